"""Robustness on real flight data: from random starts (every free parameter of the optimum scaled
by 1 + U(-0.5, 0.5)) output error reaches the same optimum in >= 95 % of 20 trials per case
(TC3, TC11, HFB-320); a start that makes the simulation diverge gives a clear FitFailed."""

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tsid_cli.errors import FitFailed
from tsid_cli.estimation.problem import FitOptions, run_fit
from tsid_cli.estimation.study import random_starts
from tsid_cli.model import load_model
from tsid_cli.pipeline import load_pipeline, run_pipeline
from tsid_cli.workspace import Workspace

ROOT = Path(__file__).resolve().parents[1]
PIPES = ROOT / "pipelines"

CASES = {
    "attas-tc3": (["fAttasAilRud1", "fAttasAilRud2"], 0.04, FitOptions()),
    "attas-tc11": (["fAttasElv1", "fAttasElv2"], 0.04, FitOptions(initial_state="first-segment")),
    "hfb320": (["hfb320_1_10"], 0.1, FitOptions(tol=1e-6)),
}


def setup_case(name, work):
    flights, dt, options = CASES[name]
    run_pipeline(load_pipeline(PIPES / name), Workspace(work), only="ingest")
    model = load_model(PIPES / name / "model.toml")
    segs = [pd.read_parquet(work / "ingest" / f"{f}.parquet") for f in flights]
    data = model.prepare([{c: s[c].to_numpy() for c in s.columns} for s in segs], names=flights, dt=dt)
    ref = run_fit(model, data, dataclasses.replace(options, tol=1e-8), flights).result
    return model, data, options, flights, ref


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "hfb320" else n for n in CASES])
def test_random_starts_reach_the_same_optimum(name, tmp_path):
    model, data, options, flights, ref = setup_case(name, tmp_path)
    p = len(model.param_names)
    trials = random_starts(model, data, options, flights, ref.value[:p], ref.std[:p], trials=20, seed=4)
    same = sum(t.outcome == "same" for t in trials)
    assert same >= 19, [(t.outcome, round(t.max_sigma, 3)) for t in trials if t.outcome != "same"]


def test_diverging_start_is_reported_not_crashed(tmp_path):
    model, data, options, flights, _ = setup_case("hfb320", tmp_path)
    start = dict(zip(model.param_names, model.theta0, strict=True))
    start.update(Cma=3.0, Cmq=40.0)  # statically and dynamically unstable: the pitch motion blows up
    with pytest.raises(FitFailed, match="diverges from the start values in segment"):
        run_fit(model, data, dataclasses.replace(options, values=start), flights)


def test_horizon_continuation_rescues_starts_that_plain_gauss_newton_loses(tmp_path):
    """Some random starts (seed 4, trial 4 here) on HFB-320 land in a local minimum (det R about
    4.4e-24 against 3.016e-24) with plain Gauss-Newton; fitting the first third, then two thirds of
    the record first reaches the global optimum from the same starts."""
    model, data, options, flights, ref = setup_case("hfb320", tmp_path)
    p = len(model.param_names)
    rng = np.random.default_rng(4)
    starts = [ref.value[:p] * (1 + rng.uniform(-0.5, 0.5, p)) for _ in range(20)]
    lost = starts[4]  # the trial the plain method loses in test_random_starts_reach_the_same_optimum
    plain = run_fit(model, data, dataclasses.replace(options, values=dict(zip(model.param_names, lost,
                                                                              strict=True))), flights).result
    assert plain.det_r > 1.3 * ref.det_r
    cont = run_fit(model, data, dataclasses.replace(options, values=dict(zip(model.param_names, lost, strict=True)),
                                                    horizon=[0.33, 0.67]), flights).result
    assert cont.det_r == pytest.approx(ref.det_r, rel=1e-6)
    assert np.max(np.abs(cont.value[:p] - ref.value[:p]) / ref.std[:p]) < 0.1


@pytest.mark.parametrize("name", ["attas-tc3", "attas-tc11"])
def test_equation_error_start_values_lead_to_the_optimum(name, tmp_path):
    model, data, options, flights, ref = setup_case(name, tmp_path)
    segs = [{c: v.to_numpy() for c, v in pd.read_parquet(tmp_path / "ingest" / f"{f}.parquet").items()}
            for f in flights]
    fit = run_fit(model, data, dataclasses.replace(options, start="equation-error"), flights, segments=segs)
    p = len(model.param_names)
    ee = fit.equation_error
    big = np.abs(ref.value[:p]) > 20 * ref.std[:p]   # well-determined parameters
    assert np.all(np.abs(ee[big] / ref.value[:p][big] - 1) < 0.25), dict(zip(model.param_names, ee.round(4),
                                                                                 strict=True))
    assert np.max(np.abs(fit.result.value[:p] - ref.value[:p]) / ref.std[:p]) < 0.1
    assert fit.result.iterations <= 4
