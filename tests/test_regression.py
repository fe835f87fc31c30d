"""Equation error and stepwise regression as point-identify fits (`method`), against hand
computations of the closed-form statistics (the ones tests/test_lesq.py checks on analytic cases)
on the real ATTAS and HFB-320 records, and against the truth of a noise-free aircraft-kind
simulation (measured coefficients from the accelerations, inertia terms and moment transfer).

- ATTAS TC3 (`pipelines/attas-tc3-ee`): p' and r' regressed on the recorded pdot, rdot with one
  trim constant per record: estimates, s^2 (X^T X)^-1 sigmas, R^2 centred per record, PRESS and
  both colored-residual definitions (per record, Toeplitz sandwich) equal the hand computation.
- Stepwise: the selection is the partial-F rule's (every kept regressor above f_out, every left
  one below f_in), settable; the kept ones have the least-squares values.
- HFB-320 (`pipelines/hfb320-ee`): ax, az (CD, CL together, weighted) and qdot (Cm) regressors
  derived by hand from the model's equations; the estimates equal weighted least squares.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import FLIGHT_DATA, PIPELINES, tc3_pipeline
from scipy.linalg import toeplitz

from tsid_cli.errors import TsidError
from tsid_cli.estimation import stats
from tsid_cli.estimation.problem import FitOptions, fit_options
from tsid_cli.pipeline import load_pipeline, run_pipeline
from tsid_cli.workspace import Workspace

RECORDS = ("fAttasAilRud1", "fAttasAilRud2")
L_NAMES = ["Lp", "Lr", "Lda", "Ldr", "Lbeta"]
N_NAMES = ["Np", "Nr", "Nda", "Ndr", "Nbeta"]


def run(pipeline: Path, work: Path) -> None:
    assert (FLIGHT_DATA / "README.md").is_file(), f"real flight data missing at {FLIGHT_DATA}"
    run_pipeline(load_pipeline(pipeline), Workspace(work))


@pytest.fixture(scope="module")
def tc3(tmp_path_factory):
    work = tmp_path_factory.mktemp("tc3ee")
    run(PIPELINES / "attas-tc3-ee", work)
    return work


@pytest.fixture(scope="module")
def tc3_variants(tmp_path_factory):
    """The same records: all-lags colored bounds, trim = "none", and stepwise with a high F."""
    root = tmp_path_factory.mktemp("tc3var")
    tc3_pipeline(root, "tc3-regression", """
figures = false
method = "equation-error"
fits = [
    { name = "all-lags", colored = "all-lags" },
    { name = "no-trim", trim = "none" },
    { name = "strict", method = "stepwise", f_in = 1300.0, f_out = 1200.0 },
]
""")
    run(root / "pipeline.toml", root / "work")
    return root / "work"


def records(work: Path) -> list[pd.DataFrame]:
    return [pd.read_parquet(work / "ingest" / f"{r}.parquet") for r in RECORDS]


def design(work: Path, axis: str) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per record the regressors [p r da dr beta] and the recorded pdot or rdot (SI)."""
    xs, zs = [], []
    for d in records(work):
        xs.append(np.column_stack([d.p, d.r, (d.da_r - d.da_l) / 2, d.dr, d.beta]))
        zs.append(d[f"{axis}dot"].to_numpy())
    return xs, zs


def hand_ols(xs: list[np.ndarray], zs: list[np.ndarray]) -> dict:
    """Least squares with one constant per record, by the normal equations."""
    n = [len(z) for z in zs]
    ind = np.zeros((sum(n), len(n)))
    for s, (a, b) in enumerate(zip(np.cumsum([0] + n[:-1]), np.cumsum(n), strict=True)):
        ind[a:b, s] = 1.0
    x = np.column_stack([ind, np.vstack(xs)])
    z = np.concatenate(zs)
    a_inv = np.linalg.inv(x.T @ x)
    theta = a_inv @ x.T @ z
    e = z - x @ theta
    s2 = e @ e / (len(z) - x.shape[1])
    h = np.einsum("ij,jk,ik->i", x, a_inv, x)
    dev = np.concatenate([zz - zz.mean() for zz in zs])
    return {"theta": theta, "std": np.sqrt(s2 * np.diag(a_inv)), "e": e, "x": x, "a_inv": a_inv, "n": n,
            "r2": 1 - e @ e / (dev @ dev), "press": np.sum((e / (1 - h)) ** 2), "s2": s2}


def hand_colored(h: dict, window: bool) -> np.ndarray:
    """Morelli & Klein's regression sandwich per record: A^-1 (sum_s X_s^T R_s X_s) A^-1 with R_s
    the Toeplitz matrix of the record's biased residual autocorrelation, over every lag or under
    the Bartlett window of tsid's lag choice."""
    mid = np.zeros_like(h["a_inv"])
    start = 0
    for n in h["n"]:
        e = h["e"][start:start + n]
        xs = h["x"][start:start + n]
        r = np.array([e[k:] @ e[:n - k] for k in range(n)]) / n
        if window:
            half = stats.residual_lags(e[:, None], n)
            r = r * np.clip(1 - np.arange(n) / (half + 1), 0, None)
        mid += xs.T @ toeplitz(r) @ xs
        start += n
    return np.sqrt(np.diag(h["a_inv"] @ mid @ h["a_inv"]))


def estimates(work: Path, fit: str) -> pd.DataFrame:
    est = pd.read_parquet(work / "point-identify" / "estimates.parquet")
    return est[est.fit == fit].set_index("parameter")


def summary(work: Path, fit: str) -> dict:
    doc = json.loads((work / "point-identify" / "summary.json").read_text())
    return next(f for f in doc["fits"] if f["fit"] == fit)


@pytest.mark.parametrize("axis, names", [("p", L_NAMES), ("r", N_NAMES)])
def test_tc3_equation_error_is_the_closed_form_least_squares(tc3, tc3_variants, axis, names):
    h = hand_ols(*design(tc3, axis))
    est = estimates(tc3, "equation-error")
    trims = [f"trim_{axis}dot_{r}" for r in RECORDS]
    np.testing.assert_allclose(est.loc[trims + names, "value"], h["theta"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.loc[trims + names, "std"], h["std"], rtol=1e-7)
    np.testing.assert_allclose(est.loc[trims + names, "std_corrected"], hand_colored(h, True), rtol=1e-7)
    lags = estimates(tc3_variants, "all-lags")
    np.testing.assert_allclose(lags.loc[trims + names, "value"], h["theta"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(lags.loc[trims + names, "std_corrected"], hand_colored(h, False), rtol=1e-7)
    assert set(lags.colored) == {"all-lags"} and set(est.colored) == {"bartlett"}
    group = next(g for g in summary(tc3, "equation-error")["regression"] if g["parameters"] == names)
    eq = group["equations"][0]
    assert eq["equation"] == f"{axis}dot" and eq["measured"] == f"{axis}dot" and eq["n"] == sum(h["n"])
    assert eq["r2"] == pytest.approx(h["r2"], rel=1e-10) and eq["press"] == pytest.approx(h["press"], rel=1e-8)
    assert group["s2"] == pytest.approx(h["s2"], rel=1e-10) and group["dof"] == sum(h["n"]) - 7
    # the model's constant is absorbed by the trim values; with trim = "none" it is estimated
    const = names[0][0] + "0"
    assert est.loc[const, "flags"] == "trim" and not est.loc[const, "free"]
    none = estimates(tc3_variants, "no-trim")
    assert none.loc[const, "free"] and np.isfinite(none.loc[const, "std"])
    assert not any(p.startswith("trim_") for p in none.index)


def test_tc3_equation_error_outputs_like_output_error(tc3):
    """fits, residuals, correlation and figures as output error writes them, per equation."""
    stage = tc3 / "point-identify"
    fits = pd.read_parquet(stage / "fits.parquet")
    ee = fits[fits.fit == "equation-error"]
    assert set(ee.output) == {"pdot", "rdot"} and set(ee.segment) == {*RECORDS, "all"}
    assert (ee.theil < 0.15).all()
    res = pd.read_parquet(stage / "residuals.parquet")
    res = res[res.fit == "equation-error"]
    assert len(res) == 2 * 2 * 1502
    np.testing.assert_allclose(res.measured - res.model, res.residual, atol=1e-14)
    h = hand_ols(*design(tc3, "p"))
    got = res[res.output == "pdot"].residual.to_numpy()
    np.testing.assert_allclose(got, h["e"], atol=1e-10)
    corr = pd.read_parquet(stage / "correlation.parquet")
    assert set(corr[corr.fit == "stepwise"].parameter) >= set(L_NAMES + N_NAMES)
    for fit in ("equation-error", "stepwise"):
        for r in RECORDS:
            assert (stage / "figures" / f"{fit}_{r}.png").read_bytes()[:4] == b"\x89PNG"
    doc = summary(tc3, "equation-error")
    assert doc["method"] == "equation-error" and doc["converged"] and doc["input_noise"] is False
    assert doc["r"] == pytest.approx([float(np.mean(h["e"] ** 2)), doc["r"][1]])


def test_stepwise_follows_the_partial_f_rule(tc3, tc3_variants):
    """Default F = 20: every derivative of TC3 is far above it and enters; with f_in = 1300,
    f_out = 1200 the kept set is the rule's: every kept one's partial F >= 1200 in the final
    model, every left-out one (Ldr, the weakest, among them) would enter with F < 1300, the kept ones
    have the least-squares values of that model; the left-out ones are held at 0."""
    sw = estimates(tc3, "stepwise")
    ee = estimates(tc3, "equation-error")
    np.testing.assert_allclose(sw.loc[L_NAMES + N_NAMES, "value"], ee.loc[L_NAMES + N_NAMES, "value"], rtol=1e-12)
    doc = summary(tc3, "stepwise")
    assert [g["f_in"] for g in doc["regression"]] == [20.0, 20.0]
    strict = estimates(tc3_variants, "strict")
    excluded = [p for p, f in strict["flags"].items() if f == "excluded"]
    assert "Ldr" in excluded and len(excluded) < 6, excluded
    for axis, names in (("p", L_NAMES), ("r", N_NAMES)):
        xs, zs = design(tc3_variants, axis)
        kept = [i for i, n in enumerate(names) if "excluded" not in strict.loc[n, "flags"]]
        left = [i for i in range(5) if i not in kept]
        assert kept, strict.loc[names, "flags"]
        h = hand_ols([x[:, kept] for x in xs], zs)
        np.testing.assert_allclose(strict.loc[[names[i] for i in kept], "value"], h["theta"][2:], rtol=1e-9)
        assert (strict.loc[[names[i] for i in left], "value"] == 0).all()
        partial = (h["theta"][2:] / h["std"][2:]) ** 2
        assert (partial >= 1200.0).all(), partial
        sse = h["e"] @ h["e"]
        for i in left:
            more = hand_ols([x[:, kept + [i]] for x in xs], zs)
            assert (sse - more["e"] @ more["e"]) / more["s2"] < 1300.0
    steps = summary(tc3_variants, "strict")["regression"][0]["steps"]
    assert steps[0]["action"] == "start" and all(s["action"] in ("add", "remove") for s in steps[1:])


def test_hfb320_equation_error_is_weighted_least_squares_of_the_model_equations(tmp_path):
    """The regressors of ax, az and qdot derived by hand from the model's equations (qbar with
    the model's rho, measured V, alpha, q, de, thrust); CD and CL from ax and az together with
    the fit's weights; Cm from qdot alone."""
    run(PIPELINES / "hfb320-ee", tmp_path)
    d = {c: v.to_numpy() for c, v in pd.read_parquet(tmp_path / "ingest" / "hfb320_1_10.parquet").items()}
    k = {"S_m": 4.028e-3, "Sc_Iy": 8.0027e-4, "Fltx_Iy": -7.0153e-6, "V0": 104.67, "m": 7472.0, "sigma_T": 0.0524,
         "rho": 0.792}
    qs = 0.5 * k["rho"] * d["v_tas"] ** 2 * k["S_m"]
    vr, al = d["v_tas"] / k["V0"], d["alpha"]
    cd = np.column_stack([np.ones(len(d["t"])), vr, al])          # CD0 CDV CDa, CL0 CLV CLa share these
    ax_x = np.column_stack([-(qs * np.cos(al))[:, None] * cd, (qs * np.sin(al))[:, None] * cd])
    az_x = np.column_stack([-(qs * np.sin(al))[:, None] * cd, -(qs * np.cos(al))[:, None] * cd])
    ax_z = d["ax"] - d["thrust"] / k["m"] * np.cos(k["sigma_T"])
    az_z = d["az"] + d["thrust"] / k["m"] * np.sin(k["sigma_T"])
    doc = summary(tmp_path, "equation-error")
    force = next(g for g in doc["regression"] if len(g["equations"]) == 2)
    w = {e["equation"]: e["weight"] for e in force["equations"]}
    x = np.vstack([w["ax"] * ax_x, w["az"] * az_x])
    z = np.concatenate([w["ax"] * ax_z, w["az"] * az_z])
    est = estimates(tmp_path, "equation-error")
    names = ["CD0", "CDV", "CDa", "CL0", "CLV", "CLa"]
    np.testing.assert_allclose(est.loc[names, "value"], np.linalg.lstsq(x, z, rcond=None)[0], rtol=1e-7)
    qb = 0.5 * k["rho"] * d["v_tas"] ** 2 * k["Sc_Iy"]
    cm_x = qb[:, None] * np.column_stack([np.ones(len(d["t"])), vr, al, 1.215 * d["q"] / k["V0"], d["de"]])
    cm_z = d["qdot"] - k["Fltx_Iy"] * d["thrust"]
    names = ["Cm0", "CmV", "Cma", "Cmq", "Cmde"]
    np.testing.assert_allclose(est.loc[names, "value"], np.linalg.lstsq(cm_x, cm_z, rcond=None)[0], rtol=1e-8)
    assert [e["equation"] for g in doc["regression"] for e in g["equations"]] == ["ax", "az", "qdot"]
    assert all(e["r2"] > 0.85 for g in doc["regression"] for e in g["equations"])
    assert doc["converged"] and doc["iterations"] <= 10


AIRCRAFT_HEAD = """
kind = "aircraft"
[geometry]
S = 160.0
b = 40.0
c = 4.15
mrp = {mrp}
x_mac_le = 1.0
[mass]
mass = 40000.0
xcg = {xcg}
ixx = 1.1e6
iyy = 1.9e6
izz = 2.9e6
ixz = 5.0e4
"""


def aircraft_model(mrp="[0.0, 0.0, 0.0]", xcg="0.0"):
    from test_lesq import AIRCRAFT

    from tsid_cli.model import model_from_text

    body = AIRCRAFT[AIRCRAFT.index("[[engines]]"):]
    return model_from_text(AIRCRAFT_HEAD.format(mrp=mrp, xcg=xcg) + body)


def flown(m):
    """A noise-free trajectory of the model with doublets on every control (channels as a
    calibrated flight: ax ay az at the c.g., pdot qdot rdot)."""
    seg = {k: np.asarray(v, float).copy() for k, v in m.trim({"h": 2400.0, "v_tas": 100.0}).segment(20.0, 0.02).items()}
    tt = seg["t"]
    seg["de"] = seg["de"] + 0.03 * np.sign(np.sin(0.8 * tt)) * (tt < 12)
    seg["da"] = 0.05 * np.sign(np.sin(0.5 * tt + 1)) * (tt > 3) * (tt < 15)
    seg["dr"] = 0.04 * np.sign(np.sin(0.6 * tt + 2)) * (tt > 5) * (tt < 17)
    res = m.simulate(m.theta0[None], m.prepare([seg], names=["s"]))
    for k, o in enumerate(m.outputs):
        seg[o] = res.y[0, 0, :, k]
    return seg


@pytest.mark.parametrize("mrp, xcg", [("[0.0, 0.0, 0.0]", "0.0"), ("[0.4, 0.0, 0.3]", "-0.5")])
def test_aircraft_coefficients_from_accelerations_recover_the_truth(mrp, xcg):
    """Aircraft kind, default equations (CL CD CY Cl Cm Cn against the coefficients measured from
    the accelerations): from starts 30 % off every parameter (k_CD enters nonlinearly) returns
    to rounding error, also with the c.g. away from the moment reference point (the moment
    transfer)."""
    from tsid_cli.estimation import regression

    m = aircraft_model(mrp, xcg)
    seg = flown(m)
    data = m.prepare([seg], names=["s"])
    opt = FitOptions(method="equation-error", trim="none", values={n: 0.7 * v for n, v in
                                                                   zip(m.param_names, m.theta0, strict=True)})
    fit = regression.run(m, data, [seg], opt, ["s"])
    assert fit.output_names == ["CL", "CD", "CY", "Cl", "Cm", "Cn"]
    np.testing.assert_allclose(fit.result.value[: len(m.theta0)], m.theta0, rtol=1e-8)
    assert fit.result.converged


def test_measured_coefficients_are_the_rigid_body_equations_inverted():
    """The coefficients measured from the recorded accelerations equal coeffs.measured with the
    aircraft's mass, inertias and thrust (force and moment of the engine at [2, 0, 0] m, inclined
    0.02 rad) written out by hand, and the model's own coefficients on the true trajectory."""
    from tsid_cli.common.physics import isa
    from tsid_cli.estimation import coeffs, regression
    from tsid_cli.estimation.equation_error import state_histories

    m = aircraft_model()
    seg = flown(m)
    data = m.prepare([seg], names=["s"])
    names = ["CL", "CD", "CY", "Cl", "Cm", "Cn"]
    x = state_histories(m, [seg], data)
    rough = 0.5 * m.theta0
    got = regression.measured_coefficients(m, names, [seg], data, x, rough)[0]
    tx, tz = seg["thrust"] * np.cos(0.02), -seg["thrust"] * np.sin(0.02)
    qbar = 0.5 * isa(seg["h"])[2] * seg["v_tas"] ** 2
    ref = coeffs.measured(qbar, 160.0, 40.0, 4.15, 40000.0, 1.1e6, 1.9e6, 2.9e6, 5.0e4, seg["alpha"], seg["ax"],
                          seg["ay"], seg["az"], seg["p"], seg["q"], seg["r"], seg["pdot"], seg["qdot"], seg["rdot"],
                          thrust_body=(tx, 0.0, tz), thrust_moment=(0.0, -2.0 * tz, 0.0))
    for j, n in enumerate(names):
        np.testing.assert_allclose(got[:, j], getattr(ref, n), rtol=1e-7, atol=1e-9)
    truth = regression.predict(m, m.theta0[None], x, data, lambda p: np.stack([p[n] for n in names], axis=1))[0, 0]
    np.testing.assert_allclose(got, truth, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("raw, message", [
    ({"method": "regression"}, "'method' must be one of output-error, equation-error, stepwise"),
    ({"f_in": 10.0}, "'f_in' applies to method = \"equation-error\" or \"stepwise\" only"),
    ({"method": "stepwise", "f_in": 4.0, "f_out": 10.0}, "'f_out' (10) must not exceed 'f_in' (4)"),
    ({"method": "stepwise", "trim": "mean"}, "'trim' must be one of segment, none"),
    ({"method": "equation-error", "equations": []}, "'equations' must be a non-empty list"),
    ({"method": "stepwise", "f_out": 0}, "'f_out' must be a positive number"),
])
def test_regression_options_are_validated(raw, message):
    with pytest.raises(TsidError) as err:
        fit_options(raw, "[point-identify] fits[0]")
    assert message in str(err.value) and "fits[0]" in str(err.value)
    ok = fit_options({"method": "stepwise"}, "x")
    assert (ok.f_in, ok.f_out, ok.trim) == (20.0, 20.0, "segment")


def test_unknown_equation_and_missing_channel_are_named(tmp_path):
    from tsid_cli.estimation import regression
    from tsid_cli.model import load_model

    m = load_model(PIPELINES / "attas-tc3" / "model.toml")
    with pytest.raises(TsidError, match="equation 'qdot' is no quantity of the model"):
        regression.equations(m, ["qdot"], "fit 'x'")
    with pytest.raises(TsidError, match="'from-accelerations' gives aerodynamic coefficients of the aircraft kind"):
        regression.equations(m, {"pdot": "from-accelerations"}, "fit 'x'")
    n = 50
    seg = {"t": np.arange(n) * 0.04, **{c: np.zeros(n) for c in ("p", "r", "da_l", "da_r", "dr", "beta")}}
    data = m.prepare([seg], names=["s"])
    opt = FitOptions(method="equation-error", equations={"pdot": "pdot_filtered"})
    with pytest.raises(TsidError, match="segment s: equation 'pdot' is regressed on channel 'pdot_filtered'"):
        regression.run(m, data, [seg], opt, ["s"], "fit 'x'")
