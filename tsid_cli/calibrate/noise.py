"""Measured-input noise of a reconstruction fit: its white-noise level and what it adds to the
estimates' covariance.

`input_noise(u, mask)`: the white-noise standard deviation [6] of each measured input u [S, N, 6]
(`common.signals.noise_std`, the estimator point-identify uses too). `input_noise_info(model, theta,
wk, cols, sigma_u, size)`: the information-like matrix Q of that noise seen by the output-error
fit, from the reconstruction's Jacobians along the fitted trajectory (finite differences) and the
adjoint sweep of `estimation.inputnoise.linear_info`; the fit's total covariance is then
M^-1 + M^-1 Q M^-1 (`estimation.inputnoise.linear_total`).
"""

from __future__ import annotations

import numpy as np

from ..common.signals import noise_std
from ..estimation.inputnoise import linear_info
from .names import INPUTS, STATES
from .reconstruction import Reconstruction


def input_noise(u: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Standard deviation [6] of white noise on each measured input u [S, N, 6] (units of u)."""
    return noise_std(u, mask)


def input_noise_info(model: Reconstruction, theta: np.ndarray, wk: np.ndarray, cols: np.ndarray,
                     sigma_u: np.ndarray, size: int) -> np.ndarray:
    """Information-like matrix Q [size, size] of the measured-input noise (std sigma_u [6]) seen
    by an output-error fit of the reconstruction at theta: the state and output Jacobians along
    the fitted trajectory by finite differences (RK2-accurate one-step transition), then
    `estimation.inputnoise.linear_info`. wk [S, N, ny, K]: each segment's weighted sensitivities
    to the parameters it sees, at the columns cols [S, K] of Q (-1: none), as
    `fitting.sensitivities` gives them."""
    d = model.data
    S, nx = d.segments, len(STATES)
    seg = np.arange(S)
    par, x0 = (a[0] for a in model.split(theta[None]))
    u = model.inputs(par, seg)                                            # [N, 6, S]
    x = model.integrate(u, x0, seg)                                       # [N, 7, S]

    def _f(x, u):
        return model.derivative(x, u, seg)

    f0 = _f(x, u)
    wind = model.wind_of(theta[None])[0]
    y0 = model.observe(x, u, par, seg, skew=False, wind=wind)             # [S, N, ny]
    hx = 1e-6 * np.maximum(np.abs(x), 1.0)
    hu = 1e-6 * np.maximum(np.abs(u), 1.0)
    A = np.empty((x.shape[0], nx, nx, S))
    C = np.empty(y0.shape + (nx,))
    for i in range(nx):
        xp = x.copy()
        xp[:, i] += hx[:, i]
        A[:, :, i] = (_f(xp, u) - f0) / hx[:, i][:, None]
        C[..., i] = (model.observe(xp, u, par, seg, skew=False, wind=wind) - y0) / hx[:, i].T[:, :, None]
    B = np.empty((x.shape[0], nx, len(INPUTS), S))
    D = np.empty(y0.shape + (len(INPUTS),))
    for j in range(len(INPUTS)):
        up = u.copy()
        up[:, j] += hu[:, j]
        B[:, :, j] = (_f(x, up) - f0) / hu[:, j][:, None]
        D[..., j] = (model.observe(x, up, par, seg, skew=False, wind=wind) - y0) / hu[:, j].T[:, :, None]
    Ad = np.moveaxis(A, -1, 1) * d.dt                                     # [N, S, 7, 7]
    phi_t = np.swapaxes(np.eye(nx) + Ad + 0.5 * Ad @ Ad, -1, -2)
    b_t = np.swapaxes(np.moveaxis(B, -1, 1) * d.dt, -1, -2)               # [N, S, 6, 7]
    return linear_info(phi_t, b_t, np.swapaxes(C, -1, -2), np.swapaxes(D, -1, -2), wk, sigma_u, d.mask,
                       cols, size)
