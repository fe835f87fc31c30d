"""Aircraft kind: flat-earth rigid-body 6-DoF equations in body axes, built in; the file supplies
geometry, mass properties, engines, wind, aerodynamic coefficient terms and outputs.

States u v w (ground-relative body velocity, m/s), p q r (rad/s), phi theta psi (rad, 3-2-1),
h (m), optionally x y (north, east, m), then the file's extra states. Per derivative call:
wind -> air data (V, alpha, beta, ISA rho/a, Mach, qbar, non-dimensional rates) -> delays ->
[definitions] -> [mass] -> engines -> aero terms (wind or body axes; moments about the moment
reference point, transferred to the c.g.) -> equations of motion -> extra states. Outputs may
also use accelerations, specific force at the c.g., coefficients, and sensors off the c.g.
All quantities SI; conventions in docs/models.md and docs/conventions.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..common import physics as atm
from ..common.expr import Node
from ..common.physics import G
from .compiled import Kernel, wanted
from .spec import (
    AC_AIR,
    AC_DERIV,
    AC_FORCE,
    AC_MASS,
    AC_OUTPUT_ONLY,
    AC_POSITION,
    AC_STATES,
    Sensor,
    Spec,
)
from .statespace import equation_signals
from .system import Builder, Program, System

REQUIRED_FIRST = ("v_tas", "alpha", "theta", "h")
OPTIONAL_FIRST = ("beta", "p", "q", "r", "phi", "psi")
WIND_SLOTS = {"north": "_wn", "east": "_we", "down": "_wd", "u": "_gu", "v": "_gv", "w": "_gw"}
TRIG = ["_sphi", "_cphi", "_sth", "_cth", "_spsi", "_cpsi", "_sa", "_ca", "_wbx", "_wby", "_wbz"]
THRUST = ["_FTx", "_FTy", "_FTz", "_MTx", "_MTy", "_MTz"]


@dataclass
class AircraftInfo:
    """What the Model and trim need to know about a compiled aircraft file."""

    spec: Spec
    states: list[str]
    extra_states: list[str]
    system: System

    def initial_channels(self) -> list[str]:
        init = self.spec.initial
        out = []
        if not {"u", "v", "w"} <= set(init):
            out += ["v_tas", "alpha", "beta"]
        out += [s for s in ("p", "q", "r", "phi", "theta", "psi", "h") if s not in init]
        return out

    def initial_state(self, model, theta: np.ndarray, data) -> np.ndarray:
        """x0 [B, S, nx] from the first samples (or [initial]); adds the wind at t0."""
        B, S = theta.shape[0], data.S
        nx = len(self.states)
        x0 = np.zeros((B, S, nx))
        idx = {s: i for i, s in enumerate(self.states)}
        given = model.options["initial_state"] == "given"

        def val(name, default=None):
            if name in self.spec.initial or given:
                return model.initial_value(name, theta, data)
            if name in OPTIONAL_FIRST or name in ("x", "y"):
                col = data.first.get(name, np.full(S, np.nan))
                return np.broadcast_to(np.where(np.isnan(col), 0.0, col), (B, S))
            return model.initial_value(name, theta, data)

        for s in ("p", "q", "r", "phi", "theta", "psi", "h") + (("x", "y") if "x" in idx else ()):
            x0[:, :, idx[s]] = val(s)
        air = {"u", "v", "w"} - set(self.spec.initial)
        if air and not given:
            V, a, b = val("v_tas"), val("alpha"), val("beta")
            uvw = {"u": V * np.cos(a) * np.cos(b), "v": V * np.sin(b), "w": V * np.sin(a) * np.cos(b)}
        else:
            uvw = {}
        for s in ("u", "v", "w"):
            x0[:, :, idx[s]] = uvw[s] if s in uvw else val(s)
        for s in self.extra_states:
            x0[:, :, idx[s]] = val(s)
        if self.spec.aircraft.wind and uvw:
            M = B * S
            xm = x0.reshape(M, nx).T.copy()
            seg = np.tile(np.arange(S), B)
            self.add_wind(np.repeat(theta, S, axis=0), xm, data.E[seg, 0, :].T, which=tuple(uvw))
            for s in uvw:
                x0[:, :, idx[s]] = xm[idx[s]].reshape(B, S)
        return x0

    def add_wind(self, thetaM: np.ndarray, x: np.ndarray, w: np.ndarray, t: float = 0.0,
                 overrides: dict | None = None, which: tuple[str, ...] = ("u", "v", "w")) -> None:
        """Air-relative -> ground-relative body velocity, in place: the states `which` of
        x [nx, M] (m/s) get the [wind] velocity in body axes added, evaluated at x's attitude and
        altitude with parameters thetaM [M, P], exogenous values w [nw, M] at time t (s)."""
        if not self.spec.aircraft.wind:
            return
        M = thetaM.shape[0]
        v = self.system.point(thetaM, x, w, t, overrides)
        slot = self.system.slot
        for s, k in (("u", "_wbx"), ("v", "_wby"), ("w", "_wbz")):
            if s in which:
                x[self.states.index(s)] += np.broadcast_to(v[slot[k]], (M,))


def build_aircraft(spec: Spec) -> tuple[System, list[str], AircraftInfo]:
    ac = spec.aircraft
    position = spec.options["position"]
    rigid = AC_STATES + (AC_POSITION if position else [])
    extra_states = list(spec.states)
    states = rigid + extra_states
    exprs: list[Node] = list(spec.states.values()) + list(spec.definitions.values())
    exprs += [e for e in spec.outputs.values() if isinstance(e, Node)]
    exprs += list(ac.mass.values()) + [e.thrust for e in ac.engines] + list(ac.wind.values())
    exprs += [n for terms in ac.aero.values() for n in terms.values()]
    exo = list(spec.inputs) + equation_signals(spec, exprs) + list(spec.references)
    consts = {"S": ac.S, "b": ac.b, "c": ac.c, "g": G}
    coefs = ["CL", "CD", "CY", "CX", "CZ", "Cl", "Cm", "Cn"]
    term_names = [f"{c}.{t}" for c, terms in ac.aero.items() for t in terms]
    dyn = [n for n in AC_AIR if n not in consts] + AC_MASS + AC_FORCE + AC_DERIV + AC_OUTPUT_ONLY
    dyn += ["_X"] + TRIG + THRUST + INERTIA + ["_T_isa", "_dx", "_dy", "_dz"] + term_names
    b = Builder(spec, consts, states, exo, dyn)
    sl = b.slot

    wind = Program()
    for k, e in ac.wind.items():
        wind.add(b.add(WIND_SLOTS[k]), b.closure(e, f"{spec.path}: [wind] {k}"))
    air = Program()
    air.add(None, _air_step(sl, ac, bool(ac.wind), position or bool(ac.wind)))
    defs = Program()
    b.definitions(defs)
    mass = Program()
    known: dict[str, float | None] = {}        # mass property -> number when fixed in the file
    kinds = []
    for k, e in ac.mass.items():
        node = b.prep(e, f"{spec.path}: [mass] {k}")
        known[k] = node.value if node.op == "num" else None
        kinds.append(_place(b, mass, k, node))
    b.static.add(None, b.override_hook())
    b.exo_prog.add(None, b.override_hook())
    inertia = _inertia_step(sl, known)
    if all(x == "static" for x in kinds):
        b.static.add(None, inertia)
    elif all(x in ("static", "exo") for x in kinds):
        b.add_exo(None, inertia, outputs=INERTIA)
    else:
        mass.add(None, inertia)
    mass.add(None, _mass_step(sl, ac, known))
    engines = Program()
    tkinds = [_place(b, engines, f"_T{i}", b.prep(e.thrust, f"{spec.path}: [[engines]] #{i + 1} thrust"))
              for i, e in enumerate(ac.engines)]
    cg_kinds = [x for k, x in zip(ac.mass, kinds, strict=True) if k in ("x_cg", "y_cg", "z_cg")]
    thrust = _thrust_step(sl, ac, known)
    if all(x in ("static", "exo") for x in tkinds + cg_kinds):
        b.add_exo(None, thrust, outputs=THRUST + ["thrust_total"])
    else:
        engines.add(None, thrust)
    aero = Program()
    for coef, terms in ac.aero.items():
        for t, e in terms.items():
            aero.add(sl[f"{coef}.{t}"], b.closure(e, f"{spec.path}: [aero.{coef}] {t}"))
    dslots = [sl[n] for n in ("udot", "vdot", "wdot", "pdot", "qdot", "rdot", "phidot", "thetadot",
                               "psidot", "hdot")]
    if position:
        dslots += [b.add("_xdot"), b.add("_ydot")]
    aero.add(None, _eom_step(sl, ac, position, known, bool(ac.engines)))
    extra = Program()
    for s, e in spec.states.items():
        d = b.add(f"_dx_{s}")
        extra.add(d, b.closure(e, f"{spec.path}: [states] {s}"))
        dslots.append(d)
    outs = Program()
    outs.add(None, _derived_step(sl))
    yslots = []
    for k, e in spec.outputs.items():
        y = b.add(f"_y_{k}")
        if isinstance(e, Sensor):
            outs.add(y, _sensor(sl, e))
        else:
            outs.add(y, b.closure(e, f"{spec.path}: [outputs] {k}"))
        yslots.append(y)
    delays = Program()
    b.state_delay_steps(delays)

    deriv = Program()
    deriv.steps = (wind.steps + air.steps + delays.steps + defs.steps + mass.steps + engines.steps
                   + aero.steps + extra.steps)
    variables = ["V", "alpha", "beta", "qbar", "mach", "rho", "m_ac", "x_cg", "x_cg_mac", "I_xx",
                 "I_yy", "I_zz", "thrust_total", "ax_cg", "ay_cg", "az_cg", "pdot", "qdot", "rdot"]
    extras = {
        "coefficients": {n: sl[n] for n in coefs + term_names},
        "definitions": {n: sl[n] for n in list(spec.definitions) + variables},
    }
    system = System(b, deriv, outs, dslots, yslots, extras, spec.options["method"],
                    spec.options["input_hold"], stacked=sl["_X"])
    system.codegen = {"known": known}              # what compiled.py's generator needs
    if wanted(spec):
        system.kernel = Kernel(spec, system)
    return system, exo, AircraftInfo(spec, states, extra_states, system)


INERTIA = ["_c1", "_c2", "_c3", "_c4", "_c5", "_c6", "_c7", "_c8", "_c9"]


def _place(b: Builder, prog: Program, name: str, node: Node) -> str:
    """Compute slot `name` from `node` once per simulation (static), once for all samples before
    the loop (exo: data-only), or at every stage (dynamic: added to prog)."""
    fn = b.build(node)
    if b.is_static(node):
        b.static.add(b.add(name), fn)
        b.static_names.add(name)
        return "static"
    if b.is_exo(node):
        b.add_exo(name, fn, node=node)
        return "exo"
    prog.add(b.add(name), fn)
    return "dynamic"


def _k(x: float) -> np.ndarray:
    """A build-time number as a 0-d array (numpy combines those with arrays fastest)."""
    return np.array(float(x))


def _add(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return a + b


def _sub(a, b):
    if b is None:
        return a
    if a is None:
        return -b
    return a - b


def _mul(a, b):
    if a is None or b is None:
        return None
    return a * b


def _air_step(sl: dict[str, int], ac, has_wind: bool, need_psi: bool):
    """Wind -> air-relative velocity, V, alpha, beta, ISA, Mach, qbar, non-dimensional rates."""
    iX, ih = sl["_X"], sl["h"]
    u_air, v_air, w_air, iV, ialpha, ibeta = (sl[n] for n in ("u_air", "v_air", "w_air", "V", "alpha", "beta"))
    iT, ip_air, irho, ia, imach, iqbar = (sl[n] for n in ("T_air", "p_air", "rho", "a_sound", "mach", "qbar"))
    iph, iqh, irh = sl["p_hat"], sl["q_hat"], sl["r_hat"]
    isphi, icphi, isth, icth, ispsi, icpsi, isa_, ica = (sl[n] for n in TRIG[:8])
    iwb = (sl["_wbx"], sl["_wby"], sl["_wbz"])
    wsl = [sl.get(WIND_SLOTS[k]) for k in ("north", "east", "down", "u", "v", "w")]
    rates = np.array([0.5 * ac.b, 0.5 * ac.c, 0.5 * ac.b])
    one, half = _k(1.0), _k(0.5)
    # ISA as in atmosphere.isa, written out to keep the number of array operations small
    T0, lapse, h11 = _k(atm.T0), _k(atm.LAPSE), _k(atm.H_TROPO)
    inv_T0, P0, expo = _k(1 / atm.T0), _k(atm.P0), _k(atm.EXP_TROPO)
    inv_R, gR = _k(1 / atm.R_AIR), _k(atm.GAMMA * atm.R_AIR)
    strat = _k(-atm.G0 / (atm.R_AIR * atm.T11))

    def step(v):
        x = v[iX]
        att_s = np.sin(x[6:9] if need_psi else x[6:8])
        att_c = np.cos(x[6:9] if need_psi else x[6:8])
        sphi, sth, cphi, cth = att_s[0], att_s[1], att_c[0], att_c[1]
        ua, va, wa = x[0], x[1], x[2]
        if has_wind:
            spsi, cpsi = att_s[2], att_c[2]
            wn, we, wd, gu, gv, gw = (0.0 if s is None else v[s] for s in wsl)
            wbx = cth * cpsi * wn + cth * spsi * we - sth * wd + gu
            wby = ((sphi * sth * cpsi - cphi * spsi) * wn + (sphi * sth * spsi + cphi * cpsi) * we
                   + sphi * cth * wd + gv)
            wbz = ((cphi * sth * cpsi + sphi * spsi) * wn + (cphi * sth * spsi - sphi * cpsi) * we
                   + cphi * cth * wd + gw)
            ua, va, wa = ua - wbx, va - wby, wa - wbz
            v[iwb[0]], v[iwb[1]], v[iwb[2]] = wbx, wby, wbz
        if need_psi:
            v[ispsi], v[icpsi] = att_s[2], att_c[2]
        uw2 = ua * ua + wa * wa
        V2 = uw2 + va * va
        V = np.sqrt(V2)
        inv = one / V
        vxz = np.sqrt(uw2)
        h = v[ih]
        hmax = np.max(h)
        T = T0 - lapse * np.minimum(h, h11)
        p_air = P0 * (T * inv_T0) ** expo
        if hmax > atm.H_TROPO:
            p_air = p_air * np.exp(strat * np.maximum(h - h11, 0.0))
        rho = p_air * inv_R / T
        a = np.sqrt(gR * T)
        hats = x[3:6] * inv * rates.reshape((3,) + (1,) * (x.ndim - 1))
        v[u_air], v[v_air], v[w_air], v[iV] = ua, va, wa, V
        v[ialpha] = np.arctan2(wa, ua)
        v[ibeta] = np.arcsin(va * inv)
        v[iT], v[ip_air], v[irho], v[ia] = T, p_air, rho, a
        v[imach] = V / a
        v[iqbar] = half * rho * V2
        v[iph], v[iqh], v[irh] = hats[0], hats[1], hats[2]
        v[isphi], v[icphi], v[isth], v[icth] = sphi, cphi, sth, cth
        v[isa_], v[ica] = wa / vxz, ua / vxz
    return step


def _inertia_step(sl, known):
    """Stevens-Lewis inertia coefficients c1..c9 from Ixx, Iyy, Izz, Ixz (kg m^2)."""
    ixx, iyy, izz, ixz = sl["I_xx"], sl["I_yy"], sl["I_zz"], sl["I_xz"]
    out = [sl[n] for n in INERTIA]
    xz_zero = known.get("I_xz") == 0.0

    def step(v):
        Ixx, Iyy, Izz = v[ixx], v[iyy], v[izz]
        if xz_zero:
            c = ((Iyy - Izz) / Ixx, 0.0, 1.0 / Ixx, 0.0, (Izz - Ixx) / Iyy, 0.0, 1.0 / Iyy,
                 (Ixx - Iyy) / Izz, 1.0 / Izz)
        else:
            Ixz = v[ixz]
            gam = Ixx * Izz - Ixz * Ixz
            c = (((Iyy - Izz) * Izz - Ixz * Ixz) / gam, (Ixx - Iyy + Izz) * Ixz / gam, Izz / gam,
                 Ixz / gam, (Izz - Ixx) / Iyy, Ixz / Iyy, 1.0 / Iyy,
                 (Ixx * (Ixx - Iyy) + Ixz * Ixz) / gam, Ixx / gam)
        for s, x in zip(out, c, strict=True):
            v[s] = np.asarray(x, dtype=float)
    return step


def _mass_step(sl, ac, known):
    """Overrides (trim), % MAC, and the moment-reference arm d = r_mrp - r_cg (m)."""
    ctx, imac = sl["_ctx"], sl["x_cg_mac"]
    icg = (sl["x_cg"], sl["y_cg"], sl["z_cg"])
    idd = (sl["_dx"], sl["_dy"], sl["_dz"])
    le, inv_c = _k(ac.x_mac_le), _k(100.0 / ac.c)
    fixed = [known.get(k) for k in ("x_cg", "y_cg", "z_cg")]
    arm = [None if f is None else (None if ac.mrp[i] - f == 0.0 else _k(ac.mrp[i] - f))
           for i, f in enumerate(fixed)]
    mrp = [_k(x) for x in ac.mrp]

    def step(v):
        ov = v[ctx].overrides
        for s, val in ov:
            v[s] = val
        v[imac] = (le - v[icg[0]]) * inv_c
        for i in range(3):
            if fixed[i] is not None and not ov:
                v[idd[i]] = arm[i]
            else:
                v[idd[i]] = mrp[i] - v[icg[i]]
    return step


def thrust_geometry(ac, known):
    """The engines' thrust directions dirs [n, 3], whether all are the same, whether the c.g. is
    fixed in the file (then moments per newton kvec [n, 3] are about it, else about the datum),
    and the c.g. the arms were taken from (m; 0 when not fixed)."""
    dirs = np.array([(np.cos(e.incline) * np.cos(e.toe), np.cos(e.incline) * np.sin(e.toe),
                      -np.sin(e.incline)) for e in ac.engines]).reshape(-1, 3)
    pos = np.array([e.position for e in ac.engines]).reshape(-1, 3)
    same = bool(len(ac.engines)) and bool(np.all(dirs == dirs[0]))
    cg_known = [known.get(k) for k in ("x_cg", "y_cg", "z_cg")]
    fixed_cg = all(c is not None for c in cg_known)
    # moment arms about the c.g. when it is fixed in the file, else about the datum
    arm = pos - (np.array(cg_known, dtype=float) if fixed_cg else 0.0)
    kvec = np.cross(arm, dirs)                        # moment per newton of each engine
    return dirs, same, fixed_cg, kvec, [c if fixed_cg else 0.0 for c in cg_known]


def _thrust_step(sl, ac, known):
    """Total thrust force (N) and moment about the c.g. (N m), body axes."""
    ts = [sl[f"_T{i}"] for i in range(len(ac.engines))]
    dirs, same, fixed_cg, kvec, cg_base = thrust_geometry(ac, known)
    fcoef = [[_k(d[j]) for d in dirs] if np.any(dirs[:, j] != 0) else None for j in range(3)]
    mcoef = [[(i, _k(kvec[i, j])) for i in range(len(ts)) if kvec[i, j] != 0] for j in range(3)]
    icg = (sl["x_cg"], sl["y_cg"], sl["z_cg"])
    base = [_k(c) for c in cg_base]
    ixyz = [sl[n] for n in THRUST]
    itot = sl["thrust_total"]
    ictx = sl["_ctx"]
    zero = _k(0.0)

    def step(v):
        T = [v[s] for s in ts]
        if not T:
            for s in ixyz:
                v[s] = zero
            v[itot] = zero
            return
        tot = T[0]
        for x in T[1:]:
            tot = tot + x
        F = []
        for j in range(3):
            if fcoef[j] is None:
                F.append(zero)
            elif same:
                F.append(tot * fcoef[j][0])
            else:
                acc = T[0] * fcoef[j][0]
                for Ti, c in zip(T[1:], fcoef[j][1:], strict=True):
                    acc = acc + Ti * c
                F.append(acc)
        Mv = []
        for j in range(3):
            acc = zero
            for i, c in mcoef[j]:
                acc = T[i] * c if acc is zero else acc + T[i] * c
            Mv.append(acc)
        if not fixed_cg or v[ictx].overrides:         # M_cg = M_ref - (r_cg - r_ref) x F
            xc, yc, zc = (v[icg[i]] - base[i] for i in range(3))
            Mv[0] = Mv[0] - (yc * F[2] - zc * F[1])
            Mv[1] = Mv[1] - (zc * F[0] - xc * F[2])
            Mv[2] = Mv[2] - (xc * F[1] - yc * F[0])
        v[ixyz[0]], v[ixyz[1]], v[ixyz[2]] = F
        v[ixyz[3]], v[ixyz[4]], v[ixyz[5]] = Mv
        v[itot] = tot
    return step


def _eom_step(sl, ac, position: bool, known, engines: bool):
    """Coefficients -> forces and moments about the c.g. -> state derivatives (body axes).

    Terms known to vanish at build time (no side force, c.g. on a reference axis, Ixz = 0, no
    side thrust) are left out, so the common cases cost fewer array operations."""
    terms = {c: [sl[f"{c}.{t}"] for t in ts] for c, ts in ac.aero.items() if ts}
    wind_axes = ac.axes == "wind"
    S, b, c = _k(ac.S), _k(ac.b), _k(ac.c)
    g, one, zero = _k(G), _k(1.0), _k(0.0)
    I = {k: sl[k] for k in sl}
    iC = [sl[k] for k in ("CL", "CD", "CY", "CX", "CZ", "Cl", "Cm", "Cn")]
    ic = [sl[n] for n in INERTIA]
    fixed = [known.get(k) for k in ("x_cg", "y_cg", "z_cg")]
    arm_zero = [ac.moments == "cg" or (f is not None and ac.mrp[i] - f == 0.0) for i, f in enumerate(fixed)]
    has_side = "CY" in terms
    toe = any(e.toe != 0.0 for e in ac.engines)
    xz = known.get("I_xz") != 0.0
    ix_, iy_, iz_ = I["_dx"], I["_dy"], I["_dz"]
    iFx, iFy, iFz, iMx, iMy, iMz = (sl[n] for n in THRUST)
    outs = [I[k] for k in ("X", "Y", "Z", "ax_cg", "ay_cg", "az_cg", "udot", "vdot", "wdot",
                           "pdot", "qdot", "rdot", "phidot", "thetadot", "psidot", "hdot")]
    iX, isa_, ica_, iq, im = I["_X"], I["_sa"], I["_ca"], I["qbar"], I["m_ac"]
    isphi, icphi, isth, icth = I["_sphi"], I["_cphi"], I["_sth"], I["_cth"]
    ispsi, icpsi = I["_spsi"], I["_cpsi"]
    ixd, iyd = (sl["_xdot"], sl["_ydot"]) if position else (None, None)

    def total(v, name):
        ss = terms.get(name)
        if ss is None:
            return zero
        out = v[ss[0]]
        for s in ss[1:]:
            out = out + v[s]
        return out

    def step(v):
        sa, ca = v[isa_], v[ica_]
        if wind_axes:
            CL, CD = total(v, "CL"), total(v, "CD")
            CX = CL * sa - CD * ca
            CZ = -(CL * ca + CD * sa)
        else:
            CX, CZ = total(v, "CX"), total(v, "CZ")
            CL = CX * sa - CZ * ca
            CD = -(CX * ca + CZ * sa)
        CY, Cl, Cm, Cn = total(v, "CY"), total(v, "Cl"), total(v, "Cm"), total(v, "Cn")
        for s, val in zip(iC, (CL, CD, CY, CX, CZ, Cl, Cm, Cn), strict=True):
            v[s] = val
        qS = v[iq] * S
        Xa, Za = qS * CX, qS * CZ
        Ya = qS * CY if has_side else zero
        qSb = qS * b
        L, M, N = qSb * Cl, qS * c * Cm, qSb * Cn
        if not arm_zero[0]:
            dx = v[ix_]
            M = M - dx * Za
            if has_side:
                N = N + dx * Ya
        if not arm_zero[1]:
            dy = v[iy_]
            L = L + dy * Za
            N = N - dy * Xa
        if not arm_zero[2]:
            dz = v[iz_]
            M = M + dz * Xa
            if has_side:
                L = L - dz * Ya
        X, Y, Z = Xa, Ya, Za
        if engines:
            X, Z = X + v[iFx], Z + v[iFz]
            if toe:
                Y = Y + v[iFy]
            L, M, N = L + v[iMx], M + v[iMy], N + v[iMz]
        inv_m = one / v[im]
        ax, ay, az = X * inv_m, Y * inv_m, Z * inv_m
        x = v[iX]
        u, vv, w, p, q, r = x[0], x[1], x[2], x[3], x[4], x[5]
        sphi, cphi, sth, cth = v[isphi], v[icphi], v[isth], v[icth]
        gcth = g * cth
        udot = r * vv - q * w + ax - g * sth
        vdot = p * w - r * u + ay + gcth * sphi
        wdot = q * u - p * vv + az + gcth * cphi
        c1, c2, c3, c4, c5, c6, c7, c8, c9 = (v[s] for s in ic)
        qr, pq = q * r, p * q
        if xz:
            pdot = c1 * qr + c2 * pq + c3 * L + c4 * N
            qdot = c5 * p * r - c6 * (p * p - r * r) + c7 * M
            rdot = c8 * pq - c2 * qr + c4 * L + c9 * N
        else:
            pdot = c1 * qr + c3 * L
            qdot = c5 * p * r + c7 * M
            rdot = c8 * pq + c9 * N
        qs_rc = q * sphi + r * cphi
        inv_cth = one / cth
        vals = (X, Y, Z, ax, ay, az, udot, vdot, wdot, pdot, qdot, rdot, p + qs_rc * sth * inv_cth,
                q * cphi - r * sphi, qs_rc * inv_cth, u * sth - (vv * sphi + w * cphi) * cth)
        for s, val in zip(outs, vals, strict=True):
            v[s] = val
        if position:
            spsi, cpsi = v[ispsi], v[icpsi]
            v[ixd] = (cth * cpsi * u + (sphi * sth * cpsi - cphi * spsi) * vv
                      + (cphi * sth * cpsi + sphi * spsi) * w)
            v[iyd] = (cth * spsi * u + (sphi * sth * spsi + cphi * cpsi) * vv
                      + (cphi * sth * spsi - sphi * cpsi) * w)
    return step


def _derived_step(sl):
    iua, iwa, iud, iwd, iad = sl["u_air"], sl["w_air"], sl["udot"], sl["wdot"], sl["alpha_dot"]

    def step(v):
        ua, wa = v[iua], v[iwa]
        v[iad] = (ua * v[iwd] - wa * v[iud]) / (ua * ua + wa * wa)
    return step


def _sensor(sl, sensor: Sensor):
    px, py, pz = sensor.at
    n = {k: sl[k] for k in ("x_cg", "y_cg", "z_cg", "p", "q", "r", "pdot", "qdot", "rdot", "ax_cg",
                            "ay_cg", "az_cg", "u_air", "v_air", "w_air")}
    quantity = sensor.quantity

    def f(v):
        dx, dy, dz = px - v[n["x_cg"]], py - v[n["y_cg"]], pz - v[n["z_cg"]]
        p, q, r = v[n["p"]], v[n["q"]], v[n["r"]]
        wx, wy, wz = q * dz - r * dy, r * dx - p * dz, p * dy - q * dx      # omega x d
        if quantity in ("ax", "ay", "az"):
            pd, qd, rd = v[n["pdot"]], v[n["qdot"]], v[n["rdot"]]
            if quantity == "ax":
                return v[n["ax_cg"]] + qd * dz - rd * dy + q * wz - r * wy
            if quantity == "ay":
                return v[n["ay_cg"]] + rd * dx - pd * dz + r * wx - p * wz
            return v[n["az_cg"]] + pd * dy - qd * dx + p * wy - q * wx
        ul, vl, wl = v[n["u_air"]] + wx, v[n["v_air"]] + wy, v[n["w_air"]] + wz
        if quantity == "alpha":
            return np.arctan2(wl, ul)
        V = np.sqrt(ul * ul + vl * vl + wl * wl)
        if quantity == "beta":
            return np.arcsin(vl / V)
        return V
    return f
