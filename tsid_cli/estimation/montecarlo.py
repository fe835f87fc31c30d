"""Monte Carlo checks of reported sigmas: does a sigma column match the scatter over repeats?

Input: per repeat (seed) k and parameter j the estimate values[K, P], a sigma column sigmas[K, P]
(same unit) and the true values truth[P] (NaN where no truth is known). Output (`sigma_check`):
per parameter the scatter (sample std over the repeats), the mean sigma, their ratio, the bias
(mean - truth) / scatter and the 95 % coverage (share of repeats with |value - truth| <= 1.96
sigma; against the repeats' mean where there is no truth). `ratio_bounds(K, alpha)` gives the
interval a correct sigma's ratio stays in with probability 1 - alpha (chi-square, K - 1 degrees
of freedom), which a test can assert.
"""

from __future__ import annotations

import numpy as np
from scipy import stats as sps

Z95 = 1.959963984540054


def sigma_check(values: np.ndarray, sigmas: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """Scatter, mean sigma, ratio, bias in scatter units and 95 % coverage per parameter [P]."""
    v = np.asarray(values, float)
    s = np.asarray(sigmas, float)
    ref = np.asarray(truth, float)
    mean = np.nanmean(v, axis=0)
    scatter = np.nanstd(v, axis=0, ddof=1)
    sig = np.nanmean(s, axis=0)
    known = np.isfinite(ref)
    centre = np.where(known, ref, mean)
    with np.errstate(invalid="ignore", divide="ignore"):
        inside = np.abs(v - centre) <= Z95 * s
        coverage = np.where(np.isfinite(s).any(axis=0), np.nanmean(np.where(np.isfinite(s), inside, np.nan), axis=0),
                            np.nan)
        return {"mean": mean, "scatter": scatter, "sigma": sig, "ratio": scatter / sig,
                "bias": np.where(known, (mean - ref) / scatter, np.nan), "coverage": coverage,
                "truth_known": known}


def ratio_bounds(k: int, alpha: float) -> tuple[float, float]:
    """Interval of scatter / sigma for K repeats that a correct sigma leaves with probability
    alpha: (K - 1) scatter^2 / sigma^2 is chi-square with K - 1 degrees of freedom."""
    lo = sps.chi2.ppf(alpha / 2, k - 1)
    hi = sps.chi2.ppf(1 - alpha / 2, k - 1)
    return float(np.sqrt(lo / (k - 1))), float(np.sqrt(hi / (k - 1)))
