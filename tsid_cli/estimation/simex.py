"""The bias that noise on the recorded inputs puts into an output-error estimate, by
simulation-extrapolation (SIMEX: Cook & Stefanski, J. Am. Stat. Assoc. 89, 1994).

An output-error fit drives its model with the recorded control positions as if they were exact.
Their noise is an errors-in-variables problem: it pulls the estimates (control power and damping
towards zero, and whatever correlates with them), the same way in every flight, so no sigma and
no scatter over repeated flights shows it. SIMEX measures the pull by making it worse: refit with
more noise added to the recorded channels, lambda times the variance they already carry
(lambda = 1 and 2), and extrapolate the estimates' path theta(lambda) back to lambda = -1, inputs
without noise, by the quadratic through lambda = 0, 1, 2:

    bias = theta(0) - theta(-1) = 3 (theta(1) - theta(0)) - (theta(2) - theta(0)),
    theta_corrected = theta(0) - bias.

Each added noise n is used twice, +n and -n (an antithetic pair): the first-order change of the
estimate, J n, cancels in the pair's mean and leaves the second-order pull, so a few pairs give it
to a small part of its size; `std` is the pairs' scatter / sqrt(pairs). The noise std of each
channel is the input-noise term's (`inputnoise.propagate`: estimated from the data or given;
white, independent between channels). Noise on the channels, not on the model's inputs: every
input expression, skew and delay sees it as it sees the recorded noise.

Input: the model, the `problem.Fit`, the segments' channel dicts, the fit's `InputNoise` (channels
and sigma). Output: `Simex`: bias [P] and its std [P] (parameter units, NaN where not free), the
pairs, lambdas, seconds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

PAIRS = 4
LAMBDAS = (1.0, 2.0)
TOL_SIGMA = 1e-3     # the refits stop when a step moves every parameter by < 1e-3 of its sigma


@dataclass
class Simex:
    bias: np.ndarray          # [P] estimated pull theta(0) - theta(-1), parameter units
    std: np.ndarray           # [P] its Monte-Carlo standard error
    pairs: int
    lambdas: tuple[float, ...]
    seconds: float
    warnings: list[str] = field(default_factory=list)


def simex(model, fit, segments: list[dict], noise, *, dt: float | None = None, pairs: int = PAIRS,
          lams: tuple[float, ...] = LAMBDAS, seed: int = 0, where: str = "fit") -> Simex:
    """The input-noise pull of `fit`'s estimates (module doc); `noise` the fit's InputNoise,
    `segments` and `dt` those the fit's data were prepared from. Deterministic for a seed."""
    from ..errors import TsidError
    from .problem import run_fit

    t0 = time.perf_counter()
    r = fit.result
    n_par = len(r.names)
    idx = np.flatnonzero(r.free)
    bias, std = np.full(n_par, np.nan), np.full(n_par, np.nan)
    noisy = [(c, float(s)) for c, s in zip(noise.channels, noise.sigma, strict=True) if s > 0]
    if not len(idx) or not noisy:
        bias[idx], std[idx] = 0.0, 0.0
        return Simex(bias, std, 0, lams, time.perf_counter() - t0)
    p = len(model.param_names)
    values = {n: float(v) for n, v in zip(r.names[:p], r.value[:p], strict=True)}
    opts = replace(fit.options, values=values, horizon=[], input_noise=False, start="given",
                   tol_sigma=TOL_SIGMA, x0_start=fit.x0 if fit.x0_index else None)
    rng = np.random.default_rng(seed)
    theta0 = r.value
    moves, warnings = [], []
    for _ in range(pairs):
        draws = [{c: s * rng.standard_normal(len(np.asarray(seg[c]))) for c, s in noisy} for seg in segments]
        at = []
        for lam in lams:
            pair = []
            for sign in (1.0, -1.0):
                k = sign * np.sqrt(lam)
                segs = [{**seg, **{c: np.asarray(seg[c], float) + k * d[c] for c in d}}
                        for seg, d in zip(segments, draws, strict=True)]
                data = model.prepare(segs, names=fit.segment_names, dt=dt)
                try:
                    refit = run_fit(model, data, opts, fit.segment_names, where=f"{where} (SIMEX)")
                except TsidError as err:
                    warnings.append(f"SIMEX: a refit with added input noise failed ({err}); bias not estimated")
                    return Simex(bias, std, 0, lams, time.perf_counter() - t0, warnings)
                pair.append(refit.result.value[: len(theta0)])
            at.append(0.5 * (pair[0] + pair[1]) - theta0)
        moves.append(extrapolation(lams) @ np.array(at))
    moves = np.array(moves)[:, idx]
    bias[idx] = moves.mean(axis=0)
    std[idx] = moves.std(axis=0, ddof=1) / np.sqrt(pairs) if pairs > 1 else np.nan
    return Simex(bias, std, pairs, lams, time.perf_counter() - t0, warnings)


def extrapolation(lams: tuple[float, ...]) -> np.ndarray:
    """Weights [L] giving theta(0) - theta(-1) from the moves theta(lambda_l) - theta(0): the
    polynomial through (0, 0) and the L points, of degree L, at lambda = -1, negated."""
    lam = np.asarray(lams, float)
    V = lam[:, None] ** np.arange(1, len(lam) + 1)[None]          # move(lambda) = sum_k c_k lambda^k
    at_minus_one = (-1.0) ** np.arange(1, len(lam) + 1)
    return -(at_minus_one @ np.linalg.inv(V))
