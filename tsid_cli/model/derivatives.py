"""Local stability and control derivatives of an aircraft-kind model at a trim point.

`local_derivatives(model, theta, trim, controls)`: central differences of the model's point
evaluation (`Model.evaluate`) about the trim state `trim.x0` with its exogenous values
`trim.signals`: d/d(alpha, beta) per rad (the air-relative velocity turned at constant airspeed,
wind kept), d/d(p_hat, q_hat, r_hat) with the usual non-dimensional rates p b/(2V), q c/(2V),
r b/(2V), and d/d(control) per unit of each control or configuration signal the model reads (rad,
or per unit of a 0..1 signal), of CL, CD, CY and of Cl, Cm, Cn about the actual c.g. Delays are at
their steady value, so a transit lag's Cm_alphadot is not in Cm_q. Names `<coef>_<variable>`,
e.g. `CL_alpha`, `Cm_q`, `Cn_dr`.
"""

from __future__ import annotations

import math

import numpy as np

RATE_OF = {"p": "b", "q": "c", "r": "b"}
CONTROLS = ("de", "da", "dr", "sp_l", "sp_r", "dsb", "gear", "ramp")
STEP = 1e-4      # rad, non-dimensional rate, or signal unit


def local_derivatives(model, theta: np.ndarray, trim, controls: tuple[str, ...] = CONTROLS) -> dict[str, float]:
    """Derivatives at `trim` (a TrimResult of `model`) for parameters theta [P] (module doc)."""
    exo = model.exo
    ix = {s: i for i, s in enumerate(model.states)}
    geo = model.spec.aircraft
    mrp = geo.mrp
    base_x = np.asarray(trim.x0, float)
    base_w = np.array([trim.signals[n] for n in exo], float)
    th = np.asarray(theta, float)[None, :]

    def coefs(x, w):
        p = model.evaluate(th, x[None, :], w[None, :], 0.0)
        g = {k: float(p[k][0]) for k in ("CL", "CD", "CY", "CX", "CZ", "Cl", "Cm", "Cn", "x_cg", "y_cg", "z_cg",
                                          "V", "alpha", "beta")}
        if geo.moments == "cg":
            return g
        dx, dy, dz = mrp[0] - g["x_cg"], mrp[1] - g["y_cg"], mrp[2] - g["z_cg"]
        g["Cm"] += (dz * g["CX"] - dx * g["CZ"]) / geo.c
        g["Cl"] += (dy * g["CZ"] - dz * g["CY"]) / geo.b
        g["Cn"] += (dx * g["CY"] - dy * g["CX"]) / geo.b
        return g

    ref = coefs(base_x, base_w)
    V, a0, b0 = ref["V"], ref["alpha"], ref["beta"]
    wind = base_x[[ix["u"], ix["v"], ix["w"]]] - V * np.array(
        [math.cos(a0) * math.cos(b0), math.sin(b0), math.sin(a0) * math.cos(b0)])

    def flow(alpha, beta):
        x = base_x.copy()
        x[ix["u"]], x[ix["v"]], x[ix["w"]] = wind + V * np.array(
            [math.cos(alpha) * math.cos(beta), math.sin(beta), math.sin(alpha) * math.cos(beta)])
        return x

    out: dict[str, float] = {}
    h = STEP

    def put(name, up, dn, step, coefs_of):
        for c in coefs_of:
            out[f"{c}_{name}"] = (up[c] - dn[c]) / (2 * step)

    put("alpha", coefs(flow(a0 + h, b0), base_w), coefs(flow(a0 - h, b0), base_w), h, ("CL", "CD", "Cm"))
    put("beta", coefs(flow(a0, b0 + h), base_w), coefs(flow(a0, b0 - h), base_w), h, ("CY", "Cl", "Cn"))
    for rate, ref_len in RATE_OF.items():
        d = h * 2 * V / getattr(geo, ref_len)
        up, dn = base_x.copy(), base_x.copy()
        up[ix[rate]] += d
        dn[ix[rate]] -= d
        which = ("CL", "Cm") if rate == "q" else ("CY", "Cl", "Cn")
        put(rate, coefs(up, base_w), coefs(dn, base_w), h, which)
    for ctl in controls:
        if ctl not in exo:
            continue
        up, dn = base_w.copy(), base_w.copy()
        j = exo.index(ctl)
        up[j] += h
        dn[j] -= h
        put(ctl, coefs(base_x, up), coefs(base_x, dn), h, ("CL", "CD", "CY", "Cl", "Cm", "Cn"))
    return out
