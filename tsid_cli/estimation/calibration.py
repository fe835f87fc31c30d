"""Calibration uncertainty carried into a fit's sigmas: `std_calibration`.

The calibrate stage estimates sensor errors e (biases, scale factors, skews, position error)
with a covariance Cov_e and corrects every flight with them (`calibrate.apply.correct`); each
calibrated flight table keeps the errors, their covariance and the measured channels in its
metadata. An error in e moves the corrected channels, hence the measured outputs z and the
model's inputs, hence the estimate. Linearised (one Gauss-Newton step from the estimate):

    dtheta / de_i = M^-1 sum S^T R^-1 (dz_i - dy_i) / h_i,      Cov_cal = J Cov_e J^T

with dz_i, dy_i the changes of the measured and the simulated outputs when the corrected
channels move along error i by h_i = its one-sigma (the channels' derivatives d/de_i from finite
differences of `correct`; M^-1 the Cramer-Rao covariance, S the output sensitivities, R the
fit's noise covariance). The errors are common to every segment of
a flight (and, calibrated pooled, to every flight), so they do not average out with more data:
offsets such as CY0, Cl0, Cn0 follow a sideslip-vane bias one for one.

`calibrate.moves.flight_moves(cols, cal)`: per sensor error, d(channel)/d(error) over one
calibrated flight, with the errors' names and covariance (calibrate's layer: it runs calibrate's
`correct`). `segment_moves(...)` slices them to the fit's segments.
`propagate_calibration(model, data, fit, segments, moves, cov_e, errors, theta_moves)`: the
`Calibration` term (J [P, n_e] in parameter units per error unit, Cov_cal [P, P], std [P]; NaN for
fixed parameters); `theta_moves` carries an error through held parameters estimated with it
too. The same function serves any output-error fit of a model file (point, multipoint and
increment stages).
`propagate_parameters(model, data, fit, names, cov)`: the same step for model parameters a fit
held at values estimated before (an increment's basic model), `cov` their covariance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Calibration:
    """Calibration covariance of a fit's parameters (all of them; NaN where not free)."""

    errors: list[str]            # sensor-error names (compatibility.json)
    jacobian: np.ndarray         # [P, n_e] d(parameter) / d(error)
    cov: np.ndarray              # [P, P]
    std: np.ndarray              # [P] parameter units
    correlation: np.ndarray      # [P, n_e] correlation of each parameter with each error
    warnings: list[str] = field(default_factory=list)
    sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))   # [n_e] the errors' own sigmas

    def total(self, std: np.ndarray) -> np.ndarray:
        """std combined with the calibration term (independent sources add in variance)."""
        c = np.where(np.isfinite(self.std), self.std, 0.0)
        return np.sqrt(np.asarray(std, float) ** 2 + c * c)


def segment_moves(moves: list[dict[str, np.ndarray]], keep: np.ndarray) -> list[dict[str, np.ndarray]]:
    """The flight's moves on one segment's samples (`keep`, a mask over the flight)."""
    return [{c: d[keep] for c, d in m.items()} for m in moves]


def propagate_calibration(model, data, fit, segments: list[dict], moves: list[list[dict[str, np.ndarray]]],
                          cov_e: np.ndarray, errors: list[str], theta_moves: np.ndarray | None = None) -> Calibration:
    """Calibration covariance of `fit` (a `problem.Fit` of `model` on the prepared `data`,
    prepared from the channel dicts `segments`).

    moves[s][i]: for segment s and sensor error i, d(channel)/d(error) of each channel the error
    moves ({} where it moves none); cov_e [n_e, n_e] the errors' covariance (their units);
    errors: their names. Segments of differently calibrated flights (calibrated one by one) give
    errors of their own: pass them as separate entries with a block-diagonal cov_e.
    theta_moves [n_e, P_model]: d(held model parameter)/d(error) of parameters the fit holds at
    values estimated on data with the same errors (an increment's basic model): each error then
    moves them with the channels, and the two effects are carried jointly."""
    from .inputnoise import fit_sensitivities

    r = fit.result
    n_par, n_e = len(r.names), len(errors)
    idx = np.flatnonzero(r.free)
    jac = np.full((n_par, n_e), np.nan)
    warnings: list[str] = []
    sens = fit_sensitivities(model, data, fit, fit.options.rel_step) if len(idx) else None
    if sens is None or not n_e:
        if len(idx) and n_e:
            warnings.append("calibration: a parameter perturbation diverges at the estimate; std_calibration "
                            "not computed")
        return _result(errors, jac, cov_e, r, warnings)
    w = sens * (data.mask[..., None] / r.r)[..., None]
    cov_f = np.nan_to_num(r.cov[np.ix_(idx, idx)])
    p = len(model.param_names)
    theta = r.value[None, :p]
    y0 = _simulate(model, data, fit, theta)
    for i in range(n_e):
        held = theta_moves is not None and np.any(np.nan_to_num(theta_moves[i]) != 0)
        if not held and not any(moves[s][i] for s in range(len(segments))):
            jac[idx, i] = 0.0
            continue
        h = float(np.sqrt(max(cov_e[i, i], 0.0)))    # one sigma: inside the linear range
        if not h > 0:
            jac[idx, i] = 0.0
            continue
        moved = [{**seg, **{c: np.asarray(seg[c], float) + h * d for c, d in moves[s][i].items() if c in seg}}
                 for s, seg in enumerate(segments)]
        data_i = model.prepare(moved, names=data.names, dt=data.dt)
        theta_i = theta if theta_moves is None else theta + h * np.nan_to_num(theta_moves[i])[None, :]
        y_i = _simulate(model, data_i, fit, theta_i)
        if y_i is None or y0 is None:
            warnings.append(f"calibration: the fit's simulation diverges with {errors[i]} moved; left out")
            jac[idx, i] = 0.0
            continue
        de = np.where(data.mask[..., None], (np.nan_to_num(data_i.z) - np.nan_to_num(data.z)) - (y_i - y0), 0.0)
        jac[idx, i] = cov_f @ np.einsum("snyk,sny->k", w, de) / h
    return _result(errors, jac, cov_e, r, warnings)


def propagate_parameters(model, data, fit, names: list[str], cov: np.ndarray) -> Calibration:
    """Covariance of `fit`'s estimates from model parameters it held fixed at values that are
    themselves estimates (an increment on a basic model identified before): `names` those
    parameters, `cov` [n, n] their covariance. The same Gauss-Newton step as for a sensor error,
    with the data unmoved: d(theta) / d(b_j) = -M^-1 sum S^T R^-1 dy_j / h_j, each b_j moved by
    its sigma h_j in one batch simulation; Cov = J cov J^T. Returned as a `Calibration` whose
    `errors` are the parameters' names."""
    from .inputnoise import fit_sensitivities

    r = fit.result
    n_par, n_b = len(r.names), len(names)
    idx = np.flatnonzero(r.free)
    jac = np.full((n_par, n_b), np.nan)
    warnings: list[str] = []
    sens = fit_sensitivities(model, data, fit, fit.options.rel_step) if len(idx) and n_b else None
    if sens is None:
        if len(idx) and n_b:
            warnings.append("base parameters: a perturbation diverges at the estimate; their share not computed")
        return _result(list(names), jac, cov, r, warnings)
    w = sens * (data.mask[..., None] / r.r)[..., None]
    cov_f = np.nan_to_num(r.cov[np.ix_(idx, idx)])
    p = len(model.param_names)
    h = np.sqrt(np.maximum(np.diag(np.asarray(cov, float)), 0.0))
    cols = [model.param_names.index(n) for n in names]
    batch = np.repeat(r.value[None, :p], 1 + n_b, axis=0)
    for j, c in enumerate(cols):
        batch[1 + j, c] += h[j]
    x0 = None if fit.x0 is None else np.repeat(fit.x0[None], 1 + n_b, axis=0)
    with np.errstate(all="ignore"):
        res = model.simulate(batch, data, x0=x0, detail=False)
    y = np.asarray(res.y, float)
    bad = np.asarray(res.diverged).reshape(1 + n_b, -1).any(axis=1)
    if bad[0]:
        warnings.append("base parameters: the fit's simulation diverges at the estimate; their share not computed")
        return _result(list(names), jac, cov, r, warnings)
    for j in range(n_b):
        if bad[1 + j] or not h[j] > 0:
            if bad[1 + j]:
                warnings.append(f"base parameters: the simulation diverges with {names[j]} moved; left out")
            jac[idx, j] = 0.0
            continue
        dy = np.where(data.mask[..., None], y[1 + j] - y[0], 0.0)
        jac[idx, j] = -cov_f @ np.einsum("snyk,sny->k", w, dy) / h[j]
    return _result(list(names), jac, cov, r, warnings)


def _simulate(model, data, fit, theta: np.ndarray) -> np.ndarray | None:
    """Model outputs [S, N, ny] at theta with the fit's initial states (first samples: the
    data's own); None when the simulation diverges. Output biases cancel in the differences."""
    x0 = None if fit.x0 is None else fit.x0[None]
    with np.errstate(all="ignore"):
        res = model.simulate(theta, data, x0=x0, detail=False)
    if np.asarray(res.diverged).any():
        return None
    return np.asarray(res.y, float)[0]


def _result(errors: list[str], jac: np.ndarray, cov_e: np.ndarray, r, warnings: list[str]) -> Calibration:
    j = np.nan_to_num(jac)
    cov = j @ np.asarray(cov_e, float) @ j.T
    free = np.asarray(r.free, bool)
    cov[~free, :] = np.nan
    cov[:, ~free] = np.nan
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    std[~free] = np.nan
    se = np.sqrt(np.maximum(np.diag(cov_e), 0.0)) if len(errors) else np.zeros(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = (j @ np.asarray(cov_e, float)) / np.outer(std, se) if len(errors) else np.zeros((len(std), 0))
    corr[~free] = np.nan
    jac = jac.copy()
    jac[~free] = np.nan
    return Calibration(list(errors), jac, cov, std, corr, warnings, se)
