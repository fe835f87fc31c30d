"""Equation residuals along the measured trajectory: where in the equations the model departs.

Aircraft kind: the force and moment coefficients the measured accelerations imply minus the
model's, both about the model's actual c.g. with the model's mass properties, thrust and rates:
dCX = m (ax_meas - ax_model) / (qbar S) (likewise CY, CZ; specific force at the c.g., m/s^2),
dCl = (Ixx dpdot - Ixz drdot) / (qbar S b), dCm = Iyy dqdot / (qbar S c),
dCn = (Izz drdot - Ixz dpdot) / (qbar S b) (the inertia-coupling and thrust terms are the same in
both and cancel), dCL and dCD by the rotation through alpha. State-space kind: the measured
state derivative (a Savitzky-Golay derivative of the measured state) minus the model's state
equation, in state units per s. The model is evaluated with `Model.evaluate` at the measured
states and inputs; `delay(x, tau)` is made exact by naming every delay (`named_delays`) and
overriding it with the measured history of its argument shifted by tau.

Inputs: a `Model`, its `Prepared` data, the segments (dicts of channel -> array, SI) and the
simulated states of a fit for states no channel measures. Outputs: `Equations` with residuals
[S, N, ne] (zero outside the mask) and the scale that turns model accelerations into
coefficients, so a candidate's regressors are computed the same way (`model_part`).
"""

from __future__ import annotations

import ast
import tomllib
from dataclasses import dataclass

import numpy as np

from ..common.signals import rate_derivative
from ..model import model_from_text, toml_text

AIRCRAFT_EQUATIONS = ("CL", "CD", "CY", "Cl", "Cm", "Cn")
EXPRESSION_TABLES = ("definitions", "states", "outputs", "mass", "wind")
RATE_WINDOW_S = 0.2


@dataclass
class Equations:
    """Equation residuals of one model on prepared data: names [ne], units [ne], residual
    [S, N, ne] (measured minus model, zero outside mask), the measured part and the scale
    (aircraft kind: per sample m/(qbar S), Ixx/(qbar S b), ... fixed by the base model)."""

    names: list[str]
    units: list[str]
    residual: np.ndarray
    measured: np.ndarray
    model: np.ndarray
    mask: np.ndarray
    scale: dict


def named_delays(model):
    """The model with every `delay(expr, tau)` read from a signal `dly<k>` (a data channel
    `Model.evaluate` takes like any other), with definitions `dly<k>_arg = expr` and
    `dly<k>_tau = tau` beside it, so that the delayed values can be supplied exactly. Returns
    (model, [(name, arg, tau)]); the model itself when it has no delay."""
    doc = tomllib.loads(model.spec.source)
    taken = set(model.variables) | set(model.spec.constants)
    found: list[tuple[str, str, str]] = []
    base = "dly"
    while any(n.startswith(base) for n in taken):
        base += "x"

    def rewrite(text):
        if not isinstance(text, str) or "delay" not in text:
            return text
        tree = ast.parse(text.strip(), mode="eval")

        class Named(ast.NodeTransformer):
            def visit_Call(self, node):
                self.generic_visit(node)
                if isinstance(node.func, ast.Name) and node.func.id == "delay" and len(node.args) == 2:
                    name = f"{base}{len(found)}"
                    found.append((name, ast.unparse(node.args[0]), ast.unparse(node.args[1])))
                    return ast.copy_location(ast.Name(id=name, ctx=ast.Load()), node)
                return node

        return ast.unparse(Named().visit(tree))

    for table in EXPRESSION_TABLES:
        tab = doc.get(table)
        if isinstance(tab, dict):
            for k, v in list(tab.items()):
                tab[k] = rewrite(v)
    aero = doc.get("aero", {})
    for coef, terms in list(aero.items()):
        if isinstance(terms, dict):
            for k, v in list(terms.items()):
                terms[k] = rewrite(v)
        elif coef != "axes":
            aero[coef] = rewrite(terms)
    for eng in doc.get("engines", []) or []:
        if isinstance(eng, dict):
            eng["thrust"] = rewrite(eng.get("thrust"))
    if not found:
        return model, []
    defs = doc.setdefault("definitions", {})
    for name, arg, tau in found:
        defs[f"{name}_arg"] = arg
        defs[f"{name}_tau"] = tau
    doc["signals"] = list(dict.fromkeys([*doc.get("signals", []), *(n for n, _, _ in found)]))
    return model_from_text(toml_text(doc), f"{model.spec.path} (delays named)"), found


def shifted(x: np.ndarray, t: np.ndarray, mask: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """x [S, N] at t - tau per segment (linear interpolation, held at the first sample before a
    segment's start and at the last after its end), the engine's convention for a delay of data:
    a negative tau [S, N] s reads the measured history ahead."""
    out = np.array(x, dtype=float)
    for s in range(x.shape[0]):
        m = mask[s]
        ts, xs = t[s, m], x[s, m]
        out[s, m] = np.interp(ts - tau[s, m], ts, xs, left=xs[0], right=xs[-1])
    return out


def trajectory(model, data, segments: list[dict], simulated: np.ndarray | None) -> np.ndarray:
    """States [S, N, nx] along the measured trajectory: each state from its channel where the
    data measure it (aircraft kind: u, v, w from v_tas, alpha, beta as air-relative velocities;
    psi missing -> 0), else from `simulated` [S, N, nx] (a fit's state history)."""
    S, N = data.mask.shape
    x = np.zeros((S, N, len(model.states)))
    measured = dict(model.spec.estimation.get("measured", {}))
    for s, seg in enumerate(segments):
        n = int(data.n[s])

        def channel(name, default=None, seg=seg, n=n):
            if name in seg:
                return np.asarray(seg[name], float)[:n]
            return default

        for j, st in enumerate(model.states):
            val = None
            if model.kind == "aircraft" and st in ("u", "v", "w"):
                v_tas, alpha, beta = channel("v_tas"), channel("alpha"), channel("beta", np.zeros(n))
                if v_tas is not None and alpha is not None:
                    val = {"u": v_tas * np.cos(alpha) * np.cos(beta), "v": v_tas * np.sin(beta),
                           "w": v_tas * np.sin(alpha) * np.cos(beta)}[st]
            elif model.kind == "aircraft" and st == "psi":
                val = channel("psi", np.zeros(n))
            else:
                val = channel(measured.get(st, st))
            if val is None:
                if simulated is None:
                    raise ValueError(f"state '{st}' has no channel and no simulated history")
                val = simulated[s, :n, j]
            x[s, :n, j] = val
            x[s, n:, j] = val[-1]
    return x


def evaluate_along(model, theta: np.ndarray, data, states: np.ndarray, delays, exo: list[str],
                   measured: bool = True):
    """`Model.evaluate` at every valid sample (states [S, N, nx], the data's exogenous channels
    `exo` (the names of data.E's columns) and times), with the delays of `delays` (from
    `named_delays`) exact: their arguments' histories shifted by tau. `measured`: the states' u,
    v, w are the measured air-relative velocities (aircraft kind; the model's wind is added),
    else the model's own (ground-relative) states. Returns (Point, index of the valid samples)."""
    mask = data.mask
    flat = np.flatnonzero(mask.reshape(-1))
    x = states.reshape(-1, states.shape[-1])[flat]
    E = data.E.reshape(-1, data.E.shape[-1])[flat]
    w = {name: E[:, j] for j, name in enumerate(exo)}
    t = data.t.reshape(-1)[flat]
    for name, _, _ in delays or []:
        w[name] = np.zeros(len(flat))
    if model.kind == "aircraft" and measured:
        x = _air_relative(model, theta, x, w, t)
    point = model.evaluate(theta, np.ascontiguousarray(x), w, t=t)
    if delays:
        for name, _, _ in delays:
            arg = _grid(point[f"{name}_arg"], flat, mask.shape)
            tau = _grid(point[f"{name}_tau"], flat, mask.shape)
            w[name] = shifted(arg, data.t, mask, tau).reshape(-1)[flat]
        point = model.evaluate(theta, np.ascontiguousarray(x), w, t=t)
    return point, flat


def _air_relative(model, theta, x, w, t):
    """Measured u, v, w are air-relative; add the model's wind so that its u_air, v_air, w_air
    match them (two fixed-point passes; exact when the wind does not depend on u, v, w)."""
    x = np.array(x)
    want = x[:, :3].copy()
    for _ in range(2):
        p = model.evaluate(theta, x, w, t=t)
        got = np.stack([p["u_air"], p["v_air"], p["w_air"]], axis=1)
        if np.allclose(got, want, rtol=0.0, atol=1e-12):
            break
        x[:, :3] += want - got
    return x


def _grid(values, flat, shape) -> np.ndarray:
    out = np.zeros(int(np.prod(shape)))
    out[flat] = np.broadcast_to(np.asarray(values, float), flat.shape)
    return out.reshape(shape)


def measured_part(model, data, segments: list[dict]) -> tuple[list[str], list[str], np.ndarray]:
    """What the data say the equations' left-hand sides are: aircraft kind, the specific force at
    the c.g. (ax_cg ay_cg az_cg, else ax ay az, m/s^2) and the angular accelerations (pdot qdot
    rdot channels, else Savitzky-Golay derivatives of p q r, rad/s^2); state-space kind, the
    derivative of each measured state (units of the state per s). Returns (names, units, [S, N, k])."""
    S, N = data.mask.shape
    if model.kind == "aircraft":
        names = ["ax_cg", "ay_cg", "az_cg", "pdot", "qdot", "rdot"]
        units = ["m/s^2"] * 3 + ["rad/s^2"] * 3
    else:
        meas = dict(model.spec.estimation.get("measured", {}))
        names = [st for st in model.states if meas.get(st, st) in segments[0]]
        units = ["1/s"] * len(names)
    out = np.zeros((S, N, len(names)))
    for s, seg in enumerate(segments):
        n = int(data.n[s])
        for j, name in enumerate(names):
            if model.kind == "aircraft":
                if name in seg:
                    v = np.asarray(seg[name], float)[:n]
                elif name.endswith("_cg") and name[:2] in seg:
                    v = np.asarray(seg[name[:2]], float)[:n]
                else:
                    v = rate_derivative(np.asarray(seg[name[0]], float)[:n], data.dt, RATE_WINDOW_S, 2)
            else:
                ch = dict(model.spec.estimation.get("measured", {})).get(name, name)
                v = rate_derivative(np.asarray(seg[ch], float)[:n], data.dt, RATE_WINDOW_S, 2)
            out[s, :n, j] = v
    return names, units, out


def model_part(model, point, flat, shape, names: list[str]) -> np.ndarray:
    """The model's values of the measured quantities `names` at the evaluated points, [S, N, k]."""
    out = np.zeros((int(np.prod(shape)), len(names)))
    for j, name in enumerate(names):
        if model.kind == "aircraft":
            out[flat, j] = point[name]
        else:
            out[flat, j] = point.xdot[:, model.states.index(name)]
    return out.reshape(*shape, len(names))


def scale_of(model, point, flat, shape) -> dict:
    """Aircraft kind: the per-sample factors that turn acceleration residuals into coefficient
    residuals (m/(qbar S), the inertias over qbar S b or qbar S c, alpha), [S, N] each."""
    if model.kind != "aircraft":
        return {}
    ac = model.spec.aircraft
    qs = point["qbar"] * ac.S
    vals = {"force": point["m_ac"] / qs, "ixx": point["I_xx"] / (qs * ac.b), "izz": point["I_zz"] / (qs * ac.b),
            "ixz_b": point["I_xz"] / (qs * ac.b), "iyy": point["I_yy"] / (qs * ac.c), "alpha": point["alpha"]}
    return {k: _grid(v, flat, shape) for k, v in vals.items()}


def to_coefficients(d: np.ndarray, scale: dict) -> np.ndarray:
    """Aircraft kind: acceleration differences [S, N, 6] (ax ay az pdot qdot rdot) -> coefficient
    differences [S, N, 6] in AIRCRAFT_EQUATIONS order (CL CD CY Cl Cm Cn)."""
    f = scale["force"]
    cx, cy, cz = f * d[..., 0], f * d[..., 1], f * d[..., 2]
    cl_roll = scale["ixx"] * d[..., 3] - scale["ixz_b"] * d[..., 5]
    cm = scale["iyy"] * d[..., 4]
    cn = scale["izz"] * d[..., 5] - scale["ixz_b"] * d[..., 3]
    sa, ca = np.sin(scale["alpha"]), np.cos(scale["alpha"])
    lift = cx * sa - cz * ca
    drag = -cx * ca - cz * sa
    return np.stack([lift, drag, cy, cl_roll, cm, cn], axis=-1)


def equations(model, theta: np.ndarray, data, segments: list[dict], states: np.ndarray,
              scale: dict | None = None) -> Equations:
    """Equation residuals of `model` at `theta` along the measured trajectory `states`
    (`trajectory`); `scale` (aircraft kind) from a base model keeps candidates comparable."""
    named, delays = named_delays(model)
    point, flat = evaluate_along(named, theta, data, states, delays, model.exo)
    mnames, units, meas = measured_part(model, data, segments)
    mod = model_part(named, point, flat, data.mask.shape, mnames)
    m3 = data.mask[..., None]
    if model.kind == "aircraft":
        scale = scale or scale_of(named, point, flat, data.mask.shape)
        meas_c, mod_c = to_coefficients(meas, scale), to_coefficients(mod, scale)
        return Equations(list(AIRCRAFT_EQUATIONS), ["1"] * 6, np.where(m3, meas_c - mod_c, 0.0),
                         np.where(m3, meas_c, 0.0), np.where(m3, mod_c, 0.0), data.mask, scale)
    names = [f"d{n}/dt" for n in mnames]
    return Equations(names, units, np.where(m3, meas - mod, 0.0), np.where(m3, meas, 0.0),
                     np.where(m3, mod, 0.0), data.mask, {})


def regressors(model, theta: np.ndarray, columns: list[int], steps: np.ndarray, data, segments,
               states: np.ndarray, scale: dict) -> np.ndarray:
    """d(model part)/d(theta_j) along the trajectory for the parameter indices `columns`, by
    forward differences of `equations` with `steps` [len(columns)]: [S, N, ne, len(columns)]
    (the regressors of the equation residuals; the residual falls by X dtheta)."""
    named, delays = named_delays(model)
    mnames, _, _ = measured_part(model, data, segments)

    def part(th):
        point, flat = evaluate_along(named, th, data, states, delays, model.exo)
        mod = model_part(named, point, flat, data.mask.shape, mnames)
        return to_coefficients(mod, scale) if model.kind == "aircraft" else mod

    base = part(theta)
    out = np.zeros(base.shape + (len(columns),))
    for k, (j, h) in enumerate(zip(columns, steps, strict=True)):
        th = np.array(theta, dtype=float)
        th[j] += h
        out[..., k] = (part(th) - base) / h
    return np.where(data.mask[..., None, None], out, 0.0)


def output_regressors(model, theta: np.ndarray, columns: list[int], steps: np.ndarray, data,
                      states: np.ndarray) -> np.ndarray:
    """d(model outputs)/d(theta_j) at the states `states` [S, N, nx] (a fit's simulated
    history), for candidates that act on the output equations only: [S, N, ny, len(columns)]."""
    named, delays = named_delays(model)
    shape = data.mask.shape

    def outputs(th):
        point, flat = evaluate_along(named, th, data, states, delays, model.exo, measured=False)
        y = np.zeros((int(np.prod(shape)), len(model.outputs)))
        for k, o in enumerate(model.outputs):
            y[flat, k] = point.output(o)
        return y.reshape(*shape, len(model.outputs))

    base = outputs(theta)
    out = np.zeros(base.shape + (len(columns),))
    for k, (j, h) in enumerate(zip(columns, steps, strict=True)):
        th = np.array(theta, dtype=float)
        th[j] += h
        out[..., k] = (outputs(th) - base) / h
    return np.where(data.mask[..., None, None], out, 0.0)
