"""Stepwise regression for model structure (Klein & Morelli 2006, sec. 5.4): forward selection by
partial F, backward elimination by partial F, with R^2, PRESS and predicted squared error (PSE)
recorded at every step.

Input: candidate regressors X[N,m] with names, dependent variable z[N]; a constant column is always
in the model (or the columns given as `base`, e.g. one constant per segment). Output: `SwrResult`
with the selected regressors, the steps taken and the final `OlsResult` (units as in `lesq`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .lesq import OlsResult, ols

F_IN = 4.0
F_OUT = 4.0


@dataclass
class Step:
    action: str  # "start", "add", "remove"
    regressor: str
    partial_f: float
    r2: float
    press: float
    pse: float
    model: list[str]


@dataclass
class SwrResult:
    selected: list[str]
    fit: OlsResult
    steps: list[Step] = field(default_factory=list)


def pse(fit: OlsResult, z: np.ndarray) -> float:
    """Predicted squared error SSE/N + var(z) p / N (Klein & Morelli eq. 5.77, sigma_max^2 = var z)."""
    n = len(z)
    sigma_max2 = float(np.mean((z - z.mean()) ** 2))
    return float(fit.residuals @ fit.residuals) / n + sigma_max2 * len(fit.value) / n


def _empty(z: np.ndarray) -> OlsResult:
    """The model without any regressor: residuals z."""
    n, none = len(z), np.zeros(0)
    return OlsResult(names=[], value=none, std=none, std_corrected=none, cov=np.zeros((0, 0)), corr=np.zeros((0, 0)),
                     r2=0.0, f=0.0, s2=float(z @ z) / max(n, 1), press=float(z @ z), residuals=z.copy(),
                     fitted=np.zeros(n), dof=n, flags=[], warnings=[])


def stepwise(
    x: np.ndarray,
    z: np.ndarray,
    names: list[str],
    f_in: float = F_IN,
    f_out: float = F_OUT,
    include: list[str] | None = None,
    colored: str = "bartlett",
    base: np.ndarray | None = None,
    base_names: list[str] | None = None,
    layout: np.ndarray | None = None,
) -> SwrResult:
    """Select regressors from the columns of x for z: add the candidate of highest partial F while
    it exceeds f_in, then drop any included regressor whose partial F falls below f_out; repeat
    until nothing changes. `include` names regressors forced in from the start (never dropped);
    `colored` the colored-residual definition of the fits' std_corrected (lesq.ols). `base`
    [N, b] (named `base_names`) replaces the constant column "bias" as the columns always in the
    model (none when b = 0); `layout` places the rows in segments and equations (lesq.ols)."""
    x = np.asarray(x, float)
    z = np.asarray(z, float)
    n, m = x.shape
    if base is None:
        base, base_names = np.ones((n, 1)), ["bias"]
    base = np.asarray(base, float).reshape(n, -1)
    base_names = list(base_names or [])
    forced = [names.index(s) for s in (include or [])]
    chosen: list[int] = list(forced)

    def fit_of(cols):
        if not base.shape[1] and not cols:
            return _empty(z)
        xx = np.column_stack([base] + [x[:, c] for c in cols])
        return ols(xx, z, base_names + [names[c] for c in cols], intercept=True, colored=colored, layout=layout)

    current = fit_of(chosen)
    steps = [Step("start", ", ".join(base_names), np.nan, current.r2, current.press, pse(current, z),
                  current.names)]
    for _ in range(4 * m + 1):
        changed = False
        best, best_f, best_fit = None, f_in, None
        sse_now = float(current.residuals @ current.residuals)
        for c in range(m):
            if c in chosen:
                continue
            trial = fit_of(chosen + [c])
            sse = float(trial.residuals @ trial.residuals)
            f = (sse_now - sse) / trial.s2 if trial.s2 > 0 else np.inf
            if f > best_f:
                best, best_f, best_fit = c, f, trial
        if best is not None:
            chosen.append(best)
            current = best_fit
            steps.append(Step("add", names[best], best_f, current.r2, current.press, pse(current, z),
                              current.names))
            changed = True
        while True:
            pf = current.partial_f[base.shape[1]:]
            removable = [(pf[i], c) for i, c in enumerate(chosen) if c not in forced]
            if not removable:
                break
            f_min, worst = min(removable)
            if f_min >= f_out:
                break
            chosen.remove(worst)
            current = fit_of(chosen)
            steps.append(Step("remove", names[worst], f_min, current.r2, current.press, pse(current, z),
                              current.names))
            changed = True
        if not changed:
            break
    return SwrResult(selected=[names[c] for c in chosen], fit=current, steps=steps)
