"""Benchmark: member-steps per second of the batched 6-DoF aircraft engine against a plain
per-member Python loop of the same equations (scalar math, RK4, same inputs), in one run.

Two loops of the same equations are timed: one in plain Python float math (the fastest a
per-member Python loop gets) and one with numpy vectors per member (3-vectors, np.cross, a
linear solve for the rotational equations). Both are checked to reproduce the engine's trajectory
before they are timed (against the numpy engine). Prints, for batch sizes 1, 64, 256, 1024: the
numpy engine's and the compiled backend's microseconds per member-step, their ratio, and the
ratio of each loop's cost per member-step to the compiled engine's. Targets: at most 0.3 us per
member-step at batch >= 256, at most 50 us at batch 1.

Then the backend comparison, each as a ratio against the numpy backend in the same process: the
HFB-320 state-space model (nonlinear: the generic integration) simulated by the numpy runtime and
by the compiled backend (tsid_cli/model/compiled.py) at batch 1, 64, 256, 1024, 4096 (us per
member-step), the kernel's cold compile and warm load (fresh processes, empty and filled
TSID_CACHE), and one HFB-320 output-error fit on the sample log with each backend (and with the
exact sensitivities of the compiled backend instead of forward differences); the 6-DoF model
above on both backends and as a hand-written numba prototype of the same equations. With
--transall WORK (a workspace of pipelines/transall with calibrate and trim, e.g. from `tsid run
pipelines/transall --work WORK`): the aircraft files pipelines/transall/simulator.toml (full
6-DoF, delays) and point-short-period-lag.toml (reduced form, delays) simulated on a calibrated
elevator 3-2-1-1 at batch 1, 30, 256 on both backends (agreement and us per member-step), the
simulator kernel's cold compile and warm load, and the point fit of the reduced-form model on
that segment with each backend.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


ROOT = Path(__file__).resolve().parents[1]
HFB = ROOT / "pipelines" / "hfb320"


def hfb_data(work: Path):
    """The HFB-320 model and its sample log, ingested into `work`."""
    import pandas as pd

    from tsid_cli.model import load_model
    from tsid_cli.pipeline import load_pipeline, run_pipeline
    from tsid_cli.workspace import Workspace

    run_pipeline(load_pipeline(HFB), Workspace(work), only="ingest")
    m = load_model(HFB / "model.toml")
    seg = {c: v.to_numpy() for c, v in pd.read_parquet(work / "ingest" / "hfb320_1_10.parquet").items()}
    return m, m.prepare([seg], names=["hfb320_1_10"], dt=0.1), seg


LOAD = """
import time, numpy as np
from tsid_cli.model import load_model
m = load_model({path!r}).use_backend("compiled")
data = m.prepare([{{"t": 0.1 * np.arange(3), "de": np.zeros(3), "thrust": np.zeros(3)}}])
t0 = time.perf_counter()
m.simulate(m.theta0, data)                       # numba imported, kernel compiled or loaded
print(time.perf_counter() - t0)
"""


def kernel_load_seconds(cache: Path) -> float:
    """Kernel ready for its first call in a fresh process (numba import, compile or cache load)."""
    env = dict(os.environ, TSID_CACHE=str(cache))
    out = subprocess.run([sys.executable, "-c", LOAD.format(path=str(HFB / "model.toml"))], env=env,
                         capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def backends(steps: int) -> None:
    from tsid_cli.estimation.problem import FitOptions, run_fit

    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        cold = kernel_load_seconds(cache)
        warm = min(kernel_load_seconds(cache) for _ in range(2))
        os.environ["TSID_CACHE"] = str(cache)
        m, data, _ = hfb_data(Path(tmp) / "work")
        m.use_backend("compiled").simulate(m.theta0, data)
        print(f"\nHFB-320 state-space model (nonlinear, RK4, {data.N - 1} steps): numpy runtime against the "
              "compiled backend")
        print(f"kernel ready in a fresh process: cold (compile) {cold:.2f} s, warm (disk cache) {warm:.2f} s")
        print(f"{'batch':>6} {'numpy us/member-step':>21} {'compiled us/member-step':>24} {'numpy/compiled':>15}")
        rng = np.random.default_rng(0)
        for B in (1, 64, 256, 1024, 4096):
            theta = m.theta0 * (1 + 0.01 * rng.standard_normal((B, len(m.theta0))))
            cost = {}
            for name in ("numpy", "compiled"):
                m.use_backend(name)
                m.simulate(theta[:1], data, detail=False)
                reps = 3 if (name == "compiled" or B <= 256) else 1
                t0 = time.perf_counter()
                for _ in range(reps):
                    m.simulate(theta, data, detail=False)
                cost[name] = (time.perf_counter() - t0) / reps / (B * (data.N - 1))
            print(f"{B:>6} {cost['numpy'] * 1e6:>21.3f} {cost['compiled'] * 1e6:>24.3f} "
                  f"{cost['numpy'] / cost['compiled']:>15.1f}")
        fit_s, fits = {}, {}
        for name, backend, sens in (("numpy", "numpy", "differences"), ("compiled", "compiled", "differences"),
                                    ("compiled, exact sensitivities", "compiled", "exact")):
            m.use_backend(backend)
            best = np.inf
            for _ in range(3):
                t0 = time.perf_counter()
                fits[name] = run_fit(m, data, FitOptions(sensitivities=sens), ["hfb320_1_10"])
                best = min(best, time.perf_counter() - t0)
            fit_s[name] = best
        a = fits["numpy"].result
        print("HFB-320 output-error fit (best of 3):")
        for name, f in fits.items():
            dev = float(np.max(np.abs(f.result.value - a.value) / a.std))
            print(f"  {name:30s} {fit_s[name]:.3f} s  numpy/this {fit_s['numpy'] / fit_s[name]:6.1f}  "
                  f"{f.result.iterations} iterations, det R {f.result.det_r:.10g}, {dev:.1e} sigma from numpy's")
    six_dof_numba(steps)


def six_dof_numba(steps: int) -> None:
    """The 6-DoF model on the compiled backend and its equations (rhs_scalar) jitted by hand
    (parameters as an array), RK4 with linear hold over every member: both checked against the
    numpy engine, then timed against it."""
    import numba

    rhs = numba.njit(cache=False, error_model="numpy")(_rhs_nb)
    os.environ.setdefault("TSID_CACHE", tempfile.mkdtemp(prefix="tsid-bench-cache-"))

    @numba.njit(cache=False, error_model="numpy")
    def run(X0, W, P, dt):
        M, nx = X0.shape
        N = W.shape[0]
        out = np.empty((M, N, nx))
        wm = np.empty(W.shape[1])
        for m in range(M):
            x = X0[m].copy()
            out[m, 0] = x
            p = P[m]
            for k in range(N - 1):
                for j in range(W.shape[1]):
                    wm[j] = 0.5 * (W[k, j] + W[k + 1, j])
                k1 = rhs(x, W[k], p)
                k2 = rhs(x + 0.5 * dt * k1, wm, p)
                k3 = rhs(x + 0.5 * dt * k2, wm, p)
                k4 = rhs(x + dt * k3, W[k + 1], p)
                x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                out[m, k + 1] = x
        return out

    from tsid_cli.model import model_from_text

    dt, n = 0.02, steps + 1
    m = model_from_text(MODEL, "bench.toml").use_backend("numpy")
    data = m.prepare([inputs(n, dt)])
    W = np.ascontiguousarray(data.E[0])
    x0 = m.initial_state(m.theta0, data)[0, 0]
    t0 = time.perf_counter()
    got = run(x0[None], W, m.theta0[None], dt)[0]
    compile_s = time.perf_counter() - t0
    eng = m.simulate(m.theta0, data, detail=False).x[0, 0]
    err = np.max(np.abs(eng - got) / (np.abs(eng).max(axis=0) + 1e-9))
    assert err < 1e-9, f"numba prototype and engine disagree ({err:.2e})"
    mc = model_from_text(MODEL, "bench.toml").use_backend("compiled")
    t0 = time.perf_counter()
    comp = mc.simulate(m.theta0, data, detail=False).x[0, 0]
    compile_c = time.perf_counter() - t0
    err_c = np.max(np.abs(eng - comp) / (np.abs(eng).max(axis=0) + 1e-9))
    print(f"\n6-DoF aircraft: the numpy engine against the compiled backend (agree to {err_c:.1e}; kernel ready "
          f"in {compile_c:.1f} s) and a hand-written numba prototype of the same equations (checked to {err:.1e}; "
          f"compile {compile_s:.1f} s)")
    print(f"{'batch':>6} {'numpy us/member-step':>21} {'compiled us/member-step':>24} {'numpy/compiled':>15} "
          f"{'prototype us/member-step':>25}")
    rng = np.random.default_rng(0)
    for B in (1, 64, 256, 1024, 4096):
        theta = m.theta0 * (1 + 0.05 * rng.standard_normal((B, len(m.theta0))))
        X0 = np.repeat(x0[None], B, axis=0)
        m.simulate(theta[:1], data, detail=False)
        reps = 3 if B <= 256 else 1
        t0 = time.perf_counter()
        for _ in range(reps):
            m.simulate(theta, data, detail=False)
        e = (time.perf_counter() - t0) / reps / (B * (n - 1))
        t0 = time.perf_counter()
        for _ in range(3):
            mc.simulate(theta, data, detail=False)
        k = (time.perf_counter() - t0) / 3 / (B * (n - 1))
        t0 = time.perf_counter()
        for _ in range(3):
            run(X0, W, theta, dt)
        c = (time.perf_counter() - t0) / 3 / (B * (n - 1))
        print(f"{B:>6} {e * 1e6:>21.3f} {k * 1e6:>24.3f} {e / k:>15.1f} {c * 1e6:>25.3f}")


TRANSALL = Path(__file__).resolve().parents[1] / "pipelines" / "transall"
LOAD_AC = """
import sys, time, numpy as np
sys.path.insert(0, {bench!r})
from engine import elevator_3211
from tsid_cli.model import load_model
m = load_model({path!r}).use_backend("compiled")
segs, names = elevator_3211({work!r})
data = m.prepare([{{k: (v[:3] if hasattr(v, "shape") else v) for k, v in segs[0].items()}}], names=names)
t0 = time.perf_counter()
m.simulate(m.theta0, data)
print(time.perf_counter() - t0)
"""


def elevator_3211(work: Path | str, flight: str | None = None):
    """The first elevator 3-2-1-1 of the workspace's trim table (of `flight` if given), its
    calibrated samples with the trim-table row; ([segment], [name])."""
    import pandas as pd

    from tsid_cli.model import TRIM_ROW

    work = Path(work)
    table = pd.read_parquet(work / "trim" / "segments.parquet")
    table = table[(table.kind == "elevator_3211") & ((table.flight == flight) if flight else True)]
    row = table.iloc[0].to_dict()
    df = pd.read_parquet(work / "calibrate" / f"{row['flight']}.parquet")
    keep = (df.t >= row["t0"] - 1e-6) & (df.t <= row["t1"] + 1e-6)
    seg = {c: df[c].to_numpy(dtype=float)[keep] for c in df.columns if df[c].dtype.kind in "fiub"}
    seg[TRIM_ROW] = row
    return [seg], [row["segment"]]


def transall(work: Path) -> None:
    """The Transall aircraft files on both backends (see the module docstring)."""
    from tsid_cli.estimation.problem import fit_options, run_fit
    from tsid_cli.model import load_model

    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, TSID_CACHE=str(Path(tmp) / "cache"))
        code = LOAD_AC.format(bench=str(Path(__file__).parent), path=str(TRANSALL / "simulator.toml"), work=str(work))
        ready = [float(subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                      check=True).stdout.split()[-1]) for _ in range(3)]
        print(f"\nsimulator.toml kernel ready in a fresh process: cold (compile) {ready[0]:.2f} s, warm (disk cache) "
              f"{min(ready[1:]):.2f} s")
        os.environ["TSID_CACHE"] = env["TSID_CACHE"]
        segs, names = elevator_3211(work, "rampclosed_h08_v130_f00")
        for file in ("simulator.toml", "point-short-period-lag.toml"):
            m = load_model(TRANSALL / file)
            data = m.prepare(segs, names=names)
            print(f"\n{file} on {names[0]} ({data.N - 1} steps): numpy runtime against the compiled backend")
            print(f"{'batch':>6} {'numpy us/member-step':>21} {'compiled us/member-step':>24} {'numpy/compiled':>15} "
                  f"{'max rel difference':>19}")
            rng = np.random.default_rng(0)
            for B in (1, 30, 256):
                theta = m.theta0 * (1 + 0.01 * rng.standard_normal((B, len(m.theta0))))
                cost, y = {}, {}
                for name in ("numpy", "compiled"):
                    m.use_backend(name)
                    m.simulate(theta[:1], data, detail=False)
                    reps = 3 if (name == "compiled" or B == 1) else 1
                    t0 = time.perf_counter()
                    for _ in range(reps):
                        y[name] = m.simulate(theta, data, detail=False).y
                    cost[name] = (time.perf_counter() - t0) / reps / (B * (data.N - 1))
                a = y["numpy"]
                dev = float(np.nanmax(np.abs(y["compiled"] - a) / (np.nanmax(np.abs(a), axis=(0, 1, 2)) + 1e-300)))
                print(f"{B:>6} {cost['numpy'] * 1e6:>21.2f} {cost['compiled'] * 1e6:>24.3f} "
                      f"{cost['numpy'] / cost['compiled']:>15.1f} {dev:>19.1e}")
        m = load_model(TRANSALL / "point-short-period-lag.toml")
        fit_s, fits = {}, {}
        for name in ("numpy", "compiled"):
            m.use_backend(name)
            data = m.prepare(segs, names=names)
            best = np.inf
            for _ in range(2 if name == "numpy" else 3):
                t0 = time.perf_counter()
                fits[name] = run_fit(m, data, fit_options({"input_noise": False}, "bench"), names, segments=segs)
                best = min(best, time.perf_counter() - t0)
            fit_s[name] = best
        a, b = fits["numpy"].result, fits["compiled"].result
        dev = float(np.max(np.abs(b.value - a.value) / a.std))
        print(f"point-short-period-lag fit on {names[0]} (best of 2 / 3): numpy {fit_s['numpy']:.3f} s, compiled "
              f"{fit_s['compiled']:.3f} s, numpy/compiled {fit_s['numpy'] / fit_s['compiled']:.1f}; "
              f"{a.iterations} / {b.iterations} iterations, estimates {dev:.1e} sigma apart")


def _rhs_nb(x, w, P):
    """rhs_scalar with the parameters as an array in MODEL's order (numba has no dict of floats)."""
    u, v, wv, p, q, r, phi, th = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    h = x[9]
    de, da, dr, T1, T2 = w[0], w[1], w[2], w[3], w[4]
    (CL0, CL_alpha, CL_q, CL_de, CD0, k_CD, CY_beta, CY_dr, Cl_beta, Cl_p, Cl_r, Cl_da, Cm0, Cm_alpha,
     Cm_q, Cm_de, Cn_beta, Cn_r, Cn_p, Cn_dr) = (P[0], P[1], P[2], P[3], P[4], P[5], P[6], P[7], P[8], P[9],
                                                P[10], P[11], P[12], P[13], P[14], P[15], P[16], P[17], P[18],
                                                P[19])
    S, b, c, m = 160.0, 40.0, 4.2, 42000.0
    xcg, ycg, zcg = 0.05, 0.0, 0.3
    Ixx, Iyy, Izz, Ixz = 1.3e6, 2.2e6, 3.3e6, 1.0e5
    V = math.sqrt(u * u + v * v + wv * wv)
    alpha = math.atan2(wv, u)
    beta = math.asin(v / V)
    T = 288.15 - 0.0065 * min(h, 11000.0)
    pa = 101325.0 * (T / 288.15) ** (9.80665 / (0.0065 * 287.05287))
    if h > 11000.0:
        pa = pa * math.exp(-9.80665 * (h - 11000.0) / (287.05287 * T))
    rho = pa / (287.05287 * T)
    qbar = 0.5 * rho * V * V
    ph, qh, rh = p * b / (2 * V), q * c / (2 * V), r * b / (2 * V)
    CL = CL0 + CL_alpha * alpha + CL_q * qh + CL_de * de
    CD = CD0 + k_CD * (CL0 + CL_alpha * alpha) ** 2
    CY = CY_beta * beta + CY_dr * dr
    Cl = Cl_beta * beta + Cl_p * ph + Cl_r * rh + Cl_da * da
    Cm = Cm0 + Cm_alpha * alpha + Cm_q * qh + Cm_de * de
    Cn = Cn_beta * beta + Cn_r * rh + Cn_p * ph + Cn_dr * dr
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
    for Ti, py in ((T1, -5.0), (T2, 5.0)):
        ex, ez = Ti * ci, -Ti * si
        rx, ry, rz = 3.0 - xcg, py - ycg, -0.5 - zcg
        L += ry * ez
        M += rz * ex - rx * ez
        N += -ry * ex
    sphi, cphi, sth, cth = math.sin(phi), math.cos(phi), math.sin(th), math.cos(th)
    g = 9.80665
    L1 = L + (Iyy - Izz) * q * r + Ixz * p * q
    N1 = N + (Ixx - Iyy) * p * q - Ixz * q * r
    det = Ixx * Izz - Ixz * Ixz
    qs = q * sphi + r * cphi
    return np.array([r * v - q * wv + X / m - g * sth, p * wv - r * u + Y / m + g * cth * sphi,
                     q * u - p * v + Z / m + g * cth * cphi, (Izz * L1 + Ixz * N1) / det,
                     (M + (Izz - Ixx) * p * r + Ixz * (r * r - p * p)) / Iyy, (Ixz * L1 + Ixx * N1) / det,
                     p + qs * sth / cth, q * cphi - r * sphi, qs / cth,
                     u * sth - v * sphi * cth - wv * cphi * cth])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--no-backends", action="store_true", help="only the numpy engine against the loops")
    ap.add_argument("--transall", type=Path, help="a pipelines/transall workspace (calibrate, trim): the aircraft "
                    "files on both backends")
    args = ap.parse_args()
    dt, n = 0.02, args.steps + 1
    m = model_from_text(MODEL, "bench.toml").use_backend("numpy")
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
    mc = model_from_text(MODEL, "bench.toml").use_backend("compiled")
    mc.simulate(m.theta0, data, detail=False)                     # the kernel compiled or loaded, untimed
    print(f"{'batch':>6} {'numpy us/member-step':>21} {'compiled us/member-step':>24} {'numpy/compiled':>15} "
          f"{'float-loop/compiled':>20} {'numpy-loop/compiled':>20}")
    rng = np.random.default_rng(0)
    per = {}
    for B in (1, 64, 256, 1024):
        theta = m.theta0 * (1 + 0.05 * rng.standard_normal((B, len(m.theta0))))
        for name, model in (("numpy", m), ("compiled", mc)):
            model.simulate(theta[:1], data, detail=False)
            reps = 3 if B <= 256 else 1
            t0 = time.perf_counter()
            for _ in range(reps):
                model.simulate(theta, data, detail=False)
            per[name, B] = (time.perf_counter() - t0) / reps / (B * (n - 1))
        c = per["compiled", B]
        print(f"{B:>6} {per['numpy', B] * 1e6:>21.2f} {c * 1e6:>24.2f} {per['numpy', B] / c:>15.1f} "
              f"{loop_cost / c:>20.1f} {np_cost / c:>20.1f}")
    print(f"targets: at most 0.3 us per member-step at batch >= 256 (compiled {per['compiled', 256] * 1e6:.2f}, "
          f"{per['compiled', 1024] * 1e6:.2f}), at most 50 us at batch 1 (compiled {per['compiled', 1] * 1e6:.2f})")
    if not args.no_backends:
        backends(args.steps)
    if args.transall:
        transall(args.transall)


if __name__ == "__main__":
    main()
