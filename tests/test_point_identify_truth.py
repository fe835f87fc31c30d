"""Point identification over the simulated Transall campaign against the simulator's truth.

The pipeline's point-identify (pipelines/transall/pipeline.toml: local short-period model
point-short-period-v.toml on the 190 KCAS elevator 3-2-1-1 of sysid_h08_v190_f00_cg28, calibrated
data) is compared with the truth sidecar's local derivatives (non-dimensional, about the actual
c.g., downwash at its steady value) made dimensional with the truth's own qbar, V, mass, I_yy and
CD at the segment start (sample_logs/truth/<flight>.parquet) and S, c of truth.toml:

    Za = -qbar S (CL_alpha + CD) / (m V)       Zq = -qbar S c CL_q / (2 m V^2)
    Zde = -qbar S CL_de / (m V)                Ma = qbar S c Cm_alpha / I_yy
    Mq = qbar S c^2 Cm_q / (2 V I_yy)          Mde = qbar S c Cm_de / I_yy

Well excited (Cramer-Rao relative sigma, colored-residual corrected, < 10 %): Za, Ma, Mq, Mde.
- Za lies within 3 sigma of the truth (asserted). It needs the speed term Zv v: without it the
  1 m/s the 3-2-1-1 bleeds biases Za by 7 % (-1.29 against -1.23, even on the noise-free truth).
- Zq, Zde are poorly excited (relative sigma 40 % and 20 %): the elevator's direct lift and the
  pitch rate's lift are small beside Za alpha; they are asserted within 3 sigma all the same.
- Ma, Mq, Mde are NOT expected to match, for a structural reason: the truth's tail sees the wing's
  downwash tau_alpha = 0.18 s late (a pure transit delay), which the model, without an alpha-dot
  or delay term, absorbs into its moment derivatives. To first order the delay is an alpha-dot
  term Madot = -qbar S c eta_H (S_H l_H / S c) a_H deps/dalpha tau_alpha / I_yy (-0.56 /s here),
  giving the equivalent Ma + Madot Za, Mq + Madot (1 + Zq), Mde + Madot Zde; the estimates still
  miss that first-order equivalent by 3-7 sigma (the delay's higher orders at the short-period
  frequency, 2 rad/s x 0.18 s = 0.36 rad, and the speed and slipstream terms move it too; the
  noise-free truth itself fits to Mq -1.84, Mde -3.17 against -1.73, -3.06). That comparison is
  kept as a strict xfail, so it fails loudly the day the model structure is made to match. A
  model with `delay(alpha, tau)` and tau held at 0.18 s is not a way out: Ma and the delay
  term correlate so strongly on one 3-2-1-1 that sigma Ma is 0.9 /s^2 (40 %).

The fast test ingests and calibrates only the identification flight (5 s); the slow one runs the
whole campaign pipeline (calibration pooled over all ten flights).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tsid_cli.pipeline import load_pipeline
from tsid_cli.stages import calibrate, ingest, point_identify, trim
from tsid_cli.workspace import Workspace, run_stage

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT / "sample_logs"
PIPE = ROOT / "pipelines" / "transall"
FLIGHT = "sysid_h08_v190_f00_cg28"
WELL_EXCITED = 0.10
NSIGMA = 3.0

pytestmark = pytest.mark.skipif(not (LOGS / "truth").is_dir(), reason="sample_logs/ campaign not present")


def run(work: Workspace, module, config: dict) -> None:
    with work.lock():
        run_stage(work, module.plan(work, config, PIPE), module.run)


def identify(work: Workspace, logs: list[str]) -> pd.DataFrame:
    """ingest -> calibrate -> trim -> point-identify with the pipeline's settings over `logs`."""
    cfg = load_pipeline(PIPE).config
    run(work, ingest, {**cfg["ingest"], "logs": logs})
    run(work, calibrate, cfg["calibrate"])
    run(work, trim, cfg["trim"])
    run(work, point_identify, {**cfg["point-identify"], "figures": False, "workers": 1})
    est = pd.read_parquet(work.stage_dir("point-identify") / "estimates.parquet")
    seg = pd.read_parquet(work.stage_dir("point-identify") / "segments.parquet")
    return est[est.fit == "short-period"].set_index("parameter"), seg[seg.kind == "elevator_3211"].iloc[0]


def truth_dimensional(segment) -> dict[str, float]:
    """The truth's local derivatives in the model's dimensional form at the segment start."""
    meta = json.loads((LOGS / "truth" / f"{FLIGHT}.json").read_text())
    d, par = meta["local_derivatives"], meta["parameters"]
    geo = tomllib.loads((PIPE / "truth.toml").read_text())
    S, c = geo["geometry"]["S"], geo["geometry"]["c"]
    km = geo["constants"]["km"]
    tr = pd.read_parquet(LOGS / "truth" / f"{FLIGHT}.parquet")
    at = tr.iloc[int(np.searchsorted(tr.t.to_numpy(), segment.t0))]
    qS, V, m, Iyy, a = at.qbar * S, at.v_tas, at.mass, at.iyy, at.alpha
    out = {
        "Za": -qS * (d["CL_alpha"] + at.CD) / (m * V),
        "Zq": -qS * c * d["CL_q"] / (2 * m * V**2),
        "Zde": -qS * d["CL_de"] / (m * V),
        "Ma": qS * c * d["Cm_alpha"] / Iyy,
        "Mq": qS * c**2 * d["Cm_q"] / (2 * V * Iyy),
        "Mde": qS * c * d["Cm_de"] / Iyy,
    }
    deps = par["deps_a0"] + 2 * par["deps_a1"] * a + 3 * par["deps_a2"] * a**2
    out["Madot"] = -qS * c * at.eta_H * km * par["a_H"] * deps * par["tau_alpha"] / Iyy
    return out


def equivalent(t: dict[str, float]) -> dict[str, float]:
    """Moment derivatives of a model without alpha-dot, to first order in the downwash lag."""
    return {"Ma": t["Ma"] + t["Madot"] * t["Za"], "Mq": t["Mq"] + t["Madot"] * (1 + t["Zq"]),
            "Mde": t["Mde"] + t["Madot"] * t["Zde"]}


def check(est: pd.DataFrame, truth: dict[str, float], names: list[str]) -> list[str]:
    """Names whose estimate is farther than NSIGMA corrected sigmas from the truth."""
    return [f"{n}: {est.value[n]:.4f} +- {est.std_corrected[n]:.4f}, truth {truth[n]:.4f}"
            for n in names if abs(est.value[n] - truth[n]) > NSIGMA * est.std_corrected[n]]


@pytest.fixture(scope="module")
def one_flight(tmp_path_factory):
    work = Workspace(tmp_path_factory.mktemp("pi-truth"))
    return identify(work, [str(LOGS / f"{FLIGHT}.csv.gz")])


def test_well_excited_set_is_the_stated_one(one_flight):
    est, _ = one_flight
    well = {n for n in ("Za", "Zq", "Zde", "Ma", "Mq", "Mde")
            if est.std_corrected[n] / abs(est.value[n]) < WELL_EXCITED}
    assert well == {"Za", "Ma", "Mq", "Mde"}


def test_lift_derivatives_within_three_sigma_of_the_truth(one_flight):
    est, seg = one_flight
    assert check(est, truth_dimensional(seg), ["Za", "Zq", "Zde"]) == []


@pytest.mark.xfail(strict=True, reason="structural: the model has no downwash lag (module docstring)")
def test_moment_derivatives_against_the_first_order_lag_equivalent(one_flight):
    est, seg = one_flight
    assert check(est, equivalent(truth_dimensional(seg)), ["Ma", "Mq", "Mde"]) == []


@pytest.mark.slow
def test_whole_campaign_pipeline_recovers_the_lift_derivatives(tmp_path):
    logs = [str((PIPE / p).resolve()) for p in load_pipeline(PIPE).logs]
    est, seg = identify(Workspace(tmp_path), logs)
    assert check(est, truth_dimensional(seg), ["Za", "Zq", "Zde"]) == []
