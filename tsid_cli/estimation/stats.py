"""Statistics of an estimate: Cramer-Rao bounds, correlation, colored-residual correction, fit
measures, and the warnings a user must see.

All functions are pure numpy. Shapes: residuals v[S,N,ny] (measured minus model, zero where
masked), weighted sensitivities w[S,N,ny,P] (R^-1 dy/dtheta), mask[S,N], information matrix
M[P,P]. Units follow the signals (fit measures in output units; Theil coefficient dimensionless).
"""

from __future__ import annotations

import numpy as np
from scipy import fft as sfft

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


def residual_lags(v: np.ndarray, n: int) -> int:
    """Half-width of the lag window for one segment's residuals v[N,ny] (n valid samples).

    k0 is the first lag at which the output-averaged autocorrelation coefficient enters the 95 %
    white-noise band +-1.96/sqrt(n); the window spans 3 k0 lags (at most n - 1).
    """
    r0 = np.maximum((v * v).sum(axis=0), 1e-300)
    length = 1 << int(np.ceil(np.log2(2 * max(n, 1))))
    f = np.fft.rfft(v, n=length, axis=0)
    acf = np.fft.irfft(np.abs(f) ** 2, n=length, axis=0)[:n]
    rho = (acf / r0).mean(axis=1)
    inside = np.flatnonzero(np.abs(rho[1:]) < 1.96 / np.sqrt(max(n, 1)))
    k0 = int(inside[0]) + 1 if len(inside) else n - 1
    return int(min(3 * k0, n - 1))


COLORED = ("bartlett", "all-lags")


def lag_correlation(raw: np.ndarray, valid: np.ndarray, colored: str = "bartlett", half: int = 0,
                    unbiased: bool = True) -> np.ndarray:
    """Residual correlation sequence R(k) [L, ny, ny] over circular lags (k = 0.. at the start,
    negative k from the end) as a colored-residual definition weights it.

    raw: lag products raw[k] = sum_t v(t+k) v(t)^T of one segment's residuals (zero where
    masked), length L >= N + half + 1; valid: its mask [N].
    - 'bartlett': biased R(k) = raw[k] / m (m valid samples), R(-k) = R(k)^T, tapered by
      1 - |k| / (half + 1).
    - 'all-lags' (Morelli & Klein; SIDPAC): every lag, no window, the same matrix R(|k|) for both
      signs of the lag; unbiased R(k) = raw[k] / n_k (n_k pairs of valid samples k apart; output
      error, m_colores) or biased raw[k] / m (regression, r_colores).
    """
    length = raw.shape[0]
    m = max(int(valid.sum()), 1)
    if colored == "bartlett":
        k = np.fft.fftfreq(length, 1.0 / length)
        return raw / m * np.clip(1.0 - np.abs(k) / (half + 1.0), 0.0, None)[:, None, None]
    n = valid.shape[0]
    if unbiased:
        f = np.fft.rfft(valid.astype(float), n=length)
        pairs = np.rint(np.fft.irfft(np.abs(f) ** 2, n=length)[:n])
        scale = np.where(pairs > 0, 1.0 / np.maximum(pairs, 1.0), 0.0)
    else:
        scale = np.full(n, 1.0 / m)
    out = np.zeros_like(raw)
    out[:n] = raw[:n] * scale[:, None, None]
    out[length - n + 1:] = out[1:n][::-1]
    return out


def colored_info(w, v: np.ndarray, mask: np.ndarray, lags: int | None = None, colored: str = "bartlett",
                 unbiased: bool = True) -> np.ndarray:
    """Middle factor of Morelli's colored-residual covariance, summed over segments [P,P]; w the
    weighted sensitivities [S,N,ny,P] or oem's per-segment `Blocks` of them.

    Q = sum_s sum_i sum_j w_i^T Rvv_s(i-j) w_j (per segment only over the parameters it is
    sensitive to, e.g. shared ones plus its own initial states), with Rvv_s the residual auto-
    and cross-correlation of segment s (all outputs) as `colored` defines it (`lag_correlation`):
    'bartlett' (default) the biased Rvv_s(k) = 1/N_s sum_t v(t+k) v(t)^T tapered by a Bartlett
    window of half-width `lags` (default `residual_lags` per segment; a window keeps the
    estimate positive semi-definite and stops the noisy long lags from cancelling the
    low-frequency content); 'all-lags' every lag untapered with Rvv_s(|i-j|) for both signs,
    unbiased (output error) or biased (`unbiased=False`, regression). Evaluated in the frequency
    domain: Q = sum_t w(t)^T g(t) with g the circular convolution of Rvv_s and w (real FFTs of
    a fast length L >= N + lags + 1, so no lag inside the window wraps).
    """
    q = np.zeros((w.p, w.p) if hasattr(w, "blocks") else (w.shape[-1],) * 2)
    for s in range(mask.shape[0]):
        m = int(mask[s].sum())
        if m < 2:
            continue
        if hasattr(w, "blocks"):
            cols, ws = w.cols[s], w.blocks[s]
        else:
            cols = np.flatnonzero(np.any(w[s] != 0.0, axis=(0, 1)))
            ws = w[s][..., cols]
        if not len(cols):
            continue
        n, vs = ws.shape[0], v[s]
        if colored == "all-lags":
            half = n - 1
        else:
            half = residual_lags(vs, m) if lags is None else int(min(lags, m - 1))
        length = sfft.next_fast_len(n + half + 1, real=True)
        vf = sfft.rfft(vs, n=length, axis=0)
        raw = sfft.irfft(vf[:, :, None] * np.conj(vf)[:, None, :], n=length, axis=0)
        spec = sfft.rfft(lag_correlation(raw, mask[s], colored, half, unbiased), axis=0)
        pc = len(cols)
        g = sfft.irfft(np.matmul(spec, sfft.rfft(ws, n=length, axis=0)), n=length, axis=0)[:n]
        q[np.ix_(cols, cols)] += ws.reshape(-1, pc).T @ g.reshape(-1, pc)
    return q


def colored_covariance(cov: np.ndarray, w: np.ndarray, v: np.ndarray, mask: np.ndarray,
                       colored: str = "bartlett") -> np.ndarray:
    """Morelli-Klein colored-residual covariance M^-1 Q M^-1 (equals M^-1 for white residuals);
    `colored` as in `colored_info` (output error: unbiased correlations with 'all-lags')."""
    q = colored_info(w, v, mask, colored=colored)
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
