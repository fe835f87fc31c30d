"""Reduced-order aircraft form (kind = "aircraft" with `options.integrate`): the rigid-body
equations of the chosen motion variables, every other motion variable held to its measurement.

Motion variables: V (m/s), alpha, beta (rad, air-relative: there is no wind in this form),
p q r (rad/s), phi theta psi (rad, 3-2-1), h (m). The integrated ones are the states, in the order
of `integrate`, then the file's extra states; the others come from `[measured]` (default: the
channel of the same name, V from v_tas). Per derivative call: motion -> trigonometry, body
velocity (u, v, w = V (cos a cos b, sin b, sin a cos b)), non-dimensional rates, air data (ISA at
h, or `air_data = "measured"`: qbar, rho, Mach from their channels) -> delays -> [definitions] ->
[mass] -> engines -> aero terms -> specific force (m/s^2) along the stability axes x_s (the air
velocity's projection on the body x-z plane), body y and z_s: modelled coefficients plus thrust,
or, for the force coefficients in `[aero] measured`, the measured specific force at the c.g.
(ax_cg, az_cg rotated by alpha; ay_cg) -> moments about the c.g. -> the exact derivatives:

    Vdot      = cos(beta) (A_xs + g_xs) + sin(beta) (A_y + g_y)
    alpha_dot = q - tan(beta) (p cos(alpha) + r sin(alpha)) + (A_zs + g_zs) / (V cos(beta))
    beta_dot  = p sin(alpha) - r cos(alpha) + (cos(beta) (A_y + g_y) - sin(beta) (A_xs + g_xs)) / V
    pdot, qdot, rdot: the inertia-coupled moment equations of the full form
    phidot, thetadot, psidot: Euler kinematics; hdot = u sin(theta) - (v sin(phi) + w cos(phi)) cos(theta)

with g_xs, g_y, g_zs the components of gravity (9.80665 m/s^2) along those axes. Every built-in is
compiled from an expression through the `Builder`, so the parts that depend on measured data only
are computed once for all samples, like the file's own data-only expressions; the built-ins that
no state equation needs are computed with the outputs (those the outputs read) or on demand
(`System.derived`: points, detail histories).
"""

from __future__ import annotations

import math

import numpy as np

from ..common.expr import Node, fold, name, names, num, parse, substitute
from ..common.physics import EXP_TROPO, GAMMA, H_TROPO, LAPSE, P0, R_AIR, T0, T11, G
from ..errors import TsidError
from .aircraft import _sensor
from .compiled import Kernel, wanted
from .spec import (
    AC_FORCE,
    AC_MASS,
    DERIV_OF,
    MOTION,
    MOTION_CHANNEL,
    RO_AIR,
    RO_DERIV,
    Sensor,
    Spec,
)
from .system import Builder, Program, System

SPECIFIC_FORCE = {"ax_cg": "_mf_x", "ay_cg": "_mf_y", "az_cg": "_mf_z"}
COEFS = ["CL", "CD", "CY", "CX", "CZ", "Cl", "Cm", "Cn"]
VARIABLES = ["V", "alpha", "beta", "qbar", "mach", "rho", "m_ac", "x_cg", "x_cg_mac", "I_xx", "I_yy", "I_zz",
             "thrust_total", "ax_cg", "ay_cg", "az_cg", "pdot", "qdot", "rdot"]


class ReducedInfo:
    """What the Model and trim need to know about a compiled reduced-order file."""

    reduced = True

    def __init__(self, spec: Spec, states: list[str], system: System):
        self.spec = spec
        self.integrate = list(spec.aircraft.integrate)
        self.states = states
        self.extra_states = list(spec.states)
        self.system = system

    def initial_channels(self) -> list[str]:
        return [MOTION_CHANNEL.get(s, s) for s in self.integrate if s not in self.spec.initial]

    def initial_state(self, model, theta: np.ndarray, data) -> np.ndarray:
        """x0 [B, S, nx]: each integrated variable from its channel's first sample (or
        [initial]), the extra states from [initial] or their channels."""
        B, S = theta.shape[0], data.S
        x0 = np.zeros((B, S, len(self.states)))
        given = model.options["initial_state"] == "given"
        for j, s in enumerate(self.states):
            ch = MOTION_CHANNEL.get(s, s)
            if s in self.spec.initial or given or s in self.extra_states:
                x0[:, :, j] = model.initial_value(s, theta, data)
                continue
            col = data.first.get(ch)
            if col is None or np.isnan(col).any():
                i = 0 if col is None else int(np.argmax(np.isnan(col)))
                raise TsidError(f"{data.names[i]}: missing channel '{ch}' for the initial value of '{s}' "
                                f"(options.initial_state = '{model.options['initial_state']}'; pass x0, or give "
                                "an [initial] entry)")
            x0[:, :, j] = col[None, :]
        return x0

    def add_wind(self, *args, **kwargs) -> None:
        """No wind in the reduced-order form (the motion is air-relative)."""


def _closure(roots: set[str], deps: dict[str, set[str]]) -> set[str]:
    """The built-ins in `deps` that `roots` read, directly or through other built-ins."""
    out: set[str] = set()
    stack = [n for n in roots if n in deps]
    while stack:
        n = stack.pop()
        if n not in out:
            out.add(n)
            stack += [m for m in deps[n] if m in deps and m not in out]
    return out


def _node(text: str) -> Node:
    """An engine expression: names spelt 'i_x' are the internal slots '_x'."""
    node = parse(text, "reduced-order form")
    return substitute(node, lambda n: name("_" + n.value[2:]) if n.op == "name" and n.value.startswith("i_")
                      else None)


def _sum(nodes: list[Node]) -> Node:
    if not nodes:
        return num(0.0)
    out = nodes[0]
    for n in nodes[1:]:
        out = Node("add", (out, n))
    return out


def build_reduced(spec: Spec) -> tuple[System, list[str], ReducedInfo]:
    ac = spec.aircraft
    integ = list(ac.integrate)
    states = integ + list(spec.states)
    builtin = set(MOTION + RO_AIR + AC_MASS + AC_FORCE + RO_DERIV)
    params = {p.name for p in spec.parameters}

    # exogenous data: inputs, signals the file's expressions read, references, then the channels
    # of the engine's measured inputs (private slots where a channel's name is a built-in's)
    user_nodes = [*spec.definitions.values(), *spec.states.values(), *ac.mass.values(),
                  *(e.thrust for e in ac.engines), *(n for t in ac.aero.values() for n in t.values()),
                  *(o for o in spec.outputs.values() if isinstance(o, Node))]
    taken = builtin | set(spec.states) | set(spec.inputs) | set(spec.definitions) | params
    taken |= set(spec.constants) | set(spec.references) | {"t"}
    user_sig: list[str] = []
    for e in user_nodes:
        for n in sorted(names(e)):
            if n not in taken and n in spec.signals and n not in user_sig:
                user_sig.append(n)
    exo = list(spec.inputs) + user_sig + list(spec.references)
    slots = list(exo)
    chan_slot = {c: c for c in user_sig}
    for node in ac.measured.values():
        for m in sorted(names(node)):
            if m in params or m in spec.constants or m == "t" or m in chan_slot:
                continue
            chan_slot[m] = f"_m_{m}" if m in builtin else m
            exo.append(m)
            slots.append(chan_slot[m])

    def measured(key: str) -> Node:
        return substitute(ac.measured[key], lambda n: name(chan_slot[n.value])
                          if n.op == "name" and n.value in chan_slot else None)

    consts = {"S": ac.S, "b": ac.b, "c": ac.c, "g": G}
    b = Builder(spec, consts, states, slots, [])
    gen = _equations(spec, measured)
    for n, _ in gen:
        b.add(n)
        b.state_like.add(n)       # delays of built-ins keep a history (they are not recorded data)
    for n in AC_MASS:
        b.add(n)
        b.state_like.add(n)
    term_names = [f"{c}.{t}" for c, terms in ac.aero.items() for t in terms]
    for n in term_names:
        b.add(n)

    # which built-ins the state equations need (the rest are computed with the outputs)
    deps = {n: names(e) for n, e in gen}
    roots = {DERIV_OF[v] for v in integ}
    for e in [*spec.definitions.values(), *spec.states.values(), *ac.mass.values(),
              *(e.thrust for e in ac.engines), *(n for t in ac.aero.values() for n in t.values())]:
        roots |= names(e)
    needed = _closure(roots, deps)
    out_roots = {"x_cg", "y_cg", "z_cg", "p", "q", "r", "pdot", "qdot", "rdot", "ax_cg", "ay_cg", "az_cg",
                 "u_air", "v_air", "w_air"} if any(isinstance(o, Sensor) for o in spec.outputs.values()) else set()
    for o in spec.outputs.values():
        if isinstance(o, Node):
            out_roots |= names(o)
    for_outputs = _closure(out_roots, deps) - needed

    reads: set[str] = {DERIV_OF[v] for v in integ}     # names the stage programs read

    def put(prog: Program, tail: Program, n: str, node: Node, where: str, always: bool = False) -> None:
        if not always and n not in needed:      # computed with the outputs, or on demand: no hoisting
            node = fold(substitute(node, b.const_sub))
            fn = b.build(node)
            if b.is_static(node):
                b.static.add(b.slot[n], fn)
                b.static_names.add(n)
            else:
                (tail if n in for_outputs else derived).add(b.slot[n], fn)
                reads.update(names(node))
            return
        node = b.prep(node, where)
        fn = b.build(node)
        if b.is_static(node):
            b.static.add(b.slot[n], fn)
            b.static_names.add(n)
        elif b.is_exo(node):
            b.add_exo(n, fn, node=node)
        else:
            prog.add(b.slot[n], fn)
            reads.update(names(node))

    where = f"{spec.path}: reduced-order equations"
    split = {n: i for i, (n, _) in enumerate(gen)}
    first_mass = split["x_cg_mac"]
    motion, tail_gen, derived = Program(), Program(), Program()
    for n, e in gen[:first_mass]:
        put(motion, tail_gen, n, e, where)
    defs = Program()
    b.definitions(defs)
    mass = Program()
    for k, e in ac.mass.items():
        put(mass, tail_gen, k, e, f"{spec.path}: [mass] {k}", always=True)
    b.static.add(None, b.override_hook())
    b.exo_prog.add(None, b.override_hook())
    mass.add(None, b.override_hook())
    forces = Program()
    for i, e in enumerate(ac.engines):
        n = f"_T{i}"
        b.add(n)
        put(forces, tail_gen, n, e.thrust, f"{spec.path}: [[engines]] #{i + 1} thrust", always=True)
    for coef, terms in ac.aero.items():
        for t, e in terms.items():
            put(forces, tail_gen, f"{coef}.{t}", e, f"{spec.path}: [aero.{coef}] {t}", always=True)
    for n, e in gen[first_mass:]:
        put(forces, tail_gen, n, e, where)
    extra = Program()
    dslots = [b.slot[DERIV_OF[v]] for v in integ]
    for s, e in spec.states.items():
        d = b.add(f"_dx_{s}")
        node = b.prep(e, f"{spec.path}: [states] {s}")
        extra.add(d, b.build(node))
        reads.update(names(node))
        dslots.append(d)
    outs = Program()
    outs.steps = list(tail_gen.steps)
    yslots = []
    for k, e in spec.outputs.items():
        y = b.add(f"_y_{k}")
        if isinstance(e, Sensor):
            outs.add(y, _sensor(b.slot, e))
            reads.update(out_roots)
        else:
            node = b.prep(e, f"{spec.path}: [outputs] {k}")
            outs.add(y, b.build(node))
            reads.update(names(node))
        yslots.append(y)
    delays = Program()                          # every delay is known now; they run before the definitions
    b.state_delay_steps(delays)
    for k in b.dyn_defs:
        reads.update(names(b.def_nodes[k]))
    for d in b.delays:
        if not d.data:
            reads.update(names(d.arg))
    deriv = Program()
    deriv.steps = motion.steps + delays.steps + defs.steps + mass.steps + forces.steps + extra.steps
    present = set(split) | set(AC_MASS) | set(states)
    extras = {
        "coefficients": {n: b.slot[n] for n in COEFS + term_names},
        "definitions": {n: b.slot[n] for n in list(spec.definitions) + [v for v in VARIABLES if v in present]},
    }
    system = System(b, deriv, outs, dslots, yslots, extras, spec.options["method"], spec.options["input_hold"],
                    derived=derived)
    system.exo_read = [s for s in b.exo_outputs if s in {b.slot[n] for n in reads if n in b.slot}]
    system.codegen = {"gen": gen, "needed": needed}   # what compiled.py's generator needs
    if wanted(spec):
        system.kernel = Kernel(spec, system)
    return system, exo, ReducedInfo(spec, states, system)


def _equations(spec: Spec, measured) -> list[tuple[str, Node]]:
    """The engine's built-ins in evaluation order, as (slot name, expression): motion and air
    data, then (from 'x_cg_mac' on) what follows the mass properties and aero terms."""
    ac = spec.aircraft
    integ = ac.integrate
    out: list[tuple[str, Node]] = []

    def add(n: str, text: str | Node) -> None:
        out.append((n, text if isinstance(text, Node) else _node(text)))

    for m in MOTION:
        if m not in integ and m in ac.measured:
            add(m, measured(m))
    for key, slot in SPECIFIC_FORCE.items():
        if key in ac.measured:
            add(slot, measured(key))
    for n, text in (("i_ca", "cos(alpha)"), ("i_sa", "sin(alpha)"), ("i_cb", "cos(beta)"), ("i_sb", "sin(beta)"),
                    ("i_cphi", "cos(phi)"), ("i_sphi", "sin(phi)"), ("i_cth", "cos(theta)"),
                    ("i_sth", "sin(theta)")):
        add("_" + n[2:], text)
    add("u_air", "V * i_ca * i_cb")
    add("v_air", "V * i_sb")
    add("w_air", "V * i_sa * i_cb")
    for n in ("u", "v", "w"):
        add(n, f"{n}_air")
    add("p_hat", f"p * {0.5 * ac.b!r} / V")
    add("q_hat", f"q * {0.5 * ac.c!r} / V")
    add("r_hat", f"r * {0.5 * ac.b!r} / V")
    have_h = "h" in integ or "h" in ac.measured
    if have_h:
        add("T_air", f"{T0!r} - {LAPSE!r} * min(h, {H_TROPO!r})")
        strat = -G / (R_AIR * T11)
        add("p_air", f"{P0!r} * (T_air / {T0!r}) ** {EXP_TROPO!r} * exp({strat!r} * max(h - {H_TROPO!r}, 0))")
    if ac.air_data == "isa":
        add("rho", f"p_air / ({R_AIR!r} * T_air)")
        add("a_sound", f"sqrt({GAMMA * R_AIR!r} * T_air)")
        add("mach", "V / a_sound")
        add("qbar", "0.5 * rho * V * V")
    elif "V" in integ:
        add("rho", measured("rho"))
        if "a_sound" in ac.measured:
            add("a_sound", measured("a_sound"))
            add("mach", "V / a_sound")
        add("qbar", "0.5 * rho * V * V")
    else:
        add("qbar", measured("qbar"))
        if "rho" in ac.measured:
            add("rho", measured("rho"))
        if "mach" in ac.measured:
            add("mach", measured("mach"))
            add("a_sound", "V / mach")

    # after [mass], engines and aero terms
    add("x_cg_mac", f"({ac.x_mac_le!r} - x_cg) * {100.0 / ac.c!r}")
    engines = ac.engines
    if engines:
        dirs = [(math.cos(e.incline) * math.cos(e.toe), math.cos(e.incline) * math.sin(e.toe),
                 -math.sin(e.incline)) for e in engines]
        for j, ax in enumerate("xyz"):
            add(f"_T{ax}", _sum([_node(f"i_T{i} * {d[j]!r}") for i, d in enumerate(dirs) if d[j] != 0.0]))
        add("thrust_total", _sum([name(f"_T{i}") for i in range(len(engines))]))
        cg = ("x_cg", "y_cg", "z_cg")
        for j, (k1, k2) in enumerate(((1, 2), (2, 0), (0, 1))):       # (r_i - r_cg) x F_i
            parts = []
            for i, (e, d) in enumerate(zip(engines, dirs, strict=True)):
                a1, a2 = f"({e.position[k1]!r} - {cg[k1]})", f"({e.position[k2]!r} - {cg[k2]})"
                parts.append(_node(f"i_T{i} * ({a1} * {d[k2]!r} - {a2} * {d[k1]!r})"))
            add(f"_MT{'xyz'[j]}", _sum(parts))
    else:
        add("thrust_total", "0")
    T = {ax: (f"i_T{ax}" if engines else "0") for ax in "xyz"}
    for coef, terms in ac.aero.items():
        if terms:
            add(coef, _sum([name(f"{coef}.{t}") for t in terms]))
        elif coef not in ac.measured_forces:
            add(coef, "0")
    fm = {c: c in ac.measured_forces for c in ("CL", "CD", "CY", "CX", "CZ")}
    if ac.axes == "wind":
        txs, tzs = f"(i_ca * {T['x']} + i_sa * {T['z']})", f"(-i_sa * {T['x']} + i_ca * {T['z']})"
        add("_Axs", "i_ca * i_mf_x + i_sa * i_mf_z" if fm["CD"] else f"(-qbar * S * CD + {txs}) / m_ac")
        add("_Azs", "-i_sa * i_mf_x + i_ca * i_mf_z" if fm["CL"] else f"(-qbar * S * CL + {tzs}) / m_ac")
        add("_Ay", "i_mf_y" if fm["CY"] else f"(qbar * S * CY + {T['y']}) / m_ac")
        add("ax_cg", "i_ca * i_Axs - i_sa * i_Azs")
        add("ay_cg", "i_Ay")
        add("az_cg", "i_sa * i_Axs + i_ca * i_Azs")
        if fm["CD"]:
            add("CD", f"-(m_ac * i_Axs - {txs}) / (qbar * S)")
        if fm["CL"]:
            add("CL", f"-(m_ac * i_Azs - {tzs}) / (qbar * S)")
        if fm["CY"]:
            add("CY", f"(m_ac * i_Ay - {T['y']}) / (qbar * S)")
        add("CX", "CL * i_sa - CD * i_ca")
        add("CZ", "-(CL * i_ca + CD * i_sa)")
    else:
        for c, ax in (("CX", "x"), ("CY", "y"), ("CZ", "z")):
            add(f"a{ax}_cg", f"i_mf_{ax}" if fm[c] else f"(qbar * S * {c} + {T[ax]}) / m_ac")
            if fm[c]:
                add(c, f"(m_ac * a{ax}_cg - {T[ax]}) / (qbar * S)")
        add("_Axs", "i_ca * ax_cg + i_sa * az_cg")
        add("_Azs", "-i_sa * ax_cg + i_ca * az_cg")
        add("_Ay", "ay_cg")
        add("CL", "CX * i_sa - CZ * i_ca")
        add("CD", "-(CX * i_ca + CZ * i_sa)")
    for ax in ("X", "Y", "Z"):
        add(ax, f"m_ac * a{ax.lower()}_cg")
    L, M, N = "qbar * S * b * Cl", "qbar * S * c * Cm", "qbar * S * b * Cn"
    if ac.moments == "mrp":                      # M_cg = M_mrp + (r_mrp - r_cg) x F_aero
        arm = []
        for i, k in enumerate(("x_cg", "y_cg", "z_cg")):
            node = ac.mass.get(k)
            fixed = node is not None and node.op == "num"
            d = (ac.mrp[i] - node.value) if fixed else None
            arm.append(None if d == 0.0 else (repr(d) if fixed else f"({ac.mrp[i]!r} - {k})"))
        dx, dy, dz = arm
        Fa = {"x": "(qbar * S * CX)", "y": "(qbar * S * CY)", "z": "(qbar * S * CZ)"}
        if dy:
            L += f" + {dy} * {Fa['z']}"
            N += f" - {dy} * {Fa['x']}"
        if dz:
            L += f" - {dz} * {Fa['y']}"
            M += f" + {dz} * {Fa['x']}"
        if dx:
            M += f" - {dx} * {Fa['z']}"
            N += f" + {dx} * {Fa['y']}"
    if engines:
        L, M, N = f"{L} + i_MTx", f"{M} + i_MTy", f"{N} + i_MTz"
    add("_L", L)
    add("_M", M)
    add("_N", N)
    xz = ac.mass.get("I_xz")
    if xz is None or (xz.op == "num" and xz.value == 0.0):
        add("pdot", "(I_yy - I_zz) / I_xx * q * r + i_L / I_xx")
        add("qdot", "(I_zz - I_xx) / I_yy * p * r + i_M / I_yy")
        add("rdot", "(I_xx - I_yy) / I_zz * p * q + i_N / I_zz")
    else:
        add("_gam", "I_xx * I_zz - I_xz * I_xz")
        add("pdot", "(((I_yy - I_zz) * I_zz - I_xz * I_xz) * q * r + (I_xx - I_yy + I_zz) * I_xz * p * q"
                    " + I_zz * i_L + I_xz * i_N) / i_gam")
        add("qdot", "((I_zz - I_xx) * p * r - I_xz * (p * p - r * r) + i_M) / I_yy")
        add("rdot", "((I_xx * (I_xx - I_yy) + I_xz * I_xz) * p * q - (I_xx - I_yy + I_zz) * I_xz * q * r"
                    " + I_xz * i_L + I_xx * i_N) / i_gam")
    add("_gxs", "g * (i_sa * i_cth * i_cphi - i_ca * i_sth)")
    add("_gy", "g * i_cth * i_sphi")
    add("_gzs", "g * (i_sa * i_sth + i_ca * i_cth * i_cphi)")
    add("Vdot", "i_cb * (i_Axs + i_gxs) + i_sb * (i_Ay + i_gy)")
    add("alpha_dot", "q - tan(beta) * (p * i_ca + r * i_sa) + (i_Azs + i_gzs) / (V * i_cb)")
    add("beta_dot", "p * i_sa - r * i_ca + (i_cb * (i_Ay + i_gy) - i_sb * (i_Axs + i_gxs)) / V")
    add("phidot", "p + (q * i_sphi + r * i_cphi) * i_sth / i_cth")
    add("thetadot", "q * i_cphi - r * i_sphi")
    add("psidot", "(q * i_sphi + r * i_cphi) / i_cth")
    add("hdot", "u * i_sth - (v * i_sphi + w * i_cphi) * i_cth")
    add("udot", "r * v - q * w + ax_cg - g * i_sth")
    add("vdot", "p * w - r * u + ay_cg + g * i_cth * i_sphi")
    add("wdot", "q * u - p * v + az_cg + g * i_cth * i_cphi")
    return out
