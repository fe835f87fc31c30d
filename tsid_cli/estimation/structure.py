"""Structure bias made visible: do the fit's windows agree on the estimates beyond their noise?

A model that carries everything in the data gives the same parameters on every part of it, up to
noise. Structure it cannot carry (an effect of alpha or speed over the manoeuvres' range, a
missing term) pulls each part its own way, and no sigma computed from the residuals says so. The
check: each window w (every segment of a fit with several; the first and the second half of
every segment, pooled; the samples below and above the median alpha and true airspeed, where the
model reads or outputs them: so a residual that follows time or the flight condition is seen
even when every segment has it alike) takes one Gauss-Newton step from the whole fit's estimate
on its own samples,

    d_w = theta_w - theta = M_w^+ sum_w S^T R^-1 e,

and a free model parameter is flagged `structure` when some window moves it by more than Z_LIMIT
sigmas of the move's noise part and the move changes some output by more than REL_FLOOR of its
variation over the window (rms of S_j d_j against the rms of the output about its mean: a
parameter near zero, a skew, is not flagged for a move that changes nothing).

The yardstick. Linearised, the noise v in the outputs moves the window by d_w = sum_t B_t v_t,
B_t = M_w^+ S_t^T R^-1 [t in w] - M^-1 S_t^T R^-1 (its own estimate less the whole fit's), so
Var(d_w) = 1/N sum_f B(f)^H Phi(f) B(f) for noise of spectral matrix Phi(f). Phi must be the
noise's, not the residual's: a residual that holds structure is coherent with the sensitivities
(it is the response to a term the model lacks, through the same dynamics), and a colored-residual
covariance built from it grows with the very structure it should reveal (on a noise-free fit of
an incomplete model its z stays near 1). Noise, white or colored, is incoherent with them. So
Phi is the residual's spectrum less what the sensitivities carry (`noise_spectrum`): in each band
of frequency bins, per output, the residual's Fourier coefficients are fitted by least squares on
that output's sensitivities with coefficients free per band; at each bin the periodogram of what
is left, averaged over the narrowest span of bins about it that holds 2 SMOOTH + 1 degrees of
freedom (1 - the fit's leverage of each bin, summed), is Phi there. Colored noise keeps
its color (a sensor's or a gust's spectrum is not fitted away), white noise its level, while the
response to a missing term, a smooth function of frequency times the same inputs, is taken out.
What this cannot tell apart is a disturbance coherent with the sensitivities (a gust that is
itself a function of the manoeuvre) from structure.

Noise on the recorded inputs (control positions) reaches the residual through the sensitivities,
which are computed from the same noisy inputs, so part of it is taken out of Phi with the
structure. When the fit carries its input-noise members (`inputnoise.propagate`, run first by
point-identify), their mean cross-periodogram of the output changes dy gives that share of
Var(d_w) directly (`input_variance`) and is added; the part of it Phi kept is then counted
twice (the yardstick errs large there).

Input: the model, its prepared data and the `problem.Fit`. Output: `Structure` with the windows,
the moves [W, P] (parameter units), their z values and the flagged parameter names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

Z_LIMIT = 4.0        # sigmas of the move's noise part (a normal move exceeds it with probability 6e-5)
REL_FLOOR = 1e-3     # and a move that changes an output by 0.1 % of its variation: below it nothing matters
BAND_PER_PAR = 3     # a band of the noise spectrum spans 3 frequency bins per sensitivity fitted in it,
MIN_BAND = 12        # and at least 12 bins; what is left is averaged over spans holding
SMOOTH = 4           # 2 SMOOTH + 1 = 9 bins' worth of degrees of freedom
SPLIT_BY = ("alpha", "v_tas")   # canonical channels whose median splits the samples into two windows


@dataclass
class Structure:
    windows: list[str]
    move: np.ndarray             # [W, P] theta_w - theta
    z: np.ndarray                # [W, P] move / its noise sigma (NaN: not resolved in the window)
    flagged: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def windows_of(data, model) -> list[tuple[str, np.ndarray]]:
    """(label, mask [S, N]) of each window: the segments (when there are several), the first and
    the second half of every segment (time), and, where the model reads or outputs them, the
    samples below and above the median angle of attack and true airspeed (the condition a local
    model's derivatives depend on). Each split holds every segment's samples on its side."""
    mask = np.asarray(data.mask, bool)
    S = mask.shape[0]
    out = []
    if S >= 2:
        for s in range(S):
            m = np.zeros_like(mask)
            m[s] = mask[s]
            out.append((str(data.names[s]), m))
    first = np.zeros_like(mask)
    for s in range(S):
        idx = np.flatnonzero(mask[s])
        first[s, idx[: len(idx) // 2]] = True
    of = f" of {data.names[0]}" if S == 1 else " of every segment"
    out += [(f"first half{of}", first), (f"second half{of}", mask & ~first)]
    for name in SPLIT_BY:
        x = _signal(data, model, name)
        if x is None:
            continue
        ok = mask & np.isfinite(x)
        if ok.sum() < 2 or np.ptp(x[ok]) <= 0:
            continue
        low = ok & (x <= np.median(x[ok]))
        if low.any() and (ok & ~low).any():
            out += [(f"{name} below its median", low), (f"{name} above its median", ok & ~low)]
    return out


def _signal(data, model, name: str) -> np.ndarray | None:
    """[S, N] values of a channel the model reads (exogenous) or outputs, else None."""
    if name in model.exo:
        return np.asarray(data.E[..., list(model.exo).index(name)], float)
    if name in model.outputs:
        return np.asarray(data.z[..., list(model.outputs).index(name)], float)
    return None


def noise_spectrum(e: np.ndarray, x: np.ndarray, m: int) -> np.ndarray:
    """Spectral matrix Phi [nf, ny, ny] (output unit^2, on the rfft bins of length N) of the part of
    one segment's residuals e [N, ny] (zero where masked) that its sensitivities x [N, ny, F]
    cannot carry. Per band of max(BAND_PER_PAR * F, MIN_BAND) bins and per output, the residual's
    Fourier coefficients less their least-squares fit on that output's sensitivities; then at each
    bin the periodogram (1/m, m valid samples) of what is left, summed over the narrowest span of
    bins about it whose 1 - h (h the fit's leverage of a bin: the share of the noise there it
    took) sums to 2 SMOOTH + 1, and divided by that sum; cross terms over the geometric mean of
    the two outputs' sums."""
    ny = e.shape[1]
    ef = np.fft.rfft(e, axis=0)
    xf = np.fft.rfft(x, axis=0)
    nf = ef.shape[0]
    cols = [np.flatnonzero(np.any(x[:, y] != 0.0, axis=0)) for y in range(ny)]
    nb = max(BAND_PER_PAR * max(len(c) for c in cols), MIN_BAND)
    edges = list(range(0, nf, nb))
    if len(edges) > 1 and nf - edges[-1] < nb:
        edges.pop()
    edges.append(nf)
    res = ef.copy()
    keep = np.ones((nf, ny))
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        for y in range(ny):
            if len(cols[y]) and hi - lo > len(cols[y]):
                u, sv, _ = np.linalg.svd(xf[lo:hi, y][:, cols[y]], full_matrices=False)
                u = u[:, sv > sv[0] * 1e-10] if sv[0] > 0 else u[:, :0]
                res[lo:hi, y] -= u @ (np.conj(u).T @ res[lo:hi, y])
                keep[lo:hi, y] -= (np.abs(u) ** 2).sum(axis=1)
    power = np.einsum("fa,fb->fab", res, np.conj(res)).real.reshape(nf, -1)
    keep = np.clip(keep, 0.0, 1.0)
    lo, hi = smoothing_span(keep.min(axis=1), 2 * SMOOTH + 1)
    c_pow = np.concatenate([np.zeros((1, power.shape[1])), np.cumsum(power, axis=0)])
    c_keep = np.concatenate([np.zeros((1, ny)), np.cumsum(keep, axis=0)])
    num = (c_pow[hi] - c_pow[lo]).reshape(nf, ny, ny)
    den = c_keep[hi] - c_keep[lo]
    return num / m / np.sqrt(np.maximum(den[:, :, None] * den[:, None, :], 1e-300))


def smoothing_span(keep: np.ndarray, dof: float) -> tuple[np.ndarray, np.ndarray]:
    """Per bin f of keep [nf] (degrees of freedom left in each bin), the bins [lo, hi) of the
    narrowest span centred on f (truncated at the ends) whose keep sums to `dof`, all bins at most
    (a bisection on the half-width, the sum growing with it)."""
    nf = len(keep)
    c = np.concatenate([[0.0], np.cumsum(keep)])
    f = np.arange(nf)

    def total(k):
        return c[np.minimum(f + k + 1, nf)] - c[np.maximum(f - k, 0)]

    a, b = np.zeros(nf, int), np.full(nf, nf - 1)               # total(b) >= dof or b = nf - 1
    while np.any(a < b):
        mid = (a + b) // 2
        ok = total(mid) >= dof - 1e-9
        b = np.where(ok, mid, b)
        a = np.where(ok, a, np.minimum(mid + 1, b))
    return np.maximum(f - b, 0), np.minimum(f + b + 1, nf)


def move_variance(b: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Variance [n] of sum_t b_t^T v_t over one segment, b [N, ny, n] the gains, v noise of
    spectral matrix phi [nf, ny, ny] on the rfft bins of length N (Parseval: 1/N sum over both
    signs of the frequency)."""
    n = b.shape[0]
    bf = np.fft.rfft(b, axis=0)
    w = np.full(bf.shape[0], 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    return np.einsum("f,fyi,fyz,fzi->i", w, np.conj(bf), phi, bf).real / n


def input_variance(b: np.ndarray, n_fft: int, pbar: np.ndarray, m: int) -> np.ndarray:
    """Variance [n] of sum_t b_t^T dy_t over one segment, b [N, ny, n], for stationary output
    changes dy of mean cross-periodogram pbar [n_fft // 2 + 1, ny, ny] (the members' mean of
    dY dY^H, rfft of length n_fft >= 2 N over m valid samples: `InputNoise.spectra`), through
    their correlation R(k) = lag products / m as the colored-residual covariance takes it."""
    bf = np.fft.rfft(b, n=n_fft, axis=0)
    w = np.full(bf.shape[0], 2.0)
    w[0] = 1.0
    if n_fft % 2 == 0:
        w[-1] = 1.0
    return np.einsum("f,fyi,fyz,fzi->i", w, np.conj(bf), pbar, bf).real / n_fft / max(m, 1)


def structure_check(model, data, fit) -> Structure:
    """Window-by-window moves of the estimate and the parameters they flag (module doc). With
    the fit's input-noise members (`fit.input_noise.spectra`) their share of each move's variance
    is added to the measurement noise's."""
    from .inputnoise import fit_sensitivities

    r = fit.result
    idx = np.flatnonzero(r.free)
    n_par = len(r.names)
    wins = windows_of(data, model)
    move = np.full((len(wins), n_par), np.nan)
    z = np.full((len(wins), n_par), np.nan)
    effect = np.full((len(wins), n_par), np.nan)
    if not len(idx):
        return Structure([w for w, _ in wins], move, z)
    sens = fit_sensitivities(model, data, fit, fit.options.rel_step)
    if sens is None:
        return Structure([w for w, _ in wins], move, z, warnings=["structure check: a parameter perturbation "
                                                                  "diverges at the estimate; not done"])
    mask = np.asarray(data.mask, bool)
    e = np.where(mask[..., None], r.residuals, 0.0)
    spectra = getattr(getattr(fit, "input_noise", None), "spectra", None) or []
    phi = [noise_spectrum(e[s], sens[s], max(int(mask[s].sum()), 1)) for s in range(mask.shape[0])]
    w_all = sens * (mask[..., None] / r.r)[..., None]                                       # S^T R^-1 per sample
    gain_all = w_all @ np.linalg.pinv(np.einsum("snyi,snyj->ij", w_all, sens), rcond=1e-12, hermitian=True)
    for k, (_, m) in enumerate(wins):
        wk = w_all * m[..., None, None]
        info = np.einsum("snyi,snyj->ij", wk, sens)
        seen = np.abs(info).sum(axis=1) > 0
        if not seen.any():
            continue
        inv = np.linalg.pinv(info[np.ix_(seen, seen)], rcond=1e-12, hermitian=True)
        d = inv @ np.einsum("snyi,sny->i", wk[..., seen], e)
        b = wk[..., seen] @ inv - gain_all[..., seen]
        var_d = sum(move_variance(b[s], phi[s]) for s in range(mask.shape[0]))
        for s, n_fft, pbar in spectra:
            var_d = var_d + input_variance(b[s], n_fft, pbar, int(mask[s].sum()))
        cols = idx[seen]
        move[k, cols] = d
        zk = np.where(m[..., None], np.nan_to_num(data.z), np.nan)
        spread = np.sqrt(np.nanmean((zk - np.nanmean(zk, axis=(0, 1)))**2, axis=(0, 1)))       # [ny]
        shift = np.sqrt((np.where(m[..., None, None], sens[..., seen], 0.0) ** 2).sum(axis=(0, 1))
                        / max(int(m.sum()), 1)) * np.abs(d)[None]                            # [ny, n]
        with np.errstate(invalid="ignore", divide="ignore"):
            effect[k, cols] = np.nanmax(shift / spread[:, None], axis=0)
            z[k, cols] = np.where(var_d > 0, np.abs(d) / np.sqrt(np.where(var_d > 0, var_d, 1.0)),
                                  np.where(d != 0, np.inf, np.nan))
    with np.errstate(invalid="ignore"):
        big = (z > Z_LIMIT) & (effect > REL_FLOOR)
    kinds = np.array(fit.kinds)
    flagged = [r.names[j] for j in idx if big[:, j].any() and kinds[j] == "model"]
    warnings = []
    for j in idx:
        if r.names[j] in flagged:
            k = int(np.nanargmax(np.where(big[:, j], z[:, j], -np.inf)))
            warnings.append(f"parameter {r.names[j]}: window {wins[k][0]} moves it by {move[k, j]:+.4g} "
                            f"({z[k, j]:.1f} sigma of the noise): structure the model does not carry biases it "
                            "(flag 'structure'; its sigmas do not cover that)")
    return Structure([w for w, _ in wins], move, z, flagged, warnings)
