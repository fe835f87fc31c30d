"""Calibration uncertainty carried into the sigmas (estimation/calibration.py): the linearised
propagation against brute force, and the calibrate stage's covariance in its outputs.

Brute force: on the ATTAS test case 3 records (model pipelines/attas-tc3/model.toml: p, r from
da, dr and the measured sideslip as an input), a "calibrated" sensor error is moved by its sigma,
the channels it corrects move with it, and the fit is repeated; the change of every estimate must
match the propagation's Jacobian times that sigma (the model is linear in its inputs, so one
Gauss-Newton step is exact up to the refit's re-weighting of the outputs through R: 0.3 % of the
Jacobian here)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
from conftest import PIPELINES

from tsid_cli.estimation.calibration import propagate_calibration
from tsid_cli.estimation.problem import fit_options, run_fit
from tsid_cli.model import load_model
from tsid_cli.pipeline import load_pipeline, run_pipeline
from tsid_cli.workspace import Workspace

FLIGHTS = ["fAttasAilRud1", "fAttasAilRud2"]


@pytest.fixture(scope="module")
def tc3(tmp_path_factory):
    work = tmp_path_factory.mktemp("tc3-cal")
    run_pipeline(load_pipeline(PIPELINES / "attas-tc3"), Workspace(work), only="ingest")
    segs = [{c: v.to_numpy(float) for c, v in pd.read_parquet(work / "ingest" / f"{f}.parquet").items()}
            for f in FLIGHTS]
    model = load_model(PIPELINES / "attas-tc3" / "model.toml")
    opt = fit_options({"input_noise": False, "tol": 1e-10, "max_iter": 30}, "tc3")

    def fit(segments):
        return run_fit(model, model.prepare(segments, names=FLIGHTS, dt=0.04), opt, FLIGHTS)

    return model, segs, fit


def test_propagation_matches_refitting_with_the_error_moved(tc3):
    model, segs, fit = tc3
    base = fit(segs)
    data = model.prepare(segs, names=FLIGHTS, dt=0.04)
    # two sensor errors: a sideslip-vane bias (moves the input beta by -1 per unit) and a roll-gyro
    # scale factor (moves the output p by -p per unit), with a correlated covariance
    moves = [[{"beta": -np.ones_like(s["beta"])}, {"p": -np.asarray(s["p"], float)}] for s in segs]
    sig = np.array([2e-3, 5e-3])
    cov_e = np.array([[1.0, 0.3], [0.3, 1.0]]) * np.outer(sig, sig)
    cal = propagate_calibration(model, data, base, segs, moves, cov_e, ["bias_beta", "scale_p"])
    names = base.result.names
    for i in range(2):
        moved = [{**s, **{c: np.asarray(s[c], float) + sig[i] * d for c, d in moves[k][i].items()}}
                 for k, s in enumerate(segs)]
        brute = (fit(moved).result.value - base.result.value) / sig[i]
        lin = cal.jacobian[:, i]
        # the shifts one sigma of the error makes agree to 3 % or to 5 % of the parameter's own sigma
        # (the refit also re-weights the outputs through R, which one step with R held does not)
        miss = np.abs(lin - brute) * sig[i] - (0.03 * np.abs(brute) * sig[i] + 0.05 * base.result.std)
        assert np.all(miss[base.result.free] < 0), (names, lin, brute)
    j = np.nan_to_num(cal.jacobian)
    assert np.allclose(cal.std, np.sqrt(np.diag(j @ cov_e @ j.T)))
    # the roll-acceleration offset takes up the sideslip bias times the dihedral: L0 moves by Lbeta
    l0, lb = names.index("L0"), names.index("Lbeta")
    assert cal.jacobian[l0, 0] == pytest.approx(base.result.value[lb], rel=1e-3)
    assert np.all(cal.total(base.result.std) >= base.result.std)


def test_no_moves_no_calibration_sigma(tc3):
    model, segs, fit = tc3
    base = fit(segs)
    data = model.prepare(segs, names=FLIGHTS, dt=0.04)
    cal = propagate_calibration(model, data, base, segs, [[{}] for _ in segs], np.eye(1) * 1e-6, ["bias_x"])
    assert np.all(cal.std[base.result.free] == 0.0)
    assert dataclasses.asdict(cal)["errors"] == ["bias_x"]


def test_held_parameters_propagate_as_refitting_with_them_moved(tc3):
    """propagate_parameters: parameters a fit holds at earlier estimates (an increment's basic
    model) moved by their sigmas against refits with them moved, and Cov = J C J^T."""
    from tsid_cli.estimation.calibration import propagate_parameters

    model, segs, _ = tc3
    held = ["Lp", "Nr"]
    opt = fit_options({"input_noise": False, "tol": 1e-10, "max_iter": 30, "fix": held}, "tc3")
    data = model.prepare(segs, names=FLIGHTS, dt=0.04)

    def fit(values):
        o = dataclasses.replace(opt, values=values)
        return run_fit(model, data, o, FLIGHTS)

    every = run_fit(model, data, fit_options({"input_noise": False, "tol": 1e-10, "max_iter": 30}, "tc3"),
                    FLIGHTS)
    at = {n: float(every.result.value[model.param_names.index(n)]) for n in held}   # held at earlier estimates
    start = fit(at)
    sig = np.array([0.02, 0.01])
    cov = np.array([[1.0, -0.4], [-0.4, 1.0]]) * np.outer(sig, sig)
    prop = propagate_parameters(model, data, start, held, cov)
    free = start.result.free
    for i, n in enumerate(held):
        brute = (fit({**at, n: at[n] + sig[i]}).result.value - start.result.value) / sig[i]
        # agree to 3 % or to a tenth of the parameter's own sigma (the refit re-weights through R)
        miss = np.abs(prop.jacobian[:, i] - brute) * sig[i] - (0.03 * np.abs(brute) * sig[i] + 0.1 * start.result.std)
        assert np.all(miss[free] < 0), (n, prop.jacobian[:, i], brute)
        assert np.isnan(prop.jacobian[~free, i]).all()
    j = np.nan_to_num(prop.jacobian)
    assert np.allclose(prop.std[free], np.sqrt(np.diag(j @ cov @ j.T))[free])
    assert prop.errors == held and np.all(prop.std[free] > 0)


def test_an_error_shared_with_held_parameters_propagates_as_refitting_both(tc3):
    """theta_moves: an error that moved the held parameters where they were estimated (an
    increment's basic model, fitted on data with the same sensor) moves them with the channels;
    the joint change of the estimates against a refit with the channel and the held parameters
    moved together, and against the error alone (the two effects do not add as independent)."""
    model, segs, _ = tc3
    held = ["Lp", "Nr"]
    opt = fit_options({"input_noise": False, "tol": 1e-10, "max_iter": 30, "fix": held}, "tc3")
    every = run_fit(model, model.prepare(segs, names=FLIGHTS, dt=0.04),
                    fit_options({"input_noise": False, "tol": 1e-10, "max_iter": 30}, "tc3"), FLIGHTS)
    at = {n: float(every.result.value[model.param_names.index(n)]) for n in held}

    def fit(segments, values):
        return run_fit(model, model.prepare(segments, names=FLIGHTS, dt=0.04), dataclasses.replace(opt, values=values),
                       FLIGHTS)

    start = fit(segs, at)
    data = model.prepare(segs, names=FLIGHTS, dt=0.04)
    moves = [[{"beta": -np.ones_like(s["beta"])}] for s in segs]       # a sideslip-vane bias
    sig = 2e-3
    dheld = {"Lp": -0.8, "Nr": 0.5}                                    # d(held)/d(bias), per rad
    theta_moves = np.zeros((1, len(model.param_names)))
    for n, d in dheld.items():
        theta_moves[0, model.param_names.index(n)] = d
    joint = propagate_calibration(model, data, start, segs, moves, np.eye(1) * sig**2, ["bias_beta"], theta_moves)
    alone = propagate_calibration(model, data, start, segs, moves, np.eye(1) * sig**2, ["bias_beta"])
    moved = [{**s, "beta": np.asarray(s["beta"], float) - sig} for s in segs]
    brute = (fit(moved, {n: at[n] + sig * d for n, d in dheld.items()}).result.value - start.result.value) / sig
    free = start.result.free
    miss = np.abs(joint.jacobian[:, 0] - brute) * sig - (0.03 * np.abs(brute) * sig + 0.1 * start.result.std)
    assert np.all(miss[free] < 0), (joint.jacobian[:, 0], brute)
    assert np.abs(joint.jacobian[free, 0] - alone.jacobian[free, 0]).max() > 0.1 * np.abs(brute[free]).max()
