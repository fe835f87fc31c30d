"""Screening: regression of residuals on a candidate's regressors, with colored-residual
corrected statistics (plain t-values of correlated residuals give false alarms).

`regress(residual, X, mask, colored) -> Screen`. residual [S, N, k] (equation residuals, or a
fit's output residuals), X [S, N, k, p] (the change of the model's side per unit parameter:
the residual falls by X theta), mask [S, N]. Each of the k series is scaled by its RMS about
its mean so that coefficients (or outputs) of different size count alike, and gets its own
intercept (the model's mean offset). Least squares gives theta; the covariance is the
regression form of Morelli and Klein's correction, (X^T X)^-1 X^T R_v X (X^T X)^-1 with R_v
the residuals' auto- and cross-correlation per segment (estimation.stats.colored_info, the
statistics of estimation/lesq.py). Wald W = theta^T C^-1 theta is chi-square with p degrees of
freedom when the candidate has no effect; `p_value` is its tail. Columns that are zero
everywhere (a transit time whose gain is zero at the start) are left out.

`inflation(residual, x, xu, mask) -> float`: the variance inflation of a regressor x [S, N, k]
against its ungated counterpart xu (the same term with the candidate's configuration signal at
one setting everywhere: `gear * beta` against `beta`) and the intercepts, with the series scaled
as `regress` scales them. Large when the configuration is at one setting wherever the term is
excited: the data cannot tell the increment from an error of the model's own term.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from ..estimation import stats


@dataclass
class Screen:
    """Screening statistics of one candidate: theta [p] (NaN for columns left out), plain and
    colored-corrected sigmas, the corrected Wald statistic, its degrees of freedom and tail
    probability, the largest plain |t|, and the share of the residual variance it explains."""

    value: np.ndarray
    std_plain: np.ndarray
    std_colored: np.ndarray
    wald: float
    df: int
    p_value: float
    t_plain: float
    explained: float


def regress(residual: np.ndarray, X: np.ndarray, mask: np.ndarray, colored: str = "bartlett",
            extra: np.ndarray | None = None) -> Screen:
    """`extra` [S, N, k, q]: regressors fitted alongside but not tested (the parameters of
    effects already added, free in the refit as well)."""
    S, N, k, p = X.shape
    m3 = mask[..., None]
    n = max(int(mask.sum()), 1)
    mean = np.where(m3, residual, 0.0).sum(axis=(0, 1)) / n
    cen = np.where(m3, residual - mean, 0.0)
    scale = np.sqrt((cen**2).sum(axis=(0, 1)) / n)
    scale = np.where(scale > 0, scale, 1.0)
    r = np.where(m3, residual / scale, 0.0)
    Xs = np.where(m3[..., None], X / scale[None, None, :, None], 0.0)
    live = np.flatnonzero(np.abs(Xs).reshape(-1, p).max(axis=0) > 0)
    value = np.full(p, np.nan)
    sp, sc = np.full(p, np.nan), np.full(p, np.nan)
    if not len(live):
        return Screen(value, sp, sc, 0.0, 0, 1.0, 0.0, 0.0)
    inter = np.zeros((S, N, k, k))
    for j in range(k):
        inter[:, :, j, j] = mask
    cols = [Xs[..., live], inter]
    if extra is not None and extra.shape[-1]:
        ex = np.where(m3[..., None], extra / scale[None, None, :, None], 0.0)
        cols.append(ex[..., np.abs(ex).reshape(-1, ex.shape[-1]).max(axis=0) > 0])
    W = np.concatenate(cols, axis=-1)
    q = W.shape[-1]
    rows = mask.reshape(-1)
    A = W.reshape(S * N, k, q)[rows].reshape(-1, q)
    b = r.reshape(S * N, k)[rows].reshape(-1)
    theta, *_ = np.linalg.lstsq(A, b, rcond=None)
    e = np.where(m3, r - W @ theta, 0.0)
    dof = max(len(b) - q, 1)
    s2 = float((e**2).sum() / dof)
    inv = np.linalg.pinv(A.T @ A)
    cov_plain = s2 * inv
    ccov = inv @ stats.colored_info(W, e, mask, colored=colored, unbiased=False) @ inv
    c = len(live)
    th = theta[:c]
    sub = ccov[:c, :c]
    wald = float(th @ np.linalg.pinv(sub) @ th)
    rank = int(np.linalg.matrix_rank(sub)) if c else 0
    value[live] = th
    sp[live] = np.sqrt(np.diag(cov_plain)[:c])
    with np.errstate(invalid="ignore"):
        sc[live] = np.sqrt(np.maximum(np.diag(sub), 0.0))
        t_plain = float(np.nanmax(np.abs(th) / sp[live]))
    e0 = np.where(m3, r - W[..., c:] @ np.linalg.lstsq(A[:, c:], b, rcond=None)[0], 0.0)
    explained = float(1.0 - (e**2).sum() / max((e0**2).sum(), 1e-300))
    return Screen(value, sp, sc, wald, rank, float(chi2.sf(wald, max(rank, 1))), t_plain, explained)


def inflation(residual: np.ndarray, x: np.ndarray, xu: np.ndarray, mask: np.ndarray) -> float:
    """Variance inflation factor 1 / (1 - R^2) of x on [xu, one intercept per series] (module
    doc); 1 where xu is zero or x has no spread, inf where x is a multiple of xu."""
    S, N, k = x.shape
    m3 = mask[..., None]
    n = max(int(mask.sum()), 1)
    mean = np.where(m3, residual, 0.0).sum(axis=(0, 1)) / n
    scale = np.sqrt((np.where(m3, residual - mean, 0.0) ** 2).sum(axis=(0, 1)) / n)
    scale = np.where(scale > 0, scale, 1.0)
    rows = mask.reshape(-1)
    xs = (x / scale).reshape(S * N, k)[rows]
    us = (xu / scale).reshape(S * N, k)[rows]
    centred = xs - xs.mean(axis=0)
    total = float((centred**2).sum())
    if total <= 0.0 or not np.any(us != 0.0):
        return 1.0
    A = np.concatenate([us.reshape(-1, 1), np.kron(np.ones((len(us), 1)), np.eye(k))], axis=1)
    b = xs.reshape(-1)
    coef, *_ = np.linalg.lstsq(A, b, rcond=None)
    left = float(((b - A @ coef) ** 2).sum())
    return math.inf if left <= 1e-24 * total else total / left
