"""The pilot in the loop of piloted manoeuvres (level turns, stall approaches).

The engine integrates precomputed inputs, so a pilot who corrects what he sees is found as a
fixed point: the surface commands u (rad, before the actuators) that, flown by the truth, give
a trajectory Y(u) on which the pilot's law returns u again, u = law(Y(u)). `fly` solves it by
Newton's method with an approximate Jacobian, started from a `rehearse`al (the closed loop flown
with the truth evaluated point by point, transit delays steady): each iteration flies every
piloted test in one batched engine call, and corrects the commands by the residual
r = law(Y(u)) - u passed through the linearised closed loop (plant and pilot linearised along
the last trajectory every KNOT_S, integrators and actuators, exact discretisation), so the
iteration stops with the pilot's law satisfied to TOL_RAD on the exact, deterministic truth
trajectory, gusts included (they are precomputed signals). The surfaces recorded are the ones
flown. The aileron should stay below the spoilers' 3 deg threshold: the linearisation leaves
the spoiler schedule's kink out, and beyond it the iteration crawls.

The law (gains scaled from the truth's own derivatives at the trim, as a pilot knows his
aircraft; rad, rad/s, m, m/s):
  aileron  da = p_ref / b_p + k_phi (phi - phi_ref)                     (bank held, roll rate fed forward)
  rudder   dr = -k_beta beta + k_r (r - g sin(phi) / V)                 (coordinated, yaw damped)
  elevator altitude hold (turns): de = (1/cos(phi) - 1) / n_de + k_q (q - g sin(phi) tan(phi) / V)
                                       + k_h (h - h0) + k_hdot hdot + k_ih int(h - h0)
           alpha tracking (stall approaches): de = (alpha_ref - alpha0) / a_de + k_a (alpha - alpha_ref)
                                       + k_ia int(alpha - alpha_ref)
with b_p the roll rate per aileron, n_de the load factor and a_de the alpha per elevator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..common.physics import G
from ..errors import TsidError
from . import campaign as C

KNOT_S = 1.0                  # s between linearisation points
TOL_RAD = 5e-5                # converged when |law(Y(u)) - u| stays below this everywhere (rad, 0.003 deg)
MAX_ITER = 12
STEP = {"u": 0.05, "v": 0.05, "w": 0.05, "p": 1e-4, "q": 1e-4, "r": 1e-4, "phi": 1e-4, "theta": 1e-4,
        "psi": 1e-4, "h": 0.5, "x": 1.0, "y": 1.0, "eng": 1e-4}
BANDWIDTH = {"phi": 0.8, "h": 0.3}   # rad/s of the pilot's bank and altitude loops
DAMPING_H = 0.8


@dataclass
class Gains:
    """The pilot's gains (rad of surface per unit of the error, SI) and his aircraft knowledge."""

    b_p: float        # roll rate per aileron (rad/s per rad), negative
    k_phi: float
    k_beta: float
    k_r: float
    k_q: float
    n_de: float       # load factor per elevator (1/rad), negative
    k_h: float
    k_hdot: float
    k_ih: float
    a_de: float       # alpha per elevator (rad/rad), negative
    k_a: float
    k_ia: float


def gains(deriv: dict[str, float], v_tas: float, qbar: float, mass: float, geo) -> Gains:
    """Pilot gains from the truth's local derivatives at the trim (per rad, per non-dimensional
    rate) and the condition: V (m/s), qbar (Pa), mass (kg), geometry S b c (m^2, m)."""
    b_p = deriv["Cl_da"] / -deriv["Cl_p"] * 2.0 * v_tas / geo.b
    a_de = -deriv["Cm_de"] / deriv["Cm_alpha"]
    n_de = a_de * deriv["CL_alpha"] * qbar * geo.S / (mass * G)
    wh = BANDWIDTH["h"]
    k_h = wh ** 2 / (G * abs(n_de))
    k_a = 1.0 / abs(a_de)
    return Gains(
        b_p=b_p, k_phi=BANDWIDTH["phi"] / abs(b_p),
        k_beta=0.5 * deriv["Cn_beta"] / abs(deriv["Cn_dr"]),
        k_r=abs(deriv["Cn_r"]) * geo.b / (2.0 * v_tas) / abs(deriv["Cn_dr"]),
        k_q=0.5 * abs(deriv["Cm_q"]) * geo.c / (2.0 * v_tas) / abs(deriv["Cm_de"]),
        n_de=n_de, k_h=k_h, k_hdot=2.0 * DAMPING_H * wh / (G * abs(n_de)), k_ih=0.3 * wh * k_h,
        a_de=a_de, k_a=k_a, k_ia=k_a,
    )


@dataclass
class Piloted:
    """One piloted test: its segment (inputs as scheduled), plan, gains, initial state, trim alpha."""

    name: str
    segment: dict
    plan: C.Plan
    gains: Gains
    x0: np.ndarray
    alpha0: float
    h0: float


def observe(model, theta: np.ndarray, x: np.ndarray, w: np.ndarray) -> dict[str, np.ndarray]:
    """What the pilot sees at states x [nx, M] with exogenous values w [nw, M]: phi, p, q, r, h
    (states), hdot, V, alpha, beta (the truth's air data, gusts included), and the derivatives
    xdot [nx, M]."""
    xdot, out = model.at_points(theta, x.T, w.T, names=("phi", "p", "q", "r", "h", "V", "alpha", "beta", "hdot"))
    out["xdot"] = xdot.T
    return out


def law(o: dict[str, np.ndarray], z: np.ndarray, k: np.ndarray, pl: Piloted) -> tuple[np.ndarray, np.ndarray]:
    """Pilot commands [3 (de, da, dr), M] (rad) and integrator rates [2 (h, alpha), M] for
    observations o, integrator states z [2, M] at sample indices k [M] (module doc)."""
    g, plan = pl.gains, pl.plan
    sphi, cphi = np.sin(o["phi"]), np.cos(o["phi"])
    q_turn = G * sphi * sphi / (cphi * o["V"])
    r_turn = G * sphi / o["V"]
    da = plan.p_ref[k] / g.b_p + g.k_phi * (o["phi"] - plan.phi_ref[k])
    dr = -g.k_beta * o["beta"] + g.k_r * (o["r"] - r_turn)
    if plan.alpha_ref is None:
        eh = o["h"] - pl.h0
        de = (g.k_q * (o["q"] - q_turn) + (1.0 / cphi - 1.0) / g.n_de + g.k_h * eh + g.k_hdot * o["hdot"]
              + g.k_ih * z[0])
        rates = np.stack([eh, np.zeros_like(eh)])
    else:
        ea = o["alpha"] - plan.alpha_ref[k]
        de = (plan.alpha_ref[k] - pl.alpha0) / g.a_de + g.k_a * ea + g.k_ia * z[1]
        rates = np.stack([np.zeros_like(ea), ea])
    return np.stack([de, da, dr]), rates


def surfaces(seg: dict, fb: np.ndarray, dt: float) -> dict:
    """The segment with the pilot's commands fb [3, N] (rad) added through the actuators."""
    out = dict(seg)
    for j, (name, tau) in enumerate((("de", C.TAU_ELEVATOR_S), ("da", C.TAU_AILERON_S), ("dr", C.TAU_RUDDER_S))):
        out[name] = seg[name] + C.first_order(fb[j], dt, tau)
    out["sp_l"], out["sp_r"] = C.spoilers(out["da"], dt)
    return out


def fly(model, theta: np.ndarray, tests: list[Piloted], dt: float):
    """Solve every piloted test's fixed point (module doc); returns (SimResult, Prepared,
    segments as flown, report {iterations, residual_rad, history_rad} of the batch: the largest
    residual over all its tests, rad)."""
    from scipy.linalg import expm

    theta = np.asarray(theta, float)
    n = [seg["t"].size for seg in (p.segment for p in tests)]
    fb = rehearse(model, theta, tests, dt)
    x0 = np.stack([p.x0 for p in tests])[None]
    history = []
    for it in range(1, MAX_ITER + 1):
        segs = [surfaces(p.segment, f, dt) for p, f in zip(tests, fb, strict=True)]
        data = model.prepare(segs, names=[p.name for p in tests])
        res = model.simulate(theta[None, :], data, x0)
        bad = [tests[s].name for s in np.flatnonzero(res.diverged[0])]
        if bad:
            raise TsidError(f"{model.path}: the truth diverged in piloted test(s) {', '.join(bad)}")
        worst, steps = 0.0, []
        for s, p in enumerate(tests):
            x, w = res.x[0, s, : n[s]].T, data.E[s, : n[s]].T
            o = observe(model, theta, x, w)
            k = np.arange(n[s])
            z = np.zeros((2, n[s]))
            u, rates = law(o, z, k, p)
            z = _integrate(rates, dt)
            u, _ = law(o, z, k, p)
            r = u - fb[s]
            worst = max(worst, float(np.max(np.abs(r))))
            steps.append((x, w, z, r))
        history.append(worst)
        if worst < TOL_RAD:
            report = {"iterations": it, "residual_rad": worst, "history_rad": history}
            return res, data, segs, report
        for s, (p, (x, w, z, r)) in enumerate(zip(tests, steps, strict=True)):
            fb[s] = fb[s] + _newton_step(model, theta, p, x, w, z, r, dt, expm)
    raise TsidError(f"{model.path}: the pilot model did not converge in {MAX_ITER} iterations in "
                    f"{', '.join(p.name for p in tests)} (residual {history[-1]:.2e} rad); "
                    "check the manoeuvre (bank, alpha, doublets)")


def rehearse(model, theta: np.ndarray, tests: list[Piloted], dt: float) -> list[np.ndarray]:
    """The pilot's commands [3, N] (rad) of every test flown closed loop with the truth evaluated
    point by point (midpoint rule, inputs held over a step, transit delays at their steady values): the
    starting point of the Newton iteration, close to its solution."""
    exo = model.exo
    S = len(tests)
    N = max(p.segment["t"].size for p in tests)
    iu = [exo.index(c) for c in C.SURFACES]
    isp = [exo.index("sp_l"), exo.index("sp_r")]
    W = np.stack([np.stack([_padded(p.segment[n], N) for n in exo]) for p in tests], axis=2)   # [nw, N, S]
    th = np.broadcast_to(theta, (S, theta.size))
    lag = np.exp(-dt / np.array([C.TAU_ELEVATOR_S, C.TAU_AILERON_S, C.TAU_RUDDER_S]))[:, None]
    x = np.stack([p.x0 for p in tests], axis=1)
    z = np.zeros((2, S))
    act = np.zeros((3, S))
    cmds = np.zeros((3, N, S))

    def deriv(x, w, t):
        return np.ascontiguousarray(model.at_points(th, x.T, w.T, t)[0].T)

    for k in range(N):
        w = W[:, k].copy()
        o = observe(model, theta, x, w)
        cmd = np.empty((3, S))
        rate = np.empty((2, S))
        for s, p in enumerate(tests):
            kk = np.array([min(k, p.segment["t"].size - 1)])
            u, r = law({key: val[s:s + 1] for key, val in o.items() if key != "xdot"}, z[:, s:s + 1], kk, p)
            cmd[:, s], rate[:, s] = u[:, 0], r[:, 0]
        cmds[:, k] = cmd
        act = cmd if k == 0 else lag * act + (1.0 - lag) * cmd
        w[iu] += act
        da = w[iu[1]]
        w[isp[0]] = C.spoiler(np.maximum(da, 0.0) / C.DEG) * C.DEG
        w[isp[1]] = C.spoiler(np.maximum(-da, 0.0) / C.DEG) * C.DEG
        if k == N - 1:
            break
        t = k * dt
        x = x + dt * deriv(x + 0.5 * dt * deriv(x, w, t), w, t + 0.5 * dt)
        z = z + dt * rate
    return [cmds[:, : p.segment["t"].size, s] for s, p in enumerate(tests)]


def _padded(a: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([a, np.full(n - a.size, a[-1])]) if a.size < n else a


def _integrate(rates: np.ndarray, dt: float) -> np.ndarray:
    """Causal running integral (trapezoid) along the last axis, 0 at the first sample."""
    out = np.zeros_like(rates)
    out[:, 1:] = np.cumsum(0.5 * (rates[:, 1:] + rates[:, :-1]), axis=1) * dt
    return out


def _newton_step(model, theta, pl: Piloted, x, w, z, r, dt, expm) -> np.ndarray:
    """Correction du [3, N] of the commands: the residual r through the closed loop linearised
    along the flown trajectory (states x [nx, N], exogenous w [nw, N], integrators z [2, N])."""
    nx, N = x.shape
    knots = np.arange(0, N, max(1, int(round(KNOT_S / dt))))
    K = knots.size
    steps = np.array([STEP.get(s, 1e-4) for s in model.states])
    iu = [model.exo.index(c) for c in C.SURFACES]
    # members per knot: base, +/- each state, +/- each surface
    P = 1 + 2 * nx + 2 * 3
    X = np.repeat(x[:, knots], P, axis=1).reshape(nx, K, P)
    W = np.repeat(w[:, knots], P, axis=1).reshape(w.shape[0], K, P)
    for i in range(nx):
        X[i, :, 1 + 2 * i] += steps[i]
        X[i, :, 2 + 2 * i] -= steps[i]
    hu = 1e-4
    for j, c in enumerate(iu):
        W[c, :, 1 + 2 * nx + 2 * j] += hu
        W[c, :, 2 + 2 * nx + 2 * j] -= hu
    o = observe(model, theta, X.reshape(nx, -1), W.reshape(W.shape[0], -1))
    kk = np.repeat(knots, P)
    zz = np.repeat(z[:, knots], P, axis=1)
    u, rates = law(o, zz, kk, pl)
    f = o["xdot"].reshape(nx, K, P)
    u = u.reshape(3, K, P)
    rates = rates.reshape(2, K, P)
    sx = 2.0 * steps[None, None, :]
    A = (f[:, :, 1:1 + 2 * nx:2] - f[:, :, 2:2 + 2 * nx:2]).transpose(1, 0, 2) / sx      # [K, nx, nx]
    B = (f[:, :, 1 + 2 * nx::2] - f[:, :, 2 + 2 * nx::2]).transpose(1, 0, 2) / (2 * hu)  # [K, nx, 3]
    Lx = (u[:, :, 1:1 + 2 * nx:2] - u[:, :, 2:2 + 2 * nx:2]).transpose(1, 0, 2) / sx     # [K, 3, nx]
    Zx = (rates[:, :, 1:1 + 2 * nx:2] - rates[:, :, 2:2 + 2 * nx:2]).transpose(1, 0, 2) / sx
    g = pl.gains
    Lz = np.zeros((3, 2))
    Lz[0] = (g.k_ih, 0.0) if pl.plan.alpha_ref is None else (0.0, g.k_ia)
    # closed loop: plant states, integrators, actuators (commands du = r + L xi reach the plant through them)
    tau = np.array([C.TAU_ELEVATOR_S, C.TAU_AILERON_S, C.TAU_RUDDER_S])
    m = nx + 2 + 3
    Phi = np.empty((K, m, m))
    Gam = np.empty((K, m, 3))
    L = np.zeros((K, 3, m))
    L[:, :, :nx] = Lx
    L[:, :, nx:nx + 2] = Lz
    for i in range(K):
        big = np.zeros((m + 3, m + 3))
        big[:nx, nx + 2:m] = B[i]
        big[nx:nx + 2, :nx] = Zx[i]
        big[nx + 2:m, :m] = L[i] / tau[:, None]
        big[nx + 2:m, nx + 2:m] -= np.diag(1.0 / tau)
        big[nx + 2:m, m:] = np.diag(1.0 / tau)
        big[:nx, :nx] = A[i]
        E = expm(big * dt)
        Phi[i], Gam[i] = E[:m, :m], E[:m, m:]
    which = np.minimum(np.arange(N) // max(1, int(round(KNOT_S / dt))), K - 1)
    xi = np.zeros(m)
    du = np.empty((3, N))
    for k in range(N):
        i = which[k]
        du[:, k] = r[:, k] + L[i] @ xi
        xi = Phi[i] @ xi + Gam[i] @ r[:, k]
    return du


def report_gains(g: Gains) -> dict[str, float]:
    """The gains for the truth sidecar (SI, rad of surface per unit)."""
    return {k: round(float(v), 8) for k, v in vars(g).items() if math.isfinite(v)}
