"""Covariance of an output-error estimate due to white noise on the measured inputs.

Two methods, one for each kind of model. `propagate` (Monte Carlo, any model file, below) for
point-identify; `linear_info` (one adjoint sweep along the fitted trajectory of a model whose
Jacobians the caller provides) for calibrate's flight-path reconstruction, with `linear_total`
the resulting standard deviations. Both take the channels' noise level from
`common.signals.noise_std`.

Monte Carlo. The fit simulates the model with the recorded inputs as if they were exact. Noise eps on a
recorded input channel (control positions, or measured signals such as qbar, v_tas, alpha fed in
as inputs) moves the model outputs by dy = G eps and the estimate by the linearised
    dtheta = M^-1 sum S^T R^-1 dy
(M the information matrix, S = dy/dtheta at the estimate, R the fit's noise covariance).
Cov_input = E[dtheta dtheta^T] is estimated by Monte Carlo: K members, each the recorded channels
plus Rademacher noise of the channel's std (+-sigma per sample), stacked on the engine's segment
axis (one batched call per chunk of members). The relative standard error of each sigma is at
most 1/sqrt(2 K) (4.4 % at K = 256); `mc_error` gives it per parameter from the samples. Members
stop once every std_total is known to TARGET (2 %), between MIN_MEMBERS and `members`.

std_total: the fit's residuals already hold -G eps, so the colored-residual covariance counts part
of the input noise, as if it were measurement noise (the part its lag window sees). That part
is computed from the members' mean output cross-periodogram with the fit's colored-residual
definition (its window, or all lags) and removed:
    std_total^2 = std_corrected^2 - seen + std_input^2    (the first two clipped at 0).
Without input noise std_total = std_corrected.

Noise std per channel: `noise_std`, from the second differences over the fitted samples of all
segments (robust to a manoeuvre's corners); the user may give a channel's value (channel units,
SI) or 0 to declare it exact. Assumes white noise, independent between channels.
The recorded channels are perturbed, not the model's inputs: an input that is an expression of
channels (da = (da_r - da_l) / 2) sees the channels' noise through its local Jacobian, and
`delay(...)` of an input reads the perturbed history. Initial states taken from first samples
are not perturbed (they are outputs' measurements).

Input: the model, its prepared data, the `Fit` of `problem.run_fit` and the segments' channel
dicts (without them the model's exogenous columns are taken as the recorded channels).
Output: `InputNoise`: the channels' sigma, the input-noise covariance [P, P] of all parameters
(NaN for fixed ones), its standard deviations std (parameter units), and `total(std_corrected)`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..common.signals import noise_std
from ..errors import TsidError
from . import stats

__all__ = ["InputNoise", "linear_info", "linear_total", "noise_std", "propagate"]

MEMBERS = 256           # at most, per fit
MIN_MEMBERS = 64        # at least
TARGET = 0.02           # relative Monte-Carlo error of std_total at which the members stop
CHUNK_BYTES = 48e6      # exogenous data per engine call (members are simulated in chunks)


@dataclass
class InputNoise:
    """Input-noise covariance of a fit's parameters (all of them; NaN where not free)."""

    channels: list[str]
    sigma: np.ndarray            # [nc] noise std per channel, channel units (SI)
    given: list[str]             # channels whose sigma the user set
    cov: np.ndarray              # [P, P]
    std: np.ndarray              # [P] parameter units
    mc_error: np.ndarray         # [P] relative standard error of std from the K members
    seen: np.ndarray             # [P] the part of std_corrected^2 the input noise's residual makes
    members: int
    seconds: float
    warnings: list[str] = field(default_factory=list)
    spectra: list = field(default_factory=list)  # (segment, n_fft, E[dY dY^H] [n_fft // 2 + 1, ny, ny]) of the members

    def total(self, std_corrected: np.ndarray) -> np.ndarray:
        """Standard deviation from measurement and input noise together: the colored-residual
        variance less the part of it the input noise's own residual makes (`seen`), plus the
        input-noise variance. Equal to std_corrected where there is no input noise."""
        u = np.where(np.isfinite(self.std), self.std, 0.0)
        seen = np.where(np.isfinite(self.seen), self.seen, 0.0)
        with np.errstate(invalid="ignore"):
            both = np.sqrt(np.maximum(std_corrected**2 - seen, 0.0) + u * u)
        return np.where(seen > 0, both, np.hypot(std_corrected, u))

    def sigma_of(self) -> dict[str, float]:
        return {c: float(s) for c, s in zip(self.channels, self.sigma, strict=True)}


def linear_info(phi_t: np.ndarray, b_t: np.ndarray, c_t: np.ndarray, d_t: np.ndarray, w: np.ndarray,
                sigma: np.ndarray, mask: np.ndarray, cols: np.ndarray, size: int) -> np.ndarray:
    """Information-like matrix Q [size, size] of white input noise seen by an output-error fit.

    White noise eps_k (std sigma [nu]) on the inputs that drive a model linearised along its
    fitted trajectory moves the outputs by dy_t = C_t Phi(t, k+1) B_k dt eps_k + D_k eps_k; with
    the weighted sensitivities w (R^-1 dy/dtheta, zero where masked) the estimate's covariance
    grows from M^-1 to M^-1 + M^-1 Q M^-1, Q = sum_k J_k^T diag(sigma^2) J_k,
    J_k = sum_{t>=k} w_t^T dy_t/deps_k, found by one backward (adjoint) sweep per segment.

    Per sample and segment (S segments, N samples, nx states, nu inputs, ny outputs, K columns):
    phi_t [N, S, nx, nx] the transposed one-step transition, b_t [N, S, nu, nx] the transposed
    B_k dt, c_t [S, N, nx, ny] and d_t [S, N, nu, ny] the transposed output Jacobians; w
    [S, N, ny, K] each segment's weighted sensitivities to the parameters it sees, at the columns
    cols [S, K] of Q (-1: none); mask [S, N] the fitted samples."""
    S, nx, k = w.shape[0], phi_t.shape[-1], cols.shape[1]
    sd = sigma[None, :, None]
    n = w.shape[1]
    lam = np.zeros((S, nx, k))
    qk = np.zeros((S, k, k))
    for t in range(n - 1, -1, -1):
        jk = d_t[:, t] @ w[:, t]
        if t < n - 1:
            jk += b_t[t] @ lam
            lam = phi_t[t] @ lam
        lam += c_t[:, t] @ w[:, t]
        jk *= sd * mask[:, t][:, None, None]
        qk += np.swapaxes(jk, -1, -2) @ jk
    q = np.zeros((size, size))
    for s in range(S):
        v = cols[s] >= 0
        q[np.ix_(cols[s][v], cols[s][v])] += qk[s][np.ix_(v, v)]
    return q


def linear_total(cov: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Standard deviations [F] from measurement and input noise: sqrt(diag(M^-1 + M^-1 Q M^-1))
    for the fit's covariance cov = M^-1 [F, F] (non-finite entries count as 0 in the product)."""
    c = np.nan_to_num(cov)
    return np.sqrt(np.maximum(np.diag(cov) + np.diag(c @ q @ c), 0.0))


def recorded_channels(model) -> list[str]:
    """The recorded channels the model's exogenous data come from: the channels in each input
    expression and the signals the equations read directly, in first-use order."""
    from ..common.expr import names

    consts = set(model.spec.constants)
    out: list[str] = []
    for x in model.exo:
        if x in model.spec.references:
            continue                     # one value per segment (trim table), not a recorded channel
        node = model.spec.inputs.get(x)
        used = [x] if node is None else sorted(m for m in names(node) if m not in consts and m != "t")
        out += [c for c in used if c not in out]
    return out


def channel_jacobian(model, data, segments: list[dict], channels: list[str], which: np.ndarray
                     ) -> list[tuple[int, int, np.ndarray]]:
    """dE/dchannel as (exogenous column j, channel c, [S, N] values) for the non-zero pairs of
    the channels `which` (indices), by forward differences of `model.prepare` (inputs are
    pointwise in time, so each sample's Jacobian is local)."""
    base = model.prepare(segments, names=data.names, dt=data.dt).E
    pairs = []
    for c in which:
        ch = channels[c]
        scale = max(float(np.max(np.abs(np.concatenate([np.asarray(s[ch], float) for s in segments])))), 1e-6)
        h = 1e-6 * scale
        moved = [{**s, ch: np.asarray(s[ch], float) + h} for s in segments]
        d = (model.prepare(moved, names=data.names, dt=data.dt).E - base) / h
        for j in range(d.shape[-1]):
            col = np.where(data.mask, d[..., j], 0.0)
            if np.any(col != 0.0):          # columns that do not read the channel are unchanged
                pairs.append((j, int(c), col))
    return pairs


def channel_values(data, segments: list[dict], channels: list[str]) -> np.ndarray:
    """The recorded channels [S, N, nc] on the prepared grid (zero-padded past each segment)."""
    out = np.zeros(data.mask.shape + (len(channels),))
    for s, seg in enumerate(segments):
        n = int(data.n[s])
        for c, ch in enumerate(channels):
            out[s, :n, c] = np.asarray(seg[ch], float)[:n]
    return out


def fit_sensitivities(model, data, fit, rel_step: float) -> np.ndarray | None:
    """dy/dtheta [S, N, ny, F] of the fit's free parameters at the estimate (zero outside the
    mask): forward differences of the model parameters and estimated initial states in one
    batched simulation, analytic for the output biases. None when a perturbation diverges."""
    r = fit.result
    p = len(model.param_names)
    theta = r.value
    idx = np.flatnonzero(r.free)
    kinds = np.array(fit.kinds)
    diff = idx[kinds[idx] != "bias"]
    d = rel_step * np.abs(theta[diff])
    d[d == 0] = rel_step
    upper = np.array([q.upper for q in model.parameters] + [np.inf] * (len(theta) - p))
    d = np.where(theta[diff] + d > upper[diff], -d, d)
    b = 1 + len(diff)
    tb = np.repeat(theta[None, :p], b, axis=0)
    x0b = None if fit.x0 is None else np.repeat(fit.x0[None], b, axis=0)
    x0_at = {p + i: sk for i, sk in enumerate(fit.x0_index)}
    for m, (i, di) in enumerate(zip(diff, d, strict=True), start=1):
        if i < p:
            tb[m, i] += di
        else:
            s, k = x0_at[i]
            x0b[m, s, k] += di
    with np.errstate(all="ignore"):
        res = model.simulate(tb, data, x0=x0b, detail=False)
    y = np.asarray(res.y, float)
    if np.asarray(res.diverged).any():
        return None
    m3 = data.mask[..., None]
    sens = np.zeros(data.mask.shape + (len(fit.output_names), len(idx)))
    col = {int(i): j for j, i in enumerate(idx)}
    with np.errstate(invalid="ignore"):
        for m, (i, di) in enumerate(zip(diff, d, strict=True), start=1):
            sens[..., col[int(i)]] = np.where(m3, (y[m] - y[0]) / di, 0.0)
    first_bias = p + len(fit.x0_index)
    for i in idx[kinds[idx] == "bias"]:
        s, k = fit.bias_index[i - first_bias]
        sens[s, :, k, col[int(i)]] = data.mask[s]
    return sens


def propagate(model, data, fit, segments: list[dict] | None = None, *, given: dict[str, float] | None = None,
              members: int = MEMBERS, seed: int = 0, where: str = "fit") -> InputNoise:
    """Input-noise covariance of `fit` (a `problem.Fit` of `model` on the prepared `data`).

    given: channel (or bare-channel input name) -> noise std in channel units, overriding the
    estimate (0: exact). Members are simulated in chunks, from MIN_MEMBERS on until the
    Monte-Carlo error of every free parameter's std_total is below TARGET, at most `members`;
    they are drawn from a generator seeded with `seed`, so a rerun gives the same figures.
    """
    t_start = time.perf_counter()
    r = fit.result
    n_par = len(r.names)
    channels, values = _channels(model, data, segments, where)
    sigma = noise_std(values, data.mask)
    set_by_user = _override(sigma, channels, model, given or {}, where)
    idx = np.flatnonzero(r.free)
    warnings: list[str] = []
    noisy = np.flatnonzero(sigma > 0)

    def done(cov_f: np.ndarray, err: np.ndarray, seen_f: np.ndarray, count: int) -> InputNoise:
        cov = np.full((n_par, n_par), np.nan)
        cov[np.ix_(idx, idx)] = cov_f
        std, mc, seen = np.full(n_par, np.nan), np.full(n_par, np.nan), np.full(n_par, np.nan)
        std[idx] = np.sqrt(np.maximum(np.diag(cov_f), 0.0))
        mc[idx] = err
        seen[idx] = seen_f
        return InputNoise(channels, sigma, set_by_user, cov, std, mc, seen, count,
                          time.perf_counter() - t_start, warnings)

    nf = len(idx)
    if not nf or not len(noisy):
        return done(np.zeros((nf, nf)), np.zeros(nf), np.zeros(nf), 0)
    sens = fit_sensitivities(model, data, fit, fit.options.rel_step)
    if sens is None:
        warnings.append("input noise: a parameter perturbation diverges at the estimate; std_input not computed")
        return done(np.full((nf, nf), np.nan), np.full(nf, np.nan), np.full(nf, np.nan), 0)
    w = sens * (data.mask[..., None] / r.r)[..., None]
    jac = ([(int(c), int(c), data.mask.astype(float)) for c in noisy] if segments is None
           else channel_jacobian(model, data, segments, channels, noisy))
    p = len(model.param_names)
    theta = r.value[None, :p]
    x0 = fit.x0 if fit.x0 is not None else np.asarray(model.initial_state(theta, data), float)[0]
    sums = _Sums(w, r.residuals, data.mask, np.nan_to_num(r.cov[np.ix_(idx, idx)]), r.colored)
    S, N = data.mask.shape
    chunk = int(max(1, CHUNK_BYTES // max(data.E[0].nbytes * S, 1)))
    rng = np.random.default_rng(seed)
    tried = 0
    y0 = None
    while tried < members:
        k = min(MIN_MEMBERS if tried == 0 else chunk, members - tried)
        signs = rng.integers(0, 2, size=(k, S, N, len(channels)), dtype=np.int8)
        E = np.repeat(data.E[None], k + (y0 is None), axis=0)
        for j, c, col in jac:
            E[-k:, :, :, j] += (2.0 * signs[..., c] - 1.0) * (sigma[c] * col)
        y, bad = _simulate_stacked(model, data, theta, x0, E)
        if y0 is None:
            y0, y, bad = y[0], y[1:], bad[1:]
        tried += k
        if bad.any():
            warnings.append(f"input noise: {int(bad.sum())} of {k} noisy members diverge; left out")
        sums.add(np.where(data.mask[None, ..., None], y - y0[None], 0.0)[~bad])
        if sums.count >= MIN_MEMBERS and sums.error_of_total(r.std_corrected[idx]) <= TARGET:
            break
    cov_f, err, seen = sums.finish()
    out = done(cov_f, err, seen, sums.count)
    out.spectra = sums.spectra()
    return out


def _channels(model, data, segments: list[dict] | None, where: str) -> tuple[list[str], np.ndarray]:
    """The recorded input channels and their values [S, N, nc] (the exogenous columns when the
    segments' channel dicts are not given)."""
    if segments is None:
        return list(model.exo), np.where(data.mask[..., None], data.E, 0.0)
    channels = recorded_channels(model)
    for s, seg in enumerate(segments):
        for ch in channels:
            if ch not in seg:
                raise TsidError(f"{where}: segment {data.names[s]}: recorded channel '{ch}' missing")
    return channels, channel_values(data, segments, channels)


def _override(sigma: np.ndarray, channels: list[str], model, given: dict[str, float], where: str) -> list[str]:
    """Put the user's noise std into sigma (in place); keys are channels or bare-channel inputs."""
    alias = {x: str(n.value) for x, n in model.spec.inputs.items() if n.op == "name" and x not in channels}
    out = []
    for key, val in given.items():
        ch = key if key in channels else alias.get(key)
        if ch not in channels:
            raise TsidError(f"{where}: input_noise names '{key}', which is not a recorded input channel of "
                            f"{model.path} (channels: {', '.join(channels)})")
        sigma[channels.index(ch)] = float(val)
        out.append(ch)
    return out


class _Sums:
    """Running sums over the noisy members' output changes dy [K, S, N, ny]: the estimate
    changes dtheta = Cov_F w^T dy (second and fourth moments) and, per segment, the mean
    cross-periodogram of dy, from which follows what the colored-residual correction
    (stats.colored_info: the fit's definition, with its Bartlett window of the fit's residuals)
    sees of them."""

    def __init__(self, w: np.ndarray, residuals: np.ndarray, mask: np.ndarray, cov_f: np.ndarray,
                 colored: str = "bartlett"):
        self.wflat = w.reshape(-1, w.shape[-1])
        self.cov_f = cov_f
        self.colored = colored
        nf = w.shape[-1]
        self.acc = np.zeros((nf, nf))
        self.p4 = np.zeros(nf)
        self.count = 0
        self.windows = []
        for s in range(w.shape[0]):
            m = int(mask[s].sum())
            if m < 2:
                continue
            half = w.shape[1] - 1 if colored == "all-lags" else stats.residual_lags(residuals[s], m)
            n_fft = 1 << int(np.ceil(np.log2(w.shape[1] + half + 1)))
            wf = np.fft.rfft(w[s], n=n_fft, axis=0)
            weight = np.full(len(wf), 2.0)                # one-sided spectra of real signals
            weight[0] = 1.0
            if n_fft % 2 == 0:
                weight[-1] = 1.0
            pbar = np.zeros((len(wf), w.shape[2], w.shape[2]), complex)
            self.windows.append((s, mask[s], half, n_fft, wf, weight, pbar))

    def add(self, dy: np.ndarray) -> None:
        dth = (dy.reshape(len(dy), -1) @ self.wflat) @ self.cov_f
        self.acc += dth.T @ dth
        self.p4 += (dth**4).sum(axis=0)
        self.count += len(dy)
        for s, _, _, n_fft, _, _, pbar in self.windows:
            f = np.fft.rfft(dy[:, s], n=n_fft, axis=1).transpose(1, 2, 0)      # [L/2+1, ny, K]
            pbar += f @ np.conj(f).transpose(0, 2, 1)

    def finish(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Covariance [F, F], relative standard error of each std, and the seen variance [F]."""
        k = max(self.count, 1)
        cov = self.acc / k
        var = np.diag(cov)
        with np.errstate(invalid="ignore", divide="ignore"):
            err = 0.5 * np.sqrt(np.maximum(self.p4 / k - var**2, 0.0) / k) / var
        nf = len(var)
        q = np.zeros((nf, nf))
        for _, valid, half, n_fft, wf, weight, pbar in self.windows:
            raw = np.fft.irfft(pbar / k, n=n_fft, axis=0)
            spec = np.fft.rfft(stats.lag_correlation(raw, valid, self.colored, half), axis=0)
            lhs = (np.conj(wf) * weight[:, None, None]).reshape(-1, nf).T
            q += (lhs @ np.matmul(spec, wf).reshape(-1, nf)).real / n_fft
        seen = np.diag(self.cov_f @ q @ self.cov_f)
        return cov, np.where(var > 0, err, 0.0), seen

    def spectra(self) -> list:
        """(segment, n_fft, mean cross-periodogram E[dY dY^H] [n_fft // 2 + 1, ny, ny]) per segment."""
        k = max(self.count, 1)
        return [(s, n_fft, pbar / k) for s, _, _, n_fft, _, _, pbar in self.windows]

    def error_of_total(self, std_corrected: np.ndarray) -> float:
        """Largest relative Monte-Carlo error of sqrt(std_corrected^2 - seen + std_input^2)."""
        cov, err, seen = self.finish()
        u2 = np.diag(cov)
        tot2 = np.maximum(np.nan_to_num(std_corrected) ** 2 - seen, 0.0) + u2
        with np.errstate(invalid="ignore", divide="ignore"):
            e = np.where(tot2 > 0, err * u2 / tot2, 0.0)
        return float(np.nanmax(e)) if len(e) else 0.0


def _simulate_stacked(model, data, theta: np.ndarray, x0: np.ndarray, E: np.ndarray):
    """Outputs [K, S, N, ny] and divergence [K] of K copies of the segments with their own
    exogenous data E [K, S, N, nw], stacked on the engine's segment axis (one batched call)."""
    import dataclasses

    k, S, N, nw = E.shape
    big = dataclasses.replace(
        data, t=np.tile(data.t, (k, 1)), u=E.reshape(k * S, N, nw)[..., : data.u.shape[-1]],
        z=np.tile(data.z, (k, 1, 1)), mask=np.tile(data.mask, (k, 1)), n=np.tile(data.n, k),
        names=[f"{c}/{nm}" for c in range(k) for nm in data.names], E=E.reshape(k * S, N, nw),
        first={}, has_z=None,
    )
    with np.errstate(all="ignore"):
        res = model.simulate(theta, big, x0=np.tile(x0, (k, 1))[None], detail=False)
    y = np.asarray(res.y, float)[0].reshape(k, S, N, -1)
    bad = np.asarray(res.diverged)[0].reshape(k, S).any(axis=1)
    return y, bad
