"""Numerics of multipoint identification: which dependence the point estimates support, and the
sigmas of a global model's local derivatives.

- `dependence(x, y, sigma, alpha)`: weighted polynomial regressions of point estimates y [n]
  (sigma [n], same unit) on a condition variable x [n] (alpha rad, Mach): constant, linear and
  quadratic, each added term tested by a regression F-test (extra sum of squares over the
  larger model's residual variance), and the supported degree (the highest whose term and all
  lower ones are significant at `alpha`). Returns a `Dependence`.
- `derivative_sigmas(f, theta, cov, free)`: standard deviations of the values f(theta) [m] of a
  function of the parameters (a global model's local derivatives at a condition), by central
  differences of f and the parameters' covariance cov [P, P].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from math import comb

import numpy as np
from scipy import stats

MAX_DEGREE = 2


@dataclass
class Dependence:
    """Weighted fits of degree 0..2: coef[d] (lowest power first), chi2[d], F[d] and p[d] of the
    term of degree d (NaN for d = 0 and where too few points), degree: the supported degree."""

    coef: list[np.ndarray]
    chi2: np.ndarray
    F: np.ndarray
    p: np.ndarray
    degree: int
    n: int


def dependence(x: np.ndarray, y: np.ndarray, sigma: np.ndarray, alpha: float = 0.05) -> Dependence:
    """Constant vs linear vs quadratic in x, weights 1/sigma^2 (module docstring)."""
    x, y, s = (np.asarray(a, float) for a in (x, y, sigma))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(s) & (s > 0)
    x, y, s = x[ok], y[ok], s[ok]
    n = len(y)
    x0 = x.mean() if n else 0.0
    coef, chi2 = [], np.full(MAX_DEGREE + 1, np.nan)
    for d in range(MAX_DEGREE + 1):
        if n < d + 1:
            coef.append(np.full(d + 1, np.nan))
            continue
        X = np.vander(x - x0, d + 1, increasing=True) / s[:, None]
        c, *_ = np.linalg.lstsq(X, y / s, rcond=None)
        chi2[d] = float(np.sum((X @ c - y / s) ** 2))
        coef.append(_shift(c, x0))
    F, p = np.full(MAX_DEGREE + 1, np.nan), np.full(MAX_DEGREE + 1, np.nan)
    for d in range(1, MAX_DEGREE + 1):
        dof = n - (d + 1)
        if dof < 1 or not np.isfinite(chi2[d]):
            continue
        F[d] = (chi2[d - 1] - chi2[d]) / max(chi2[d] / dof, 1e-300)
        p[d] = float(stats.f.sf(F[d], 1, dof))
    degree = 0
    for d in range(1, MAX_DEGREE + 1):
        if np.isfinite(p[d]) and p[d] < alpha:
            degree = d
        else:
            break
    return Dependence(coef, chi2, F, p, degree, n)


def _shift(c: np.ndarray, x0: float) -> np.ndarray:
    """Coefficients of sum c_k (x - x0)^k as coefficients of powers of x (lowest first)."""
    out = np.zeros(len(c))
    for k, ck in enumerate(c):
        for j in range(k + 1):
            out[j] += ck * comb(k, j) * (-x0) ** (k - j)
    return out


def derivative_sigmas(f: Callable[[np.ndarray], np.ndarray], theta: np.ndarray, cov: np.ndarray,
                      free: np.ndarray, rel_step: float = 1e-4) -> np.ndarray:
    """sqrt(diag(J cov J')) with J [m, P] the central-difference Jacobian of f at theta over the
    free parameters (step rel_step |theta_j|, at least rel_step)."""
    theta = np.asarray(theta, float)
    idx = np.flatnonzero(free)
    f0 = np.asarray(f(theta), float)
    J = np.zeros((len(f0), len(idx)))
    for k, j in enumerate(idx):
        h = rel_step * max(abs(theta[j]), 1.0)
        up, dn = theta.copy(), theta.copy()
        up[j] += h
        dn[j] -= h
        J[:, k] = (np.asarray(f(up), float) - np.asarray(f(dn), float)) / (2 * h)
    C = np.asarray(cov, float)[np.ix_(idx, idx)]
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, C, J), 0.0))


RATES = {"q": "c"}
STEP = 1e-4      # rad, non-dimensional rate or control unit


def reduced_derivatives(model, theta: np.ndarray, trim, controls: tuple[str, ...] = ("de",)) -> dict[str, float]:
    """Local derivatives of a reduced-order aircraft model (alpha and q integrated) at a trim
    point: central differences of its point evaluation (`Model.evaluate`; delays at their
    steady value) in alpha (per rad), q_hat = q c / (2 V) and each control read (per unit), of CL
    and CD as the model defines them and of Cm about the actual c.g. (moved from the moment
    reference point with the model's CX, CZ when `[aero] moments = "mrp"`). Names as
    `Model.local_derivatives`: CL_alpha, Cm_q, Cm_de, ..."""
    geo = model.spec.aircraft
    ix = {s: i for i, s in enumerate(model.states)}
    x0 = np.asarray(trim.x0, float)
    w0 = np.array([trim.signals[n] for n in model.exo], float)
    th = np.asarray(theta, float)[None, :]

    def coefs(x, w):
        p = model.evaluate(th, x[None, :], w[None, :], 0.0)
        g = {k: float(p[k][0]) for k in ("CL", "CD", "Cm", "CX", "CZ", "x_cg", "z_cg", "V") if k in p}
        if geo.moments != "cg":
            dx, dz = geo.mrp[0] - g["x_cg"], geo.mrp[2] - g["z_cg"]
            g["Cm"] += (dz * g["CX"] - dx * g["CZ"]) / geo.c
        return g

    ref = coefs(x0, w0)
    out: dict[str, float] = {}

    def put(name, up, dn, step):
        for c in ("CL", "CD", "Cm"):
            if c in up:
                out[f"{c}_{name}"] = (up[c] - dn[c]) / (2 * step)

    for var, h in (("alpha", STEP), ("q", STEP * 2 * ref["V"] / geo.c)):
        if var not in ix:
            continue
        up, dn = x0.copy(), x0.copy()
        up[ix[var]] += h
        dn[ix[var]] -= h
        put(var, coefs(up, w0), coefs(dn, w0), STEP)
    for ctl in controls:
        if ctl in model.exo:
            j = model.exo.index(ctl)
            up, dn = w0.copy(), w0.copy()
            up[j] += STEP
            dn[j] -= STEP
            put(ctl, coefs(x0, up), coefs(x0, dn), STEP)
    return out
