"""Random-start study: how often output error reaches the same optimum from poor start values.

Input: a model, prepared data, fit options, the reference optimum theta_ref (model parameters,
their units) with its Cramer-Rao sigmas. Each trial multiplies every free parameter of theta_ref by
(1 + U(-spread, spread)) and fits from there. Output: per trial the outcome ('same', 'other',
'not converged', 'failed: ...'), the largest deviation from theta_ref in sigmas, iterations and
seconds.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from ..errors import FitFailed
from .problem import FitOptions, run_fit


@dataclass
class Trial:
    start: np.ndarray
    outcome: str
    max_sigma: float
    iterations: int
    seconds: float


def random_starts(model, data, options: FitOptions, segment_names: list[str], theta_ref: np.ndarray,
                  sigma_ref: np.ndarray, trials: int = 20, spread: float = 0.5, seed: int = 0,
                  same_within: float = 0.1) -> list[Trial]:
    """Fit from `trials` random starts; 'same' when every free parameter ends within
    `same_within` Cramer-Rao sigmas of theta_ref."""
    rng = np.random.default_rng(seed)
    names = model.param_names
    free = np.array([p.free for p in model.parameters]) & ~np.isin(names, options.fix)
    out = []
    for _ in range(trials):
        start = theta_ref * np.where(free, 1.0 + rng.uniform(-spread, spread, len(names)), 1.0)
        opt = dataclasses.replace(options, values=dict(zip(names, start.tolist(), strict=True)))
        t0 = time.perf_counter()
        try:
            fit = run_fit(model, data, opt, segment_names)
        except FitFailed as err:
            out.append(Trial(start, f"failed: {err}", np.inf, 0, time.perf_counter() - t0))
            continue
        r = fit.result
        dev = np.abs(r.value[: len(names)] - theta_ref)[free] / sigma_ref[free]
        worst = float(dev.max())
        outcome = "same" if r.converged and worst < same_within else ("other" if r.converged else "not converged")
        out.append(Trial(start, outcome, worst, r.iterations, time.perf_counter() - t0))
    return out
