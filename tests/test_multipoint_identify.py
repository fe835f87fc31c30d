"""Stage multipoint-identify on the sample campaign.

Fast: two clean conditions (8,000 ft 190 KCAS, 26,000 ft 170 KCAS) ingested, calibrated on
every fourth sample (12.5 Hz; the sensor errors and the global fit's estimates move by a
fraction of their sigmas, and the calibration, most of this module's time, takes a third of
its full-rate time) and cut, the global model over both 3-2-1-1s in one fit: database.toml is
a model file every command reads (estimates as values, sigmas as std, the [identified] table
with the condition range of the segments), per-segment fit metrics, and a filter selecting
nothing is an error naming it.
The truth check (about 25 s): the pipeline's chain over the five clean conditions and the level
turns with calibration, the point fits per condition as guidance, and every local derivative of
the global model within 3 sigma of the truth's at each condition but the one the fit flags as
not identifiable (CN_q), and the drag polar against the truth's (docs/estimation.md,
"Multipoint identification"). The stated accuracy of the thrust channels in the sigmas.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from conftest import LOGS, TRANSALL, run_stage_in, tsid

from tsid_cli.errors import TsidError
from tsid_cli.model import load_model
from tsid_cli.pipeline import load_pipeline
from tsid_cli.stages import calibrate, ingest, multipoint_identify, point_identify, trim
from tsid_cli.workspace import Workspace

PIPE = TRANSALL
FAST = ["sysid_h08_v190_f00_cg28", "sysid_h26_v170_f00_cg28"]
CLEAN = ["rampclosed_h08_v130_f00", "gearup_h16_v140_f00", "sysid_h26_v170_f00_cg28", "sysid_h08_v190_f00_cg28",
         "sysid_h08_v240_f00_cg28"]
TURNS = "turn_h08_v190_f00"

pytestmark = pytest.mark.skipif(not (LOGS / "truth" / f"{FAST[1]}.json").is_file(), reason="sample_logs/ not present")


def run(work, module, config):
    return run_stage_in(work, module, config, base=PIPE)


@pytest.fixture(scope="module")
def fast(tmp_path_factory):
    work = Workspace(tmp_path_factory.mktemp("mp-fast"))
    cfg = load_pipeline(PIPE).config
    run(work, ingest, {**cfg["ingest"], "logs": [str(LOGS / f"{n}.csv.gz") for n in FAST]})
    run(work, calibrate, {**cfg["calibrate"], "figures": False, "decimate": 4})
    run(work, trim, cfg["trim"])
    # two conditions: the alpha and Mach curvatures, the power and the drag's Mach slope held
    held = ["Cm_aa", "Cm_dwa", "Cm_dea", "CN_dea", "Cm_dd", "CN_aa", "CN_CS", "Cm_CS", "CD_a2", "CD_M"]
    run(work, multipoint_identify, {"model": "global.toml", "where": "kind == 'elevator_3211'", "figures": False,
                                    "fix": held})
    return work


def test_database_is_a_model_file_with_sigmas_and_the_condition_range(fast):
    folder = fast.stage_dir("multipoint-identify")
    db = load_model(folder / "database.toml")
    est = pd.read_parquet(folder / "estimates.parquet").set_index("parameter")
    seg = pd.read_parquet(fast.stage_dir("trim") / "segments.parquet")
    used = seg[seg.kind == "elevator_3211"]
    ident = db.spec.identified
    assert ident["stage"] == "multipoint-identify" and ident["std"] == "std_total_cal"
    assert sorted(ident["segments"]) == sorted(used.segment)
    by_name = {p.name: p for p in db.spec.parameters}
    for name in ("CN_a0", "CN_aM", "Cm_a0", "Cm_aM", "Cm_q", "Cm_de0", "CN_de0"):
        assert by_name[name].value == pytest.approx(est.value[name], rel=1e-12)
        assert by_name[name].std == pytest.approx(est.std_total_cal[name], rel=1e-12)
        assert by_name[name].std >= est.std_corrected[name] > 0       # the calibration's share added
    # the offsets follow the calibration's sensor errors (an alpha-vane bias moves CN0 by CN_alpha times it)
    assert est.std_calibration["CN0"] > est.std_corrected["CN0"]
    corr = ident["correlation"]
    assert "CN_a0" in corr["parameters"] and len(corr["matrix"]) == len(corr["parameters"])
    assert np.isnan(by_name["Cm_aa"].std)                  # held: no sigma
    lo, hi = ident["range"]["mach"]
    assert lo < 0.34 and hi > 0.41                        # both conditions: Mach 0.33 and 0.42
    # the Mach dependence the two conditions show: the lift-curve slope rises with Mach
    assert est.value["CN_aM"] > 3 * est.std_corrected["CN_aM"]


def test_fit_metrics_per_segment_and_whole(fast):
    folder = fast.stage_dir("multipoint-identify")
    fits = pd.read_parquet(folder / "fits.parquet")
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["converged"] and set(fits.segment) == {*summary["segments"], "all"}
    assert set(fits.output) == {"alpha", "q", "ax_cg"} and (fits.rms > 0).all()
    assert pd.read_parquet(folder / "guidance.parquet").empty      # no point-identify in this workspace


def test_where_selecting_nothing_is_an_error(fast):
    with pytest.raises(TsidError, match="selects no segment"):
        run(fast, multipoint_identify, {"model": "global.toml", "where": "kind == 'elevator_3211' and flap_deg > 90",
                                        "figures": False})


def test_show_prints_the_database_parameters(fast):
    res = tsid("show", "multipoint-identify", "--work", fast.root)
    assert res.returncode == 0, res.stderr
    assert "basic database" in res.stdout and "CN_a0" in res.stdout and "CD0" in res.stdout
    assert "Cm_aa" not in res.stdout                       # held in this fit: not an estimate


def test_command_needs_a_model_or_a_config(fast):
    res = tsid("multipoint-identify", "--work", fast.root)
    assert res.returncode == 2 and "give --model GLOBAL.toml or --config FILE" in res.stderr


def test_stated_accuracy_of_a_channel_enters_the_sigmas(fast, tmp_path):
    """accuracy = { thrust_1 = {bias, scale}, ... }: the thrust channels' stated errors join
    calibrate's in std_calibration (the drag level leans on the thrust: CD0's sigma grows by at
    least the scale error's share) and in the database's [identified.calibration]; a channel in no
    flight is an error."""
    import shutil

    work = Workspace(shutil.copytree(fast.root, tmp_path / "w"))
    held = ["Cm_aa", "Cm_dwa", "Cm_dea", "CN_dea", "Cm_dd", "CN_aa", "CN_CS", "Cm_CS", "CD_a2", "CD_M"]
    cfg = {"model": "global.toml", "where": "kind == 'elevator_3211'", "figures": False, "fix": held}
    acc = {c: {"bias": 1000.0, "scale": 0.03} for c in ("thrust_1", "thrust_2")}
    run(work, multipoint_identify, {**cfg, "accuracy": acc})
    folder = work.stage_dir("multipoint-identify")
    est = pd.read_parquet(folder / "estimates.parquet").set_index("parameter")
    before = pd.read_parquet(fast.stage_dir("multipoint-identify") / "estimates.parquet").set_index("parameter")
    assert est.value["CD0"] == pytest.approx(before.value["CD0"], rel=1e-9)       # the estimates stay
    # the thrust's share: at trim the thrust is the drag, so its 3 % scale error alone is 3 % of CD0
    thrust = np.sqrt(est.std_calibration["CD0"] ** 2 - before.std_calibration["CD0"] ** 2)
    assert thrust > 0.03 * est.value["CD0"] and thrust > 3 * before.std_calibration["CD0"]
    cal = load_model(folder / "database.toml").calibration_jacobian()
    assert cal is not None and {"bias_thrust_1", "scale_thrust_2", "bias_alpha"} <= set(cal[1])
    with pytest.raises(TsidError, match="accuracy: channel 'thrust_9' is in none of the flights"):
        run(work, multipoint_identify, {**cfg, "accuracy": {"thrust_9": {"bias": 1.0}}})


def truth_at(flight: str) -> dict[str, float]:
    """The truth's local derivatives in the global model's terms at the flight's 3-2-1-1 trim."""
    meta = json.loads((LOGS / "truth" / f"{flight}.json").read_text())
    d = meta["local_derivatives"]
    t0 = next(e["t"] for e in meta["events"] if e["event"] == "elevator_3211") - 1.0
    tr = pd.read_parquet(LOGS / "truth" / f"{flight}.parquet")
    at = tr.iloc[int(np.searchsorted(tr.t.to_numpy(), t0))]
    return {"CN_alpha": d["CL_alpha"] + at.CD, "CN_q": d["CL_q"], "CN_de": d["CL_de"], "Cm_alpha": d["Cm_alpha"],
            "Cm_q": d["Cm_q"], "Cm_de": d["Cm_de"]}


def test_global_model_against_the_truth_at_each_condition(tmp_path):
    """The pipeline's point-identify guidance fits and multipoint-identify over the five clean
    conditions and the level turns: every local derivative of the global model within 3 sigma
    of the truth's at each condition (the issue's truth check), but the one the fit itself
    reports as not identifiable from the data (CN_q)."""
    work = Workspace(tmp_path)
    cfg = load_pipeline(PIPE).config
    run(work, ingest, {**cfg["ingest"], "logs": [str(LOGS / f"{n}.csv.gz") for n in [*CLEAN, TURNS]]})
    run(work, calibrate, {**cfg["calibrate"], "figures": False})
    run(work, trim, cfg["trim"])
    guide = [f for f in cfg["point-identify"]["fits"] if f["name"].startswith("sp-")]
    run(work, point_identify, {"fits": guide, "figures": False, "workers": 1})
    run(work, multipoint_identify, {**cfg["multipoint-identify"], "figures": False})
    cond = pd.read_parquet(work.stage_dir("multipoint-identify") / "conditions.parquet")
    flight = {f["name"]: f["where"].split("flight == '")[1].rstrip("'") for f in guide}
    assert len(cond.fit.unique()) == 5
    summary = json.loads((work.stage_dir("multipoint-identify") / "summary.json").read_text())
    est = pd.read_parquet(work.stage_dir("multipoint-identify") / "estimates.parquet").set_index("parameter")
    unidentified = {n for n, f in est["flags"].items() if "rel_std" in f.split(",")}
    assert "CN_q" in unidentified            # a lift of 0.4 % of the turns' CL: relative sigma above 50 %
    seen = set()
    for _, r in cond.iterrows():
        if r.parameter in unidentified:
            continue
        t = truth_at(flight[r.fit])[r.parameter]
        seen.add(r.parameter)
        assert abs(r["global"] - t) < 3 * r.global_std, (r.fit, r.parameter, r["global"], r.global_std, t)
    assert seen == {"CN_alpha", "CN_de", "Cm_alpha", "Cm_q", "Cm_de"}
    # the drag polar against the same form fitted to the truth's own drag over the same segments
    table = pd.read_parquet(work.stage_dir("trim") / "segments.parquet")
    rows = [], []
    for seg in table[table.segment.isin(summary["segments"])].itertuples():
        tr = pd.read_parquet(LOGS / "truth" / f"{seg.flight}.parquet")
        tr = tr[(tr.t >= seg.t0 - 1e-9) & (tr.t <= seg.t1 + 1e-9)]
        a = tr.alpha.to_numpy()
        rows[0].append(np.column_stack([np.ones_like(a), a, a**2, tr.mach.to_numpy() - 0.35]))
        rows[1].append(tr.CD.to_numpy())
    polar = np.linalg.lstsq(np.vstack(rows[0]), np.concatenate(rows[1]), rcond=None)[0]
    for name, ref in zip(("CD0", "CD_a", "CD_a2", "CD_M"), polar, strict=True):
        assert abs(est.value[name] - ref) < 3 * est.std_total_cal[name], (name, est.value[name], ref)
    guidance = pd.read_parquet(work.stage_dir("multipoint-identify") / "guidance.parquet").set_index(
        ["parameter", "variable"])
    assert guidance.degree["Cm_de", "alpha"] >= 1 and guidance.degree["CN_alpha", "mach"] >= 1
