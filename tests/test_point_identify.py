"""Real flight data: the point-identify pipelines reproduce the published output-error estimates
(sample_logs/flight/README.md) and the stage behaves as a stage (outputs, figures, manifest,
up-to-date rerun, --where, warnings, clear failures)."""

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import FLIGHT_DATA as DATA
from conftest import PIPELINES as PIPES
from conftest import reference, tsid

from tsid_cli.pipeline import load_pipeline, run_pipeline
from tsid_cli.workspace import Workspace

TC3 = reference("attas-tc3", "fit")
TC11 = reference("attas-tc11", "published")
# each segment from its own first sample: an independent implementation converged tightly
TC11_OWN = reference("attas-tc11", "own-start")
HFB_ROW1 = reference("hfb320", "oem")
HFB_ROW2 = reference("hfb320", "tight")


def run(name: str, work: Path):
    assert (DATA / "README.md").is_file(), f"real flight data missing at {DATA}"
    return run_pipeline(load_pipeline(PIPES / name), Workspace(work))


def estimates(work: Path, fit: str) -> dict[str, pd.Series]:
    est = pd.read_parquet(work / "point-identify" / "estimates.parquet")
    return {r.parameter: r for r in est[est["fit"] == fit].itertuples(index=False)}


def assert_close(got: dict, ref: dict, rel: float):
    dev = {k: abs(got[k].value / v - 1) for k, v in ref.items()}
    assert max(dev.values()) < rel, {k: f"{d:.1e}" for k, d in dev.items()}


@pytest.fixture(scope="module")
def tc3(tmp_path_factory):
    work = tmp_path_factory.mktemp("tc3")
    run("attas-tc3", work)
    return work


def test_tc3_reproduces_published_estimates(tc3):
    est = estimates(tc3, "fit")
    assert_close(est, TC3, 5e-5)          # the table's rounding: Ldr is printed 1.1452
    assert est["Lp"].std == pytest.approx(4e-3, rel=0.25)
    assert est["Lda"].std == pytest.approx(1e-2, rel=0.25)
    assert est["Nbeta"].std == pytest.approx(1e-2, rel=0.25)
    assert all(r.std_corrected > r.std for r in est.values())  # real residuals are colored
    summary = json.loads((tc3 / "point-identify" / "summary.json").read_text())
    fit = summary["fits"][0]
    assert fit["converged"] and fit["segments"] == ["fAttasAilRud1", "fAttasAilRud2"]
    assert [h["iteration"] for h in fit["history"]] == list(range(1, fit["iterations"] + 1))
    assert fit["history"][-1]["step_sigma"] < 1e-3    # the pipeline's tol_sigma stop


def test_tc3_estimates_stand_beside_the_published_values(tc3):
    """reference.toml is read into estimates.parquet (reference, deviation_sigma in std_total)
    and summary.json, and `tsid run` prints them: the user sees the reproduction."""
    est = pd.read_parquet(tc3 / "point-identify" / "estimates.parquet").set_index("parameter")
    for k, v in TC3.items():
        assert est.loc[k, "reference"] == v
        assert est.loc[k, "deviation_sigma"] == pytest.approx((est.loc[k, "value"] - v) / est.loc[k, "std_total"])
    assert est["deviation_sigma"].abs().max() < 0.01
    fit = json.loads((tc3 / "point-identify" / "summary.json").read_text())["fits"][0]
    assert "Jategaonkar" in fit["reference"]["source"] and fit["reference"]["parameters"] == 12
    assert fit["reference"]["max_rel_deviation"] < 5e-5
    done = tsid("run", PIPES / "attas-tc3", "--work", tc3)
    assert done.returncode == 0, done.stderr
    assert "reference" in done.stdout and "dev/std_total" in done.stdout and "Jategaonkar" in done.stdout
    row = next(line for line in done.stdout.splitlines() if " Ldr " in line)
    assert "1.1452" in row and "1/s^2" in row


def test_tc3_structure_flag_is_where_the_user_reads(tc3):
    """The structure check (estimation/structure.py) on the published records: the two records
    disagree on the roll damping and aileron effectiveness beyond their noise (Lp, Lda flagged by
    the residual-based and the noise-spectrum yardstick alike, docs/estimation.md). The flag is in
    estimates.parquet's flags, in summary.json with each parameter's z per record, and a warning
    per flagged parameter."""
    from tsid_cli.estimation.structure import Z_LIMIT

    est = pd.read_parquet(tc3 / "point-identify" / "estimates.parquet").set_index("parameter")
    fit = json.loads((tc3 / "point-identify" / "summary.json").read_text())["fits"][0]
    st = fit["structure"]
    assert st["windows"] == ["fAttasAilRud1", "fAttasAilRud2", "first half of every segment",
                             "second half of every segment"]                  # no alpha, no v_tas
    assert {"Lp", "Lda"} <= set(st["flagged"])
    assert sorted(st["flagged"]) == sorted(est.index[est["flags"].str.contains("structure")])
    assert set(st["z"]) == set(TC3)
    assert all(max(st["z"][n]) > Z_LIMIT for n in st["flagged"])
    assert all(any(w.startswith(f"parameter {n}: window") and "structure" in w for w in fit["warnings"])
               for n in st["flagged"])


def test_tc3_stage_outputs_figures_and_rerun(tc3):
    stage = tc3 / "point-identify"
    fits = pd.read_parquet(stage / "fits.parquet")
    assert set(fits["segment"]) == {"fAttasAilRud1", "fAttasAilRud2", "all"}
    assert set(fits["output"]) == {"p", "r"}
    assert (fits["theil"] < 0.15).all() and (fits["rms"] > 0).all()
    res = pd.read_parquet(stage / "residuals.parquet")
    assert len(res) == 2 * 2 * 1502
    np.testing.assert_allclose(res["measured"] - res["model"], res["residual"], atol=1e-15)
    corr = pd.read_parquet(stage / "correlation.parquet")
    assert len(corr) == 144 and np.allclose(corr[corr.parameter == corr.other]["corr"], 1.0)
    for seg in ("fAttasAilRud1", "fAttasAilRud2"):
        png = stage / "figures" / f"fit_{seg}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000
    manifest = json.loads((stage / "manifest.json").read_text())
    assert manifest["outcome"] in ("ok", "ok with warnings")
    assert {o["path"] for o in manifest["outputs"]} >= {"estimates.parquet", "fits.parquet", "residuals.parquet",
                                                        "correlation.parquet", "summary.json"}
    again = run("attas-tc3", tc3)
    assert [o.status for o in again] == ["up to date", "up to date"]


def test_tc3_estimates_say_at_which_flight_condition_they_hold(tc3):
    """Without a trim stage the condition is the mean of the segments' samples; units in the
    field metadata; what the records lack (mass, configuration) is NaN."""
    import pyarrow.parquet as pq

    path = tc3 / "point-identify" / "estimates.parquet"
    est = pd.read_parquet(path)
    flights = [pd.read_parquet(tc3 / "ingest" / f"{f}.parquet") for f in ("fAttasAilRud1", "fAttasAilRud2")]
    for col, channel in (("h", "h"), ("v_tas", "v_tas"), ("mach", "mach"), ("alpha_trim", "alpha")):
        want = np.mean([f[channel].mean() for f in flights])
        assert est[col].nunique() == 1 and est[col].iloc[0] == pytest.approx(want, rel=1e-12), col
    assert est["mass"].isna().all() and (est["load_state"] == "").all()
    units = {f.name: (f.metadata or {}).get(b"unit", b"").decode() for f in pq.read_schema(path)}
    assert units["h"] == "m" and units["v_tas"] == "m/s" and units["alpha_trim"] == "rad" and units["mach"] == "1"


def test_tc11_both_initial_state_variants(tmp_path):
    run("attas-tc11", tmp_path)
    assert_close(estimates(tmp_path, "published"), TC11, 1e-5)
    own = estimates(tmp_path, "own-start")
    assert_close(own, TC11_OWN, 1e-5)
    assert own["Mde"].value == pytest.approx(-7.2265, abs=2e-4)


def test_hfb320_output_error_from_readme_start_values(tmp_path):
    run("hfb320", tmp_path)
    oem = estimates(tmp_path, "oem")
    tight = estimates(tmp_path, "tight")
    assert_close(oem, HFB_ROW1, 1e-3)
    assert_close(tight, HFB_ROW2, 1e-4)
    summary = {f["fit"]: f for f in json.loads((tmp_path / "point-identify" / "summary.json").read_text())["fits"]}
    assert summary["oem"]["iterations"] == 5
    assert summary["oem"]["det_r"] == pytest.approx(3.0161e-24, rel=1e-4)
    assert summary["tight"]["det_r"] == pytest.approx(3.0161391e-24, rel=1e-7)
    assert tight["Cmq"].std == pytest.approx(0.68, rel=0.05)
    corr = pd.read_parquet(tmp_path / "point-identify" / "correlation.parquet")
    c = corr[(corr.fit == "tight") & (corr.parameter != corr.other)]
    top = c.loc[c["corr"].abs().idxmax()]
    assert {top.parameter, top.other} == {"Cm0", "CmV"} and abs(top["corr"]) == pytest.approx(0.985, abs=0.003)
    assert "corr" in tight["Cm0"].flags


@pytest.fixture(scope="module")
def elv(tmp_path_factory):
    """A workspace with the two elevator records ingested."""
    work = tmp_path_factory.mktemp("elv")
    pipe = load_pipeline(PIPES / "attas-tc11")  # by the stage command: the fits below are the commands' own
    done = tsid("ingest", *pipe.logs, "-c", pipe.base / pipe.config["ingest"]["channels"], "--work", work)
    assert done.returncode == 0, done.stderr
    return work


def test_cli_where_selects_segments_and_json_summary(elv):
    r = tsid("point-identify", "--work", elv, "--model", PIPES / "attas-tc11" / "model.toml", "--dt", "0.04",
             "--where", "flight == 'fAttasElv2' and duration > 20", "--no-figures", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    fit = doc["fits"][0]
    assert fit["segments"] == ["fAttasElv2"] and fit["converged"]
    assert {e["parameter"] for e in fit["estimates"]} == set(TC11)
    r = tsid("point-identify", "--work", elv, "--model", PIPES / "attas-tc11" / "model.toml", "--where",
             "duration > 1000", "--no-figures")
    assert r.returncode == 2 and "selects no segment" in r.stderr and "Traceback" not in r.stderr
    r = tsid("point-identify", "--work", elv, "--model", PIPES / "attas-tc11" / "model.toml", "--where",
             "durration > 1", "--no-figures")
    assert r.returncode == 2 and "unknown column 'durration'" in r.stderr


def test_cli_config_file_gives_the_pipeline_fits(elv, tmp_path):
    """--config takes the [point-identify] table of a pipeline.toml (model files relative to it),
    from any working folder; --where overrides every fit's; neither --model nor --config: exit 2."""
    r = tsid("point-identify", "--work", elv, "--config", PIPES / "attas-tc11" / "pipeline.toml",
             "--where", "flight == 'fAttasElv1' or flight == 'fAttasElv2'", "--no-figures", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    fits = {f["fit"]: f for f in json.loads(r.stdout)["fits"]}
    assert set(fits) == {"published", "own-start"}
    est = {e["parameter"]: e["value"] for e in fits["published"]["estimates"]}
    assert max(abs(est[k] / v - 1) for k, v in TC11.items()) < 1e-4
    r = tsid("point-identify", "--work", elv, "--no-figures")
    assert r.returncode == 2 and "give --model" in r.stderr and "Traceback" not in r.stderr


def test_cli_divergent_start_is_exit_4(elv, tmp_path):
    text = (PIPES / "attas-tc11" / "model.toml").read_text()
    bad = tmp_path / "unstable.toml"
    bad.write_text(text.replace('Ma  = { value = -3.0', 'Ma  = { value = 300.0'))
    before = (elv / "ingest" / "manifest.json").read_bytes()
    r = tsid("point-identify", "--work", elv, "--model", bad, "--dt", "0.04", "--no-figures")
    assert r.returncode == 4, r.stderr
    assert "diverges from the start values" in r.stderr and "Traceback" not in r.stderr
    assert (elv / "ingest" / "manifest.json").read_bytes() == before


def test_unexcited_input_and_unidentifiable_parameter_are_warned(elv, tmp_path):
    """Two terms these records cannot resolve: a gear increment (the gear stays up: no
    sensitivity at all) and a stabiliser-trim derivative (ih_trim barely moves, so it cannot be
    told apart from the bias M0). The user is told about both."""
    text = (PIPES / "attas-tc11" / "model.toml").read_text()
    text = text.replace('de = "de"', 'de = "de"\nih = "ih_trim"\ngear = "gear"')
    text = text.replace('q = "M0 + Ma*alpha + Mq*q + Mde*de"',
                        'q = "M0 + Ma*alpha + Mq*q + Mde*de + Mih*ih + dM_gear*gear"')
    text += 'Mih = { value = -1.0, unit = "1/s^2", description = "stabiliser trim" }\n'
    text += 'dM_gear = { value = 0.01, unit = "rad/s^2", description = "gear-down pitch increment" }\n'
    model = tmp_path / "with_ih.toml"
    model.write_text(text)
    r = tsid("point-identify", "--work", elv, "--model", model, "--dt", "0.04", "--no-figures", "--json")
    assert r.returncode == 0, r.stderr
    fit = json.loads(r.stdout)["fits"][0]
    warns = "\n".join(fit["warnings"])
    assert "input gear: no excitation" in warns
    assert "parameter dM_gear: no sensitivity in this data (not identifiable)" in warns
    assert "parameters M0 and Mih: correlation" in warns
    est = {e["parameter"]: e for e in fit["estimates"]}
    assert "unidentifiable" in est["dM_gear"]["flags"] and est["dM_gear"]["value"] == 0.01
    assert "corr" in est["Mih"]["flags"] and "corr" in est["M0"]["flags"]
    # the resolvable parameters still come out: Ma, Mq within a few sigma of the published fit
    for k in ("Za", "Ma", "Mq"):
        assert abs(est[k]["value"] - TC11_OWN[k]) < 5 * est[k]["std"], k


def test_one_fit_per_segment_in_worker_processes(elv, tmp_path):
    """group = "segment": each elevator record fitted alone (two work units in two processes);
    each matches a fit of that record made directly. `workers` says where the work runs, not
    what it gives: it is not hashed, so another value leaves the stage up to date."""
    from tsid_cli.estimation.problem import FitOptions, run_fit
    from tsid_cli.model import load_model
    from tsid_cli.stages import point_identify as stage
    from tsid_cli.workspace import run_stage, staleness

    ws = Workspace(elv)
    cfg = {"model": "model.toml", "dt": 0.04, "group": "segment", "workers": 2, "figures": False}
    with ws.lock():
        out = run_stage(ws, stage.plan(ws, cfg, PIPES / "attas-tc11"), stage.run, force=True)
    assert "workers" not in out.manifest["params"]
    assert staleness(ws, stage.plan(ws, {**cfg, "workers": 1}, PIPES / "attas-tc11")) == []
    est = pd.read_parquet(elv / "point-identify" / "estimates.parquet")
    assert sorted(set(est["fit"])) == ["fit/fAttasElv1", "fit/fAttasElv2"]
    model = load_model(PIPES / "attas-tc11" / "model.toml")
    seg = {c: v.to_numpy() for c, v in pd.read_parquet(elv / "ingest" / "fAttasElv2.parquet").items()}
    direct = run_fit(model, model.prepare([seg], names=["fAttasElv2"], dt=0.04), FitOptions(), ["fAttasElv2"])
    got = est[est["fit"] == "fit/fAttasElv2"].set_index("parameter")["value"]
    np.testing.assert_allclose(got[model.param_names].to_numpy(), direct.result.value, rtol=1e-12)


def test_each_fit_may_have_its_own_model_and_where(elv, tmp_path):
    """fits = [{model, where}, ...]: one stage run holds fits of different models over different
    segments (the Transall pipeline's longitudinal and lateral fits); each equals the same fit
    run alone, and a changed second model reruns the stage."""
    from tsid_cli.stages import point_identify as stage
    from tsid_cli.workspace import run_stage

    ws = Workspace(elv)
    variant = tmp_path / "no_zq.toml"
    variant.write_text((PIPES / "attas-tc11" / "model.toml").read_text() + "\n")
    both = {"dt": 0.04, "figures": False, "workers": 1, "fits": [
        {"name": "one", "model": "model.toml", "where": "flight == 'fAttasElv1'"},
        {"name": "two", "model": str(variant), "where": "flight == 'fAttasElv2'", "fix": ["Zq"]},
    ]}
    with ws.lock():
        out = run_stage(ws, stage.plan(ws, both, PIPES / "attas-tc11"), stage.run, force=True)
    est = pd.read_parquet(elv / "point-identify" / "estimates.parquet").set_index(["fit", "parameter"])
    summary = json.loads((elv / "point-identify" / "summary.json").read_text())["fits"]
    assert [(f["fit"], f["segments"], Path(f["model"]).name) for f in summary] == [
        ("one", ["fAttasElv1"], "model.toml"), ("two", ["fAttasElv2"], "no_zq.toml")]
    assert {str(variant.resolve()), str((PIPES / "attas-tc11" / "model.toml").resolve())} == {
        str((PIPES / "attas-tc11" / c["path"]).resolve()) for c in out.manifest["configs"]}
    with ws.lock():
        assert run_stage(ws, stage.plan(ws, both, PIPES / "attas-tc11"), stage.run).status == "up to date"
        variant.write_text(variant.read_text() + "# edited\n")
        assert run_stage(ws, stage.plan(ws, both, PIPES / "attas-tc11"), stage.run).status == "ran"
    alone = {"dt": 0.04, "figures": False, "model": str(variant), "where": "flight == 'fAttasElv2'", "fix": ["Zq"]}
    with ws.lock():
        run_stage(ws, stage.plan(ws, alone, PIPES / "attas-tc11"), stage.run, force=True)
    ref = pd.read_parquet(elv / "point-identify" / "estimates.parquet").set_index("parameter")["value"]
    np.testing.assert_allclose(est.loc["two"]["value"][ref.index].to_numpy(), ref.to_numpy(), rtol=1e-12)
    assert not est.loc[("two", "Zq"), "free"] and est.loc[("one", "Zq"), "free"]


@pytest.mark.parametrize("cfg, message", [
    ({"model": "model.toml", "fits": [{"name": "a", "tol_x": 1}]}, "fits[0]: unknown key 'tol_x'"),
    ({"model": "model.toml", "fits": [{"name": "a"}, {"name": "a"}]}, "fit names must be unique"),
    ({"model": "model.toml", "fits": [{"initial_state": "sometimes"}]}, "'initial_state' must be one of"),
    ({"model": "model.toml", "horizon": [0.7, 0.3]}, "'horizon' must be an increasing list"),
    ({"model": "nope.toml"}, "nope.toml: model file not found"),
    ({"model": "model.toml", "segments": [{"flight": "x", "t0": "a"}]}, "segments[0]: 't0' must be a number"),
    ({"model": "model.toml", "dt": -1}, "'dt' must be a positive number"),
    ({"model": "model.toml", "colour": 1}, "unknown key 'colour'"),
    ({"fits": [{"name": "a", "model": "model.toml"}, {"name": "b"}]}, "fits[1] has none and there is no stage"),
    ({"fits": [{"name": "a", "model": "model.toml", "where": 3}]}, "fits[0]: 'where' must be a string"),
])
def test_config_errors_name_the_key(elv, cfg, message):
    from tsid_cli.errors import TsidError
    from tsid_cli.stages import point_identify as stage

    with pytest.raises(TsidError) as err:
        stage.plan(Workspace(elv), cfg, PIPES / "attas-tc11")
    assert message in str(err.value)


def test_fit_option_errors_name_the_fit_and_parameter(elv):
    from tsid_cli.errors import TsidError
    from tsid_cli.stages import point_identify as stage
    from tsid_cli.workspace import run_stage

    ws = Workspace(elv)
    cfg = {"model": "model.toml", "dt": 0.04, "figures": False, "fits": [{"name": "x", "fix": ["Mqq"]}]}
    with ws.lock(), pytest.raises(TsidError, match="fit 'x': unknown parameter 'Mqq'"):
        run_stage(ws, stage.plan(ws, cfg, PIPES / "attas-tc11"), stage.run, force=True)


@pytest.mark.parametrize("text, message", [
    ('[fits.published]\nvalues = { Ma = -4.9 }\n', "[fits.published] needs a 'source'"),
    ('source = "x"\n[fits.published]\nvalue = { Ma = -4.9 }\n', "unknown key 'value'"),
    ('source = "x"\n[fits.published]\nvalues = { Ma = "a" }\n', "'Ma' must be a number"),
    ('source = "x"\n[fits.other]\nvalues = { Ma = -4.9 }\n', "[fits.other] names no fit of"),
])
def test_reference_file_errors_name_the_file_and_key(elv, tmp_path, text, message):
    from tsid_cli.errors import TsidError
    from tsid_cli.stages import point_identify as stage

    (tmp_path / "ref.toml").write_text(text)
    cfg = {"model": str(PIPES / "attas-tc11" / "model.toml"), "reference": "ref.toml",
           "fits": [{"name": "published"}, {"name": "own"}]}
    with pytest.raises(TsidError) as err:
        stage.plan(Workspace(elv), cfg, tmp_path)
    assert message in str(err.value) and "ref.toml" in str(err.value)


def test_reference_naming_an_unknown_parameter_fails_the_run(elv, tmp_path):
    from tsid_cli.errors import TsidError
    from tsid_cli.stages import point_identify as stage
    from tsid_cli.workspace import run_stage

    (tmp_path / "ref.toml").write_text('source = "x"\n[fits.fit]\nvalues = { Mqq = -2.0 }\n')
    ws = Workspace(elv)
    cfg = {"model": str(PIPES / "attas-tc11" / "model.toml"), "dt": 0.04, "figures": False, "input_noise": False,
           "reference": "ref.toml"}
    with ws.lock(), pytest.raises(TsidError, match=r"ref.toml: \[fits.fit\] values: 'Mqq' is not a parameter"):
        run_stage(ws, stage.plan(ws, cfg, tmp_path), stage.run, force=True)


def test_flight_condition_of_a_fit_is_the_mean_over_its_segments_of_the_trim_table():
    from tsid_cli.stages.point_identify import CONDITION, condition

    table = pd.DataFrame({"segment": ["a", "b", "c"], "h": [2400.0, 2500.0, 9999.0], "v_tas": [100.0, 110.0, 1.0],
                          "alpha_trim": [0.02, np.nan, 0.5], "load_state": ["none", "dropped", "none"]})
    samples = [{"h": np.full(5, 1.0), "mach": np.full(5, 0.3)}, {"h": np.full(5, 2.0), "mach": np.full(5, 0.4)},
               {"h": np.full(5, 3.0)}]
    got = condition(table, samples, [0, 1])
    assert set(got) == set(CONDITION)
    assert got["h"] == 2450.0 and got["v_tas"] == 105.0 and got["alpha_trim"] == 0.02   # the table wins
    assert got["mach"] == pytest.approx(0.35)          # not in the table: from the samples
    assert got["load_state"] == "none,dropped" and np.isnan(got["mass"])
    assert np.isnan(condition(table, samples, [1, 2])["mach"])   # a segment without the channel
