"""Statistics of an estimate: Cramer-Rao bounds, correlation, colored-residual correction, fit
measures, and the warnings a user must see.

All functions are pure numpy. Shapes: residuals v[S,N,ny] (measured minus model, zero where
masked), weighted sensitivities w[S,N,ny,P] (R^-1 dy/dtheta), mask[S,N], information matrix
M[P,P]. Units follow the signals (fit measures in output units; Theil coefficient dimensionless).
"""

from __future__ import annotations

import numpy as np

CORR_LIMIT = 0.95
REL_STD_LIMIT = 0.5


def crb_covariance(info: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cramer-Rao covariance M^-1 and a mask of parameters M cannot resolve (zero rows).

    Parameters with an all-zero row of M get NaN variance and are left out of the inversion.
    """
    p = info.shape[0]
    null = np.abs(info).sum(axis=1) <= 0.0
    cov = np.full((p, p), np.nan)
    keep = ~null
    if keep.any():
        sub = info[np.ix_(keep, keep)]
        cov[np.ix_(keep, keep)] = np.linalg.pinv(sub, rcond=1e-15, hermitian=True)
    return cov, null


def correlation(cov: np.ndarray) -> np.ndarray:
    """Correlation matrix from a covariance; NaN where a variance is NaN or zero."""
    d = np.sqrt(np.diag(cov))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(d, d)
    np.fill_diagonal(corr, np.where(np.isfinite(d) & (d > 0), 1.0, np.nan))
    return corr


def colored_info(w: np.ndarray, v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Middle factor of Morelli's colored-residual covariance, summed over segments.

    Q = sum_s sum_i sum_j w_i^T Rvv_s(i-j) w_j with Rvv_s(k) = 1/N_s sum_t v(t+k) v(t)^T over
    all lags, which equals sum_s 1/N_s sum_m c_m c_m^T with c_m = sum_i w_i^T v(i-m): the
    cross-correlation of weighted sensitivities and residuals, computed by FFT.
    """
    s, n, ny, p = w.shape
    counts = np.maximum(mask.sum(axis=1), 1)
    length = 1 << int(np.ceil(np.log2(2 * n - 1))) if n > 1 else 1
    wf = np.fft.rfft(w, n=length, axis=1)
    vf = np.fft.rfft(v, n=length, axis=1)
    c = np.fft.irfft(np.einsum("sfkp,sfk->sfp", wf, np.conj(vf)), n=length, axis=1)
    return np.einsum("smp,smq,s->pq", c, c, 1.0 / counts)


def colored_covariance(cov: np.ndarray, w: np.ndarray, v: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Morelli-Klein colored-residual covariance M^-1 Q M^-1 (equals M^-1 for white residuals)."""
    q = colored_info(w, v, mask)
    c = np.nan_to_num(cov)
    out = c @ q @ c
    bad = ~np.isfinite(np.diag(cov))
    out[bad, :] = np.nan
    out[:, bad] = np.nan
    return out


def rms(e: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Root mean square over samples of e[S,N,ny] where mask[S,N]: per segment [S,ny]."""
    m = mask[..., None]
    n = np.maximum(m.sum(axis=1), 1)
    return np.sqrt(np.where(m, e * e, 0.0).sum(axis=1) / n)


def theil(z: np.ndarray, y: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Theil inequality coefficient per segment and output [S,ny]: 0 perfect, 1 no agreement.

    TIC = rms(z - y) / (rms(z) + rms(y)).
    """
    den = rms(z, mask) + rms(y, mask)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, rms(z - y, mask) / den, 0.0)


def pooled(per_segment: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Combine per-segment RMS values [S,ny] into one value per output [ny] (sample weighted)."""
    n = mask.sum(axis=1)[:, None]
    return np.sqrt((per_segment**2 * n).sum(axis=0) / max(n.sum(), 1))


def theil_pooled(z: np.ndarray, y: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Theil inequality coefficient per output over all segments together [ny]."""
    m = mask[..., None]
    n = max(mask.sum(), 1)

    def r(a):
        return np.sqrt(np.where(m, a * a, 0.0).sum(axis=(0, 1)) / n)

    den = r(z) + r(y)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, r(z - y) / den, 0.0)


def parameter_flags(
    names: list[str],
    value: np.ndarray,
    std: np.ndarray,
    corr: np.ndarray,
    null: np.ndarray,
    at_bound: np.ndarray,
) -> tuple[list[list[str]], list[str]]:
    """Per-parameter flags and the warning lines for a user.

    Flags: 'unidentifiable' (no sensitivity), 'rel_std' (sigma > 50 % of |value|),
    'corr' (|correlation| > 0.95 with another parameter), 'bound' (estimate at a bound).
    """
    p = len(names)
    flags: list[list[str]] = [[] for _ in range(p)]
    warnings: list[str] = []
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = std / np.abs(value)
    for i in range(p):
        if null[i]:
            flags[i].append("unidentifiable")
            warnings.append(f"parameter {names[i]}: no sensitivity in this data (not identifiable)")
        elif np.isfinite(rel[i]) and rel[i] > REL_STD_LIMIT or (value[i] == 0 and std[i] > 0):
            flags[i].append("rel_std")
            warnings.append(
                f"parameter {names[i]}: relative sigma {100 * rel[i]:.0f} % > "
                f"{100 * REL_STD_LIMIT:.0f} % (not identifiable from this data)"
            )
        if at_bound[i]:
            flags[i].append("bound")
            warnings.append(f"parameter {names[i]}: estimate is at its bound")
    iu, ju = np.triu_indices(p, k=1)
    c = corr[iu, ju]
    high = np.isfinite(c) & (np.abs(c) > CORR_LIMIT)
    for i, j, cij in zip(iu[high], ju[high], c[high], strict=True):
        for k in (i, j):
            if "corr" not in flags[k]:
                flags[k].append("corr")
        warnings.append(f"parameters {names[i]} and {names[j]}: correlation {cij:+.3f} (|r| > {CORR_LIMIT})")
    return flags, warnings


def excitation_warnings(u: np.ndarray, mask: np.ndarray, names: list[str], rel_tol: float = 1e-6) -> list[str]:
    """Warn for input or regressor columns u[S,N,nu] that do not vary within any segment.

    A column whose standard deviation within every segment is below rel_tol times its mean
    magnitude (or exactly zero) carries no excitation: derivatives multiplying it cannot be
    told apart from a bias.
    """
    m = mask[..., None]
    n = np.maximum(m.sum(axis=1), 1)
    mean = np.where(m, u, 0.0).sum(axis=1) / n
    var = np.where(m, (u - mean[:, None, :]) ** 2, 0.0).sum(axis=1) / n
    std = np.sqrt(var).max(axis=0)
    scale = np.abs(mean).max(axis=0)
    dead = std <= rel_tol * np.maximum(scale, 1e-300)
    return [f"input {names[k]}: no excitation (constant in every segment)" for k in np.flatnonzero(dead)]
