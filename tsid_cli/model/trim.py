"""Level-flight trim of an aircraft-kind model: wings level, zero sideslip, p = q = r = 0,
flight-path angle 0 (theta = alpha), at a given altitude h (m) and true airspeed v_tas (m/s).

Unknowns: alpha (rad), the elevator signal, the thrust signal (the names given in the model's
[trim] table; units of those signals) and the model's extra states; residuals: udot/g, wdot/g,
qdot (rad/s^2) and the extra states' derivatives. Solved with scipy.optimize.least_squares within
the [trim] ranges; when no level flight exists (lift short at the stall angle of attack, elevator
or thrust at its stop) a TsidError says which. Returns a `TrimResult`.

The reduced-order form (options.integrate) trims when it integrates alpha and q: the same level
flight, with the measured motion variables, specific forces and air data set to their values
there (v_tas, alpha, beta = 0, p = q = r = 0, phi = 0, theta = alpha, psi, h; ax_cg = g sin(theta),
ay_cg = 0, az_cg = -g cos(theta); qbar, rho, mach from ISA at h); unknowns alpha, the elevator and,
when V is integrated, the thrust (otherwise the thrust signal keeps the condition's value or 0);
residuals alpha_dot V/g, qdot, Vdot/g (V integrated) and the extra states' derivatives.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..common.expr import build, names, substitute
from ..common.physics import G, isa
from ..errors import TsidError

TOL = 1e-8
CONDITION_EXTRA = {"h", "v_tas", "mass", "xcg", "xcg_mac", "psi"}


@dataclass
class TrimResult:
    """A trimmed level-flight point.

    alpha, theta (rad); elevator, thrust in the units of their signals; x0 [nx] state vector;
    signals: exogenous values used (inputs and signals the model reads); residual [3 + n_extra]
    (udot/g, wdot/g, qdot, extra-state derivatives); lateral [3] (vdot/g, pdot, rdot) left over.
    """

    alpha: float
    theta: float
    elevator: float
    thrust: float
    x0: np.ndarray
    signals: dict[str, float]
    residual: np.ndarray
    lateral: np.ndarray
    condition: dict
    states: list[str] = field(default_factory=list)
    channels: dict[str, float] = field(default_factory=dict)

    def segment(self, duration: float, dt: float, t0: float = 0.0) -> dict[str, np.ndarray]:
        """Constant data segment (channel -> array, with 't') holding the trim for `duration` s."""
        n = int(round(duration / dt)) + 1
        seg = {"t": t0 + dt * np.arange(n)}
        for k, val in self.channels.items():
            seg[k] = np.full(n, float(val))
        return seg


def _mass_overrides(condition: dict, readable: set, geo) -> dict:
    """Built-ins the trim condition sets when the model does not read them as signals: m_ac
    (kg) from 'mass', x_cg (m, datum) from 'xcg_mac' (% MAC) or 'xcg' (m)."""
    out = {}
    if "mass" in condition and "mass" not in readable:
        out["m_ac"] = np.array(float(condition["mass"]))
    if "xcg_mac" in condition:
        out["x_cg"] = np.array(geo.x_mac_le - float(condition["xcg_mac"]) / 100.0 * geo.c)
    elif "xcg" in condition and "xcg" not in readable:
        out["x_cg"] = np.array(float(condition["xcg"]))
    return out


def _condition(model, condition: dict) -> tuple[float, float]:
    """The trim condition's altitude h (m) and true airspeed V (m/s), its keys checked against
    the signals and references the model reads."""
    spec = model.spec
    path = spec.path
    if "h" not in condition or "v_tas" not in condition:
        raise TsidError(f"{path}: trim condition needs 'h' (m) and 'v_tas' (m/s)")
    readable = set(model.signals) | set(spec.references)
    for k in condition:
        if k not in readable and k not in CONDITION_EXTRA:
            raise TsidError(f"{path}: trim condition '{k}' is not a signal the model reads "
                            f"(signals: {', '.join(sorted(readable)) or 'none'})")
    h, V = float(condition["h"]), float(condition["v_tas"])
    if not V > 0:
        raise TsidError(f"{path}: trim condition v_tas must be positive, got {V}")
    return h, V


def trim(model, condition: dict, theta: np.ndarray) -> TrimResult:
    if getattr(model.aircraft, "reduced", False):
        return _trim_reduced(model, condition, theta)
    ac = model.aircraft
    spec = model.spec
    cfg = spec.aircraft.trim
    path = spec.path
    h, V = _condition(model, condition)
    readable = set(model.signals) | set(spec.references)
    elev = cfg.get("elevator", "de" if "de" in model.exo else None)
    thr = cfg.get("thrust", "thrust" if "thrust" in model.exo else None)
    for role, n in (("elevator", elev), ("thrust", thr)):
        if n is None or n not in model.exo:
            raise TsidError(f"{path}: [trim] {role}: name the input or signal to solve for "
                            f"(model reads: {', '.join(model.exo)})")
        if n in spec.inputs and not (spec.inputs[n].op == "name"):
            raise TsidError(f"{path}: [trim] {role} = '{n}': an input defined by an expression cannot be "
                            "trimmed; trim a channel-valued input or signal")
    a_lo, a_hi = cfg.get("alpha", [-0.2, 0.35])
    e_lo, e_hi = cfg.get("elevator_range", [-0.5, 0.5])
    t_lo, t_hi = cfg.get("thrust_range", [0.0, np.inf])

    channels = {k: r.value for k, r in spec.references.items() if r.value is not None}
    channels.update({k: float(v) for k, v in condition.items() if k in readable})
    exo = _exo_values(model, channels)
    ie, it = model.exo.index(elev), model.exo.index(thr)
    geo = spec.aircraft
    overrides = _mass_overrides(condition, readable, geo)
    psi = float(condition.get("psi", 0.0))

    states = ac.states
    nx = len(states)
    ix = {s: i for i, s in enumerate(states)}
    extra = ac.extra_states
    iextra = [ix[s] for s in extra]
    th1 = np.asarray(theta, dtype=float)[None, :]

    def evaluate(z):
        alpha, de, T = z[0], z[1], z[2]
        x = np.zeros((nx, 1))
        x[ix["u"]] = V * np.cos(alpha)
        x[ix["w"]] = V * np.sin(alpha)
        x[ix["theta"]] = alpha
        x[ix["psi"]] = psi
        x[ix["h"]] = h
        for j, s in enumerate(extra):
            x[ix[s]] = z[3 + j]
        w = exo.copy()
        w[ie], w[it] = de, T
        ac.add_wind(th1, x, w[:, None], 0.0, overrides)
        return model.evaluate(th1, x.T, w[None, :], 0.0, overrides), x, w

    def residual(z):
        p, _, _ = evaluate(z)
        r = [_f(p["udot"]) / G, _f(p["wdot"]) / G, _f(p["qdot"])]
        if extra:
            r += [float(d) for d in p.xdot[0, iextra]]
        return np.array(r)

    p0, _, _ = evaluate(np.r_[0.0, 0.0, 0.0, np.zeros(len(extra))])
    mass = _f(p0["m_ac"])
    qS = _f(p0["rho"]) * 0.5 * V * V * geo.S
    guess_T = np.clip(0.08 * mass * G, t_lo, t_hi if np.isfinite(t_hi) else 1e12)
    lo = np.r_[a_lo, e_lo, t_lo, np.full(len(extra), -np.inf)]
    hi = np.r_[a_hi, e_hi, t_hi, np.full(len(extra), np.inf)]
    x_extra0 = [channels.get(s, 0.0) for s in extra]
    best = None
    with np.errstate(all="ignore"):
        for a0 in (np.clip(mass * G / (qS * 5.0), a_lo, a_hi), 0.0, 0.5 * (a_lo + a_hi)):
            z0 = np.clip(np.r_[a0, 0.0, guess_T, x_extra0], lo + 1e-12 * (hi - lo), hi)
            z0 = np.where(np.isfinite(z0), z0, 0.0)
            sol = least_squares(residual, z0, bounds=(lo, hi), x_scale="jac", xtol=1e-14, ftol=1e-14,
                                gtol=1e-14, max_nfev=400)
            if best is None or sol.cost < best.cost:
                best = sol
            if np.max(np.abs(sol.fun)) < TOL:
                break
    z = best.x
    res = best.fun
    if not np.all(np.isfinite(res)) or np.max(np.abs(res)) > TOL:
        raise TsidError(_no_trim(path, h, V, z, res, (a_lo, a_hi), (e_lo, e_hi), (t_lo, t_hi), elev, thr))
    p, x, w = evaluate(z)
    lateral = np.array([_f(p["vdot"]) / G, _f(p["pdot"]), _f(p["rdot"])])
    sig = {n: float(w[j]) for j, n in enumerate(model.exo)}
    out_channels = {n: channels.get(n, 0.0) for n in model.signals}
    for n in (elev, thr):
        if n not in spec.inputs:
            out_channels[n] = sig[n]
        else:
            out_channels[spec.inputs[n].value] = sig[n]
    out_channels.update(v_tas=V, alpha=float(z[0]), beta=0.0, theta=float(z[0]), phi=0.0, psi=psi,
                        h=h, p=0.0, q=0.0, r=0.0)
    for s in extra:
        out_channels.setdefault(s, float(x[ix[s], 0]))
    return TrimResult(alpha=float(z[0]), theta=float(z[0]), elevator=float(z[1]), thrust=float(z[2]),
                      x0=x[:, 0].copy(), signals=sig, residual=res, lateral=lateral,
                      condition=dict(condition), states=list(states), channels=out_channels)


def _f(x) -> float:
    return float(x[0])


def _exo_values(model, channels: dict[str, float]) -> np.ndarray:
    """Exogenous vector at the trim point: inputs evaluated from the condition's channels (0 when
    not given), signals as given (0 when not given)."""
    spec = model.spec
    out = np.zeros(len(model.exo))
    for j, n in enumerate(model.exo):
        if n in spec.inputs:
            node = substitute(spec.inputs[n], model._const)
            used = sorted(names(node))
            slot = {m: i for i, m in enumerate(used)}
            vals = [np.array(channels.get(m, 0.0)) for m in used]
            out[j] = float(build(node, slot, spec.tables)(vals))
        else:
            out[j] = channels.get(n, 0.0)
    return out


def _no_trim(path, h, V, z, res, arange, erange, trange, elev, thr) -> str:
    why = []
    tol = 1e-6
    if z[0] >= arange[1] - tol * max(1.0, abs(arange[1])):
        why.append(f"alpha at its upper limit {arange[1]:.3f} rad: not enough lift (below the stall speed?)")
    if z[0] <= arange[0] + tol * max(1.0, abs(arange[0])):
        why.append(f"alpha at its lower limit {arange[0]:.3f} rad")
    if z[1] >= erange[1] - tol * max(1.0, abs(erange[1])) or z[1] <= erange[0] + tol * max(1.0, abs(erange[0])):
        why.append(f"elevator '{elev}' saturated at {z[1]:.4g}")
    if z[2] >= trange[1] - tol * max(1.0, abs(trange[1])):
        why.append(f"thrust '{thr}' at its maximum {z[2]:.4g}")
    if z[2] <= trange[0] + tol * max(1.0, abs(trange[0])):
        why.append(f"thrust '{thr}' at its minimum {z[2]:.4g} (drag too low to balance: descending?)")
    if not why:
        why.append("the solver did not converge")
    r = ", ".join(f"{x:.2e}" for x in res[:3])
    return (f"{path}: no level-flight trim at h = {h:g} m, v_tas = {V:g} m/s: {'; '.join(why)} "
            f"(residual udot/g, wdot/g, qdot = {r})")


def _trim_reduced(model, condition: dict, theta: np.ndarray) -> TrimResult:
    """Level-flight trim of the reduced-order form (module docstring)."""
    ac = model.aircraft
    spec = model.spec
    geo = spec.aircraft
    cfg = geo.trim
    path = spec.path
    integ = ac.integrate
    if not {"alpha", "q"} <= set(integ):
        raise TsidError(f"{path}: trim needs a model that integrates alpha and q (options.integrate = {integ})")
    h, V = _condition(model, condition)
    readable = set(model.signals) | set(spec.references)
    with_thrust = "V" in integ
    elev = cfg.get("elevator", "de" if "de" in model.exo else None)
    thr = cfg.get("thrust", "thrust" if "thrust" in model.exo else None)
    roles = (("elevator", elev), ("thrust", thr)) if with_thrust else (("elevator", elev),)
    for role, n in roles:
        if n is None or n not in model.exo:
            raise TsidError(f"{path}: [trim] {role}: name the input or signal to solve for "
                            f"(model reads: {', '.join(model.exo)})")
        if n in spec.inputs and not (spec.inputs[n].op == "name"):
            raise TsidError(f"{path}: [trim] {role} = '{n}': an input defined by an expression cannot be "
                            "trimmed; trim a channel-valued input or signal")
    if not with_thrust and (thr is None or thr not in model.exo):
        thr = None
    a_lo, a_hi = cfg.get("alpha", [-0.2, 0.35])
    e_lo, e_hi = cfg.get("elevator_range", [-0.5, 0.5])
    t_lo, t_hi = cfg.get("thrust_range", [0.0, np.inf])
    channels = {k: r.value for k, r in spec.references.items() if r.value is not None}
    channels.update({k: float(v) for k, v in condition.items() if k in readable})
    exo = _exo_values(model, channels)
    col = {}
    for j, n in enumerate(model.exo):
        col.setdefault(n, j)
    overrides = _mass_overrides(condition, readable, geo)
    psi = float(condition.get("psi", 0.0))
    _, _, rho, a_snd = (float(x) for x in isa(h))
    states = ac.states
    ix = {s: i for i, s in enumerate(states)}
    extra = ac.extra_states
    iextra = [ix[s] for s in extra]
    th1 = np.asarray(theta, dtype=float)[None, :]
    held_T = channels.get(thr, 0.0) if thr is not None else 0.0
    nz = 3 if with_thrust else 2

    def motion(alpha):
        return {"V": V, "v_tas": V, "alpha": alpha, "beta": 0.0, "p": 0.0, "q": 0.0, "r": 0.0, "phi": 0.0,
                "theta": alpha, "psi": psi, "h": h, "ax_cg": G * np.sin(alpha), "ay_cg": 0.0,
                "az_cg": -G * np.cos(alpha), "qbar": 0.5 * rho * V * V, "rho": rho, "mach": V / a_snd}

    def evaluate(z):
        alpha, de = z[0], z[1]
        T = z[2] if with_thrust else held_T
        m = motion(alpha)
        x = np.zeros(len(states))
        for s in integ:
            x[ix[s]] = m[s]
        for j, s in enumerate(extra):
            x[ix[s]] = z[nz + j]
        w = exo.copy()
        for n, val in m.items():
            if n in col and n not in spec.inputs:
                w[col[n]] = val
        w[col[elev]] = de
        if thr is not None:
            w[col[thr]] = T
        return model.evaluate(th1, x[None, :], w[None, :], 0.0, overrides), x, w

    def residual(z):
        p, _, _ = evaluate(z)
        r = [_f(p["alpha_dot"]) * V / G, _f(p["qdot"])]
        if with_thrust:
            r.append(_f(p["Vdot"]) / G)
        if extra:
            r += [float(d) for d in p.xdot[0, iextra]]
        return np.array(r)

    lo = np.r_[a_lo, e_lo, [t_lo] if with_thrust else [], np.full(len(extra), -np.inf)]
    hi = np.r_[a_hi, e_hi, [t_hi] if with_thrust else [], np.full(len(extra), np.inf)]
    p0, _, _ = evaluate(np.r_[0.0, 0.0, [0.0] if with_thrust else [], np.zeros(len(extra))])
    mass = _f(p0["m_ac"])
    qS = 0.5 * rho * V * V * geo.S
    guess_T = np.clip(0.08 * mass * G, t_lo, t_hi if np.isfinite(t_hi) else 1e12)
    x_extra0 = [channels.get(s, 0.0) for s in extra]
    best = None
    with np.errstate(all="ignore"):
        for a0 in (np.clip(mass * G / (qS * 5.0), a_lo, a_hi), 0.0, 0.5 * (a_lo + a_hi)):
            z0 = np.clip(np.r_[a0, 0.0, [guess_T] if with_thrust else [], x_extra0], lo + 1e-12 * (hi - lo), hi)
            z0 = np.where(np.isfinite(z0), z0, 0.0)
            sol = least_squares(residual, z0, bounds=(lo, hi), x_scale="jac", xtol=1e-14, ftol=1e-14,
                                gtol=1e-14, max_nfev=400)
            if best is None or sol.cost < best.cost:
                best = sol
            if np.max(np.abs(sol.fun)) < TOL:
                break
    z, res = best.x, best.fun
    if not np.all(np.isfinite(res)) or np.max(np.abs(res)) > TOL:
        zz = np.r_[z[:2], z[2] if with_thrust else 0.5 * (t_lo + (t_hi if np.isfinite(t_hi) else t_lo + 1.0))]
        raise TsidError(_no_trim(path, h, V, zz, res, (a_lo, a_hi), (e_lo, e_hi),
                                 (t_lo, t_hi) if with_thrust else (-np.inf, np.inf), elev, thr))
    p, x, w = evaluate(z)
    lateral = np.array([_f(p["beta_dot"]) * V / G, _f(p["pdot"]), _f(p["rdot"])])
    sig = {n: float(w[j]) for j, n in enumerate(model.exo)}
    out_channels = {n: channels.get(n, 0.0) for n in model.signals}
    for n in (elev, thr):
        if n is None:
            continue
        if n not in spec.inputs:
            out_channels[n] = sig[n]
        else:
            out_channels[spec.inputs[n].value] = sig[n]
    m = motion(float(z[0]))
    out_channels.update({k: float(v) for k, v in m.items()
                         if k != "V" and (k in MOTION_CHANNELS or k in model.signals)})
    for s in extra:
        out_channels.setdefault(s, float(x[ix[s]]))
    return TrimResult(alpha=float(z[0]), theta=float(z[0]), elevator=float(z[1]),
                      thrust=float(z[2]) if with_thrust else float(held_T), x0=x.copy(), signals=sig,
                      residual=res, lateral=lateral, condition=dict(condition), states=list(states),
                      channels=out_channels)


MOTION_CHANNELS = ("v_tas", "alpha", "beta", "p", "q", "r", "phi", "theta", "psi", "h")

