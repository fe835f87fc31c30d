"""Atmospheric disturbances for the simulator: steady wind and Dryden turbulence.

Dryden forms of MIL-F-8785C for altitudes above 2000 ft (scale length L = 1750 ft = 533.4 m for
all three components, equal intensities sigma), frozen turbulence flown through at the test's trim
true airspeed V (m/s):
    H_u(s) = sigma sqrt(2 L / (pi V)) / (1 + L/V s)
    H_v(s) = H_w(s) = sigma sqrt(L / (pi V)) (1 + sqrt(3) L/V s) / (1 + L/V s)^2
Each filter is realised as a state-space system, discretised exactly (matrix exponential and the
Van Loan integral of the noise intensity) and scaled so that the stationary standard deviation of
its output is `sigma` exactly.
Outputs: gust velocities u_g, v_g, w_g in m/s along body x (forward), y (right) and z (down),
positive when the air moves that way: the truth model subtracts them (with the steady wind) from
the aircraft's inertial velocity, so a positive w_g (air moving down) lowers the angle of attack
by about w_g / V.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm, solve_continuous_lyapunov

FT = 0.3048
KT = 1852.0 / 3600.0
SCALE_LENGTH_M = 1750.0 * FT
INTENSITY_M_S = {"none": 0.0, "light": 1.0, "moderate": 2.0, "severe": 4.5}


def intensity(level: str | float) -> float:
    """Turbulence standard deviation in m/s from a level name or a number (m/s)."""
    if isinstance(level, str):
        return INTENSITY_M_S[level]
    return float(level)


def steady_wind_ned(speed_kt: float, from_deg: float) -> np.ndarray:
    """Wind velocity [north, east, down] in m/s of a wind of `speed_kt` blowing FROM `from_deg`
    (true, meteorological convention)."""
    speed = speed_kt * KT
    to = np.deg2rad(from_deg) + np.pi
    return np.array([speed * np.cos(to), speed * np.sin(to), 0.0])


def _dryden_ss(v_m_s: float, length_m: float, second_order: bool):
    """Continuous (A, B, C) of one Dryden filter with unit output variance (before scaling)."""
    a = length_m / v_m_s
    if not second_order:
        A = np.array([[-1.0 / a]])
        B = np.array([[1.0]])
        C = np.array([[1.0]])
    else:
        # (1 + sqrt3 a s) / (1 + a s)^2 in controllable canonical form
        A = np.array([[0.0, 1.0], [-1.0 / a**2, -2.0 / a]])
        B = np.array([[0.0], [1.0]])
        C = np.array([[1.0 / a**2, np.sqrt(3.0) / a]])
    P = solve_continuous_lyapunov(A, -B @ B.T)
    C = C / np.sqrt((C @ P @ C.T).item())
    return A, B, C, P


def _discretise(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact transition matrix and process-noise covariance of dx = A x dt + B dW over dt."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = B @ B.T
    M[n:, n:] = A.T
    E = expm(M * dt)
    Ad = E[n:, n:].T
    Qd = Ad @ E[:n, n:]
    return Ad, 0.5 * (Qd + Qd.T)


def dryden(v_m_s: np.ndarray, sigma_m_s: np.ndarray, n: int, dt: float,
           rng: np.random.Generator, length_m: float = SCALE_LENGTH_M) -> np.ndarray:
    """Gust velocities [B, 3, n] (u_g, v_g, w_g in m/s) for B tests with trim speeds v_m_s [B]
    and intensities sigma_m_s [B], sampled every dt seconds.

    Each discretised filter runs as an IIR filter (scipy.signal.lfilter) from rest over a burn-in
    of ten time constants L/V that is then discarded, so the kept part is stationary."""
    from scipy.signal import lfilter, ss2tf

    v_m_s = np.atleast_1d(np.asarray(v_m_s, float))
    sigma_m_s = np.broadcast_to(np.asarray(sigma_m_s, float), v_m_s.shape)
    out = np.zeros((v_m_s.size, 3, n))
    for b, (v, sig) in enumerate(zip(v_m_s, sigma_m_s, strict=True)):
        if sig <= 0.0:
            continue
        burn = int(np.ceil(10.0 * length_m / v / dt))
        for k, second in enumerate((False, True, True)):
            A, B, C, _ = _dryden_ss(v, length_m, second)
            Ad, Qd = _discretise(A, B, dt)
            Lq = np.linalg.cholesky(Qd + 1e-18 * np.trace(Qd) * np.eye(len(Qd)))
            y = np.zeros(n + burn)
            for j in range(Lq.shape[1]):
                num, den = ss2tf(Ad, Lq[:, j:j + 1], C, np.zeros((1, 1)))
                y += lfilter(num[0], den, rng.standard_normal(n + burn))
            out[b, k] = sig * y[burn:]
    return out
