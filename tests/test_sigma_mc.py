"""The Monte Carlo check of the sigma columns (benchmarks/sigma_mc.py), fast subset: the linear
case (ATTAS test case 3 simulated with its published parameters on the recorded inputs, white plus
first-order colored noise on p and r; exact truth), a few seeds. A correct sigma's scatter ratio
stays inside the chi-square interval of `montecarlo.ratio_bounds` with probability 1 - 1e-3 over
all parameters (Bonferroni); the Cramer-Rao `std`, which takes the colored residuals as white,
must leave it, and both colored-residual definitions must stay in it."""

from __future__ import annotations

import sys

import numpy as np
import pandas as pd
import pytest
from conftest import ROOT

from tsid_cli.estimation.montecarlo import ratio_bounds, sigma_check

sys.path.insert(0, str(ROOT / "benchmarks"))
import sigma_mc  # noqa: E402

SEEDS = 6
ALPHA = 1e-3


@pytest.fixture(scope="module")
def study() -> pd.DataFrame:
    return pd.concat([sigma_mc.linear_seed(s) for s in range(1, SEEDS + 1)], ignore_index=True)


def ratios(study: pd.DataFrame, colored: str, column: str) -> tuple[np.ndarray, np.ndarray]:
    g = study[study.colored == colored]
    v = g.pivot(index="seed", columns="parameter", values="value")
    s = g.pivot(index="seed", columns="parameter", values=column)
    truth = g.groupby("parameter").truth.first().reindex(v.columns).to_numpy()
    chk = sigma_check(v.to_numpy(), s.to_numpy(), truth)
    return chk["ratio"], chk["bias"]


def test_sigma_check_on_known_normal_draws():
    rng = np.random.default_rng(3)
    v = 2.0 + 0.5 * rng.standard_normal((4000, 3))
    chk = sigma_check(v, np.full(v.shape, 0.5), np.array([2.0, 2.0, np.nan]))
    assert np.allclose(chk["ratio"], 1.0, atol=0.03)
    assert np.allclose(chk["coverage"], 0.95, atol=0.012)
    assert np.all(np.abs(chk["bias"][:2]) < 0.06) and np.isnan(chk["bias"][2])
    lo, hi = ratio_bounds(30, 0.05)
    assert 0.7 < lo < 0.8 and 1.2 < hi < 1.3


@pytest.mark.parametrize("colored", ["bartlett", "all-lags"])
def test_colored_residual_sigmas_match_the_scatter(study, colored):
    ratio, bias = ratios(study, colored, "std_corrected")
    lo, hi = ratio_bounds(SEEDS, ALPHA / len(ratio))
    assert np.all((ratio > lo) & (ratio < hi)), ratio
    # the truth is exact: every estimate is unbiased to within the sampling error of the mean
    assert np.all(np.abs(bias) < 5.0 / np.sqrt(SEEDS)), bias


def test_white_noise_sigma_strays_under_colored_noise(study):
    ratio, _ = ratios(study, "bartlett", "std")
    lo, hi = ratio_bounds(SEEDS, ALPHA / len(ratio))
    assert np.mean(ratio > hi) > 0.5, ratio


def test_acceptance_check_classifies_each_derivative():
    """sigma_mc.verdict on per-seed values made to order (40 seeds at the normal quantiles, truth
    1, std_corrected 0.01 so every parameter is well excited, std_total_cal the reported sigma):
    honest where the sigma is the scatter, flagged where a biased parameter carries the structure
    flag in most seeds, fails where the sigma is half the scatter and nothing flags it."""
    from scipy.stats import norm

    z = norm.ppf((np.arange(40) + 0.5) / 40)              # a normal sample without sampling error
    rows = []
    for seed in range(40):
        for name, scatter, bias, flag in (("honest", 0.01, 0.0, ""), ("biased", 0.01, 0.05, "structure"),
                                          ("small", 0.02, 0.0, "")):
            rows.append({"case": "c", "fit": "f", "colored": "bartlett", "parameter": name, "seed": seed,
                         "value": 1.0 + bias + scatter * z[seed], "truth": 1.0,
                         "std": 0.01, "std_corrected": 0.01, "std_total_cal": 0.01,
                         "flags": flag if seed % 4 else ""})
    v = sigma_mc.verdict(sigma_mc.table(pd.DataFrame(rows))).set_index("parameter")
    assert v.verdict.to_dict() == {"honest": "honest", "biased": "flagged", "small": "fails"}
    assert v.structure["biased"] == pytest.approx(0.75) and v.structure["honest"] == 0.0
