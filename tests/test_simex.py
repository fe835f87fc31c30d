"""The input-noise bias by SIMEX (tsid_cli/estimation/simex.py) against a known truth.

A short-period model (tests/test_input_noise.py's) simulated from known derivatives and recorded
K = 30 times, each with its own white noise on the measured elevator, 0.012 rad (a third of the
3-2-1-1's amplitude: enough for the errors-in-variables bias to stand out of the scatter of the
K estimates' mean) and on alpha and q. Measured: the mean errors of Za, Zde, Mde are 3.4, 3.4 and
3.8 times their standard error (Zde -27 %, Mde +2.4 %); SIMEX takes 64 %, 63 % and 91 % of them,
and every corrected mean lies within 1.3 standard errors of the truth. And the stage: with
`input_bias = "simex"` point-identify subtracts the bias it reports (ATTAS TC3).
"""

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import tc3_run, tsid
from test_input_noise import SHORT_PERIOD, TRUTH, noisy_recordings

from tsid_cli.errors import TsidError
from tsid_cli.estimation.inputnoise import propagate
from tsid_cli.estimation.problem import fit_options, run_fit
from tsid_cli.estimation.simex import extrapolation, simex
from tsid_cli.model import model_from_text
from tsid_cli.report import page
from tsid_cli.workspace import Workspace

ROOT = Path(__file__).resolve().parents[1]
SIGMA_DE = 0.012
K = 30


def test_extrapolation_weights():
    np.testing.assert_allclose(extrapolation((1.0,)), [1.0])
    np.testing.assert_allclose(extrapolation((1.0, 2.0)), [3.0, -1.0])
    # a move quadratic in lambda is extrapolated exactly
    c1, c2 = 0.3, -0.05
    moves = np.array([c1 * lam + c2 * lam**2 for lam in (1.0, 2.0)])
    assert extrapolation((1.0, 2.0)) @ moves == pytest.approx(-(c1 * -1 + c2 * 1))


def test_simex_removes_most_of_the_input_noise_bias():
    model = model_from_text(SHORT_PERIOD)
    est, bias = [], []
    for k, (rec, data) in enumerate(noisy_recordings(model, K, SIGMA_DE)):
        fit = run_fit(model, data, fit_options({"input_noise": {"de": SIGMA_DE}, "tol_sigma": 1e-3}, "x"), ["s"])
        noise = propagate(model, data, fit, [rec], given={"de": SIGMA_DE}, members=16)
        sx = simex(model, fit, [rec], noise, seed=k)
        assert sx.pairs == 4 and sx.lambdas == (1.0, 2.0) and np.all(sx.std[:5] >= 0)
        est.append(fit.result.value[:5])
        bias.append(sx.bias[:5])
    err, bias = np.array(est) - TRUTH, np.array(bias)
    se = err.std(axis=0, ddof=1) / np.sqrt(K)
    raw, corrected = err.mean(axis=0), (err - bias).mean(axis=0)
    strong = [0, 1, 4]                                   # Za, Zde, Mde
    assert np.all(np.abs(raw[strong]) > 3 * se[strong]), raw / se
    assert np.all(np.sign(bias.mean(axis=0)[strong]) == np.sign(raw[strong]))
    assert np.all(np.abs(corrected[strong]) < 0.5 * np.abs(raw[strong])), corrected / raw
    assert np.all(np.abs(corrected) < 2 * se), corrected / se


def test_point_identify_subtracts_the_bias_it_reports(tmp_path):
    work, est = tc3_run(tmp_path, "tc3-simex", """
figures = false
input_noise_members = 32
fits = [{ name = "plain" }, { name = "simex", input_bias = "simex" }]
""")
    plain = est[est.fit == "plain"].set_index("parameter")
    sx = est[est.fit == "simex"].set_index("parameter")
    model = sx.kind == "model"
    assert plain.bias_input.isna().all() and sx.bias_input[model].notna().all()
    np.testing.assert_allclose(sx.value[model], plain.value[model] - sx.bias_input[model], rtol=0, atol=1e-12)
    # the records' own input noise is small: the pull is a small part of each sigma
    assert (sx.bias_input[model].abs() < sx.std_total_cal[model]).all()
    shown = tsid("show", "point-identify", "--work", work, env={"COLUMNS": "200"})
    assert shown.returncode == 0 and "bias_input" in shown.stdout, shown.stdout
    summary = json.loads((work / "point-identify" / "summary.json").read_text())["fits"]
    assert [f.get("input_bias", {}).get("method") for f in summary] == [None, "simex"]
    html = page.section_point_identify(Workspace(work))
    assert html.count("bias_input (removed)") == 1          # the simex fit's table, not the plain one


def test_input_bias_is_validated():
    assert fit_options({}, "x").input_bias == "off"
    with pytest.raises(TsidError, match="'input_bias' must be one of off, simex"):
        fit_options({"input_bias": "yes"}, "[point-identify] fits[0]")
    for raw in ({"input_noise": False}, {"method": "stepwise"}):
        with pytest.raises(TsidError, match=r"fits\[1\]: 'input_bias' = \"simex\" needs an output-error fit"):
            fit_options({"input_bias": "simex", **raw}, "[point-identify] fits[1]")
