"""Equation-error ordinary least squares with the statistics of Klein & Morelli (2006), ch. 5.

Input: regressor matrix X[N,p] (one column per parameter, in the units that make X @ theta the
dependent variable's units), dependent variable z[N]. Output: `OlsResult` with estimates, their
standard errors (s^2 (X^T X)^-1 and the colored-residual corrected ones, whose definition
`colored` names), R^2, the overall F statistic, the fit error s, PRESS, the residuals, and
flags/warnings (constant regressors other than the first constant column, |correlation| > 0.95,
relative sigma > 50 %).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import stats


@dataclass
class OlsResult:
    names: list[str]
    value: np.ndarray
    std: np.ndarray
    std_corrected: np.ndarray
    cov: np.ndarray
    corr: np.ndarray
    r2: float
    f: float
    s2: float
    press: float
    residuals: np.ndarray
    fitted: np.ndarray
    dof: int
    flags: list[list[str]]
    warnings: list[str]
    colored: str = "bartlett"     # the colored-residual definition of std_corrected (stats.COLORED)

    @property
    def rel_std(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.std / np.abs(self.value)

    @property
    def partial_f(self) -> np.ndarray:
        """(theta_j / sigma_j)^2: the partial F of each regressor given the others."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return (self.value / self.std) ** 2


def ols(x: np.ndarray, z: np.ndarray, names: list[str] | None = None, intercept: bool | None = None,
        colored: str = "bartlett", layout: np.ndarray | None = None) -> OlsResult:
    """Least-squares fit z ~ X theta.

    s^2 = SSE / (N - p); R^2 = 1 - SSE / sum (z - mean z)^2 (centred; uncentred when X has no
    constant column); F = (SSR / (p - k)) / s^2 with k = 1 for a constant column, else 0;
    PRESS = sum (e_i / (1 - h_ii))^2 (leave-one-out prediction error).
    Colored-residual covariance (X^T X)^-1 X^T R_v X (X^T X)^-1 (no s^2: R_v carries the
    variance), R_v[i, j] = r(|i - j|) the Toeplitz matrix of the biased residual autocorrelation
    r(k) = 1/N sum_t e(t+k) e(t): tapered by a Bartlett window (colored = 'bartlett', default) or
    over every lag untapered ('all-lags', Morelli & Klein's regression form). The rows are one
    series unless `layout` (bool [S, N, k]: True where a row is, rows in its C order) places them
    in S segments of N samples and k equations: the correlations are then those of each
    segment's residuals, across its equations (stats.colored_info), never across segments.
    """
    x = np.asarray(x, float)
    z = np.asarray(z, float)
    n, p = x.shape
    names = list(names) if names is not None else [f"x{i}" for i in range(p)]
    if intercept is None:
        intercept = bool(np.any(np.all(x == x[:1], axis=0) & (x[0] != 0))) if n else False
    q, r = np.linalg.qr(x)
    theta = np.linalg.lstsq(r, q.T @ z, rcond=None)[0]
    fitted = x @ theta
    e = z - fitted
    sse = float(e @ e)
    dof = max(n - p, 1)
    s2 = sse / dof
    rinv = np.linalg.pinv(r)
    xtx_inv = rinv @ rinv.T
    cov = s2 * xtx_inv
    std = np.sqrt(np.diag(cov))
    zc = z - z.mean() if intercept else z
    sst = float(zc @ zc)
    r2 = 1.0 - sse / sst if sst > 0 else 0.0
    k = 1 if intercept else 0
    f = ((sst - sse) / max(p - k, 1)) / s2 if s2 > 0 else np.inf
    h = np.einsum("ij,ij->i", q, q)
    with np.errstate(divide="ignore", invalid="ignore"):
        press = float(np.sum((e / (1.0 - h)) ** 2))
    if layout is None:
        w, v, m = x[None, :, None, :], e[None, :, None], np.ones((1, n), bool)
    else:
        w = np.zeros(layout.shape + (p,))
        w[layout] = x
        v = np.zeros(layout.shape)
        v[layout] = e
        m = layout.any(axis=2)
    ccov = xtx_inv @ stats.colored_info(w, v, m, colored=colored, unbiased=False) @ xtx_inv
    corr = stats.correlation(cov)
    const = np.all(x == x[:1], axis=0)
    dead = const & ~((x[0] != 0) & (np.cumsum(const & (x[0] != 0)) == 1)) if n else const
    flags, warnings = stats.parameter_flags(names, theta, std, corr, dead, np.zeros(p, bool))
    warnings = [f"regressor {names[i]}: no excitation (constant)" for i in np.flatnonzero(dead)] + warnings
    return OlsResult(
        names=names, value=theta, std=std, std_corrected=np.sqrt(np.diag(ccov)), cov=cov, corr=corr,
        r2=r2, f=f, s2=s2, press=press, residuals=e, fitted=fitted, dof=dof, flags=flags, warnings=warnings,
        colored=colored,
    )
