"""The reconstruction's integration and output equations as compiled code (numba): the compiled
backend of calibrate.

`integrate(u [M, N, 6], x0 [M, 7], dt s, env [M, N, 6] | None) -> X [M, N, 7]` integrates the
flight-path reconstruction's kinematics (reconstruction.kinematics, or earth.kinematics when the
earth terms env are given) of M members with classical RK4, inputs and earth terms linear over a
step, in the operation order of the numpy path (dynamics.integrate), so the two agree to rounding
(tests/test_calibrate_kernel.py). States u v w (m/s) phi theta psi (rad) h (m); inputs ax ay az
(m/s^2) p q r (rad/s); earth terms as earth.environment. Members run in `kernel_threads()`
threads (the code releases the GIL).
`air(vel [N, 3, M], omega [N, 3, M], arm [N, 3, M], which) -> [M, N]`: the flow at a sensor
lever arm (body axes, m/s, rad/s, m): its speed (which 0, m/s), angle of attack (1) or sideslip
(2, rad), as reconstruction.true_outputs computes them. `shift(y [R, N], lag [R]) -> [R, N]`:
each row delayed by its lag (samples) as common.signals.shift with ends "hold". Both in the numpy
code's operation order: the same bits. Compiled once per machine into numba's cache.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numba import njit

from ..common.physics import G
from ..model import kernel_threads


@njit(cache=True, error_model="numpy", inline="always")
def _flat(x, a, out):
    u, v, w, phi, th = x[0], x[1], x[2], x[3], x[4]
    ax, ay, az, p, q, r = a[0], a[1], a[2], a[3], a[4], a[5]
    sphi, cphi, sth, cth = np.sin(phi), np.cos(phi), np.sin(th), np.cos(th)
    qr = q * sphi + r * cphi
    out[0] = r * v - q * w - G * sth + ax
    out[1] = p * w - r * u + G * cth * sphi + ay
    out[2] = q * u - p * v + G * cth * cphi + az
    out[3] = p + qr * sth / cth
    out[4] = q * cphi - r * sphi
    out[5] = qr / cth
    out[6] = u * sth - (v * sphi + w * cphi) * cth


@njit(cache=True, error_model="numpy", inline="always")
def _round(x, a, e, out):
    u, v, w, phi, th, psi = x[0], x[1], x[2], x[3], x[4], x[5]
    g = e[0]
    sf, cf, st, ct, sp, cp = np.sin(phi), np.cos(phi), np.sin(th), np.cos(th), np.sin(psi), np.cos(psi)
    c00, c01, c02 = ct * cp, ct * sp, -st
    c10, c11, c12 = sf * st * cp - cf * sp, sf * st * sp + cf * cp, sf * ct
    c20, c21, c22 = cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct
    vn0 = c00 * u + c10 * v + c20 * w
    vn1 = c01 * u + c11 * v + c21 * w
    en0, en1, en2 = vn1 * e[4], -vn0 * e[3], -vn1 * e[4] * e[5]
    ie0 = c00 * e[1] + c01 * 0.0 + c02 * e[2]
    ie1 = c10 * e[1] + c11 * 0.0 + c12 * e[2]
    ie2 = c20 * e[1] + c21 * 0.0 + c22 * e[2]
    p = a[3] - ie0 - (c00 * en0 + c01 * en1 + c02 * en2)
    q = a[4] - ie1 - (c10 * en0 + c11 * en1 + c12 * en2)
    r = a[5] - ie2 - (c20 * en0 + c21 * en1 + c22 * en2)
    w0, w1, w2 = a[3] + ie0, a[4] + ie1, a[5] + ie2
    out[0] = a[0] - g * st - (w1 * w - w2 * v)
    out[1] = a[1] + g * ct * sf - (w2 * u - w0 * w)
    out[2] = a[2] + g * ct * cf - (w0 * v - w1 * u)
    qr = q * sf + r * cf
    out[3] = p + qr * st / ct
    out[4] = q * cf - r * sf
    out[5] = qr / ct
    out[6] = u * st - (v * sf + w * cf) * ct


@njit(cache=True, error_model="numpy", inline="always")
def _deriv(x, a, e, earth, out):
    if earth:
        _round(x, a, e, out)
    else:
        _flat(x, a, out)


@njit(cache=True, error_model="numpy", nogil=True)
def _run(u, x0, env, dt, X):
    M, N = u.shape[0], u.shape[1]
    earth = env.shape[0] > 0
    h, h2, h6 = dt, 0.5 * dt, dt / 6.0
    x = np.empty(7)
    xs = np.empty(7)
    k1, k2, k3, k4 = np.empty(7), np.empty(7), np.empty(7), np.empty(7)
    am = np.empty(6)
    em = np.empty(6)
    for m in range(M):
        for j in range(7):
            x[j] = x0[m, j]
            X[m, 0, j] = x[j]
        for k in range(N - 1):
            a0, a1 = u[m, k], u[m, k + 1]
            for j in range(6):
                am[j] = 0.5 * (a1[j] + a0[j])
            e0 = e1 = em
            if earth:
                e0, e1 = env[m, k], env[m, k + 1]
                for j in range(6):
                    em[j] = 0.5 * (e1[j] + e0[j])
            _deriv(x, a0, e0, earth, k1)
            for j in range(7):
                xs[j] = x[j] + h2 * k1[j]
            _deriv(xs, am, em, earth, k2)
            for j in range(7):
                xs[j] = x[j] + h2 * k2[j]
            _deriv(xs, am, em, earth, k3)
            for j in range(7):
                xs[j] = x[j] + h * k3[j]
            _deriv(xs, a1, e1, earth, k4)
            for j in range(7):
                x[j] = x[j] + h6 * ((k1[j] + (k2[j] + k3[j]) * 2.0) + k4[j])
                X[m, k + 1, j] = x[j]


def integrate(u: np.ndarray, x0: np.ndarray, dt: float, env: np.ndarray | None = None) -> np.ndarray:
    """States [M, N, 7] of M members from x0 [M, 7] under inputs u [M, N, 6] (and earth terms
    env [M, N, 6]); see the module docstring."""
    u = np.ascontiguousarray(u, dtype=float)
    x0 = np.ascontiguousarray(x0, dtype=float)
    env = np.zeros((0, 0, 6)) if env is None else np.ascontiguousarray(env, dtype=float)
    M, N = u.shape[0], u.shape[1]
    X = np.empty((M, N, 7))
    parts = min(kernel_threads(), M)
    if parts < 2 or M < 8:
        _run(u, x0, env, float(dt), X)
        return X
    cuts = np.linspace(0, M, parts + 1).round().astype(int)

    def part(i):
        a, b = cuts[i], cuts[i + 1]
        _run(u[a:b], x0[a:b], env[a:b] if env.shape[0] else env, float(dt), X[a:b])

    with ThreadPoolExecutor(parts) as pool:
        list(pool.map(part, range(len(cuts) - 1)))
    return X


@njit(cache=True, error_model="numpy", nogil=True)
def _air(vel, omega, arm, which, out):
    N, M = vel.shape[0], vel.shape[2]
    for n in range(N):
        for m in range(M):
            o0, o1, o2 = omega[n, 0, m], omega[n, 1, m], omega[n, 2, m]
            a0, a1, a2 = arm[n, 0, m], arm[n, 1, m], arm[n, 2, m]
            l0 = vel[n, 0, m] + (o1 * a2 - o2 * a1)
            l1 = vel[n, 1, m] + (o2 * a0 - o0 * a2)
            l2 = vel[n, 2, m] + (o0 * a1 - o1 * a0)
            speed = np.sqrt(l0 * l0 + l1 * l1 + l2 * l2)
            if which == 0:
                out[m, n] = speed
            elif which == 1:
                out[m, n] = np.arctan2(l2, l0)
            else:
                out[m, n] = np.arcsin(l1 / speed)


def air(vel: np.ndarray, omega: np.ndarray, arm: np.ndarray, which: int) -> np.ndarray:
    """Speed, alpha or beta [M, N] at a lever arm (module docstring)."""
    out = np.empty((vel.shape[2], vel.shape[0]))
    _air(vel, omega, arm, int(which), out)
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def _shift(y, lag, out):
    R, n = y.shape
    top = n - 1.0
    for r in range(R):
        for k in range(n):
            pos = min(max(k - lag[r], 0.0), top)
            i1 = min(int(np.floor(pos)), n - 2)
            f = pos - i1
            p0 = y[r, min(max(i1 - 1, 0), n - 1)]
            p1 = y[r, min(max(i1, 0), n - 1)]
            p2 = y[r, min(max(i1 + 1, 0), n - 1)]
            p3 = y[r, min(max(i1 + 2, 0), n - 1)]
            cubic = 2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3 + f * (3.0 * (p1 - p2) + p3 - p0)
            out[r, k] = p1 + 0.5 * f * (p2 - p0 + f * cubic)


def shift(y: np.ndarray, lag: np.ndarray) -> np.ndarray:
    """y [R, N] with row r delayed by lag[r] samples (module docstring)."""
    out = np.empty(y.shape)
    _shift(y, np.ascontiguousarray(np.broadcast_to(np.asarray(lag, float), y.shape[:1])), out)
    return out
