"""Lateral-directional point identification over the simulated Transall campaign against the truth.

ingest -> calibrate -> trim -> point-identify with the pipeline's settings; the lateral model
pipelines/transall/point-lateral.toml (states beta, p, r, phi; non-dimensional derivatives about
the actual c.g.; measured qbar and V) is fitted by output error to the two bank-to-bank
manoeuvres (the small one below the 3 deg spoiler threshold, the large one with the spoilers out
to 20 deg) and the rudder doublet of sysid_h08_v190_f00_cg28 in one fit: each segment with its own
estimated initial state, one set of offsets CY0, Cl0, Cn0; outputs beta, p, r, phi and ay_cg.

Truth: the sidecar's local derivatives (body axes, about the actual c.g.), Cl_beta moved to the
model's alpha_ref with Clb1 of truth.toml (sidecar value + Clb1 (alpha_ref - trim alpha)); the
model binds alpha_ref to the trim table's alpha_trim, shared by the fitted segments (their mean,
read back from point-identify's segments.parquet). The
comparison is made in dimensional form, as the longitudinal test does: the fit measures
qbar_cal C (qbar_cal / V_cal C for the rate derivatives) from the motion, so the truth's C is
scaled by the truth's qbar and V over the calibrated ones (means over the fitted samples:
qbar_true / qbar_cal = 1.0008 with the one-flight calibration, which leaves qbar 0.08 % low,
0.99995 with the pooled campaign calibration; V_cal / V_true within 1e-4 of 1). Against the
unscaled sidecar values every derivative is within 2.8 sigma as well (worst Cn_r, -2.7 and -2.8).

Well excited (colored-residual corrected relative sigma < 10 %): all 18 derivatives of the
sidecar's lateral list, CY_beta CY_p CY_r CY_dr, Cl_beta Cl_p Cl_r Cl_da Cl_dr Cl_sp_l Cl_sp_r,
Cn_beta Cn_p Cn_r Cn_da Cn_dr Cn_sp_l Cn_sp_r (worst CY_r, 2.1 %): the large bank-to-bank reaches
22 deg/s of roll rate and 21 deg of bank, the doublet 3.7 deg of sideslip, and the lateral
accelerometer pins the side-force derivatives. Each lies within 3 sigmas of the truth, the
default sigma std_total_cal (the controls' recorded noise counted: the 30-seed study of
docs/estimation.md finds the corrected sigma 1.6-2.6 times too small for the roll and spoiler
derivatives, std_total_cal 1.0-1.4). What had to be in the model for that (each measured by
refitting):
- the control-position skew: the recorder's 10 ms on da_l, da_r, dr, sp_l, sp_r (not calibrated)
  makes Cl_p, Cl_da and the spoilers' Cl 3-4 % too large (9-13 sigma) when ignored (asserted);
  tau_u, estimated with the derivatives, recovers the 10 ms, the controls read tau_u ahead
  (delay(u, -tau_u)); the one-sample backward difference used before left every roll derivative
  0.3 % small over 30 seeds;
- Cl_beta's alpha dependence: the noise-free truth fitted without it gives Cl_p 0.6 % and Cl_da
  0.55 % off (5 sigmas of the flight-data fit); with it the noise-free fit is exact (asserted);
- the residual alpha bias of the calibrated data (0.05 deg) in p sin(alpha): without d_alpha,
  Cn_p, Cn_da and the spoilers' Cn come out 2-3 % off (5-6 sigma);
- the residual beta scale k_beta (0.2-0.4 % here; the vane scale factor is known to 0.6 %).
Not usable, or poorly excited:
- Cl_beta_alpha (the dihedral's alpha slope, truth -0.40; estimate -0.63 +- 0.045): the CRB says
  7 %, but the manoeuvres move alpha by 0.4 deg only, and the control-position noise, which the
  output-error sigmas ignore, scatters it by 3-4 of its corrected sigmas (measured: 8
  realisations of the recorder's noise and quantisation on the truth's controls give -0.24 with
  a scatter of 0.14). A nuisance parameter that keeps Cl_p and Cl_da unbiased. The input-noise
  sigma (std_total) accounts for it: the estimate is outside 3 corrected sigmas and within 3
  total sigmas (asserted; std_total is 3.7 times std_corrected here). The same input noise
  makes the scatter of Cl_p, Cl_r, Cl_da, Cl_sp_l 1.9-2.2
  times their corrected sigma, of Cn_r 1.7 (others 0.6-1.5); the estimates are within 3 sigma.
- d_alpha (relative sigma 23 % and 77 %): within 3 sigma of the data's actual alpha error.
Calibration residuals recovered (asserted): tau_u against the sidecar's control skews, k_beta
against the calibrated / true sideslip ratio, d_alpha against the mean true-minus-calibrated alpha.

The fast tests ingest and calibrate only the identification flight (about 20 s in all); the slow
one runs the campaign pipeline's calibration (pooled over all ten flights, about 1 min).
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pandas as pd
import pytest
from conftest import LOGS
from conftest import TRANSALL as PIPE
from conftest import run_stage_in as run

from tsid_cli.model import load_model
from tsid_cli.pipeline import load_pipeline
from tsid_cli.stages import calibrate, ingest, point_identify, trim
from tsid_cli.workspace import Workspace

FLIGHT = "sysid_h08_v190_f00_cg28"
MODEL = "point-lateral.toml"
WHERE = f"(kind == 'bank_to_bank' or kind == 'rudder_doublet') and flight == '{FLIGHT}'"
WELL_EXCITED = 0.10
NSIGMA = 3.0
RATE = {"CY_p", "CY_r", "Cl_p", "Cl_r", "Cn_p", "Cn_r"}
DERIVATIVES = ["CY_beta", "CY_p", "CY_r", "CY_dr",
               "Cl_beta", "Cl_p", "Cl_r", "Cl_da", "Cl_dr", "Cl_sp_l", "Cl_sp_r",
               "Cn_beta", "Cn_p", "Cn_r", "Cn_da", "Cn_dr", "Cn_sp_l", "Cn_sp_r"]
CONTROLS = ["da_l", "da_r", "dr", "sp_l", "sp_r"]

pytestmark = pytest.mark.skipif(not (LOGS / "truth").is_dir(), reason="sample_logs/ campaign not present")


def identify(work: Workspace, logs: list[str]) -> dict:
    """ingest -> calibrate -> trim with the pipeline's settings, then the lateral point fit
    (and the same fit with the control skew held at zero)."""
    cfg = load_pipeline(PIPE).config
    run(work, ingest, {**cfg["ingest"], "logs": logs})
    run(work, calibrate, {**cfg["calibrate"], "figures": False})
    run(work, trim, cfg["trim"])
    fits = [{"name": "fit"}, {"name": "no-skew", "fix": ["tau_u"]}]
    run(work, point_identify, {"model": MODEL, "where": WHERE, "fits": fits, "figures": False, "workers": 1})
    out = work.stage_dir("point-identify")
    est = pd.read_parquet(out / "estimates.parquet")
    return {
        "est": est[est.fit == "fit"].set_index("parameter"),
        "no_skew": est[est.fit == "no-skew"].set_index("parameter"),
        "segments": pd.read_parquet(out / "segments.parquet"),
        "calibrated": pd.read_parquet(work.stage_dir("calibrate") / f"{FLIGHT}.parquet"),
    }


def fitted_samples(segments: pd.DataFrame, t: np.ndarray) -> np.ndarray:
    keep = np.zeros(t.shape, bool)
    for a, b in zip(segments.t0, segments.t1, strict=True):
        keep |= (t >= a - 1e-9) & (t <= b + 1e-9)
    return keep


def alpha_ref(segments: pd.DataFrame) -> float:
    """The model's alpha_ref for these fitted segments: [references] alpha_ref = { column =
    "alpha_trim", shared = true }, the mean of their trim-table alpha_trim (rad)."""
    ref = tomllib.loads((PIPE / MODEL).read_text())["references"]["alpha_ref"]
    assert ref == {"column": "alpha_trim", "shared": True}
    return float(segments.alpha_trim.mean())


def sidecar_local(alpha_ref: float) -> dict[str, float]:
    """The sidecar's local derivatives, Cl_beta at the model's alpha_ref (rad), and the dihedral's
    alpha slope Clb1 (the truth's table at the flight's flap; truth.toml includes it)."""
    meta = json.loads((LOGS / "truth" / f"{FLIGHT}.json").read_text())
    d, par = meta["local_derivatives"], meta["parameters"]
    tab = tomllib.loads(load_model(PIPE / "truth.toml").spec.source)["tables"]["Clb1"]
    clb1 = par["k_clb_alpha"] * float(np.interp(meta["condition"]["flap"], tab["x"], tab["y"]))
    out = {n: d[n] for n in DERIVATIVES if n != "Cl_beta"}
    out["Cl_beta"] = d["Cl_beta"] + clb1 * (alpha_ref - meta["trim"]["alpha"])
    out["Cl_beta_alpha"] = clb1
    return out


def truth_local(result: dict) -> dict[str, float]:
    """The sidecar's local derivatives in the fit's air-data frame (module docstring)."""
    cal = result["calibrated"]
    tr = pd.read_parquet(LOGS / "truth" / f"{FLIGHT}.parquet")
    t = cal.t.to_numpy()
    keep = fitted_samples(result["segments"], t)
    f_q = np.mean(np.interp(t, tr.t, tr.qbar)[keep] / cal.qbar.to_numpy()[keep])
    f_v = np.mean(cal.v_tas.to_numpy()[keep] / np.interp(t, tr.t, tr.v_tas)[keep])
    local = sidecar_local(alpha_ref(result["segments"]))
    return {n: v * f_q * (f_v if n in RATE else 1.0) for n, v in local.items()}


def sensor_truth(result: dict) -> dict[str, float]:
    """What calibration left in the data: control skew, sideslip scale, alpha bias."""
    meta = json.loads((LOGS / "truth" / f"{FLIGHT}.json").read_text())
    skews = {s["channel"]: s["skew_s"] for s in meta["sensors"] if s["channel"] in CONTROLS}
    assert len(skews) == len(CONTROLS) and len(set(skews.values())) == 1
    cal = result["calibrated"]
    tr = pd.read_parquet(LOGS / "truth" / f"{FLIGHT}.parquet")
    t = cal.t.to_numpy()
    keep = fitted_samples(result["segments"], t)
    beta_true = np.interp(t, tr.t, tr.beta)[keep]
    slope = np.polyfit(beta_true, cal.beta.to_numpy()[keep], 1)[0]
    d_alpha = np.mean(np.interp(t, tr.t, tr.alpha)[keep] - cal.alpha.to_numpy()[keep])
    return {"tau_u": next(iter(skews.values())), "k_beta": slope, "d_alpha": d_alpha}


def check(est: pd.DataFrame, truth: dict[str, float], names: list[str], sigma: str = "std_corrected") -> list[str]:
    """Names whose estimate is farther than NSIGMA sigmas (column `sigma`) from the truth."""
    return [f"{n}: {est.value[n]:.5f} +- {est[sigma][n]:.5f}, truth {truth[n]:.5f}"
            for n in names if abs(est.value[n] - truth[n]) > NSIGMA * est[sigma][n]]


@pytest.fixture(scope="module")
def one_flight(tmp_path_factory):
    work = Workspace(tmp_path_factory.mktemp("pi-lateral"))
    return identify(work, [str(LOGS / f"{FLIGHT}.csv.gz")])


def test_fitted_segments_are_the_lateral_manoeuvres(one_flight):
    seg = one_flight["segments"]
    assert sorted(seg.kind) == ["bank_to_bank", "bank_to_bank", "rudder_doublet"]


def test_well_excited_set_is_the_stated_one(one_flight):
    est = one_flight["est"]
    well = {n for n in DERIVATIVES if est.std_corrected[n] / abs(est.value[n]) < WELL_EXCITED}
    assert well == set(DERIVATIVES)


def test_derivatives_within_three_sigma_of_the_truth(one_flight):
    assert check(one_flight["est"], truth_local(one_flight), DERIVATIVES, "std_total_cal") == []


def test_calibration_residuals_are_recovered(one_flight):
    assert check(one_flight["est"], sensor_truth(one_flight), ["tau_u", "k_beta", "d_alpha"]) == []


def test_ignoring_the_control_skew_biases_the_roll_derivatives(one_flight):
    est, truth = one_flight["no_skew"], truth_local(one_flight)
    biased = check(est, truth, ["Cl_p", "Cl_da", "Cl_sp_l", "Cl_sp_r"])
    assert len(biased) == 4
    assert all(0.02 < est.value[n] / truth[n] - 1 < 0.05 for n in ["Cl_p", "Cl_da", "Cl_sp_l", "Cl_sp_r"])


def truth_fit(one_flight, fix: list[str] | None = None):
    """The lateral model fitted to the same segments of the truth's own trajectory (no sensor
    errors, no noise), each with its trim-table row; `fix` holds parameters at their start values
    (a term taken out of the model). Returns the model, its prepared data and the fit."""
    from tsid_cli.estimation.problem import fit_options, run_fit
    from tsid_cli.model import TRIM_ROW, load_model

    tr = pd.read_parquet(LOGS / "truth" / f"{FLIGHT}.parquet").astype(float)
    t = tr.t.to_numpy()
    seg = one_flight["segments"]
    segments = [{**{c: tr[c].to_numpy()[(t >= row.t0 - 1e-9) & (t <= row.t1 + 1e-9)] for c in tr.columns},
                 TRIM_ROW: row._asdict()} for row in seg.itertuples(index=False)]
    names = [str(s) for s in seg.segment]
    model = load_model(PIPE / MODEL)
    data = model.prepare(segments, names=names)
    fit = run_fit(model, data, fit_options({"fix": fix or []}, "noise-free truth"), names, segments=segments)
    return model, data, fit


@pytest.fixture(scope="module")
def exact_fit(one_flight):
    return truth_fit(one_flight)


def test_model_structure_is_exact_on_the_noise_free_truth(one_flight, exact_fit):
    """On the noise-free truth every derivative, the dihedral's alpha slope and the sensor
    residuals come out exactly."""
    _, _, fit = exact_fit
    value = dict(zip(fit.result.names, fit.result.value, strict=True))
    truth = sidecar_local(alpha_ref(one_flight["segments"]))
    worst = max(abs(value[n] / truth[n] - 1) for n in [*DERIVATIVES, "Cl_beta_alpha"])
    assert worst < 2e-4
    assert abs(value["tau_u"]) < 1e-5 and abs(value["k_beta"] - 1) < 1e-5 and abs(value["d_alpha"]) < 1e-6


def test_structure_flag_is_right_on_the_noise_free_truth(one_flight, exact_fit):
    """The structure check (estimation/structure.py) on the noise-free truth: the complete model's
    manoeuvres agree on every parameter (nothing flagged); without the dihedral's alpha slope the
    roll derivatives it biases (Cl_p, Cl_da: 0.55-0.6 %, module doc) are flagged, and the
    manoeuvres move them by more than their residual-based sigmas cover."""
    from tsid_cli.estimation.structure import structure_check

    model, data, fit = exact_fit
    assert structure_check(model, data, fit).flagged == []
    model, data, fit = truth_fit(one_flight, fix=["Cl_beta_alpha"])
    flagged = structure_check(model, data, fit).flagged
    assert {"Cl_p", "Cl_da"} <= set(flagged), flagged


def test_dihedral_alpha_slope_is_within_three_sigma_once_input_noise_counts(one_flight):
    """Outside 3 corrected sigmas (the output-error sigma ignores the control-position noise),
    within 3 total sigmas (std_total: colored residuals and input noise, estimation/inputnoise.py)."""
    est, ref = one_flight["est"], truth_local(one_flight)
    assert check(est, ref, ["Cl_beta_alpha"]) != []
    dev = abs(est.value["Cl_beta_alpha"] - ref["Cl_beta_alpha"])
    assert dev < NSIGMA * est.std_total["Cl_beta_alpha"]
    assert est.std_total["Cl_beta_alpha"] > 2.5 * est.std_corrected["Cl_beta_alpha"]


@pytest.mark.slow
def test_whole_campaign_calibration_recovers_the_derivatives(tmp_path):
    logs = [str((PIPE / p).resolve()) for p in load_pipeline(PIPE).logs]
    result = identify(Workspace(tmp_path), logs)
    assert check(result["est"], truth_local(result), DERIVATIVES) == []
