"""Compiled backend, aircraft kind: the engine's equations as lines of a kernel's stage function.

`aircraft_body(g, spec, system) -> (dx, ys)` adds to the generator `g` (compiled.Gen) the lines
of one derivative call of the full 6-DoF form (aircraft.py: wind -> air data -> delays ->
[definitions] -> [mass] -> inertia -> engines -> aero terms -> forces and moments about the c.g.
-> equations of motion -> extra states) or of the reduced-order form (reduced.py: its built-ins
from their expression trees, `system.codegen["gen"]`, the ones no state equation needs computed
with the outputs only), then the output lines (alpha_dot, sensors off the c.g., [outputs]), and
returns the identifiers of the state derivatives and outputs. Every quantity is a scalar of one
member; the operations are the numpy runtime's, in its order, so the two agree to rounding.
Numbers of the engine (ISA, geometry, thrust directions) are repr'd floats computed as the
runtime computes them; names come from the spec's validated trees only. Units SI as aircraft.py.
"""

from __future__ import annotations

from ..common import physics as atm
from ..common.physics import G
from .aircraft import WIND_SLOTS, thrust_geometry
from .spec import DERIV_OF, Sensor, Spec


def aircraft_body(g, spec: Spec, system) -> tuple[list[str], list[str]]:
    if spec.aircraft.integrate is not None:
        return _reduced(g, spec, system)
    return _full(g, spec, system)


def _full(g, spec: Spec, system) -> tuple[list[str], list[str]]:
    ac = spec.aircraft
    position = spec.options["position"]
    known = system.codegen["known"]
    L, I = g.let, g.ids
    has_wind = bool(ac.wind)
    need_psi = position or has_wind
    wind = {k: L(WIND_SLOTS[k], g.expr(e)) for k, e in ac.wind.items()}

    # air data (aircraft._air_step)
    sphi, sth = L("_sphi", "np.sin(x[6])"), L("_sth", "np.sin(x[7])")
    cphi, cth = L("_cphi", "np.cos(x[6])"), L("_cth", "np.cos(x[7])")
    spsi = cpsi = None
    if need_psi:
        spsi, cpsi = L("_spsi", "np.sin(x[8])"), L("_cpsi", "np.cos(x[8])")
    if has_wind:
        wn, we, wd, gu, gv, gw = (wind.get(k, "0.0") for k in ("north", "east", "down", "u", "v", "w"))
        wbx = L("_wbx", f"{cth} * {cpsi} * {wn} + {cth} * {spsi} * {we} - {sth} * {wd} + {gu}")
        wby = L("_wby", f"(({sphi} * {sth} * {cpsi} - {cphi} * {spsi}) * {wn} + ({sphi} * {sth} * {spsi} + "
                        f"{cphi} * {cpsi}) * {we} + {sphi} * {cth} * {wd} + {gv})")
        wbz = L("_wbz", f"(({cphi} * {sth} * {cpsi} + {sphi} * {spsi}) * {wn} + ({cphi} * {sth} * {spsi} - "
                        f"{sphi} * {cpsi}) * {we} + {cphi} * {cth} * {wd} + {gw})")
        ua, va, wa = L("u_air", f"x[0] - {wbx}"), L("v_air", f"x[1] - {wby}"), L("w_air", f"x[2] - {wbz}")
    else:
        ua, va, wa = L("u_air", "x[0]"), L("v_air", "x[1]"), L("w_air", "x[2]")
    uw2 = L("_uw2", f"{ua} * {ua} + {wa} * {wa}")
    V2 = L("_V2", f"{uw2} + {va} * {va}")
    V = L("V", f"np.sqrt({V2})")
    inv = L("_inv", f"1.0 / {V}")
    vxz = L("_vxz", f"np.sqrt({uw2})")
    h = I["h"]
    T = L("T_air", f"{atm.T0!r} - {atm.LAPSE!r} * _fmin({h}, {atm.H_TROPO!r})")
    pa = L("p_air", f"{atm.P0!r} * ({T} * {1 / atm.T0!r}) ** {atm.EXP_TROPO!r}")
    strat = -atm.G0 / (atm.R_AIR * atm.T11)
    g.stage += [f"    if {h} > {atm.H_TROPO!r}:",
                f"        {pa} = {pa} * np.exp({strat!r} * max({h} - {atm.H_TROPO!r}, 0.0))"]
    rho = L("rho", f"{pa} * {1 / atm.R_AIR!r} / {T}")
    a = L("a_sound", f"np.sqrt({atm.GAMMA * atm.R_AIR!r} * {T})")
    for n, s, r in (("p_hat", "x[3]", 0.5 * ac.b), ("q_hat", "x[4]", 0.5 * ac.c), ("r_hat", "x[5]", 0.5 * ac.b)):
        L(n, f"{s} * {inv} * {r!r}")
    L("alpha", f"np.arctan2({wa}, {ua})")
    L("beta", f"np.arcsin({va} * {inv})")
    L("mach", f"{V} / {a}")
    qbar = L("qbar", f"0.5 * {rho} * {V2}")
    sa, ca = L("_sa", f"{wa} / {vxz}"), L("_ca", f"{ua} / {vxz}")

    g.delays()
    for k, e in spec.definitions.items():
        L(k, g.expr(e))
    for k, e in ac.mass.items():
        L(k, g.expr(e))
    _inertia(g, known)
    L("x_cg_mac", f"({ac.x_mac_le!r} - {I['x_cg']}) * {100.0 / ac.c!r}")
    fixed = [known.get(k) for k in ("x_cg", "y_cg", "z_cg")]
    arm = [None if f is None else repr(ac.mrp[i] - f) for i, f in enumerate(fixed)]
    arm = [a_ if a_ is not None else f"({ac.mrp[i]!r} - {I[k]})"
           for i, (a_, k) in enumerate(zip(arm, ("x_cg", "y_cg", "z_cg"), strict=True))]
    F, Mt = _thrust(g, spec, known)

    # aero terms, forces and moments about the c.g., equations of motion (aircraft._eom_step)
    terms = {}
    for coef, ts in ac.aero.items():
        terms[coef] = [L(f"{coef}.{t}", g.expr(e)) for t, e in ts.items()]

    def total(c: str) -> str:
        ids = terms.get(c) or []
        return " + ".join(ids) if ids else "0.0"

    if ac.axes == "wind":
        CL, CD = L("CL", total("CL")), L("CD", total("CD"))
        CX = L("CX", f"{CL} * {sa} - {CD} * {ca}")
        CZ = L("CZ", f"-({CL} * {ca} + {CD} * {sa})")
    else:
        CX, CZ = L("CX", total("CX")), L("CZ", total("CZ"))
        L("CL", f"{CX} * {sa} - {CZ} * {ca}")
        L("CD", f"-({CX} * {ca} + {CZ} * {sa})")
    CY, Cl, Cm, Cn = (L(c, total(c)) for c in ("CY", "Cl", "Cm", "Cn"))
    has_side = bool(terms.get("CY"))
    qS = L("_qS", f"{qbar} * {ac.S!r}")
    Xa, Za = L("_Xa", f"{qS} * {CX}"), L("_Za", f"{qS} * {CZ}")
    Ya = L("_Ya", f"{qS} * {CY}" if has_side else "0.0")
    qSb = L("_qSb", f"{qS} * {ac.b!r}")
    Lm, Mm, Nm = L("_L", f"{qSb} * {Cl}"), L("_M", f"{qS} * {ac.c!r} * {Cm}"), L("_N", f"{qSb} * {Cn}")
    arm_zero = [ac.moments == "cg" or (f is not None and ac.mrp[i] - f == 0.0) for i, f in enumerate(fixed)]
    if not arm_zero[0]:
        L("_M", f"{Mm} - {arm[0]} * {Za}")
        if has_side:
            L("_N", f"{Nm} + {arm[0]} * {Ya}")
    if not arm_zero[1]:
        L("_L", f"{Lm} + {arm[1]} * {Za}")
        L("_N", f"{Nm} - {arm[1]} * {Xa}")
    if not arm_zero[2]:
        L("_M", f"{Mm} + {arm[2]} * {Xa}")
        if has_side:
            L("_L", f"{Lm} - {arm[2]} * {Ya}")
    X, Y, Z = L("X", Xa), L("Y", Ya), L("Z", Za)
    if ac.engines:
        L("X", f"{X} + {F[0]}")
        L("Z", f"{Z} + {F[2]}")
        if any(e.toe != 0.0 for e in ac.engines):
            L("Y", f"{Y} + {F[1]}")
        L("_L", f"{Lm} + {Mt[0]}")
        L("_M", f"{Mm} + {Mt[1]}")
        L("_N", f"{Nm} + {Mt[2]}")
    inv_m = L("_inv_m", f"1.0 / {I['m_ac']}")
    ax, ay, az = (L(n, f"{s} * {inv_m}") for n, s in (("ax_cg", X), ("ay_cg", Y), ("az_cg", Z)))
    u, vv, w, p, q, r = (I[n] for n in ("u", "v", "w", "p", "q", "r"))
    gcth = L("_gcth", f"{G!r} * {cth}")
    dx = [L("udot", f"{r} * {vv} - {q} * {w} + {ax} - {G!r} * {sth}"),
          L("vdot", f"{p} * {w} - {r} * {u} + {ay} + {gcth} * {sphi}"),
          L("wdot", f"{q} * {u} - {p} * {vv} + {az} + {gcth} * {cphi}")]
    c1, c2, c3, c4, c5, c6, c7, c8, c9 = (I[f"_c{i}"] for i in range(1, 10))
    qr, pq = L("_qr", f"{q} * {r}"), L("_pq", f"{p} * {q}")
    if known.get("I_xz") != 0.0:
        dx += [L("pdot", f"{c1} * {qr} + {c2} * {pq} + {c3} * {Lm} + {c4} * {Nm}"),
               L("qdot", f"{c5} * {p} * {r} - {c6} * ({p} * {p} - {r} * {r}) + {c7} * {Mm}"),
               L("rdot", f"{c8} * {pq} - {c2} * {qr} + {c4} * {Lm} + {c9} * {Nm}")]
    else:
        dx += [L("pdot", f"{c1} * {qr} + {c3} * {Lm}"), L("qdot", f"{c5} * {p} * {r} + {c7} * {Mm}"),
               L("rdot", f"{c8} * {pq} + {c9} * {Nm}")]
    qs_rc = L("_qs_rc", f"{q} * {sphi} + {r} * {cphi}")
    inv_cth = L("_inv_cth", f"1.0 / {cth}")
    dx += [L("phidot", f"{p} + {qs_rc} * {sth} * {inv_cth}"), L("thetadot", f"{q} * {cphi} - {r} * {sphi}"),
           L("psidot", f"{qs_rc} * {inv_cth}"), L("hdot", f"{u} * {sth} - ({vv} * {sphi} + {w} * {cphi}) * {cth}")]
    if position:
        dx += [L("_xdot", f"({cth} * {cpsi} * {u} + ({sphi} * {sth} * {cpsi} - {cphi} * {spsi}) * {vv}"
                          f" + ({cphi} * {sth} * {cpsi} + {sphi} * {spsi}) * {w})"),
               L("_ydot", f"({cth} * {spsi} * {u} + ({sphi} * {sth} * {spsi} + {cphi} * {cpsi}) * {vv}"
                          f" + ({cphi} * {sth} * {spsi} - {sphi} * {cpsi}) * {w})")]
    dx += [L(f"_dx_{s}", g.expr(e)) for s, e in spec.states.items()]
    L("alpha_dot", f"({ua} * {dx[2]} - {wa} * {dx[0]}) / ({ua} * {ua} + {wa} * {wa})", out=True)
    return dx, _outputs(g, spec)


def _inertia(g, known) -> None:
    """Stevens-Lewis inertia coefficients c1..c9 (aircraft._inertia_step)."""
    Ixx, Iyy, Izz, Ixz = (g.ids[k] for k in ("I_xx", "I_yy", "I_zz", "I_xz"))
    if known.get("I_xz") == 0.0:
        c = (f"({Iyy} - {Izz}) / {Ixx}", "0.0", f"1.0 / {Ixx}", "0.0", f"({Izz} - {Ixx}) / {Iyy}", "0.0",
             f"1.0 / {Iyy}", f"({Ixx} - {Iyy}) / {Izz}", f"1.0 / {Izz}")
    else:
        gam = g.let("_gam", f"{Ixx} * {Izz} - {Ixz} * {Ixz}")
        c = (f"(({Iyy} - {Izz}) * {Izz} - {Ixz} * {Ixz}) / {gam}", f"({Ixx} - {Iyy} + {Izz}) * {Ixz} / {gam}",
             f"{Izz} / {gam}", f"{Ixz} / {gam}", f"({Izz} - {Ixx}) / {Iyy}", f"{Ixz} / {Iyy}", f"1.0 / {Iyy}",
             f"({Ixx} * ({Ixx} - {Iyy}) + {Ixz} * {Ixz}) / {gam}", f"{Ixx} / {gam}")
    for i, text in enumerate(c):
        g.let(f"_c{i + 1}", text)


def _thrust(g, spec: Spec, known) -> tuple[list[str], list[str]]:
    """Thrust force (N) and moment about the c.g. (N m), body axes (aircraft._thrust_step)."""
    ac = spec.aircraft
    T = [g.let(f"_T{i}", g.expr(e.thrust)) for i, e in enumerate(ac.engines)]
    if not T:
        g.let("thrust_total", "0.0")
        return ["0.0"] * 3, ["0.0"] * 3
    dirs, same, fixed_cg, kvec, base = thrust_geometry(ac, known)
    tot = g.let("thrust_total", " + ".join(T))
    F = []
    for j in range(3):
        if not (dirs[:, j] != 0).any():
            F.append("0.0")
        elif same:
            F.append(g.let(f"_F{j}", f"{tot} * {float(dirs[0, j])!r}"))
        else:
            F.append(g.let(f"_F{j}", " + ".join(f"{Ti} * {float(d[j])!r}" for Ti, d in zip(T, dirs, strict=True))))
    Mt = []
    for j in range(3):
        parts = [f"{T[i]} * {float(kvec[i, j])!r}" for i in range(len(T)) if kvec[i, j] != 0]
        Mt.append(g.let(f"_MT{j}", " + ".join(parts) if parts else "0.0"))
    if not fixed_cg:
        xc, yc, zc = (g.let(f"_cg{i}", f"{g.ids[k]} - {base[i]!r}") for i, k in enumerate(("x_cg", "y_cg", "z_cg")))
        g.let("_MT0", f"{Mt[0]} - ({yc} * {F[2]} - {zc} * {F[1]})")
        g.let("_MT1", f"{Mt[1]} - ({zc} * {F[0]} - {xc} * {F[2]})")
        g.let("_MT2", f"{Mt[2]} - ({xc} * {F[1]} - {yc} * {F[0]})")
    return F, Mt


def _reduced(g, spec: Spec, system) -> tuple[list[str], list[str]]:
    """The reduced-order form in build_reduced's order: motion and air data, delays,
    [definitions], [mass], thrust, aero terms, the built-ins after them, extra states."""
    ac = spec.aircraft
    gen, needed = system.codegen["gen"], system.codegen["needed"]
    first_mass = [n for n, _ in gen].index("x_cg_mac")
    for n, e in gen[:first_mass]:
        if n in needed:
            g.let(n, g.expr(e))
    g.delays()
    for k, e in spec.definitions.items():
        g.let(k, g.expr(e))
    for k, e in ac.mass.items():
        g.let(k, g.expr(e))
    for i, e in enumerate(ac.engines):
        g.let(f"_T{i}", g.expr(e.thrust))
    for coef, terms in ac.aero.items():
        for t, e in terms.items():
            g.let(f"{coef}.{t}", g.expr(e))
    for n, e in gen[first_mass:]:
        if n in needed:
            g.let(n, g.expr(e))
    extra = [g.let(f"_dx_{s}", g.expr(e)) for s, e in spec.states.items()]
    dx = [g.ids[DERIV_OF[v]] for v in ac.integrate] + extra
    for n, e in gen:
        if n not in needed:
            g.let(n, g.expr(e), out=True)
    return dx, _outputs(g, spec)


def _outputs(g, spec: Spec) -> list[str]:
    """[outputs]: expressions, and sensors off the c.g. (aircraft._sensor)."""
    ys = []
    for k, e in spec.outputs.items():
        if not isinstance(e, Sensor):
            ys.append(g.let(f"_y_{k}", g.expr(e), out=True))
            continue
        I = g.ids
        px, py, pz = e.at
        dx, dy, dz = (g.let(f"_s{k}_d{i}", f"{c!r} - {I[n]}", out=True)
                      for i, (c, n) in enumerate(zip((px, py, pz), ("x_cg", "y_cg", "z_cg"), strict=True)))
        p, q, r = I["p"], I["q"], I["r"]
        wx = g.let(f"_s{k}_wx", f"{q} * {dz} - {r} * {dy}", out=True)
        wy = g.let(f"_s{k}_wy", f"{r} * {dx} - {p} * {dz}", out=True)
        wz = g.let(f"_s{k}_wz", f"{p} * {dy} - {q} * {dx}", out=True)
        pd, qd, rd = I["pdot"], I["qdot"], I["rdot"]
        quantity = e.quantity
        if quantity == "ax":
            text = f"{I['ax_cg']} + {qd} * {dz} - {rd} * {dy} + {q} * {wz} - {r} * {wy}"
        elif quantity == "ay":
            text = f"{I['ay_cg']} + {rd} * {dx} - {pd} * {dz} + {r} * {wx} - {p} * {wz}"
        elif quantity == "az":
            text = f"{I['az_cg']} + {pd} * {dy} - {qd} * {dx} + {p} * {wy} - {q} * {wx}"
        else:
            ul = g.let(f"_s{k}_ul", f"{I['u_air']} + {wx}", out=True)
            vl = g.let(f"_s{k}_vl", f"{I['v_air']} + {wy}", out=True)
            wl = g.let(f"_s{k}_wl", f"{I['w_air']} + {wz}", out=True)
            if quantity == "alpha":
                text = f"np.arctan2({wl}, {ul})"
            else:
                V = g.let(f"_s{k}_V", f"np.sqrt({ul} * {ul} + {vl} * {vl} + {wl} * {wl})", out=True)
                text = f"np.arcsin({vl} / {V})" if quantity == "beta" else V
        ys.append(g.let(f"_y_{k}", text, out=True))
    return ys
