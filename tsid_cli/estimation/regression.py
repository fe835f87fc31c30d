"""Equation-error and stepwise-regression fits of a model file (point-identify `method =
"equation-error"` or `"stepwise"`): the model's own equations evaluated at the measured states
and regressed on measured quantities, with the statistics of Klein & Morelli (2006), ch. 5.

Input: a `Model` (docs/models.md), its `Prepared` data and the segments' channel dicts (SI),
`FitOptions`. Each equation pairs a model quantity with a measured one:
- `<state>dot` (a state derivative) with the channel `<state>dot` when recorded, else the
  Savitzky-Golay derivative of the state's channel (`d(<channel>)`; equation_error.py);
- an output with its channel;
- for the aircraft kind, an aerodynamic coefficient (CL CD CY / CX CY CZ, Cl Cm Cn) with the
  measured coefficient (`from-accelerations`): the rigid-body equations inverted at the measured
  specific forces and angular accelerations, moments with the inertia terms and transferred to
  the moment reference point (coeffs.py), mass properties and thrust as the model computes them
  at the measured state (C_meas = C_model + the change of C that moves the model's
  accelerations onto the measured ones);
- or any model variable with a named channel.
The regressors are the model's sensitivities to its free parameters at the measured states
(`Model.evaluate`, forward differences; exact for models linear in their parameters, which is
what regression assumes; nonlinear ones are iterated as Gauss-Newton). Equations that share free
parameters are solved together, each weighted by the inverse of its residual standard deviation;
the others alone (iterated until no parameter moves by more than 1e-4 of its sigma or 1e-10 of
its value). With
`trim = "segment"` every segment gets its own constant per equation
(`trim_<equation>_<segment>`, the value of the measured quantity where the model's regressors
vanish): the trim values are removed, and the model's own constant terms (columns constant in
every segment) are absorbed by them and not estimated.

`stepwise` selects, per group, the model parameters to keep by partial F (enter while above
`f_in`, leave below `f_out`; swr.py); those left out are held at zero (flag `excluded`).

Output: a `problem.Fit` (units as the model's parameters; fitted and measured quantities in
the equations' units) whose `result` has the fields of an output-error result: value, std
(s^2 (X^T X)^-1), std_corrected (colored residuals, the fit's `colored` definition, per segment
and across a group's equations), correlation, flags, fitted values and residuals per segment;
`regression` holds per group R^2 and PRESS per equation, F, s^2, degrees of freedom and the
stepwise steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..common.signals import rate_derivative
from ..errors import TsidError
from . import coeffs, stats
from .equation_error import predict, state_histories
from .lesq import OlsResult, ols
from .oem import OemResult
from .swr import stepwise

COEFFICIENTS = {"CX", "CY", "CZ", "CL", "CD", "Cl", "Cm", "Cn"}
FROM_ACCELERATIONS = "from-accelerations"
DERIVATIVE_WINDOW_S = 0.2      # Savitzky-Golay window (quadratic) of a differentiated channel, as equation_error.py
MAX_ITER = 30
STEP_SIGMA = 1e-4              # the iterations end when no parameter moves by more than this many sigmas
STEP_REL = 1e-10               # (or by this relative amount: noise-free data have no sigma to speak of)


@dataclass
class Equation:
    """One regressed equation: the model quantity `name`, what it is regressed on (`measured`: a
    channel, `d(<channel>)` or `from-accelerations`) and its unit."""

    name: str
    measured: str
    unit: str
    read: Callable
    fallback: str | None = None    # d(<channel>) used where `measured` is not recorded (a default)


def equations(model, given: list[str] | dict[str, str] | None, where: str) -> list[Equation]:
    """The fit's equations: the given ones (a list of model quantities with their default
    measured side, or a table model quantity -> measured), else every state derivative
    (state-space kind) or every aerodynamic coefficient the model defines (aircraft kind)."""
    from .problem import _unit_of

    if given is None:
        if model.kind == "aircraft":
            names = [c for c in ("CL", "CD", "CX", "CY", "CZ", "Cl", "Cm", "Cn") if c in model.terms]
        else:
            names = [f"{s}dot" for s in model.states]
        pairs = [(n, None) for n in names]
    elif isinstance(given, dict):
        pairs = list(given.items())
    else:
        pairs = [(n, None) for n in given]
    out = []
    states = list(model.states)
    measured = model.spec.estimation.get("measured", {})
    for name, meas in pairs:
        read, default, unit = _reader(model, name, states, measured, where)
        fallback = None
        if meas is None and name.endswith("dot") and name[:-3] in states:
            fallback = f"d({measured.get(name[:-3], name[:-3])})"
        meas = meas or default
        if meas is None:
            raise TsidError(f"{where}: equation '{name}' needs its measured quantity (equations = "
                            f"{{ {name} = \"<channel>\" }})")
        if meas == FROM_ACCELERATIONS and not (model.kind == "aircraft" and name in COEFFICIENTS):
            raise TsidError(f"{where}: equation '{name}': '{FROM_ACCELERATIONS}' gives aerodynamic coefficients "
                            "of the aircraft kind only")
        out.append(Equation(name, meas, unit or _unit_of(_channel_of(meas)), read, fallback))
    return out


def _reader(model, name: str, states: list[str], measured: dict, where: str):
    """(Point -> [M] reader, default measured side, unit) of a model quantity."""
    from .problem import _unit_of

    if name.endswith("dot") and name[:-3] in states:
        j = states.index(name[:-3])
        unit = _unit_of(name) or _unit_of(measured.get(name[:-3], name[:-3]))
        unit = unit if _unit_of(name) or not unit else f"{unit}/s"
        return (lambda p: p.xdot[:, j]), name, unit
    if model.kind == "aircraft" and name in COEFFICIENTS:
        return (lambda p: p[name]), FROM_ACCELERATIONS, "1"
    if name in model.outputs:
        return (lambda p: p.output(name)), name, _unit_of(name)
    if name in model.variables:
        return (lambda p: p[name]), None, _unit_of(name)
    raise TsidError(f"{where}: equation '{name}' is no quantity of the model (a state derivative "
                    f"{', '.join(s + 'dot' for s in states)}, an output {', '.join(model.outputs)}, a coefficient "
                    "or a definition)")


def _channel_of(measured: str) -> str:
    return measured[2:-1] if measured.startswith("d(") and measured.endswith(")") else measured


def measured_values(model, eqs: list[Equation], segments: list[dict], data, x: np.ndarray,
                    theta: np.ndarray) -> np.ndarray:
    """The measured side of every equation [S, N, k] (NaN where a segment ends)."""
    s_count, n_max = data.mask.shape
    out = np.full((s_count, n_max, len(eqs)), np.nan)
    coef = [k for k, e in enumerate(eqs) if e.measured == FROM_ACCELERATIONS]
    if coef:
        out[..., coef] = measured_coefficients(model, [eqs[k].name for k in coef], segments, data, x, theta)
    for i, seg in enumerate(segments):
        n = int(data.n[i])
        for k, e in enumerate(eqs):
            if e.measured == FROM_ACCELERATIONS:
                continue
            if e.fallback and e.measured not in seg:
                e.measured = e.fallback
            ch = _channel_of(e.measured)
            if ch not in seg:
                raise TsidError(f"segment {data.names[i]}: equation '{e.name}' is regressed on channel '{ch}', "
                                "which the flight does not have")
            col = np.asarray(seg[ch], float)[:n]
            if ch != e.measured:
                col = rate_derivative(col, data.dt, DERIVATIVE_WINDOW_S, 2)
            out[i, :n, k] = col
    return out


def _accelerations(segments: list[dict], data) -> np.ndarray:
    """Measured specific force at the c.g. and angular accelerations [S, N, 6] (ax_cg.. or ax..,
    pdot.. or the derivatives of p q r)."""
    s_count, n_max = data.mask.shape
    out = np.full((s_count, n_max, 6), np.nan)
    for i, seg in enumerate(segments):
        n = int(data.n[i])
        for k, ch in enumerate(("ax", "ay", "az")):
            name = f"{ch}_cg" if f"{ch}_cg" in seg else ch
            if name not in seg:
                raise TsidError(f"segment {data.names[i]}: measured coefficients need channel '{ch}_cg' or '{ch}'")
            out[i, :n, k] = np.asarray(seg[name], float)[:n]
        for k, ch in enumerate(("p", "q", "r")):
            if f"{ch}dot" in seg:
                out[i, :n, 3 + k] = np.asarray(seg[f"{ch}dot"], float)[:n]
            elif ch in seg:
                out[i, :n, 3 + k] = rate_derivative(np.asarray(seg[ch], float)[:n], data.dt, DERIVATIVE_WINDOW_S, 2)
            else:
                raise TsidError(f"segment {data.names[i]}: measured coefficients need channel '{ch}dot' or '{ch}'")
    return out


POINT = ("CL", "CD", "CX", "CY", "CZ", "Cl", "Cm", "Cn", "qbar", "alpha", "m_ac", "I_xx", "I_yy", "I_zz", "I_xz",
         "x_cg", "y_cg", "z_cg", "ax_cg", "ay_cg", "az_cg", "pdot", "qdot", "rdot")


def measured_coefficients(model, names: list[str], segments: list[dict], data, x: np.ndarray,
                          theta: np.ndarray) -> np.ndarray:
    """Measured aerodynamic coefficients [S, N, len(names)] of an aircraft-kind model: the
    model's coefficients at the measured states plus the change that moves its specific forces
    and angular accelerations onto the measured ones (forces m da / (qbar S); moments about the
    c.g. from the inertia equations, I dw', moved to the moment reference point)."""
    ac = model.spec.aircraft
    meas = _accelerations(segments, data)
    vals = predict(model, theta[None], x, data, lambda p: np.stack([p[n] for n in POINT], axis=1))[0]
    v = {n: vals[..., j] for j, n in enumerate(POINT)}
    d_acc = [meas[..., k] - v[n] for k, n in enumerate(("ax_cg", "ay_cg", "az_cg", "pdot", "qdot", "rdot"))]
    dcx, dcy, dcz = coeffs.force_coefficients(v["qbar"], ac.S, v["m_ac"], *d_acc[:3])
    zero = np.zeros_like(v["qbar"])
    dl, dm, dn = coeffs.moment_coefficients(v["qbar"], ac.S, ac.b, ac.c, v["I_xx"], v["I_yy"], v["I_zz"], v["I_xz"],
                                            zero, zero, zero, *d_acc[3:])
    # M_cg = M_mrp + d x F with d = r_mrp - r_cg: the moment change about the mrp is dM_cg - d x dF
    arm = np.stack([ac.mrp[i] - v[n] for i, n in enumerate(("x_cg", "y_cg", "z_cg"))], axis=-1)
    dforce = np.stack([dcx, dcy, dcz], axis=-1) * v["qbar"][..., None] * ac.S
    dmom = np.cross(arm, dforce) / (v["qbar"][..., None] * ac.S * np.array([ac.b, ac.c, ac.b]))
    dl, dm, dn = dl - dmom[..., 0], dm - dmom[..., 1], dn - dmom[..., 2]
    dcl, dcd = coeffs.wind_from_body(dcx, dcz, v["alpha"])
    delta = {"CX": dcx, "CY": dcy, "CZ": dcz, "CL": dcl, "CD": dcd, "Cl": dl, "Cm": dm, "Cn": dn}
    return np.stack([v[n] + delta[n] for n in names], axis=-1)


def _groups(uses: np.ndarray) -> list[list[int]]:
    """Equations connected by shared parameters (uses [k, P] bool), each group in order."""
    k = uses.shape[0]
    label = list(range(k))

    def root(i):
        while label[i] != i:
            i = label[i]
        return i

    for a in range(k):
        for b in range(a + 1, k):
            if (uses[a] & uses[b]).any():
                label[root(b)] = root(a)
    out: dict[int, list[int]] = {}
    for i in range(k):
        out.setdefault(root(i), []).append(i)
    return list(out.values())


def run(model, data, segments: list[dict], options, segment_names: list[str], where: str = "fit"):
    """The regression fit of `options` (method equation-error or stepwise) as a `problem.Fit`."""
    from .problem import Fit, _input_names, enough_samples, start_parameters

    t_start = time.perf_counter()
    what = f"{where} (method = \"{options.method}\")"
    theta0, free, lower, upper = start_parameters(model, options, where)
    params = list(model.parameters)
    pnames = [p.name for p in params]
    eqs = equations(model, options.equations, where)
    x = state_histories(model, segments, data, what)
    z = measured_values(model, eqs, segments, data, x, theta0)
    mask = np.asarray(data.mask, bool)
    s_count, n_max, k_count = z.shape
    enough_samples(int(mask.sum()), int(free.sum()), 0, 0, what)

    def read(point):
        return np.stack([e.read(point) for e in eqs], axis=1)

    idx = np.flatnonzero(free)
    theta = theta0.copy()
    f, jac = _linearise(model, theta, idx, x, data, read)
    ok = mask[..., None] & np.isfinite(z) & np.isfinite(f) & np.isfinite(jac).all(axis=0)
    uses = np.array([[np.any(jac[j, ..., k][ok[..., k]] != 0.0) for j in range(len(idx))] for k in range(k_count)])
    uses = uses.reshape(k_count, len(idx))
    warnings = []
    live = [k for k in range(k_count) if uses[k].any()]
    for k in range(k_count):
        if k not in live and options.equations is not None:
            warnings.append(f"equation {eqs[k].name}: no free parameter enters it (not regressed)")
    groups = [[live[i] for i in g] for g in _groups(uses[live])] if live else []
    constant = _constant_columns(jac, ok, uses)
    selected: dict[int, np.ndarray] = {}
    weights = np.ones(k_count)
    fits: dict[int, tuple] = {}     # group -> (OlsResult, columns, rows [S, N, kg], weights, design)
    steps: dict[int, list] = {}
    iterations = 0
    converged = False
    for it in range(MAX_ITER):
        iterations = it + 1
        step_max = 0.0
        for gi, g in enumerate(groups):
            if gi not in selected:
                keep = uses[g].any(axis=0)
                selected[gi] = np.flatnonzero(keep & ~constant if options.trim == "segment" else keep)
            cols = selected[gi]
            rows = ok[..., g]                                               # [S, N, kg]
            w = weights[g]
            zstar = z[..., g] - f[..., g] + np.einsum("jsnk,j->snk", jac[cols][..., g], theta[idx[cols]])
            xa = (jac[cols][..., g] * w).transpose(1, 2, 3, 0)[rows]      # [R, nc]
            za = (zstar * w)[rows]
            base, base_names = _trim_columns(rows, w, options.trim, [eqs[k].name for k in g], segment_names)
            if options.method == "stepwise" and gi not in steps:
                names = [pnames[idx[c]] for c in cols]
                forced = [pnames[idx[c]] for c in cols if constant[c]] if options.trim == "none" else []
                sw = stepwise(xa, za, names, f_in=options.f_in, f_out=options.f_out, include=forced,
                              colored=options.colored, base=base, base_names=base_names, layout=rows)
                keep = [names.index(s) for s in sw.selected]
                selected[gi] = cols = cols[sorted(keep)]
                steps[gi] = sw.steps
                xa = (jac[cols][..., g] * w).transpose(1, 2, 3, 0)[rows]
                zstar = z[..., g] - f[..., g] + np.einsum("jsnk,j->snk", jac[cols][..., g], theta[idx[cols]])
                za = (zstar * w)[rows]
            full = np.column_stack([base, xa]) if base.shape[1] else xa
            if not full.shape[1]:
                continue
            fit = ols(full, za, base_names + [pnames[idx[c]] for c in cols], intercept=True, colored=options.colored,
                      layout=rows)
            new = fit.value[base.shape[1]:]
            old = theta[idx[cols]]
            allowed = np.maximum(STEP_SIGMA * np.nan_to_num(fit.std[base.shape[1]:]), STEP_REL * np.abs(new))
            moved = np.abs(new - old) / np.maximum(allowed, 1e-300)
            step_max = max(step_max, float(np.max(moved, initial=0.0)))
            theta[idx[cols]] = new
            fits[gi] = (fit, cols, rows, w.copy(), full)
        if options.method == "stepwise":
            for gi, g in enumerate(groups):
                candidates = uses[g].any(axis=0) & ~(constant & (options.trim == "segment"))
                theta[idx[np.setdiff1d(np.flatnonzero(candidates), selected.get(gi, []))]] = 0.0
        f, jac = _linearise(model, theta, idx, x, data, read)
        weights = _weights(z, f, ok, groups, weights)
        if step_max < 1.0 and it > 0:
            converged = True
            break
    return _result(model, options, eqs, groups, fits, steps, theta, theta0, free, idx, uses, constant, selected,
                   z, ok, mask, data, segment_names, warnings, iterations, converged, t_start,
                   _input_names(model), Fit, lower, upper)


def _linearise(model, theta: np.ndarray, idx: np.ndarray, x: np.ndarray, data, read) -> tuple[np.ndarray, ...]:
    """Equation values f [S, N, k] at theta and their sensitivities to the free parameters
    [nf, S, N, k] (forward differences, step 1e-6 max(|theta|, 1))."""
    h = 1e-6 * np.maximum(np.abs(theta[idx]), 1.0)
    batch = np.repeat(theta[None], 1 + len(idx), axis=0)
    batch[1 + np.arange(len(idx)), idx] += h
    with np.errstate(all="ignore"):
        vals = predict(model, batch, x, data, read)
    return vals[0], (vals[1:] - vals[0]) / h[:, None, None, None]


def _constant_columns(jac: np.ndarray, ok: np.ndarray, uses: np.ndarray) -> np.ndarray:
    """Free parameters whose regressor is constant within every segment in every equation it
    enters (the model's constant terms): [nf] bool."""
    out = np.zeros(jac.shape[0], bool)
    for j in range(jac.shape[0]):
        flat = True
        for k in np.flatnonzero(uses[:, j]):
            for s in range(jac.shape[1]):
                col = jac[j, s, :, k][ok[s, :, k]]
                if col.size and np.ptp(col) > 1e-9 * max(np.max(np.abs(col)), 1e-300):
                    flat = False
        out[j] = flat and uses[:, j].any()
    return out


def _trim_columns(rows: np.ndarray, w: np.ndarray, trim: str, names: list[str],
                  segments: list[str]) -> tuple[np.ndarray, list[str]]:
    """One indicator column per segment and equation of a group (weighted like its rows), or none."""
    if trim != "segment":
        return np.zeros((int(rows.sum()), 0)), []
    s_count, _, kg = rows.shape
    cols, labels = [], []
    for k in range(kg):
        for s in range(s_count):
            if not rows[s, :, k].any():
                continue
            ind = np.zeros(rows.shape)
            ind[s, :, k] = w[k]
            cols.append(ind[rows])
            labels.append(f"trim_{names[k]}_{segments[s]}")
    return np.column_stack(cols), labels


def _weights(z, f, ok, groups, old) -> np.ndarray:
    """Per equation 1 / residual std within each group of several equations (1 for one alone)."""
    w = old.copy()
    for g in groups:
        if len(g) == 1:
            w[g[0]] = 1.0
            continue
        for k in g:
            e = (z[..., k] - f[..., k])[ok[..., k]]
            sd = float(np.std(e)) if e.size else 0.0   # std: each segment's constant is fitted
            w[k] = 1.0 / sd if sd > 0 else 1.0
    return w


def _result(model, options, eqs, groups, fits, steps, theta, theta0, free, idx, uses, constant, selected, z, ok,
            mask, data, segment_names, warnings, iterations, converged, t_start, input_names, fit_class, lower, upper):
    """The Fit of a regression: values and statistics per parameter, fitted equations, summary."""
    p = len(theta)
    pnames = list(model.param_names)
    params = list(model.parameters)
    k_count = len(eqs)
    trim_names, trim_units, trim_descr, trim_vals = [], [], [], []
    std_m = np.full(p, np.nan)
    cstd_m = np.full(p, np.nan)
    trim_std, trim_cstd = [], []
    cov_blocks: list[tuple[list[int], np.ndarray]] = []
    yfit = np.where(ok, z, np.nan)
    resid = np.zeros_like(z)
    summary = []
    flags_of: dict[int, list[str]] = {}
    for gi, g in enumerate(groups):
        if gi not in fits:
            continue
        fit, cols, rows, w_eq, design = fits[gi]
        nb = len(fit.value) - len(cols)
        std_m[idx[cols]] = fit.std[nb:]
        cstd_m[idx[cols]] = fit.std_corrected[nb:]
        for j, c in enumerate(cols):
            flags_of[idx[c]] = list(fit.flags[nb + j])
        at = list(range(p + len(trim_names), p + len(trim_names) + nb))
        for j in range(nb):
            k = next(k for k in g if fit.names[j].startswith(f"trim_{eqs[k].name}_"))
            trim_names.append(fit.names[j])
            trim_units.append(eqs[k].unit)
            trim_descr.append(f"constant of equation {eqs[k].name} in segment "
                              f"{fit.names[j][len('trim_' + eqs[k].name + '_'):]} (trim values removed)")
            trim_vals.append(fit.value[j])
            trim_std.append(fit.std[j])
            trim_cstd.append(fit.std_corrected[j])
            flags_of[at[j]] = list(fit.flags[j])
        cov_blocks.append((at + [int(i) for i in idx[cols]], fit.cov))
        e_rows = np.zeros(rows.shape)
        e_rows[rows] = fit.residuals
        for j, k in enumerate(g):
            e = e_rows[..., j] / w_eq[j]                 # the equation's own units
            resid[..., k] = np.where(rows[..., j], e, 0.0)
            yfit[..., k] = np.where(rows[..., j], z[..., k] - e, np.nan)
        summary.append(_group_summary(fit, design, g, eqs, rows, e_rows, w_eq, z, options, steps.get(gi), cols,
                                      idx, pnames))
    names = pnames + trim_names
    n_all = len(names)
    value = np.concatenate([theta, trim_vals])
    free_all = np.concatenate([free.copy(), np.ones(len(trim_names), bool)])
    std = np.concatenate([std_m, trim_std])
    std_c = np.concatenate([cstd_m, trim_cstd])
    cov = np.full((n_all, n_all), np.nan)
    for at, block in cov_blocks:
        cov[np.ix_(at, at)] = block
    corr = stats.correlation(cov)
    flags: list[list[str]] = [[] for _ in range(n_all)]
    for i, fl in flags_of.items():
        flags[i] = fl
    for j, c in enumerate(idx):
        if not uses[:, j].any():
            flags[c] = ["unidentifiable"]
            warnings.append(f"parameter {pnames[c]}: no sensitivity in the regressed equations (not identifiable)")
        elif options.trim == "segment" and constant[j]:
            free_all[c] = False
            flags[c] = ["trim"]
        elif options.method == "stepwise" and not any(c in idx[sel] for sel in selected.values()):
            free_all[c] = False
            flags[c] = ["excluded"]
    for i in range(p):
        if not free[i]:
            flags[i] = ["fixed"]
    absorbed = [pnames[idx[j]] for j in np.flatnonzero(constant) if options.trim == "segment"]
    if absorbed:
        warnings.append(f"{', '.join(absorbed)}: constant in every segment, absorbed by the trim values (not "
                        "estimated; trim = \"none\" estimates them)")
    for g_sum in summary:
        warnings += g_sum.pop("warnings", [])
    r = np.array([np.mean(resid[..., k][ok[..., k]] ** 2) if ok[..., k].any() else np.nan for k in range(k_count)])
    rmask = ok.all(axis=2) if k_count else mask
    zz = np.where(ok, z, 0.0)
    yy = np.where(ok, yfit, 0.0)
    at_bound = (value[:p] <= lower) | (value[:p] >= upper)
    for i in np.flatnonzero(at_bound & free):
        flags[i].append("bound")
    result = OemResult(
        names=names, value=value, free=free_all, std=std, std_corrected=std_c, cov=cov, corr=corr, flags=flags,
        r=r, det_r=float(np.prod(r)), y=yy, residuals=resid, rms=stats.rms(resid, rmask),
        theil=stats.theil(zz, yy, rmask), rms_total=stats.pooled(stats.rms(resid, rmask), rmask),
        theil_total=stats.theil_pooled(zz, yy, rmask), iterations=iterations, converged=converged, history=[],
        warnings=list(dict.fromkeys(warnings)), seconds=time.perf_counter() - t_start, n_model=p,
        colored=options.colored,
    )
    units = [pr.unit for pr in params] + trim_units
    descr = [pr.description for pr in params] + trim_descr
    kinds = ["model"] * p + ["trim"] * len(trim_names)
    u = np.asarray(data.u, float)
    excite = stats.excitation_warnings(u, mask, input_names) if u.size else []
    return fit_class(
        options=options, result=result, kinds=kinds, units=units, descriptions=descr,
        start=np.concatenate([theta0, np.full(len(trim_names), np.nan)]),
        output_names=[e.name for e in eqs], segment_names=list(segment_names), input_names=input_names,
        t=np.asarray(data.t, float), u=u, z=zz, mask=rmask, initial_state="measured",
        warnings=excite + result.warnings, regression=summary,
    )


def _group_summary(fit: OlsResult, design: np.ndarray, g: list[int], eqs: list[Equation], rows: np.ndarray,
                   e_rows: np.ndarray, w_eq: np.ndarray, z: np.ndarray, options, steps, cols, idx,
                   pnames) -> dict:
    """summary.json entry of a group: per equation n, R^2 (centred within each segment with
    trim = "segment", else over all samples), PRESS and RMS in its own units, its weight; the
    group's F, s^2 and degrees of freedom, and the stepwise steps."""
    xtx_inv = fit.cov / fit.s2 if fit.s2 > 0 else np.zeros_like(fit.cov)
    hat = np.zeros(rows.shape)
    hat[rows] = np.einsum("ij,jk,ik->i", design, xtx_inv, design)
    out_eqs = []
    for j, k in enumerate(g):
        m = rows[..., j]
        e = e_rows[..., j][m] / w_eq[j]
        zk = z[..., k]
        if options.trim == "segment":
            dev = np.concatenate([zk[s][m[s]] - zk[s][m[s]].mean() for s in range(m.shape[0]) if m[s].any()])
        else:
            dev = zk[m] - zk[m].mean()
        sst, sse = float(dev @ dev), float(e @ e)
        with np.errstate(divide="ignore", invalid="ignore"):
            press = float(np.sum((e / (1.0 - hat[..., j][m])) ** 2))
        out_eqs.append({"equation": eqs[k].name, "measured": eqs[k].measured, "unit": eqs[k].unit,
                        "n": int(m.sum()), "r2": 1.0 - sse / sst if sst > 0 else 0.0, "press": press,
                        "rms": float(np.sqrt(sse / max(int(m.sum()), 1))), "weight": float(w_eq[j])})
    doc = {"equations": out_eqs, "parameters": [pnames[idx[c]] for c in cols], "f": float(fit.f),
           "s2": float(fit.s2), "dof": int(fit.dof),
           "warnings": list(fit.warnings)}
    if steps is not None:
        doc["steps"] = [{"action": s.action, "regressor": s.regressor,
                         "partial_f": None if not np.isfinite(s.partial_f) else float(s.partial_f),
                         "r2": float(s.r2), "press": float(s.press), "pse": float(s.pse), "model": list(s.model)}
                        for s in steps]
        doc["f_in"], doc["f_out"] = options.f_in, options.f_out
    return doc
