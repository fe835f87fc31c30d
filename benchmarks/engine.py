"""Benchmark: member-steps per second of the batched 6-DoF aircraft engine against a plain
per-member Python loop of the same equations (scalar math, RK4, same inputs), in one run.

Two loops of the same equations are timed: one in plain Python float math (the fastest a
per-member Python loop gets) and one with numpy vectors per member (3-vectors, np.cross, a
linear solve for the rotational equations). Both are checked to reproduce the engine's trajectory
before they are timed. Prints, for batch sizes 1, 64, 256, 1024: engine seconds, member-steps/s,
microseconds per member-step, and the ratio of each loop's cost per member-step to the engine's.
Target: ratio >= 50 at batch >= 256.
Run: .venv/bin/python benchmarks/engine.py [--steps N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from tsid_cli.model import model_from_text

MODEL = """
kind = "aircraft"
name = "bench-c160"
inputs = ["de", "da", "dr", "thrust_1", "thrust_2"]

[options]
method = "rk4"
input_hold = "linear"

[geometry]
S = 160.0
b = 40.0
c = 4.2
mrp = [0.0, 0.0, 0.0]
x_mac_le = 1.2

[mass]
mass = 42000.0
xcg = 0.05
ycg = 0.0
zcg = 0.3
ixx = 1.3e6
iyy = 2.2e6
izz = 3.3e6
ixz = 1.0e5

[[engines]]
thrust = "thrust_1"
position = [3.0, -5.0, -0.5]
incline = 0.03
[[engines]]
thrust = "thrust_2"
position = [3.0, 5.0, -0.5]
incline = 0.03

[parameters]
CL0 = 0.3
CL_alpha = 5.5
CL_q = 8.0
CL_de = 0.4
CD0 = 0.03
k_CD = 0.05
CY_beta = -0.9
CY_dr = 0.2
Cl_beta = -0.1
Cl_p = -0.5
Cl_r = 0.12
Cl_da = -0.15
Cm0 = 0.05
Cm_alpha = -1.2
Cm_q = -22.0
Cm_de = -1.4
Cn_beta = 0.1
Cn_r = -0.2
Cn_p = -0.03
Cn_dr = -0.08

[aero]
axes = "wind"
[aero.CL]
basic = "CL0 + CL_alpha*alpha"
q = "CL_q*q_hat"
de = "CL_de*de"
[aero.CD]
basic = "CD0 + k_CD*(CL0 + CL_alpha*alpha)**2"
[aero.CY]
beta = "CY_beta*beta"
dr = "CY_dr*dr"
[aero.Cl]
beta = "Cl_beta*beta"
p = "Cl_p*p_hat"
r = "Cl_r*r_hat"
da = "Cl_da*da"
[aero.Cm]
basic = "Cm0 + Cm_alpha*alpha"
q = "Cm_q*q_hat"
de = "Cm_de*de"
[aero.Cn]
beta = "Cn_beta*beta"
r = "Cn_r*r_hat"
p = "Cn_p*p_hat"
dr = "Cn_dr*dr"

[outputs]
v_tas = "V"
alpha = "alpha"
q = "q"
az = { quantity = "az", at = [8.0, 0.5, 0.2] }
"""


def inputs(n: int, dt: float) -> dict[str, np.ndarray]:
    t = dt * np.arange(n)
    de = 0.02 * (((t > 1) & (t < 2)).astype(float) - ((t > 2) & (t < 3)))
    da = 0.03 * (((t > 4) & (t < 5)).astype(float) - ((t > 5) & (t < 6)))
    dr = 0.03 * (((t > 7) & (t < 8)).astype(float))
    return {"t": t, "de": de - 0.01, "da": da, "dr": dr, "thrust_1": np.full(n, 19000.0),
            "thrust_2": np.full(n, 19000.0), "v_tas": np.full(n, 80.0), "alpha": np.full(n, 0.04),
            "theta": np.full(n, 0.04), "h": np.full(n, 2400.0)}


# -- the same equations, one member at a time, plain Python floats -----------------------------
def isa(h):
    T = 288.15 - 0.0065 * min(h, 11000.0)
    p = 101325.0 * (T / 288.15) ** (9.80665 / (0.0065 * 287.05287))
    if h > 11000.0:
        p = p * math.exp(-9.80665 * (h - 11000.0) / (287.05287 * T))
    return p / (287.05287 * T), math.sqrt(1.4 * 287.05287 * T)


def rhs_scalar(x, w, P):
    u, v, wv, p, q, r, phi, th, psi, h = x
    de, da, dr, T1, T2 = w
    S, b, c, m = 160.0, 40.0, 4.2, 42000.0
    xcg, ycg, zcg = 0.05, 0.0, 0.3
    Ixx, Iyy, Izz, Ixz = 1.3e6, 2.2e6, 3.3e6, 1.0e5
    V = math.sqrt(u * u + v * v + wv * wv)
    alpha = math.atan2(wv, u)
    beta = math.asin(v / V)
    rho, a = isa(h)
    qbar = 0.5 * rho * V * V
    ph, qh, rh = p * b / (2 * V), q * c / (2 * V), r * b / (2 * V)
    CL = P["CL0"] + P["CL_alpha"] * alpha + P["CL_q"] * qh + P["CL_de"] * de
    CD = P["CD0"] + P["k_CD"] * (P["CL0"] + P["CL_alpha"] * alpha) ** 2
    CY = P["CY_beta"] * beta + P["CY_dr"] * dr
    Cl = P["Cl_beta"] * beta + P["Cl_p"] * ph + P["Cl_r"] * rh + P["Cl_da"] * da
    Cm = P["Cm0"] + P["Cm_alpha"] * alpha + P["Cm_q"] * qh + P["Cm_de"] * de
    Cn = P["Cn_beta"] * beta + P["Cn_r"] * rh + P["Cn_p"] * ph + P["Cn_dr"] * dr
    sa, ca = math.sin(alpha), math.cos(alpha)
    CX, CZ = CL * sa - CD * ca, -CL * ca - CD * sa
    qS = qbar * S
    Xa, Ya, Za = qS * CX, qS * CY, qS * CZ
    dx, dy, dz = -xcg, -ycg, -zcg
    L = qS * b * Cl + dy * Za - dz * Ya
    M = qS * c * Cm + dz * Xa - dx * Za
    N = qS * b * Cn + dx * Ya - dy * Xa
    ci, si = math.cos(0.03), math.sin(0.03)
    X, Y, Z = Xa + (T1 + T2) * ci, Ya, Za - (T1 + T2) * si
    for T, (px, py, pz) in ((T1, (3.0, -5.0, -0.5)), (T2, (3.0, 5.0, -0.5))):
        ex, ez = T * ci, -T * si
        rx, ry, rz = px - xcg, py - ycg, pz - zcg
        L += ry * ez
        M += rz * ex - rx * ez
        N += -ry * ex
    sphi, cphi, sth, cth = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
    g = 9.80665
    L1 = L + (Iyy - Izz) * q * r + Ixz * p * q
    N1 = N + (Ixx - Iyy) * p * q - Ixz * q * r
    det = Ixx * Izz - Ixz * Ixz
    qs = q * sphi + r * cphi
    return [r * v - q * wv + X / m - g * sth, p * wv - r * u + Y / m + g * cth * sphi,
            q * u - p * v + Z / m + g * cth * cphi, (Izz * L1 + Ixz * N1) / det,
            (M + (Izz - Ixx) * p * r + Ixz * (r * r - p * p)) / Iyy, (Ixz * L1 + Ixx * N1) / det,
            p + qs * sth / cth, q * cphi - r * sphi, qs / cth, u * sth - v * sphi * cth - wv * cphi * cth]


def rhs_numpy(x, w, P):
    """The same equations written with numpy vectors per member (3-vectors, DCM, np.cross)."""
    uvw, pqr, att, h = x[0:3], x[3:6], x[6:9], x[9]
    de, da, dr, T1, T2 = w
    S, b, c, m = 160.0, 40.0, 4.2, 42000.0
    cg = np.array([0.05, 0.0, 0.3])
    inertia = np.array([[1.3e6, 0.0, -1.0e5], [0.0, 2.2e6, 0.0], [-1.0e5, 0.0, 3.3e6]])
    V = np.linalg.norm(uvw)
    alpha = np.arctan2(uvw[2], uvw[0])
    beta = np.arcsin(uvw[1] / V)
    rho, a = isa(h)
    qbar = 0.5 * rho * V * V
    hat = pqr * np.array([b, c, b]) / (2 * V)
    CL = P["CL0"] + P["CL_alpha"] * alpha + P["CL_q"] * hat[1] + P["CL_de"] * de
    CD = P["CD0"] + P["k_CD"] * (P["CL0"] + P["CL_alpha"] * alpha) ** 2
    CY = P["CY_beta"] * beta + P["CY_dr"] * dr
    Cl = P["Cl_beta"] * beta + P["Cl_p"] * hat[0] + P["Cl_r"] * hat[2] + P["Cl_da"] * da
    Cm = P["Cm0"] + P["Cm_alpha"] * alpha + P["Cm_q"] * hat[1] + P["Cm_de"] * de
    Cn = P["Cn_beta"] * beta + P["Cn_r"] * hat[2] + P["Cn_p"] * hat[0] + P["Cn_dr"] * dr
    sa, ca = np.sin(alpha), np.cos(alpha)
    F = qbar * S * np.array([CL * sa - CD * ca, CY, -CL * ca - CD * sa])
    Mom = qbar * S * np.array([b * Cl, c * Cm, b * Cn]) + np.cross(-cg, F)
    e = np.array([np.cos(0.03), 0.0, -np.sin(0.03)])
    for T, pos in ((T1, np.array([3.0, -5.0, -0.5])), (T2, np.array([3.0, 5.0, -0.5]))):
        F = F + T * e
        Mom = Mom + np.cross(pos - cg, T * e)
    phi, th, _ = att
    sphi, cphi, sth, cth = np.sin(phi), np.cos(phi), np.sin(th), np.cos(th)
    g = 9.80665 * np.array([-sth, cth * sphi, cth * cphi])
    duvw = np.cross(uvw, pqr) + F / m + g
    dpqr = np.linalg.solve(inertia, Mom - np.cross(pqr, inertia @ pqr))
    p, q, r = pqr
    datt = np.array([p + (q * sphi + r * cphi) * sth / cth, q * cphi - r * sphi, (q * sphi + r * cphi) / cth])
    dh = uvw[0] * sth - uvw[1] * sphi * cth - uvw[2] * cphi * cth
    return np.concatenate([duvw, dpqr, datt, [dh]])


def loop_member_numpy(x0, W, P, dt):
    """RK4, linear input hold, one member, numpy vectors."""
    x = np.array(x0, dtype=float)
    W = np.asarray(W)
    out = [x]
    for k in range(len(W) - 1):
        wm = 0.5 * (W[k] + W[k + 1])
        k1 = rhs_numpy(x, W[k], P)
        k2 = rhs_numpy(x + 0.5 * dt * k1, wm, P)
        k3 = rhs_numpy(x + 0.5 * dt * k2, wm, P)
        k4 = rhs_numpy(x + dt * k3, W[k + 1], P)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x)
    return np.array(out)


def loop_member(x0, W, P, dt):
    """RK4 with linear input hold (u_k, u_mid, u_mid, u_k+1), one member, plain Python."""
    x = list(x0)
    out = [x]
    for k in range(len(W) - 1):
        w0, w1 = W[k], W[k + 1]
        wm = [0.5 * (a + b) for a, b in zip(w0, w1, strict=True)]
        k1 = rhs_scalar(x, w0, P)
        k2 = rhs_scalar([xi + 0.5 * dt * ki for xi, ki in zip(x, k1, strict=True)], wm, P)
        k3 = rhs_scalar([xi + 0.5 * dt * ki for xi, ki in zip(x, k2, strict=True)], wm, P)
        k4 = rhs_scalar([xi + dt * ki for xi, ki in zip(x, k3, strict=True)], w1, P)
        x = [xi + dt / 6 * (a + 2 * b + 2 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)]
        out.append(x)
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    dt, n = 0.02, args.steps + 1
    m = model_from_text(MODEL, "bench.toml")
    data = m.prepare([inputs(n, dt)])
    W = [list(row) for row in data.E[0]]
    P = dict(zip(m.param_names, m.theta0.tolist(), strict=True))
    x0 = m.initial_state(m.theta0, data)[0, 0]

    eng = m.simulate(m.theta0, data, detail=False).x[0, 0]
    ref = loop_member(x0, W, P, dt)
    err = np.max(np.abs(eng - ref) / (np.abs(ref).max(axis=0) + 1e-9))
    assert err < 1e-9, f"loop and engine disagree ({err:.2e}): not the same equations"

    ref_np = loop_member_numpy(x0, W, P, dt)
    err_np = np.max(np.abs(eng - ref_np) / (np.abs(ref_np).max(axis=0) + 1e-9))
    assert err_np < 1e-9, f"numpy loop and engine disagree ({err_np:.2e})"

    members = 8
    t0 = time.perf_counter()
    for _ in range(members):
        loop_member(x0, W, P, dt)
    loop_cost = (time.perf_counter() - t0) / (members * (n - 1))
    t0 = time.perf_counter()
    for _ in range(2):
        loop_member_numpy(x0, W, P, dt)
    np_cost = (time.perf_counter() - t0) / (2 * (n - 1))

    print(f"6-DoF aircraft model, RK4, {n - 1} steps, same equations checked to {max(err, err_np):.1e}")
    print(f"plain Python loop, float math:   {loop_cost * 1e6:8.1f} us/member-step ({1 / loop_cost:,.0f}/s)")
    print(f"plain Python loop, numpy vectors: {np_cost * 1e6:8.1f} us/member-step ({1 / np_cost:,.0f}/s)")
    print(f"{'batch':>6} {'seconds':>9} {'member-steps/s':>15} {'us/member-step':>15} "
          f"{'float-loop/engine':>18} {'numpy-loop/engine':>18}")
    rng = np.random.default_rng(0)
    for B in (1, 64, 256, 1024):
        theta = m.theta0 * (1 + 0.05 * rng.standard_normal((B, len(m.theta0))))
        m.simulate(theta[:1], data, detail=False)
        reps = 3 if B <= 256 else 1
        t0 = time.perf_counter()
        for _ in range(reps):
            m.simulate(theta, data, detail=False)
        sec = (time.perf_counter() - t0) / reps
        per = sec / (B * (n - 1))
        print(f"{B:>6} {sec:>9.3f} {1 / per:>15,.0f} {per * 1e6:>15.2f} {loop_cost / per:>18.1f} "
              f"{np_cost / per:>18.1f}")


if __name__ == "__main__":
    main()
