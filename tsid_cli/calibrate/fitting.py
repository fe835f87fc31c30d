"""The compatibility fit: sensor errors and initial states of a reconstruction by output error.

`fit(data, shared, per_segment=...)` runs `estimation.oem.estimate` on the `Reconstruction` of
`data` with the sensor errors `shared` (a `sensor_errors.catalog`) and returns a `Compatibility`:
every parameter with its Cramer-Rao, colored-residual and total (measured-input noise counted)
sigma, the reconstructed outputs and residuals [S, N, ny] and the residual RMS per output
channel (SI). `sensitivities` gives the output sensitivities the input-noise part needs.
`wind_history` and `wind_summary` give the fitted wind of a reconstruction with a wind model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..estimation.inputnoise import linear_total
from ..estimation.oem import dense
from .names import INPUTS, STATES
from .noise import input_noise, input_noise_info
from .reconstruction import FprData, Reconstruction, initial_states, initial_wind
from .sensor_errors import BOUNDS, STATE_UNITS, Param


@dataclass
class Compatibility:
    """The fit: every parameter (sensor errors, then initial states) with CR and colored-residual
    sigmas; reconstructed outputs y and residuals [S, N, ny]; residual RMS per output channel."""

    params: list[Param]
    value: np.ndarray
    std: np.ndarray
    std_corrected: np.ndarray
    std_total: np.ndarray
    corr: np.ndarray
    y: np.ndarray
    residuals: np.ndarray
    rms: dict[str, float]
    input_noise: dict[str, float]
    iterations: int
    converged: bool
    warnings: list[str]
    seconds: float
    per_segment: tuple[str, ...] = ()
    term_shifts: dict[str, dict[str, float]] | None = None   # left-out earth term -> {error: shift}
    cov_corrected: np.ndarray | None = None   # [P, P] colored-residual covariance (NaN: not estimated)
    cov_total: np.ndarray | None = None       # [P, P] Cramer-Rao plus measured-input noise (std_total's)

    def errors(self) -> list[dict]:
        """Sensor-error entries of the whole fit (free ones estimated, fixed ones with sigma
        None); the per-segment errors are in `segment_errors`."""
        out = []
        for i, p in enumerate(self.params):
            if p.kind == "initial" or p.segment or p.name in self.per_segment:
                continue
            out.append({
                "name": p.name, "channel": p.channel, "kind": p.kind, "value": float(self.value[i]),
                "std": number(self.std[i]) if p.free else None,
                "std_corrected": number(self.std_corrected[i]) if p.free else None,
                "std_total": number(self.std_total[i]) if p.free else None,
                "unit": p.unit, "estimated": p.free,
            })
        return out

    def covariance(self) -> dict | None:
        """Covariance of the whole fit's estimated sensor errors (compatibility.json `covariance`):
        names, units, and the matrices `corrected` (colored residuals: std_corrected's) and
        `total` (Cramer-Rao plus measured-input noise: std_total's), in the errors' units
        (rad, s, 1, m/s^2, ...). None when nothing is estimated."""
        keep = [i for i, p in enumerate(self.params) if p.free and p.kind != "initial" and not p.segment
                and p.name not in self.per_segment]
        if not keep or self.cov_corrected is None or self.cov_total is None:
            return None
        ix = np.ix_(keep, keep)
        return {"names": [self.params[i].name for i in keep], "units": [self.params[i].unit for i in keep],
                "corrected": np.nan_to_num(self.cov_corrected[ix]).tolist(),
                "total": np.nan_to_num(self.cov_total[ix]).tolist()}

    def sensor_values(self) -> dict[str, float]:
        """Sensor errors of the whole fit by name (a per-segment error at its start value)."""
        return {p.name: float(self.value[i]) for i, p in enumerate(self.params) if p.kind != "initial"
                and not p.segment}


def wind_history(res: Compatibility, data: FprData) -> np.ndarray | None:
    """The fitted wind [S, N, 3] (north, east, down; m/s) of a fit with a wind model, else None."""
    if data.wind is None:
        return None
    at = {p.name: i for i, p in enumerate(res.params)}
    seg = data.names or [str(s) for s in range(data.segments)]
    K = data.knots
    values = np.array([[res.value[at[f"wind_{c}{k}_{n}"]] for c in "ned" for k in range(K)] for n in seg])
    return np.einsum("snk,sck->snc", data.wind, values.reshape(data.segments, 3, K))


def wind_summary(wind: np.ndarray, mask: np.ndarray) -> dict[str, list[float]]:
    """Mean wind over the valid samples and the RMS of its variation about each segment's mean
    (north, east, down; m/s) of a fitted wind [S, N, 3] with mask [S, N]."""
    m = mask[..., None]
    n = np.maximum(mask.sum(axis=1), 1)[:, None]
    seg_mean = np.where(m, wind, 0.0).sum(axis=1) / n                                # [S, 3]
    var = (np.where(m, wind - seg_mean[:, None], 0.0) ** 2).sum(axis=(0, 1)) / max(int(mask.sum()), 1)
    mean = np.where(m, wind, 0.0).sum(axis=(0, 1)) / max(int(mask.sum()), 1)
    return {"mean": [float(v) for v in mean], "variation_rms": [float(v) for v in np.sqrt(var)]}


def number(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def fit(data: FprData, shared: list[Param], *, per_segment: tuple[str, ...] = (), tol: float = 1e-4,
        max_iter: int = 30) -> Compatibility:
    """Output-error fit of the free sensor errors and every segment's initial state; the errors
    named in per_segment (names of `shared`, whose values start them) are estimated once per
    segment, whatever their `free` flag."""
    from ..estimation.oem import estimate

    model = Reconstruction(data, shared, per_segment)
    th_shared = np.array([p.value for p in shared])
    x0 = initial_states(data, shared, th_shared)
    seg = data.names or [str(s) for s in range(data.segments)]
    local = [shared[i] for i in model.local]
    blocks = np.concatenate([x0, np.tile([p.value for p in local], (data.segments, 1)),
                             initial_wind(data, shared, th_shared)], axis=1)
    theta0 = np.concatenate([th_shared, blocks.reshape(-1)])
    params = list(shared) + [q for n in seg for q in (
        *(Param(f"x0_{x}_{n}", 0.0, True, STATE_UNITS[x], "initial", x, n) for x in STATES),
        *(Param(f"{p.name}_{n}", p.value, True, p.unit, p.kind, p.channel, n) for p in local),
        *(Param(f"{w}_{n}", 0.0, True, "m/s", "wind", w.rstrip("0123456789"), n) for w in model.wind_names()))]
    free = np.array([p.free and p.name not in per_segment for p in shared] + [True] * blocks.size)
    lower = np.array([BOUNDS.get(p.kind, (-np.inf, np.inf))[0] for p in params])
    upper = np.array([BOUNDS.get(p.kind, (-np.inf, np.inf))[1] for p in params])
    res = estimate(model.simulate, data.z, data.mask, theta0, names=model.names(), free=free, lower=lower,
                   upper=upper, output_names=list(data.outputs), segment_names=data.names or None,
                   tol=tol, max_iter=max_iter)
    sigma_u = input_noise(data.u, data.mask)
    idx = np.flatnonzero(res.free)
    sens, cols = sensitivities(model, res.value, idx)
    w = sens * (data.mask[..., None] / res.r)[..., None]
    q = input_noise_info(model, res.value, w, cols, sigma_u, idx.size)
    shifts = term_shifts(model, res, idx, w, cols) if data.terms else {}
    total = np.full(res.value.size, np.nan)
    total[idx] = linear_total(res.cov[np.ix_(idx, idx)], q)
    cov_total = np.full((res.value.size,) * 2, np.nan)
    c = np.nan_to_num(res.cov[np.ix_(idx, idx)])
    cov_total[np.ix_(idx, idx)] = c + c @ q @ c
    rms = {ch: float(res.rms_total[j]) for j, ch in enumerate(data.outputs)}
    return Compatibility(params=params, value=res.value, std=res.std, std_corrected=res.std_corrected,
                         std_total=total, corr=res.corr, y=res.y, residuals=res.residuals, rms=rms,
                         input_noise=dict(zip(INPUTS, map(float, sigma_u), strict=True)),
                         iterations=res.iterations, converged=res.converged, warnings=list(res.warnings),
                         seconds=res.seconds, per_segment=tuple(per_segment), term_shifts=shifts,
                         cov_corrected=res.cov_corrected, cov_total=cov_total)


def term_shifts(model: Reconstruction, res, idx: np.ndarray, w: np.ndarray, cols: np.ndarray
                ) -> dict[str, dict[str, float]]:
    """What each term the reconstruction leaves out (data.terms: earth.variants) makes of the
    estimates, to first order: the outputs' change dy when the term is added, at the estimate,
    mapped by the fit's least-squares solution, shift = M^-1 sum S^T R^-1 dy (M^-1 the
    Cramer-Rao covariance, w = S R^-1 masked, cols as `sensitivities` gives them): per term
    {free parameter name: shift} (the parameter's unit)."""
    import dataclasses

    d = model.data
    names = model.names()
    base = dense(model.simulate(res.value[None])[0])[0]
    cov = np.nan_to_num(res.cov[np.ix_(idx, idx)])
    out = {}
    for term, env in d.terms.items():
        alt = Reconstruction(dataclasses.replace(d, earth=env), model.shared, model.per_segment)
        dy = np.where(d.mask[..., None], dense(alt.simulate(res.value[None])[0])[0] - base, 0.0)
        contrib = np.einsum("snyk,sny->sk", w, dy)
        g = np.zeros(idx.size)
        np.add.at(g, cols[cols >= 0], contrib[cols >= 0])
        out[term] = {names[i]: float(v) for i, v in zip(idx, cov @ g, strict=True)}
    return out


def sensitivities(model: Reconstruction, theta: np.ndarray, idx: np.ndarray,
                  rel_step: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Forward-difference output sensitivities of every segment to the parameters theta[idx] it
    sees: sens [S, N, ny, K] and cols [S, K], the position in idx of each column (-1: none; the
    free shared parameters, then the segment's block: 7 initial states and its per-segment
    errors). One batch member per free shared parameter and one per block entry, perturbing that
    entry in every segment at once (a segment's outputs depend on its own block only)."""
    ns, S, nx = model.ns, model.data.segments, model.block
    h = rel_step * np.maximum(np.abs(theta[idx]), 1e-3)
    sh = np.flatnonzero(idx < ns)
    own = np.flatnonzero(idx >= ns)
    seg, state = np.divmod(idx[own] - ns, nx)
    batch = np.repeat(theta[None], 1 + sh.size + nx, axis=0)
    batch[1 + np.arange(sh.size), idx[sh]] += h[sh]
    batch[1 + sh.size + state, idx[own]] += h[own]
    cols = np.full((S, sh.size + nx), -1)
    cols[:, : sh.size] = sh
    cols[seg, sh.size + state] = own
    step = np.ones(cols.shape)
    step[:, : sh.size] = h[sh]
    step[seg, sh.size + state] = h[own]
    y = dense(model.simulate(batch)[0])
    sens = np.moveaxis(y[1:] - y[0], 0, -1) / step[:, None, None, :]
    return sens * (cols >= 0)[:, None, None, :], cols


OLD_KEYS = {"sigma": "std", "sigma_corrected": "std_corrected", "sigma_total": "std_total", "sigma_even": "std_even"}


def current_keys(report: dict) -> dict:
    """A compatibility.json document with today's keys: tsid 0.4 and earlier wrote
    sigma, sigma_corrected, sigma_total (and sigma_even) for std, std_corrected, std_total."""
    if isinstance(report, dict):
        return {OLD_KEYS.get(k, k): current_keys(v) for k, v in report.items()}
    if isinstance(report, list):
        return [current_keys(v) for v in report]
    return report
