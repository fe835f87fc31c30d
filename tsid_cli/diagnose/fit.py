"""Output-error runs of a model on segments and what they say: the gap per output against the
data's noise floor, and the evidence a candidate's refit carries.

`run(model, segments, names, settings, free, values) -> Run`: the estimator's own fit
(`estimation.problem.run_fit`, as point-identify fits) with every model parameter fixed except
`free`, and the nuisance parameters estimated per segment: the initial states `x0_states` and
the output biases `biases` of the settings. The run keeps the fit, the simulated states at the
estimate (for the equation residuals and Part 60) and the prepared data.
`gap(run) -> Gap`: per output the RMS residual, its noise floor (the white-noise std of the
measured channel from second differences, estimation.inputnoise.noise_std), RMS / floor, the
Theil coefficient and the excess over the floor sqrt(max(rms^2 - floor^2, 0)) (output units);
`closed(before, after)`: the share of the excess that closed, per output and overall (the
excesses in noise-floor units added in quadrature).
`evidence(base, cand, gains) -> dict`: likelihood-ratio and Wald statistics of the candidate's
gain parameters, both corrected for colored residuals, their p-values and information criteria.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from ..errors import TsidError
from ..estimation import stats
from ..estimation.inputnoise import noise_std
from ..estimation.problem import FitOptions, run_fit

AIRCRAFT_X0 = ("u", "v", "w", "p", "q", "r", "phi", "theta")


@dataclass
class Settings:
    """Statistical settings of a diagnosis (defaults documented in docs/diagnose.md)."""

    alpha: float = 1e-3            # significance level of an effect (corrected LR and Wald tests)
    alpha_screen: float = 0.01     # screening level (corrected Wald test of the regression)
    max_refits: int = 3            # survivors of the screening re-estimated per step
    max_steps: int = 3             # effects added at most
    x0_states: list[str] | None = None   # default: aircraft u v w p q r phi theta; else all states
    biases: list[str] | None = None      # default: the model's options.biases
    colored: str = "bartlett"
    tol: float = 1e-4
    max_iter: int = 30
    min_effect: float = 2.0        # an effect moves some output by at least this many noise floors (RMS)
    min_share: float = 0.05        # and closes at least this share of the excess over the noise floor
    band_sigma: float = 4.0        # window band: median +- this many robust sigmas
    smooth_s: float = 0.5          # s, moving mean before the band test
    min_window_s: float = 0.5      # s, shortest window
    merge_s: float = 1.0           # s, windows closer than this are joined
    workers: int | None = 1


@dataclass
class Run:
    """A fit of `model` on prepared `data`: the run_fit result, the model parameter vector at
    the estimate, the simulated states x [S, N, nx] and outputs y [S, N, ny] (with biases)."""

    model: object
    data: object
    segments: list[dict]
    names: list[str]
    fit: object
    theta: np.ndarray
    x: np.ndarray
    y: np.ndarray
    free: list[str] = field(default_factory=list)

    @property
    def residual(self) -> np.ndarray:
        return np.where(self.data.mask[..., None], np.nan_to_num(self.data.z) - self.y, 0.0)

    def value(self, name: str) -> float:
        return float(self.theta[self.model.param_names.index(name)])


def x0_states(model, settings: Settings) -> list[str]:
    if settings.x0_states is not None:
        return [s for s in settings.x0_states if s in model.states]
    if model.kind == "aircraft":
        return [s for s in AIRCRAFT_X0 if s in model.states]
    return list(model.states)


def run(model, segments: list[dict], names: list[str], settings: Settings, free: list[str] = (),
        values: dict[str, float] | None = None, dt: float | None = None, label: str = "diagnose",
        x0: np.ndarray | None = None) -> Run:
    """The nuisance fit (and the `free` parameters) of `model` on the segments; `x0` [S, nx]
    starts the initial states (default: the first samples)."""
    data = model.prepare(segments, names=names, dt=dt)
    free = [f for f in free]
    fix = [p for p in model.param_names if p not in free]
    opt = FitOptions(name=label, initial_state="estimated", x0_states=x0_states(model, settings),
                     biases=list(settings.biases) if settings.biases is not None else None, fix=fix, free=free,
                     values={k: float(v) for k, v in (values or {}).items()}, tol=settings.tol,
                     max_iter=settings.max_iter, input_noise=False, colored=settings.colored, x0_start=x0)
    fit = run_fit(model, data, opt, names, where=label)
    p = len(model.param_names)
    theta = fit.result.value[:p].copy()
    with np.errstate(all="ignore"):
        sim = model.simulate(theta, data, x0=fit.x0[None], detail=False)
    if np.asarray(sim.diverged).any():
        raise TsidError(f"{label}: the model diverges at its estimate in segment "
                        f"{names[int(np.flatnonzero(np.asarray(sim.diverged)[0])[0])]}")
    return Run(model, data, segments, names, fit, theta, np.asarray(sim.x)[0], np.asarray(fit.result.y), free)


@dataclass
class Gap:
    """The gap of a run per output (arrays [ny]) and per segment ([S, ny]): RMS residual, noise
    floor, their ratio, Theil coefficient, excess over the floor (output units)."""

    outputs: list[str]
    rms: np.ndarray
    floor: np.ndarray
    ratio: np.ndarray
    theil: np.ndarray
    excess: np.ndarray
    rms_segment: np.ndarray
    theil_segment: np.ndarray

    @property
    def excess_total(self) -> float:
        """The excesses in noise-floor units added in quadrature."""
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.where(self.floor > 0, self.excess / self.floor, 0.0)
        return float(np.sqrt(np.sum(u * u)))


def floor_of(data) -> np.ndarray:
    """Noise floor per output: white-noise std of the measured channel [ny] (output units)."""
    z = np.where(data.mask[..., None], np.nan_to_num(data.z), 0.0)
    return noise_std(z, data.mask)


def gap(r: Run, floor: np.ndarray | None = None) -> Gap:
    mask = r.data.mask
    e = r.residual
    per = stats.rms(e, mask)
    tot = stats.pooled(per, mask)
    fl = floor_of(r.data) if floor is None else floor
    z = np.where(mask[..., None], np.nan_to_num(r.data.z), 0.0)
    y = np.where(mask[..., None], r.y, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(fl > 0, tot / fl, np.inf)
    return Gap(list(r.model.outputs), tot, fl, ratio, stats.theil_pooled(z, y, mask),
               np.sqrt(np.maximum(tot**2 - fl**2, 0.0)), per, stats.theil(z, y, mask))


def closed(before: Gap, after: Gap) -> tuple[np.ndarray, float]:
    """Share of the excess over the noise floor that closed, per output [ny] and overall (1:
    all of it, 0: none, negative: the gap grew). NaN where there was no excess."""
    with np.errstate(invalid="ignore", divide="ignore"):
        per = np.where(before.excess > 0, 1.0 - after.excess / before.excess, np.nan)
        b, a = before.excess_total, after.excess_total
        tot = 1.0 - a / b if b > 0 else float("nan")
    return per, float(tot)


def evidence(base: Run, cand: Run, gains: list[str], alpha: float) -> dict:
    """How strongly the data ask for a candidate whose gain parameters `gains` are zero in `base`.

    LR = N ln(det R_base / det R_cand) (N valid samples; the output-error likelihood ratio);
    kappa = median over the gains of (CRB sigma / colored sigma)^2, the share of the samples
    that count as independent (1 for white residuals); LR_c = kappa LR. Wald W = g^T C^-1 g with
    C the estimator's colored-residual covariance of the gains (OemResult.cov_corrected). Both
    are chi-square with len(gains) degrees of freedom under 'no effect'; `significant` needs both
    p-values below alpha. AIC = -LR + 2 k, AIC_c = -LR_c + 2 k (negative: better than base)."""
    r0, r1 = base.fit.result, cand.fit.result
    n = int(base.data.mask.sum())
    lr = float(n * (np.log(r0.det_r) - np.log(r1.det_r)))
    idx = [r1.names.index(g) for g in gains]
    val = r1.value[idx]
    crb = r1.std[idx]
    col = r1.std_corrected[idx]
    ok = np.isfinite(col) & np.isfinite(crb) & (col > 0)
    k = len(gains)
    if not ok.any():
        return {"lr": lr, "kappa": float("nan"), "lr_corrected": float("nan"), "wald": float("nan"), "df": k,
                "p_lr": 1.0, "p_wald": 1.0, "aic": -lr + 2 * k, "aic_corrected": float("inf"),
                "significant": False, "value": val.tolist(), "std_corrected": col.tolist()}
    kappa = float(np.clip(np.median((crb[ok] / col[ok]) ** 2), 1e-6, 1.0))
    ok_idx = [i for i, good in zip(idx, ok, strict=True) if good]
    cov = np.asarray(r1.cov_corrected)[np.ix_(ok_idx, ok_idx)]
    wald = float(val[ok] @ np.linalg.pinv(cov, hermitian=True) @ val[ok])
    lr_c = max(kappa * lr, 0.0)
    p_lr, p_w = float(chi2.sf(lr_c, k)), float(chi2.sf(wald, int(ok.sum())))
    return {"lr": lr, "kappa": kappa, "lr_corrected": lr_c, "wald": wald, "df": k, "p_lr": p_lr, "p_wald": p_w,
            "aic": -lr + 2 * k, "aic_corrected": -lr_c + 2 * k,
            "significant": bool(p_lr < alpha and p_w < alpha and lr > 0),
            "value": val.tolist(), "std_corrected": col.tolist()}


def effect(r: Run, gains: list[str], floor: np.ndarray, min_effect: float) -> dict:
    """Size of a candidate's effect in a run: the RMS over the run's samples of the outputs at
    the estimate minus the outputs with the gains at zero (same initial states), per output in
    noise-floor units; `large` when the largest is at least min_effect."""
    theta = np.repeat(r.theta[None], 2, axis=0)
    for g in gains:
        theta[1, r.model.param_names.index(g)] = 0.0
    with np.errstate(all="ignore"):
        sim = r.model.simulate(theta, r.data, x0=np.repeat(r.fit.x0[None], 2, axis=0), detail=False)
    y = np.asarray(sim.y)
    m3 = r.data.mask[..., None]
    d = np.nan_to_num(np.where(m3, y[0] - y[1], 0.0))
    n = max(int(r.data.mask.sum()), 1)
    rms = np.sqrt((d**2).sum(axis=(0, 1)) / n)
    with np.errstate(invalid="ignore", divide="ignore"):
        units = np.where(floor > 0, rms / floor, 0.0)
    units = np.nan_to_num(units)
    k = int(np.argmax(units)) if len(units) else 0
    return {"effect": float(units[k]) if len(units) else 0.0,
            "effect_output": r.model.outputs[k] if len(units) else "",
            "effect_outputs": {o: float(u) for o, u in zip(r.model.outputs, units, strict=True)},
            "large": bool(len(units) and units[k] >= min_effect)}
