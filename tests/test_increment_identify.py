"""Stage increment-identify: configuration increments on a fixed basic model.

Truth check (slow, 80 s): the gear-down flight of the sample campaign (ingested, calibrated on every
fourth sample, cut by trim) and, as the basic model, the simulator database with its gear
increments withheld (pipelines/transall/simulator.toml: the truth's aerodynamics on the recorded
thrust, mass and c.g., gear parameters set to 0 as campaign.toml [effects] gear lists them): the
six gear increments come back within 3 std_total of the truth's, and the figures and the database
with the increments are written. The increments file's errors name the file and the key. The
pipeline's own groups on the global database and the flapped point models (`tsid run
pipelines/transall` over the sixteen logs, about 100 s) against the truth: every increment within
3 std_total (the yawing-moment ones about the c.g., as the lateral point models carry them), the
airdrop's fits as the seed's Fig. 7 (docs/increments.md gives the figures).
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pandas as pd
import pytest
from conftest import LOGS, TRANSALL, run_stage_in, tsid

from tsid_cli.diagnose.increments import load_increments
from tsid_cli.errors import TsidError
from tsid_cli.model import load_model
from tsid_cli.pipeline import load_pipeline
from tsid_cli.stages import calibrate, increment_identify, ingest, trim
from tsid_cli.workspace import Workspace

GEAR = "geardn_h16_v140_f00"
TRUTH_FILE = tomllib.loads((TRANSALL / "truth.toml").read_text())
TRUTH = TRUTH_FILE["parameters"]
GEAR_TRUTH = {"dCL": "dCL_gear", "dCD": "dCD_gear", "dCm": "dCm_gear", "dCm_q": "dCm_q_gear",
              "dCY_beta": "dCY_beta_gear", "dCn_beta": "dCn_beta_gear"}

pytestmark = pytest.mark.skipif(not (LOGS / "truth" / f"{GEAR}.json").is_file(), reason="sample_logs/ not present")


def _truth(name: str) -> float:
    v = TRUTH[name]
    return float(v["value"] if isinstance(v, dict) else v)


@pytest.fixture(scope="module")
def gear(tmp_path_factory):
    root = tmp_path_factory.mktemp("inc-gear")
    work = Workspace(root / "work")
    cfg = load_pipeline(TRANSALL).config
    run_stage_in(work, ingest, {**cfg["ingest"], "logs": [str(LOGS / f"{GEAR}.csv.gz")]})
    run_stage_in(work, calibrate, {**cfg["calibrate"], "figures": False, "decimate": 4})
    run_stage_in(work, trim, cfg["trim"])
    withheld = tomllib.loads((TRANSALL / "campaign.toml").read_text())["effects"]["gear"]["set"]
    base = root / "no-gear.toml"
    base.write_text(load_model(TRANSALL / "simulator.toml").with_values(withheld).spec.source)
    incr = root / "gear.toml"
    incr.write_text('[[group]]\nname = "gear"\nwhere = "gear == 1 and (kind == \'elevator_3211\' or '
                    'kind == \'rudder_doublet\')"\neffects = ["gear"]\n')
    run_stage_in(work, increment_identify, {"model": str(incr), "base": str(base)})
    work.files = (incr, base)
    return work


@pytest.mark.slow
def test_gear_increments_on_the_simulator_without_gear_match_the_truth(gear):
    folder = gear.stage_dir("increment-identify")
    inc = pd.read_parquet(folder / "increments.parquet").set_index("parameter")
    assert list(inc.index) == list(GEAR_TRUTH)
    for local, name in GEAR_TRUTH.items():
        row = inc.loc[local]
        truth = _truth(name)
        assert abs(row.value - truth) < 3 * row.std_total, (local, row.value, truth, row.std_total)
        assert row.std_total >= row.std_corrected > 0
    # the calibration's sensor errors, not the data's noise, set the lift and moment offsets' sigmas
    assert inc.loc["dCL", "std_calibration"] > 3 * inc.loc["dCL", "std_corrected"]
    assert (inc.std_base == 0).all()                      # a basic model without sigmas


@pytest.mark.slow
def test_fits_evidence_figures_and_the_database(gear):
    folder = gear.stage_dir("increment-identify")
    fits = pd.read_parquet(folder / "fits.parquet")
    whole = fits[fits.segment == "all"].pivot(index="output", columns="model", values="rms")
    assert (whole["accounting for"] <= whole["neglecting"] * 1.0001).all()
    assert (whole["accounting for"] < 0.5 * whole["neglecting"]).any()
    ev = pd.read_parquet(folder / "evidence.parquet")
    assert ev.significant.all() and (ev.share_closed > 0.5).all()
    figs = sorted(p.name for p in (folder / "figures").glob("gear_*.png"))
    assert len(figs) == 2
    db = load_model(folder / "database.toml")
    by = {p.name: p for p in db.spec.parameters}
    inc = pd.read_parquet(folder / "increments.parquet").set_index("name")
    for name, row in inc.iterrows():
        assert by[name].value == pytest.approx(row.value, rel=1e-12)
        assert by[name].std == pytest.approx(row.std_total, rel=1e-12)
    assert db.spec.identified["stage"] == "increment-identify" and db.spec.identified["groups"] == ["gear"]
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["groups"][0]["effects"] == ["gear"] and len(summary["groups"][0]["segments"]) == 2


@pytest.mark.slow
def test_command_prints_the_increments(gear):
    incr, base = gear.files
    res = tsid("increment-identify", "--work", gear.root, "--model", incr, "--base", base, "--json")
    assert res.returncode == 0, res.stderr
    doc = json.loads(res.stdout)
    assert {r["parameter"] for r in doc["increments"]} == set(GEAR_TRUTH)
    assert doc["groups"][0]["group"] == "gear"


@pytest.mark.parametrize("text, match", [
    ("", "no \\[\\[group\\]\\] table"),
    ("[[group]]\nname = 'gear'\nwhere = 'gear == 1'\neffects = ['gear']\ncolour = 1\n", "unknown key 'colour'"),
    ("[[group]]\nname = 'gear-down'\nwhere = 'gear == 1'\neffects = ['gear']\n", "name: letters, digits"),
    ("[[group]]\nname = 'g'\nwhere = 'gear == 1'\neffects = ['wheels']\n", "unknown candidate 'wheels'"),
    ("[[group]]\nname = 'g'\nwhere = 'gear == 1'\neffects = ['gear']\n[[group]]\nname = 'g'\nwhere = 'x'\n"
     "effects = ['gear']\n", "'g': the name is used twice"),
    ("[[group]]\nname = 'g'\nwhere = 'gear == 1'\neffects = ['gear']\nestimate = ['dCX']\n",
     "estimate: 'dCX' is not a parameter"),
    ("[[group]]\nname = 'g'\neffects = ['gear']\n", "where: expected a filter"),
    ("[[group]\n", "TOML syntax error"),
])
def test_increments_file_errors_name_the_file_and_key(tmp_path, text, match):
    path = tmp_path / "inc.toml"
    path.write_text(text)
    with pytest.raises(TsidError, match=match) as err:
        load_increments(path)
    assert str(path) in str(err.value)


def test_own_candidates_join_the_library(tmp_path):
    path = tmp_path / "inc.toml"
    path.write_text("[candidates.flap_moment]\nsignals = ['flap']\n[candidates.flap_moment.parameters]\n"
                    "dCm = { value = 0.0 }\n[candidates.flap_moment.terms]\nCm = { f = 'dCm * flap' }\n"
                    "[[group]]\nname = 'flaps'\nwhere = 'flap_deg > 0'\neffects = ['flap_moment', 'gear']\n"
                    "estimate = ['flap_moment.dCm', 'dCL']\n")
    groups, library = load_increments(path)
    assert "flap_moment" in library and "speedbrake" in library
    g = groups[0]
    assert g.estimated("flap_moment", "dCm") and not g.estimated("gear", "dCm") and g.estimated("gear", "dCL")


def test_base_is_needed(tmp_path):
    work = Workspace(tmp_path / "w")
    cfg = load_pipeline(TRANSALL).config
    run_stage_in(work, ingest, {**cfg["ingest"], "logs": [str(LOGS / f"{GEAR}.csv.gz")]})
    with pytest.raises(TsidError):
        run_stage_in(work, increment_identify, {"model": str(TRANSALL / "increments.toml")})


def test_fixed_reference_values_hold_on_other_segments():
    """A shared reference with a value (what an identified model records) is that value on any
    segments; without one it is the mean over the segments prepared together."""
    text = (TRANSALL / "point-short-period-lag.toml").read_text().replace(
        'include = ["aircraft.toml"]', f'include = ["{(TRANSALL / "aircraft.toml").as_posix()}"]')
    from tsid_cli.model import TRIM_ROW, model_from_text

    model = model_from_text(text, TRANSALL / "x.toml")
    segs = [{TRIM_ROW: {"trim_de": v}} for v in (-0.05, -0.07)]
    assert model.shared_references(segs) == {"de_ref": pytest.approx(-0.06)}
    fixed = model.with_values(references={"de_ref": -0.04})
    assert fixed.shared_references(segs) == {"de_ref": -0.04}
    assert "value = -0.04" in fixed.spec.source
    with pytest.raises(TsidError, match="give shared = true"):
        model_from_text(text.replace('de_ref = { column = "trim_de", shared = true }',
                                     'de_ref = { column = "trim_de", value = 0.1 }'), TRANSALL / "x.toml")


def test_covariance_from_std_and_the_identified_correlation():
    from tsid_cli.model import correlation_table, model_from_text

    text = (TRANSALL / "point-short-period-lag.toml").read_text().replace(
        'include = ["aircraft.toml"]', f'include = ["{(TRANSALL / "aircraft.toml").as_posix()}"]')
    model = model_from_text(text, TRANSALL / "x.toml")
    cov = np.array([[4.0, -1.2], [-1.2, 1.0]])
    names = model.param_names[:2]
    ident = {"stage": "t", "correlation": correlation_table(names, cov)}
    m = model.with_values(std={names[0]: 2.0, names[1]: 1.0}, identified=ident)
    got_names, got = m.covariance()
    assert got_names == names and np.allclose(got, cov)


def _about_cg(dcn: float, dcy: float, flight: str) -> float:
    """A yawing-moment increment of the truth (about its moment reference point, 25 % MAC) about
    the flight's c.g., as the lateral point models (moments = "cg") carry it:
    dCn + dCY (x_ref - x_cg) / b."""
    x_cg = float(pd.read_parquet(LOGS / "truth" / f"{flight}.parquet", columns=["xcg"]).xcg.mean())
    geo = TRUTH_FILE["geometry"]
    return dcn + dcy * (float(geo["mrp"][0]) - x_cg) / float(geo["b"])


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    from tsid_cli.pipeline import run_pipeline

    work = Workspace(tmp_path_factory.mktemp("inc-pipeline"))
    run_pipeline(load_pipeline(TRANSALL), work)
    folder = work.stage_dir("increment-identify")
    inc = pd.read_parquet(folder / "increments.parquet")
    return {"inc": {(r.group, r.effect, r.parameter): r for r in inc[inc.free].itertuples()},
            "fits": pd.read_parquet(folder / "fits.parquet"), "folder": folder}


def test_pipeline_increments_against_the_truth(pipeline):
    """The issue's truth check: pipelines/transall/increments.toml over sample_logs, each
    increment within 3 std_total of its true value: the speed brakes' lift, drag and moment and
    their downwash at the tail per flap (0: none, as in the seed), the gear's six, the ramp's
    side force, weathercock stability and yaw damping, the airdrop's load travel (docs/increments.md
    has the table)."""
    km = float(TRUTH_FILE["constants"]["km"])              # tail volume

    def brakes(group: str, flap_deg: float) -> dict:
        flap = np.radians(flap_deg)
        lag = _truth("eta_H0") * km * _truth("a_H") * _truth("deps_dsb_flap") * flap
        return {(group, "speedbrake", "dCL"): _truth("dCL_sb_flap") * flap,
                (group, "speedbrake", "dCD"): _truth("dCD_sb"),
                (group, "speedbrake", "dCm"): _truth("dCm_sb_flap") * flap,
                (group, "sb_downwash", "dCm"): lag}

    truth = {
        **brakes("speedbrake_f00", 0.0), **brakes("speedbrake_f30", 30.0), **brakes("speedbrake_f60", 60.0),
        **{("gear", "gear", k): _truth(GEAR_TRUTH[k]) for k in ("dCL", "dCD", "dCm", "dCm_q")},
        ("gear_lateral", "gear", "dCY_beta"): _truth("dCY_beta_gear"),
        ("gear_lateral", "gear", "dCn_beta"): _about_cg(_truth("dCn_beta_gear"), _truth("dCY_beta_gear"), GEAR),
        ("ramp", "ramp", "dCY_beta"): _truth("dCY_beta_ramp"),
        ("ramp", "ramp", "dCn_beta"): _about_cg(_truth("dCn_beta_ramp"), _truth("dCY_beta_ramp"), "ramp_h08_v130_f00"),
        ("ramp", "ramp", "dCn_r"): _truth("dCn_r_ramp"),
        ("load_drop", "load_travel", "k"): 1.0,
    }
    inc = pipeline["inc"]
    assert set(truth) <= set(inc)
    for key, value in truth.items():
        r = inc[key]
        assert abs(r.value - value) < 3 * r.std_total, (key, r.value, value, r.std_total)


def test_pipeline_load_drop_fits_as_the_seed_shows(pipeline):
    """The seed's Fig. 7a against 7b on the flap-20 basic model: accounting for the load's travel
    along the rails fits the pitch rate more than ten times better than the recorded mass and
    balance alone, the angle of attack at least three times."""
    fits = pipeline["fits"]
    whole = fits[(fits.group == "load_drop") & (fits.segment == "all")].pivot(index="output", columns="model",
                                                                                values="rms")
    for out, share in (("q", 0.1), ("alpha", 1 / 3)):
        assert whole.loc[out, "accounting for"] < share * whole.loc[out, "neglecting"], whole.loc[out]


def test_errors_shared_with_the_basic_model_leave_its_share(tmp_path):
    """diagnose.increments._shared_errors: the basic model's [identified.calibration] rows for the
    errors the group carries too (same name and sigma) become parameter moves per error, and the
    base covariance loses exactly J C_e J^T of them (clipped to stay a covariance); an error of
    the same name with another sigma (another calibration) is not shared; without the table
    nothing changes."""
    from tsid_cli.diagnose.increments import _shared_errors
    from tsid_cli.model import calibration_table, correlation_table

    base = load_model(TRANSALL / "point-longitudinal.toml")
    names = ["CD0", "CD_alpha"]
    sd = np.array([2e-3, 1e-2])
    jac = np.array([[1e-3, 2e-7], [0.0, 5e-7]])                      # per bias_ax, per bias_thrust_1
    cov = np.diag(sd**2)
    ident = {"correlation": correlation_table(names, cov),
             "calibration": calibration_table(names, ["bias_ax", "bias_thrust_1"], jac, [0.01, 1000.0])}
    db = base.with_values({}, dict(zip(names, sd, strict=True)), ident)
    errors, cov_e = ["bias_thrust_1", "bias_q"], np.diag([1000.0**2, 1e-6])
    got_names, got_cov = db.covariance(names)
    moves, rest = _shared_errors(db, db, got_names, got_cov, errors, cov_e)
    col = db.param_names.index("CD0")
    assert moves.shape == (2, len(db.param_names)) and moves[0, col] == pytest.approx(2e-7)
    assert not moves[1].any()
    j = jac[:, [1]]
    assert np.allclose(rest, np.diag(sd**2) - j @ np.diag([1000.0**2]) @ j.T)
    assert np.all(np.linalg.eigvalsh(rest) >= -1e-18)
    assert _shared_errors(base, base, got_names, got_cov, errors, cov_e)[0] is None
    other = _shared_errors(db, db, got_names, got_cov, ["bias_ax"], np.diag([0.02**2]))   # another calibration
    assert other[0] is None and np.allclose(other[1], got_cov)
