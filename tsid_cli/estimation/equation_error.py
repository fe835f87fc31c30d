"""Equation-error start values for output error (`start = "equation-error"`).

The model's own equations are evaluated along the MEASURED trajectory and regressed on measured
derivatives, so no integration is needed:
- state-space kind: state derivatives xdot_j(x_meas, u, theta) against the measured derivative of
  each state (channel `<state>dot` when recorded, e.g. qdot, otherwise a Savitzky-Golay
  derivative of the state channel). State j is measured by the channel of the same name or by
  the channel named in the model file's `[estimation] measured = { V = "v_tas" }`;
- aircraft kind: specific force at the c.g. ax_cg, ay_cg, az_cg (m/s^2) and angular accelerations
  pdot, qdot, rdot (rad/s^2) against the channels ax, ay, az and pdot, qdot, rdot (or the
  derivatives of p, q, r); this is regression of the measured force and moment coefficients
  scaled by qbar S / m and qbar S (b, c) / I.
Linearised in theta by finite differences (exact for the usual models that are linear in their
parameters; repeated a few times otherwise) and solved by weighted least squares (each equation
weighted by the inverse of its residual variance). Expressions of time are evaluated at t = 0 and
delays at their steady value (start values only).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..common.signals import rate_derivative
from ..errors import TsidError
from .lesq import OlsResult, ols

AIRCRAFT_TARGETS = [("ax_cg", "ax", None), ("ay_cg", "ay", None), ("az_cg", "az", None),
                    ("pdot", "pdot", "p"), ("qdot", "qdot", "q"), ("rdot", "rdot", "r")]
CHUNK = 400_000


def state_histories(model, segments: list[dict], data, what: str = "equation-error start") -> np.ndarray:
    """Measured states x[S, N, nx] (padded samples repeat the last value); `what` names the
    estimator in the messages."""
    s_count, n_max = data.mask.shape
    states = list(model.states)
    x = np.zeros((s_count, n_max, len(states)))
    measured = model.spec.estimation.get("measured", {})
    for i, seg in enumerate(segments):
        n = int(data.n[i])
        cols = _aircraft_states(seg, data.names[i], what) if model.kind == "aircraft" else {}
        for j, s in enumerate(states):
            if s in cols:
                col = cols[s]
            else:
                ch = measured.get(s, s)
                if ch not in seg:
                    raise TsidError(f"{data.names[i]}: {what} needs the measured state '{s}' "
                                    f"(no channel '{ch}'; map it in [estimation] measured = {{ {s} = \"...\" }})")
                col = np.asarray(seg[ch], float)
            x[i, :n, j] = col[:n]
            x[i, n:, j] = col[n - 1]
    return x


def _aircraft_states(seg: dict, label: str, what: str) -> dict[str, np.ndarray]:
    for ch in ("v_tas", "alpha"):
        if ch not in seg:
            raise TsidError(f"{label}: {what} needs channel '{ch}'")
    v, al = np.asarray(seg["v_tas"], float), np.asarray(seg["alpha"], float)
    be = np.asarray(seg.get("beta", np.zeros_like(v)), float)
    out = {"u": v * np.cos(al) * np.cos(be), "v": v * np.sin(be), "w": v * np.sin(al) * np.cos(be)}
    for ch in ("p", "r", "phi", "psi"):
        if ch not in seg:
            out[ch] = np.zeros_like(v)
    return out


def _targets(model, segments: list[dict], data) -> tuple[list[str], Callable, np.ndarray]:
    """Names, reader (Point -> [M, k]) and measured values [S, N, k] of the regressed quantities."""
    s_count, n_max = data.mask.shape
    if model.kind == "aircraft":
        spec = list(AIRCRAFT_TARGETS)
        names = [name for name, *_ in spec]

        def read(point):
            return np.stack([point[n] for n in names], axis=1)
    else:
        measured = model.spec.estimation.get("measured", {})
        spec = [(f"{s}dot", f"{s}dot", measured.get(s, s)) for s in model.states]
        names = [name for name, *_ in spec]

        def read(point):
            return point.xdot
    y = np.zeros((s_count, n_max, len(spec)))
    for i, seg in enumerate(segments):
        n = int(data.n[i])
        for k, (name, ch, integral) in enumerate(spec):
            if ch in seg:
                col = np.asarray(seg[ch], float)
            elif integral is not None and integral in seg:
                col = rate_derivative(np.asarray(seg[integral], float), data.dt, 0.2, 2, axis=-1)
            else:
                raise TsidError(f"{data.names[i]}: equation-error start needs channel '{ch}' for {name}")
            y[i, :n, k] = col[:n]
    return names, read, y


def predict(model, theta: np.ndarray, x: np.ndarray, data, read: Callable) -> np.ndarray:
    """The model's values read from its Point (`read(point) -> [M, k]`) at the measured states
    x[S,N,nx], for theta[B,P]: [B,S,N,k]."""
    b = theta.shape[0]
    s_count, n_max, nx = x.shape
    m_one = s_count * n_max
    xs = x.reshape(m_one, nx).T
    ws = data.E.reshape(m_one, -1).T
    out = None
    per = max(1, CHUNK // max(m_one, 1))
    for b0 in range(0, b, per):
        bb = theta[b0:b0 + per]
        nb = bb.shape[0]
        # [M, nx] views of contiguous [nx, M] rows: the engine works on the rows
        vals = read(model.evaluate(np.repeat(bb, m_one, axis=0), np.tile(xs, nb).T, np.tile(ws, nb).T))
        if out is None:
            out = np.empty((b, m_one, vals.shape[1]))
        out[b0:b0 + nb] = vals.reshape(nb, m_one, -1)
    return out.reshape(b, s_count, n_max, -1)


def start_values(model, segments: list[dict], data, theta0: np.ndarray, free: np.ndarray,
                 iterations: int = 3) -> tuple[np.ndarray, OlsResult | None]:
    """Equation-error estimate of the free parameters (fixed ones keep theta0); also the last
    least-squares fit of the correction (weighted regressors: its sigmas and correlations are
    those of the estimate; its R^2 is that of the last correction), None when nothing is free."""
    x = state_histories(model, segments, data)
    names, read, y = _targets(model, segments, data)
    mask = np.asarray(data.mask, bool)
    idx = np.flatnonzero(free)
    theta = np.asarray(theta0, float).copy()
    if not len(idx):
        return theta, None
    fit = None
    for _ in range(iterations):
        h = 1e-6 * np.maximum(np.abs(theta[idx]), 1.0)
        batch = np.repeat(theta[None], 1 + len(idx), axis=0)
        batch[1 + np.arange(len(idx)), idx] += h
        with np.errstate(all="ignore"):
            f = predict(model, batch, x, data, read)
        jac = (f[1:] - f[0]) / h[:, None, None, None]              # [nf, S, N, k]
        r = y - f[0]
        ok = mask[..., None] & np.isfinite(r) & np.isfinite(jac).all(axis=0)
        var = np.array([np.var(r[..., k][ok[..., k]]) if ok[..., k].any() else np.inf for k in range(len(names))])
        wts = np.where(var > 0, 1.0 / np.sqrt(var), 0.0)
        rows = ok & (wts > 0)[None, None, :]
        a = (jac * wts)[:, rows].T                                 # [rows, nf]
        rhs = (r * wts)[rows]
        live = np.abs(a).sum(axis=0) > 0
        if not live.any():
            break
        fit = ols(a[:, live], rhs, [model.param_names[i] for i in idx[live]], intercept=False)
        step = np.zeros(len(idx))
        step[live] = fit.value
        theta[idx] += step
        if np.max(np.abs(step) / np.maximum(np.abs(theta[idx]), 1e-12)) < 1e-9:
            break
    bounded = np.clip(theta, model.lower, model.upper)
    return bounded, fit
