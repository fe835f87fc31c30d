"""Longitudinal point identification over the simulated Transall campaign against the truth.

The pipeline's short-period fit (pipelines/transall/pipeline.toml, model
point-short-period-lag.toml: the reduced-order aircraft form, non-dimensional, with the downwash
lag and the elevator's effectiveness change with deflection about the trim elevator, de_ref bound
to the fitted segments' mean trim_de of the trim table) over the 190 KCAS elevator 3-2-1-1 of
sysid_h08_v190_f00_cg28 and the two level turns with elevator doublets of turn_h08_v190_f00
(same condition), on calibrated data, is compared with the truth sidecar's local derivatives
(non-dimensional, about the actual c.g., downwash at its steady value, at the 3-2-1-1's trim):

    CN_alpha = CL_alpha + CD (the thrust's share, T = D in level flight), CN_q = CL_q,
    CN_de = CL_de, Cm_alpha, Cm_q, Cm_de as they are,
    Cm_dw = eta_H km a_H deps/dalpha (the share of the tail's moment that lags tau_alpha),
    Cm_dd = -eta_H km a_H tau_e k_de_de (1 - k_de_alpha alpha), the elevator's curvature.

Well excited (colored-residual corrected relative sigma < 10 %): CN_alpha, Cm_alpha, Cm_dw,
Cm_q, Cm_de. Each lies within 3 sigma of the truth (measured: -2.1, -2.6, +2.5, +2.2, +1.6;
the same fit on the noise-free truth states lands at -2.2, -1.8, +2.1, +1.9, +1.9 sigma, so
what is left is structure the local model does not carry: the downwash gradient's and the
slipstream's change with alpha and speed over the turns' range, alpha +1.3 deg, V -3 m/s).
Poorly excited, asserted within 3 sigma all the same: CN_q (57 %) and CN_de (18 %), small
beside CN_alpha alpha, Cm_dd (15 %) and the elevator channel's skew tau_u (74 %).

Why the turns: on wings-level manoeuvres alpha-dot ~ q, so the lag, Cm_q and Cm_alpha are
nearly collinear (the 3-2-1-1 alone: Cm_q and Cm_dw at 22 % sigma; asserted > 15 %). A steady
turn holds q with alpha-dot = 0, which separates them (the paper's "level turn with superimposed
elevator doublets ... to accurately estimate the downwash parameters"). Without the lag term
(Cm_dw held at 0) the same data give Cm_alpha 20 % and Cm_de 16 % off the truth (10 and 8
sigma; asserted > 5), and the elevator skew tau_u takes up the lag (51 ms against 10).

The fixture ingests, calibrates (pooled over the two flights) and trims the two flights
(about 12 s); the slow test runs the whole campaign pipeline.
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

from tsid_cli.pipeline import load_pipeline
from tsid_cli.stages import calibrate, ingest, point_identify, trim
from tsid_cli.workspace import Workspace

FLIGHT = "sysid_h08_v190_f00_cg28"
TURNS = "turn_h08_v190_f00"
FIT = "short-period"
WELL_EXCITED = 0.10
NSIGMA = 3.0
COMPARED = ["CN_alpha", "CN_q", "CN_de", "Cm_alpha", "Cm_dw", "Cm_q", "Cm_de", "Cm_dd", "tau_u"]

pytestmark = pytest.mark.skipif(not (LOGS / "truth").is_dir(), reason="sample_logs/ campaign not present")


def pipeline_fit() -> dict:
    """The pipeline's short-period fit entry."""
    fits = load_pipeline(PIPE).config["point-identify"]["fits"]
    return next(f for f in fits if f["name"] == FIT)


def identify(work: Workspace, logs: list[str]) -> dict[str, pd.DataFrame]:
    """ingest -> calibrate -> trim -> point-identify with the pipeline's settings over `logs`:
    the pipeline's short-period fit, the same model over the 3-2-1-1 alone, and without the lag."""
    cfg = load_pipeline(PIPE).config
    run(work, ingest, {**cfg["ingest"], "logs": logs})
    run(work, calibrate, {**cfg["calibrate"], "figures": False})
    run(work, trim, cfg["trim"])
    fit = pipeline_fit()
    fits = [fit, {**fit, "name": "3211-only", "where": f"kind == 'elevator_3211' and flight == '{FLIGHT}'"},
            {**fit, "name": "no-lag", "fix": ["Cm_dw"], "values": {"Cm_dw": 0.0}}]
    run(work, point_identify, {"fits": fits, "figures": False, "workers": 1})
    est = pd.read_parquet(work.stage_dir("point-identify") / "estimates.parquet")
    out = {name: est[est.fit == name].set_index("parameter") for name in (FIT, "3211-only", "no-lag")}
    summary = json.loads((work.stage_dir("point-identify") / "summary.json").read_text())
    out["segments"] = {f["fit"]: f["segments"] for f in summary["fits"]}
    out["table"] = pd.read_parquet(work.stage_dir("point-identify") / "segments.parquet")
    return out


def truth() -> dict[str, float]:
    """The truth's local derivatives in the model's terms at the 3-2-1-1's start."""
    meta = json.loads((LOGS / "truth" / f"{FLIGHT}.json").read_text())
    d, par = meta["local_derivatives"], meta["parameters"]
    km = tomllib.loads((PIPE / "truth.toml").read_text())["constants"]["km"]
    t0 = next(e["t"] for e in meta["events"] if e["event"] == "elevator_3211") - 1.0
    tr = pd.read_parquet(LOGS / "truth" / f"{FLIGHT}.parquet")
    at = tr.iloc[int(np.searchsorted(tr.t.to_numpy(), t0))]
    a = at.alpha
    deps = par["deps_a0"] + 2 * par["deps_a1"] * a + 3 * par["deps_a2"] * a**2
    tail = at.eta_H * km * par["a_H"]
    skew = {s["channel"]: s["skew_s"] for s in meta["sensors"]}
    return {
        "CN_alpha": d["CL_alpha"] + at.CD, "CN_q": d["CL_q"], "CN_de": d["CL_de"],
        "Cm_alpha": d["Cm_alpha"], "Cm_q": d["Cm_q"], "Cm_de": d["Cm_de"], "Cm_dw": tail * deps,
        "Cm_dd": -tail * par["tau_e"] * par["k_de_de"] * (1 - par["k_de_alpha"] * a),
        "tau_u": 0.5 * (skew["de_l"] + skew["de_r"]),
    }


def misses(est: pd.DataFrame, ref: dict[str, float], names: list[str]) -> list[str]:
    """Names whose estimate is farther than NSIGMA corrected sigmas from the truth."""
    return [f"{n}: {est.value[n]:.4f} +- {est.std_corrected[n]:.4f}, truth {ref[n]:.4f}"
            for n in names if abs(est.value[n] - ref[n]) > NSIGMA * est.std_corrected[n]]


def well_excited(est: pd.DataFrame) -> set[str]:
    return {n for n in COMPARED if est.std_corrected[n] / abs(est.value[n]) < WELL_EXCITED}


@pytest.fixture(scope="module")
def fits(tmp_path_factory):
    work = Workspace(tmp_path_factory.mktemp("pi-truth"))
    return identify(work, [str(LOGS / f"{FLIGHT}.csv.gz"), str(LOGS / f"{TURNS}.csv.gz")])


def test_fit_uses_the_3211_and_both_turns(fits):
    assert fits["segments"][FIT] == [f"{FLIGHT}.01", f"{TURNS}.01", f"{TURNS}.02"]
    assert fits["segments"]["3211-only"] == [f"{FLIGHT}.01"]
    est = fits[FIT]
    assert est.free[["Cm_dw", "Cm_dd", "tau_u"]].all()


def test_well_excited_set_is_the_stated_one(fits):
    assert well_excited(fits[FIT]) == {"CN_alpha", "Cm_alpha", "Cm_dw", "Cm_q", "Cm_de"}


def test_local_derivatives_within_three_sigma_of_the_truth(fits):
    assert misses(fits[FIT], truth(), COMPARED) == []


def test_the_3211_alone_cannot_separate_the_lag_from_the_pitch_damping(fits):
    est = fits["3211-only"]
    assert est.std_corrected["Cm_q"] / abs(est.value["Cm_q"]) > 0.15
    assert est.std_corrected["Cm_dw"] / abs(est.value["Cm_dw"]) > 0.15
    assert misses(est, truth(), COMPARED) == []


def test_without_the_lag_the_static_stability_and_elevator_power_are_wrong(fits):
    est, ref = fits["no-lag"], truth()
    for n in ("Cm_alpha", "Cm_de"):
        assert abs(est.value[n] - ref[n]) > 5 * est.std_corrected[n], n


@pytest.mark.slow
def test_whole_campaign_pipeline_recovers_the_local_derivatives(tmp_path):
    logs = [str((PIPE / p).resolve()) for p in load_pipeline(PIPE).logs]
    est = identify(Workspace(tmp_path), logs)[FIT]
    assert well_excited(est) == {"CN_alpha", "Cm_alpha", "Cm_dw", "Cm_q", "Cm_de"}
    assert misses(est, truth(), COMPARED) == []


def test_structure_flag_on_the_noise_free_truth(fits):
    """The acceptance test of the structure check (estimation/structure.py): the pipeline's model
    fitted to the truth's own trajectory over the same three segments (no sensor errors, no noise,
    each with its trim-table row). The local model lacks the truth's change of downwash and
    slipstream over the turns' alpha and speed range, so the five derivatives the sigma study
    found at one offset in every seed come out biased here too (CN_alpha -2 %, Cm_alpha +5 %,
    Cm_dw +18 %, Cm_q -5 %, Cm_dd +14 %) and the windows disagree on them beyond their noise:
    all five are flagged, and every flagged derivative is biased."""
    from tsid_cli.estimation.problem import fit_options, run_fit
    from tsid_cli.estimation.structure import structure_check
    from tsid_cli.model import TRIM_ROW, load_model

    entry = pipeline_fit()
    names = fits["segments"][FIT]
    table = fits["table"].set_index("segment").loc[names].reset_index()
    segments = []
    for row in table.itertuples(index=False):
        tr = pd.read_parquet(LOGS / "truth" / f"{row.flight}.parquet").astype(float)
        t = tr.t.to_numpy()
        keep = (t >= row.t0 - 1e-9) & (t <= row.t1 + 1e-9)
        segments.append({**{c: tr[c].to_numpy()[keep] for c in tr.columns}, TRIM_ROW: row._asdict()})
    model = load_model(PIPE / entry["model"])
    data = model.prepare(segments, names=names)
    options = fit_options({k: v for k, v in entry.items() if k not in ("name", "model", "where")}, "truth")
    fit = run_fit(model, data, options, names, segments=segments)
    flagged = set(structure_check(model, data, fit).flagged)
    assert {"CN_alpha", "Cm_alpha", "Cm_dw", "Cm_q", "Cm_dd"} <= flagged, flagged
    value, ref = dict(zip(fit.result.names, fit.result.value, strict=True)), truth()
    assert all(abs(value[n] / ref[n] - 1) > 5e-3 for n in flagged & set(COMPARED) - {"tau_u"}), flagged
