"""Output-error maximum likelihood: Gauss-Newton with Levenberg-Marquardt damping and bounds.

Input: `simulate(theta[B,P]) -> (y[B,S,N,ny], diverged[B,S])`, the model outputs for B parameter
vectors over S segments of N samples (or y as `Rows`: distinct output histories and the row of
every member and segment, which lets a model whose parameters each touch few segments, such as
per-segment initial states, skip the identical ones); measured z[S,N,ny] in the same units;
mask[S,N] (True where a sample counts). Optional per-segment output biases (in output units) are estimated here, added
to the simulated outputs with analytic sensitivities.
Output: `OemResult`: estimates, Cramer-Rao and colored-residual sigmas (the definition named in
`colored`), correlation, R, per output RMS and Theil coefficient, convergence history and warnings.

Cost det(R), R = diag(sum e e^T / N) re-estimated from the residuals e = z - y every iteration;
stop when |det R change| / det R < tol (and, with tol_sigma, when every free parameter moved
less than tol_sigma of its Cramer-Rao sigma in that step). Sensitivities by forward differences
(relative step 1e-6) of all free parameters in one batched simulate call (B = 1 + n_free). A failed step
(cost up) raises the damping; a step into divergence is halved. Each accepted step (iteration,
det R) is told to the run's progress reporter (common/progress.note; silent by default).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..common import progress
from ..errors import FitFailed
from . import stats

Simulate = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass
class Rows:
    """Outputs of a batch as distinct histories: member b's segment s is rows[index[b, s]]."""

    rows: np.ndarray       # [M, N, ny]
    index: np.ndarray      # [B, S] int

    def dense(self, members=slice(None)) -> np.ndarray:
        return self.rows[self.index[members]]


@dataclass
class Blocks:
    """Sensitivities per segment over only the parameters it sees: segment s has the columns
    cols[s] (indices into the free parameters) and dy/dtheta blocks[s] [N, ny, len(cols[s])]."""

    cols: list[np.ndarray]
    blocks: list[np.ndarray]
    p: int

    def weighted(self, m3: np.ndarray, r: np.ndarray) -> Blocks:
        """The blocks times mask / R (zero where a sample does not count)."""
        return Blocks(self.cols, [b * (m3[s] / r)[..., None] for s, b in enumerate(self.blocks)], self.p)

LAMBDA_START = 1e-3
LAMBDA_MAX = 1e8
MAX_TRIES = 40


@dataclass
class Iteration:
    """One accepted step: det R after it, its relative change, damping and halvings used, and the
    largest parameter change in Cramer-Rao sigmas (at the step's start)."""

    iteration: int
    det_r: float
    log_det_r: float
    rel_change: float
    damping: float
    halvings: int
    r: list[float]
    step_sigma: float = float("nan")


@dataclass
class OemResult:
    """Estimates over all parameters (model parameters, then biases) and the fit at them."""

    names: list[str]
    value: np.ndarray
    free: np.ndarray
    std: np.ndarray
    std_corrected: np.ndarray
    cov: np.ndarray
    corr: np.ndarray
    flags: list[list[str]]
    r: np.ndarray
    det_r: float
    y: np.ndarray
    residuals: np.ndarray
    rms: np.ndarray
    theil: np.ndarray
    rms_total: np.ndarray
    theil_total: np.ndarray
    iterations: int
    converged: bool
    history: list[Iteration]
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0
    n_model: int = 0
    colored: str = "bartlett"     # the colored-residual definition of std_corrected (stats.COLORED)
    cov_corrected: np.ndarray | None = None   # the colored-residual covariance (NaN rows: not estimated)

    @property
    def rel_std(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.std / np.abs(self.value)

    def get(self, name: str) -> float:
        return float(self.value[self.names.index(name)])


@dataclass
class _Eval:
    theta: np.ndarray
    y: np.ndarray
    e: np.ndarray
    r: np.ndarray
    log_det: float


class _Problem:
    """The fixed data of one estimation: simulate, measurements, parameter layout, bounds."""

    def __init__(self, simulate, z, mask, n_model, bias_at, free, lower, upper, rel_step, names, segments):
        self.names = names
        self.segments = segments
        self.simulate = simulate
        self.z = z
        self.mask = mask
        self.m3 = mask[..., None]
        self.n = max(int(mask.sum()), 1)
        self.n_model = n_model
        self.bias_at = bias_at
        self.free = free
        self.lower = lower
        self.upper = upper
        self.rel_step = rel_step
        self.idx = np.flatnonzero(free)
        self.idx_model = self.idx[self.idx < n_model]

    def outputs(self, thetas: np.ndarray, rows: bool = False) -> tuple[np.ndarray | Rows, np.ndarray]:
        """Outputs [B,S,N,ny] (or, with `rows` and a simulate that gives them, as Rows) and
        divergence [B,S] of a batch of parameter vectors (model parameters, then biases)."""
        y, diverged = self.simulate(np.ascontiguousarray(thetas[:, : self.n_model]))
        if isinstance(y, Rows):
            if rows and not len(self.bias_at):
                ok = ~(~np.isfinite(y.rows).all(axis=2) & self.mask[self._seg_of(y)]).any(axis=1)
                return y, np.asarray(diverged, bool) | ~ok[y.index]
            y = y.dense()
        y = np.array(y, dtype=float)
        if len(self.bias_at):
            s, k = self.bias_at[:, 0], self.bias_at[:, 1]
            y[:, s, :, k] += thetas[:, self.n_model :].T[:, :, None]
        bad = np.asarray(diverged, bool) | ~np.isfinite(np.where(self.m3, y, 0.0)).all(axis=(2, 3))
        return y, bad

    @staticmethod
    def _seg_of(y: Rows) -> np.ndarray:
        """The segment of every row of y (rows are never shared between segments)."""
        seg = np.zeros(len(y.rows), int)
        seg[y.index] = np.broadcast_to(np.arange(y.index.shape[1]), y.index.shape)
        return seg

    def evaluate(self, theta: np.ndarray, y: np.ndarray | None = None) -> _Eval | None:
        if y is None:
            ys, bad = self.outputs(theta[None])
            if bad.any():
                return None
            y = ys[0]
        e = np.where(self.m3, self.z - y, 0.0)
        r = np.maximum((e * e).sum(axis=(0, 1)) / self.n, 1e-300)
        return _Eval(theta, y, e, r, float(np.log(r).sum()))

    def sensitivities(self, theta: np.ndarray, strict: bool = True) -> tuple[Blocks, np.ndarray] | None:
        """dy/dtheta per segment over the free parameters it sees, and y [S,N,ny] at theta (None
        when the simulation at theta itself diverges and not strict); exact when the simulate
        has a `jacobian` that serves it, else forward differences."""
        idx = self.idx_model
        jacobian = getattr(self.simulate, "jacobian", None)
        exact = jacobian(np.ascontiguousarray(theta[: self.n_model]), idx) if jacobian is not None else None
        if exact is not None:
            return self._exact(theta, exact, strict)
        d = self.rel_step * np.abs(theta[idx])
        d[d == 0] = self.rel_step
        d = np.where(theta[idx] + d > self.upper[idx], -d, d)
        batch = np.repeat(theta[None], 1 + len(idx), axis=0)
        batch[1 + np.arange(len(idx)), idx] += d
        y, bad = self.outputs(batch, rows=True)
        if bad[0].any():
            if not strict:
                return None
            raise FitFailed(f"simulation diverges in segment(s) {self.where(bad[0])} at the current estimate")
        if bad[1:].any():
            again = np.flatnonzero(bad[1:].any(axis=1))
            d[again] = -d[again]
            batch2 = np.repeat(theta[None], len(again), axis=0)
            batch2[np.arange(len(again)), idx[again]] += d[again]
            y2, bad2 = self.outputs(batch2, rows=True)
            if bad2.any():
                raise FitFailed(f"simulation diverges for a {self.rel_step:g} relative perturbation of "
                                f"parameter {self.names[idx[again[bad2.any(axis=1)][0]]]}")
            y = _replace_members(y, 1 + again, y2)
        y0 = y.dense(0) if isinstance(y, Rows) else y[0]
        cols, blocks = [], []
        bias_cols = {s: [] for s in range(self.z.shape[0])}
        for j, (s, k) in enumerate(self.bias_at[self.idx[len(idx):] - self.n_model]):
            bias_cols[s].append((len(idx) + j, k))
        for s in range(self.z.shape[0]):
            if isinstance(y, Rows):
                c = np.flatnonzero(y.index[1:, s] != y.index[0, s])
                diff = y.rows[y.index[1 + c, s]] - y.rows[y.index[0, s]][None]
            else:
                diff = y[1:, s] - y[0, s][None]
                c = np.flatnonzero(np.any(np.where(self.m3[s][None], diff, 0.0) != 0.0, axis=(1, 2)))
                diff = diff[c]
            with np.errstate(invalid="ignore"):
                blk = np.moveaxis(diff / d[c, None, None], 0, -1)
            blk = np.where(self.m3[s][..., None], blk, 0.0)  # y is NaN past a shorter segment's end
            blk, c = _with_biases(blk, c, bias_cols[s])
            cols.append(np.asarray(c, int))
            blocks.append(blk)
        return Blocks(cols, blocks, len(self.idx)), y0

    def _bias_columns(self) -> dict[int, list[tuple[int, int]]]:
        """Per segment: (column, output) of each free bias parameter."""
        out = {s: [] for s in range(self.z.shape[0])}
        for j, (s, k) in enumerate(self.bias_at[self.idx[len(self.idx_model):] - self.n_model]):
            out[s].append((len(self.idx_model) + j, k))
        return out

    def _exact(self, theta: np.ndarray, exact, strict: bool) -> tuple[Blocks, np.ndarray] | None:
        """`sensitivities` from the simulate's exact jacobian (y, dy/dtheta over idx_model, diverged)."""
        y, J, diverged = exact
        y = np.array(y, dtype=float)
        if len(self.bias_at):
            s, k = self.bias_at[:, 0], self.bias_at[:, 1]
            y[s, :, k] += theta[self.n_model:][:, None]
        bad = np.asarray(diverged, bool) | ~np.isfinite(np.where(self.m3, y, 0.0)).all(axis=(1, 2))
        if bad.any():
            if not strict:
                return None
            raise FitFailed(f"simulation diverges in segment(s) {self.where(bad)} at the current estimate")
        bias_cols = self._bias_columns()
        cols, blocks = [], []
        for s in range(self.z.shape[0]):
            Js = np.where(self.m3[s][..., None], J[s], 0.0)
            c = np.flatnonzero(np.any(Js != 0.0, axis=(0, 1)))
            blk = Js[..., c]
            blk, c = _with_biases(blk, c, bias_cols[s])
            cols.append(np.asarray(c, int))
            blocks.append(blk)
        return Blocks(cols, blocks, len(self.idx)), y

    def where(self, bad: np.ndarray) -> str:
        return ", ".join(self.segments[i] for i in np.flatnonzero(bad))

    def normal(self, sens: Blocks, ev: _Eval, keep: bool = False) -> tuple[np.ndarray, np.ndarray, Blocks | None]:
        """Information matrix, gradient and (with `keep`) the weighted sensitivities w = mask
        dy/dtheta / R, per segment over only the parameters it sees (shared ones plus its own
        initial states and biases), so many segments with their own initial states stay cheap.
        """
        info = np.zeros((sens.p, sens.p))
        grad = np.zeros(sens.p)
        kept = []
        for s, cols in enumerate(sens.cols):
            ws = sens.blocks[s] * (self.m3[s] / ev.r)[..., None]
            if keep:
                kept.append(ws)
            if not len(cols):
                continue
            ws = ws.reshape(-1, len(cols))
            info[np.ix_(cols, cols)] += ws.T @ sens.blocks[s].reshape(-1, len(cols))
            grad[cols] += ws.T @ ev.e[s].reshape(-1)
        return info, grad, Blocks(sens.cols, kept, sens.p) if keep else None

    def step(self, info: np.ndarray, grad: np.ndarray, lam: float, theta: np.ndarray) -> np.ndarray:
        """Damped Gauss-Newton step on the free parameters, holding those pushed into a bound."""
        th = theta[self.idx]
        lo, hi = self.lower[self.idx], self.upper[self.idx]
        d = np.sqrt(np.diag(info))
        active = d > 0
        delta = np.zeros(len(self.idx))
        for _ in range(len(self.idx) + 1):
            a = np.flatnonzero(active)
            if not len(a):
                break
            da = d[a]
            scaled = info[np.ix_(a, a)] / np.outer(da, da) + lam * np.eye(len(a))
            x = np.linalg.lstsq(scaled, grad[a] / da, rcond=1e-14)[0] / da
            delta[:] = 0.0
            delta[a] = x
            pushed = ((th <= lo) & (delta < 0)) | ((th >= hi) & (delta > 0))
            if not pushed.any():
                break
            active &= ~pushed
        full = np.zeros_like(theta)
        full[self.idx] = delta
        return full


def _with_biases(blk: np.ndarray, cols, biases: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """A segment's sensitivity block [N, ny, k] and columns with its output biases' analytic
    columns appended (d y_k / d bias = 1 on output k); biases: (column, output) pairs."""
    if not biases:
        return blk, np.asarray(cols)
    extra = np.zeros(blk.shape[:-1] + (len(biases),))
    for i, (_, k) in enumerate(biases):
        extra[:, k, i] = 1.0
    return np.concatenate([blk, extra], axis=-1), np.concatenate([cols, [col for col, _ in biases]])


def _replace_members(y, members: np.ndarray, y2):
    """y with the outputs of `members` replaced by those of the batch y2 (each dense or Rows:
    a simulate returns Rows only when members share histories, so the two may differ)."""
    if isinstance(y, Rows) and isinstance(y2, Rows):
        index = y.index.copy()
        index[members] = y2.index + len(y.rows)
        return Rows(np.concatenate([y.rows, y2.rows]), index)
    y = y.dense() if isinstance(y, Rows) else y.copy()
    y[members] = y2.dense() if isinstance(y2, Rows) else y2
    return y


def step_in_sigmas(info: np.ndarray, delta: np.ndarray) -> float:
    """Largest |delta_i| / sigma_i over the free parameters, sigma the Cramer-Rao sigma of the
    information matrix `info` (parameters it cannot resolve left out); 0 for no parameters."""
    cov, null = stats.crb_covariance(info)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.abs(delta) / np.sqrt(np.diag(cov))
    ratio = ratio[~null & np.isfinite(ratio)]
    return float(ratio.max()) if len(ratio) else 0.0


def dense(y) -> np.ndarray:
    """Outputs [B,S,N,ny] of a simulate's result, dense or Rows."""
    return y.dense() if isinstance(y, Rows) else np.asarray(y)


def estimate(
    simulate: Simulate,
    z: np.ndarray,
    mask: np.ndarray,
    theta0: np.ndarray,
    *,
    names: list[str] | None = None,
    free: np.ndarray | None = None,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
    biases: np.ndarray | None = None,
    bias0: np.ndarray | None = None,
    output_names: list[str] | None = None,
    segment_names: list[str] | None = None,
    tol: float = 1e-4,
    max_iter: int = 50,
    rel_step: float = 1e-6,
    colored: str = "bartlett",
    tol_sigma: float | None = None,
) -> OemResult:
    """Output-error ML estimate of the free parameters from theta0.

    biases: bool[S,ny], True where segment s gets an estimated bias on output k (named
    'bias_<output>_<segment>'), started from bias0[S,ny] (default 0). Bounds apply to model
    parameters (default unbounded). Raises FitFailed when the start values make the simulation
    diverge or no step can be found; a fit that hits max_iter returns with converged False and
    a warning. colored: the colored-residual definition of std_corrected, 'bartlett' or 'all-lags'
    (stats.colored_info; output error takes the unbiased correlations). tol_sigma: also require,
    to stop, that the step moved every free parameter by less than tol_sigma Cramer-Rao sigmas.
    """
    t_start = time.perf_counter()
    z = np.asarray(z, float)
    mask = np.asarray(mask, bool)
    s_count, _, ny = z.shape
    theta0 = np.asarray(theta0, float)
    p = theta0.size
    names = list(names) if names is not None else [f"theta{i}" for i in range(p)]
    output_names = list(output_names) if output_names is not None else [f"y{k}" for k in range(ny)]
    segment_names = list(segment_names) if segment_names is not None else [str(s) for s in range(s_count)]
    bias_mask = np.zeros((s_count, ny), bool) if biases is None else np.asarray(biases, bool)
    bias_at = np.argwhere(bias_mask)
    b0 = np.zeros((s_count, ny)) if bias0 is None else np.asarray(bias0, float)
    names = names + [f"bias_{output_names[k]}_{segment_names[s]}" for s, k in bias_at]
    nb = len(bias_at)
    free_all = np.concatenate([np.ones(p, bool) if free is None else np.asarray(free, bool), np.ones(nb, bool)])
    lo = np.concatenate([np.full(p, -np.inf) if lower is None else np.asarray(lower, float), np.full(nb, -np.inf)])
    hi = np.concatenate([np.full(p, np.inf) if upper is None else np.asarray(upper, float), np.full(nb, np.inf)])
    z_clean = np.where(mask[..., None], np.nan_to_num(z), 0.0)
    prob = _Problem(simulate, z_clean, mask, p, bias_at, free_all, lo, hi, rel_step, names, segment_names)

    theta = np.clip(np.concatenate([theta0, b0[bias_at[:, 0], bias_at[:, 1]] if nb else []]), lo, hi)
    t_a = time.perf_counter()
    ev = prob.evaluate(theta)
    t_one = time.perf_counter() - t_a
    if ev is None:
        _, bad = prob.outputs(theta[None])
        raise FitFailed(
            f"simulation diverges from the start values in segment(s) {prob.where(bad[0])}; "
            "check start values and bounds"
        )
    history: list[Iteration] = []
    lam = 0.0
    converged = False
    warnings: list[str] = []
    t_a = time.perf_counter()
    sens, y0 = prob.sensitivities(theta)
    t_batch = time.perf_counter() - t_a
    # when a batch costs about as much as one member (per-step interpreter overhead dominates),
    # each trial point is simulated with its perturbations: an accepted step brings its own
    # sensitivities and the next iteration needs no further call
    speculative = t_batch < 2.0 * max(t_one, 1e-9) and len(prob.idx_model) > 0
    ev = prob.evaluate(theta, y0)
    iteration = 0
    for iteration in range(1, max_iter + 1):
        info, grad, _ = prob.normal(sens, ev)
        new, new_sens, halvings, alpha, optimum = None, None, 0, 1.0, False
        for _ in range(MAX_TRIES):
            delta = prob.step(info, grad, lam, theta)
            if not np.any(delta):
                optimum = True
                break
            point = np.clip(theta + alpha * delta, lo, hi)
            if speculative:
                got = prob.sensitivities(point, strict=False)
                trial = None if got is None else prob.evaluate(point, got[1])
            else:
                got, trial = None, prob.evaluate(point)
            if trial is None:
                alpha *= 0.5
                halvings += 1
                continue
            if trial.log_det <= ev.log_det:
                new, new_sens = trial, got
                break
            if np.expm1(trial.log_det - ev.log_det) < tol * 1e-2:
                optimum = True
                break
            lam = LAMBDA_START if lam == 0.0 else lam * 10.0
            if lam > LAMBDA_MAX:
                break
        if new is None:
            iteration -= 1
            converged = optimum
            if not optimum:
                if not history:
                    raise FitFailed("no step from the start values reduces det(R): the simulation diverges "
                                    "or the cost rises in every direction tried; check start values and bounds")
                warnings.append(f"fit stalled at iteration {iteration + 1}: no step reduces det(R)")
            break
        rel = float(abs(np.expm1(new.log_det - ev.log_det)))
        moved = step_in_sigmas(info, new.theta[prob.idx] - theta[prob.idx])
        history.append(Iteration(iteration, float(np.exp(new.log_det)), new.log_det, rel, lam, halvings,
                                 new.r.tolist(), moved))
        progress.note(iteration, history[-1].det_r)
        lam_used = lam
        theta, ev = new.theta, new
        sens = None if new_sens is None else new_sens[0]
        lam = lam / 10.0 if lam > 1e-6 else 0.0
        done = (rel < tol and lam_used <= LAMBDA_START and halvings == 0
                and (tol_sigma is None or moved < tol_sigma))
        if sens is None:
            sens, y0 = prob.sensitivities(theta)
            ev = prob.evaluate(theta, y0)
        if done:
            converged = True
            break
    else:
        warnings.append(f"not converged after {max_iter} iterations (det R change {history[-1].rel_change:.2e})")

    info, _, w = prob.normal(sens, ev, keep=True)
    cov_f, null_f = stats.crb_covariance(info)
    ccov_f = stats.colored_covariance(cov_f, w, ev.e, mask, colored)

    n_all = len(names)
    cov = np.full((n_all, n_all), np.nan)
    cov[np.ix_(prob.idx, prob.idx)] = cov_f
    ccov_diag = np.full(n_all, np.nan)
    ccov_diag[prob.idx] = np.diag(ccov_f)
    ccov = np.full((n_all, n_all), np.nan)
    ccov[np.ix_(prob.idx, prob.idx)] = ccov_f
    std = np.sqrt(np.diag(cov))
    negative = np.flatnonzero(ccov_diag < 0)
    with np.errstate(invalid="ignore"):
        std_c = np.sqrt(ccov_diag)
    corr = stats.correlation(cov)
    null = np.zeros(n_all, bool)
    null[prob.idx] = null_f
    at_bound = free_all & ((theta <= lo) | (theta >= hi))
    flags, pwarn = stats.parameter_flags(names, theta, std, corr, null, at_bound)
    for i in np.flatnonzero(~free_all):
        flags[i].append("fixed")
    for i in negative:
        pwarn.append(f"parameter {names[i]}: colored-residual variance {ccov_diag[i]:.3g} < 0 under colored = "
                     f"\"{colored}\" (noisy long-lag correlations); std_corrected is NaN")
    per_rms = stats.rms(ev.e, mask)
    return OemResult(
        names=names,
        value=theta,
        free=free_all,
        std=std,
        std_corrected=std_c,
        cov=cov,
        corr=corr,
        flags=flags,
        r=ev.r,
        det_r=float(np.exp(ev.log_det)),
        y=ev.y,
        residuals=ev.e,
        rms=per_rms,
        theil=stats.theil(prob.z, ev.y, mask),
        rms_total=stats.pooled(per_rms, mask),
        theil_total=stats.theil_pooled(prob.z, ev.y, mask),
        iterations=iteration,
        converged=converged,
        history=history,
        warnings=warnings + pwarn,
        seconds=time.perf_counter() - t_start,
        n_model=p,
        colored=colored,
        cov_corrected=ccov,
    )
