"""Bridge from a compiled model (tsid_cli.model) and prepared segments to the output-error
estimator: the fit options of one fit, initial states (first sample, first segment, given,
estimated), per-segment output biases, start values (given or equation error), and the result
with names, units and excitation warnings.

Input: `Model` (docs/models.md), `Prepared` data (t[S,N] s, u[S,N,nu], z[S,N,ny], mask[S,N], dt s)
and a `FitOptions`. Output: `Fit` holding the `OemResult` (value, std, ... in each parameter's
unit) and the labels needed to write tables and figures.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..common import channels
from ..errors import TsidError
from . import stats
from .oem import OemResult, Rows, estimate

CALL_MEMBERS = 256  # members whose simulation costs about one numpy-engine call's per-step overhead
MIN_SAMPLES_PER_PARAMETER = 5  # samples of each output per free parameter (docs/estimation.md)
INITIAL_MODES = ("first-sample", "first-segment", "given", "estimated")
START_MODES = ("given", "equation-error")
METHODS = ("output-error", "equation-error", "stepwise")
TRIM_MODES = ("segment", "none")
REGRESSION_KEYS = {"equations", "trim", "f_in", "f_out"}     # regression.py; refused by an output-error fit
FIT_KEYS = {
    "name", "initial_state", "biases", "start", "tol", "max_iter", "rel_step", "values", "fix",
    "free", "x0_states", "horizon", "input_noise", "input_noise_members", "input_bias", "colored", "tol_sigma",
    "method", "sensitivities", *REGRESSION_KEYS,
}
SENSITIVITIES = ("differences", "exact")
INPUT_BIAS = ("off", "simex")
F_FLIGHT = 20.0   # partial F to enter and to stay (stepwise) for flight data with colored residuals


@dataclass
class FitOptions:
    """One fit of a point-identify stage (a `[[point-identify.fits]]` entry; defaults from the
    model file's `[options]` and `[estimation]` tables).

    initial_state: 'first-sample' (each segment from its own first sample), 'first-segment'
    (every segment from the initial state of the first one), 'given', or 'estimated' (initial
    states of every segment added to the free parameters, started from the first sample);
    biases: outputs with a per-segment bias; values: start-value overrides; fix / free:
    parameter names to hold or release; x0_states: states whose initial value is estimated
    (default all, with 'estimated'); horizon: fractions of each segment's length fitted first,
    in turn, before the whole (a continuation that widens the region of convergence from poor
    starts; each short fit stops at det R change < max(tol, 1e-3)); input_noise: True (noise std
    of every recorded input channel estimated from the data), False (inputs taken as exact, no
    input-noise term), or channel -> std in channel units (SI; 0: exact), the others estimated;
    input_noise_members: Monte-Carlo members of the input-noise covariance (inputnoise.py);
    input_bias: 'simex' removes the bias the input noise puts into the estimates (simex.py: refits
    with added noise, extrapolated to none; needs the input-noise term), 'off' leaves it;
    colored: the colored-residual definition of std_corrected, 'bartlett' (lag window) or
    'all-lags' (Morelli & Klein, SIDPAC m_colores; stats.colored_info); tol_sigma: with tol,
    stop only once a step moves every free parameter by less than tol_sigma Cramer-Rao sigmas
    (None: the det R test alone); method: 'output-error' (oem.py), 'equation-error' or
    'stepwise' (regression.py: the model's equations regressed on measured derivatives, outputs
    or coefficients; the output-error options initial_state, biases, start, tol, tol_sigma,
    horizon, rel_step and input_noise do not apply); equations: what a regression fits (None:
    the defaults of regression.equations), a list of model quantities or a table model quantity
    -> measured quantity; trim: 'segment' (one constant per segment and equation: the trim values
    removed) or 'none'; f_in, f_out: partial F to enter and to stay (stepwise); x0_start: with
    'estimated', start values [S, nx] of the initial states (state units; default the model's
    initial state, e.g. the first sample)."""

    name: str = "fit"
    initial_state: str | None = None
    biases: list[str] | None = None
    start: str | None = None
    tol: float = 1e-4
    max_iter: int = 50
    rel_step: float = 1e-6
    values: dict[str, float] = field(default_factory=dict)
    fix: list[str] = field(default_factory=list)
    free: list[str] = field(default_factory=list)
    x0_states: list[str] | None = None
    horizon: list[float] = field(default_factory=list)
    input_noise: bool | dict[str, float] = True
    input_noise_members: int = 256
    input_bias: str = "off"
    colored: str = "bartlett"
    tol_sigma: float | None = None
    method: str = "output-error"
    equations: list[str] | dict[str, str] | None = None
    trim: str = "segment"
    f_in: float = F_FLIGHT
    f_out: float = F_FLIGHT
    x0_start: np.ndarray | None = None
    sensitivities: str = "differences"


def fit_options(raw: dict[str, Any], where: str, defaults: dict[str, Any] | None = None) -> FitOptions:
    """Validated FitOptions from a config table; errors name `where` and the key."""
    merged = dict(defaults or {})
    merged.update(raw)
    for key in merged:
        if key not in FIT_KEYS:
            raise TsidError(f"{where}: unknown key '{key}' (allowed: {', '.join(sorted(FIT_KEYS))})")
    opt = FitOptions()
    if "name" in merged:
        opt.name = _string(merged["name"], f"{where}: 'name'")
    if "initial_state" in merged:
        opt.initial_state = _choice(merged["initial_state"], INITIAL_MODES, f"{where}: 'initial_state'")
    if "start" in merged:
        opt.start = _choice(merged["start"], START_MODES, f"{where}: 'start'")
    if "colored" in merged:
        opt.colored = _choice(merged["colored"], stats.COLORED, f"{where}: 'colored'")
    if "method" in merged:
        opt.method = _choice(merged["method"], METHODS, f"{where}: 'method'")
    if "input_bias" in merged:
        opt.input_bias = _choice(merged["input_bias"], INPUT_BIAS, f"{where}: 'input_bias'")
    if "sensitivities" in merged:
        opt.sensitivities = _choice(merged["sensitivities"], SENSITIVITIES, f"{where}: 'sensitivities'")
    if opt.method == "output-error":
        given = sorted(REGRESSION_KEYS & set(raw))
        if given:
            raise TsidError(f"{where}: '{given[0]}' applies to method = \"equation-error\" or \"stepwise\" only "
                            "(this fit is output error)")
    if "trim" in merged:
        opt.trim = _choice(merged["trim"], TRIM_MODES, f"{where}: 'trim'")
    if "equations" in merged:
        v = merged["equations"]
        ok = (isinstance(v, list) and v and all(isinstance(x, str) and x for x in v)
              or isinstance(v, dict) and v and all(isinstance(x, str) and x for x in v.values()))
        if not ok:
            raise TsidError(f"{where}: 'equations' must be a non-empty list of model quantities or a table of "
                            "model quantity = measured quantity")
        opt.equations = list(v) if isinstance(v, list) else {str(k): x for k, x in v.items()}
    for key in ("f_in", "f_out"):
        if key in merged:
            if not _is_number(merged[key]) or not float(merged[key]) > 0:
                raise TsidError(f"{where}: '{key}' must be a positive number")
            setattr(opt, key, float(merged[key]))
    if opt.f_out > opt.f_in:
        raise TsidError(f"{where}: 'f_out' ({opt.f_out:g}) must not exceed 'f_in' ({opt.f_in:g}): a regressor "
                        "could enter and leave at every step")
    if "biases" in merged:
        opt.biases = _names(merged["biases"], f"{where}: 'biases'")
    for key in ("fix", "free"):
        if key in merged:
            setattr(opt, key, _names(merged[key], f"{where}: '{key}'"))
    if "x0_states" in merged:
        opt.x0_states = _names(merged["x0_states"], f"{where}: 'x0_states'")
    if "values" in merged:
        vals = merged["values"]
        if not isinstance(vals, dict) or not all(_is_number(v) for v in vals.values()):
            raise TsidError(f"{where}: 'values' must be a table of parameter = number")
        opt.values = {str(k): float(v) for k, v in vals.items()}
    for key, lo in (("tol", 0.0), ("rel_step", 0.0), ("tol_sigma", 0.0)):
        if key in merged:
            if not _is_number(merged[key]) or not float(merged[key]) > lo:
                raise TsidError(f"{where}: '{key}' must be a positive number")
            setattr(opt, key, float(merged[key]))
    if "horizon" in merged:
        h = merged["horizon"]
        if (not isinstance(h, list) or not all(_is_number(x) and 0 < x < 1 for x in h)
                or any(b <= a for a, b in zip(h, h[1:], strict=False))):
            raise TsidError(f"{where}: 'horizon' must be an increasing list of fractions between 0 and 1")
        opt.horizon = [float(x) for x in h]
    if "input_noise" in merged:
        v = merged["input_noise"]
        if not (isinstance(v, bool) or isinstance(v, dict) and all(_is_number(x) and x >= 0 for x in v.values())):
            raise TsidError(f"{where}: 'input_noise' must be true, false or a table of input channel = noise std "
                            "(channel units, >= 0)")
        opt.input_noise = v if isinstance(v, bool) else {str(k): float(x) for k, x in v.items()}
    if "input_noise_members" in merged:
        v = merged["input_noise_members"]
        if not isinstance(v, int) or isinstance(v, bool) or v < 2:
            raise TsidError(f"{where}: 'input_noise_members' must be an integer >= 2")
        opt.input_noise_members = v
    if "max_iter" in merged:
        if not isinstance(merged["max_iter"], int) or isinstance(merged["max_iter"], bool) or merged["max_iter"] < 1:
            raise TsidError(f"{where}: 'max_iter' must be a positive integer")
        opt.max_iter = merged["max_iter"]
    if opt.input_bias == "simex" and (opt.method != "output-error" or opt.input_noise is False):
        raise TsidError(f"{where}: 'input_bias' = \"simex\" needs an output-error fit with its input-noise term "
                        f"(method = \"{opt.method}\", input_noise = {str(opt.input_noise).lower()})")
    return opt


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v)


def _string(v: Any, where: str) -> str:
    if not isinstance(v, str) or not v.strip():
        raise TsidError(f"{where} must be a non-empty string")
    return v


def _choice(v: Any, allowed: tuple[str, ...], where: str) -> str:
    if v not in allowed:
        raise TsidError(f"{where} must be one of {', '.join(allowed)} (got {v!r})")
    return v


def _names(v: Any, where: str) -> list[str]:
    if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
        raise TsidError(f"{where} must be a list of names")
    return list(v)


@dataclass
class Fit:
    """A finished fit: options, estimator result and the labels of its rows and columns."""

    options: FitOptions
    result: OemResult
    kinds: list[str]          # per parameter: 'model', 'x0' or 'bias'
    units: list[str]
    descriptions: list[str]
    start: np.ndarray
    output_names: list[str]
    segment_names: list[str]
    input_names: list[str]
    t: np.ndarray
    u: np.ndarray
    z: np.ndarray
    mask: np.ndarray
    initial_state: str
    warnings: list[str] = field(default_factory=list)
    equation_error: np.ndarray | None = None   # start values from equation error, when used
    x0: np.ndarray | None = None               # [S, nx] initial states at the estimate (None: the model's)
    x0_index: list[tuple[int, int]] = field(default_factory=list)  # (segment, state) of each 'x0' parameter
    bias_index: np.ndarray | None = None       # [nb, 2] (segment, output) of each 'bias' parameter
    input_noise: Any = None                    # inputnoise.InputNoise, when computed
    calibration: Any = None                    # calibration.Calibration, when the flights carry one
    structure: Any = None                      # structure.Structure: the windows' check (output error)
    simex: Any = None                          # simex.Simex: the input noise's bias removed (input_bias)
    regression: list[dict] | None = None       # regression fits: per group of equations, its statistics


def _output_names(model) -> list[str]:
    outs = model.outputs
    return list(outs.keys()) if isinstance(outs, dict) else list(outs)


def _state_names(model) -> list[str]:
    st = model.states
    return list(st.keys()) if isinstance(st, dict) else list(st)


def _input_names(model) -> list[str]:
    ins = model.inputs
    return list(ins.keys()) if isinstance(ins, dict) else list(ins)


def run_fit(model, data, options: FitOptions, segment_names: list[str], where: str = "fit",
            segments: list[dict] | None = None, reference: bool = False) -> Fit:
    """Estimate the model's free parameters from the prepared segments under `options`.

    `segments` (the channel dicts `data` was prepared from) are needed for equation-error start
    values, which regress on the measured states. `reference`: the plain simulation the faster
    one is measured against (benchmarks/multipoint.py): every distinct parameter vector on every
    distinct start (`simulate_rows`), in one call."""
    mopts = dict(getattr(model, "options", {}) or {})
    initial = options.initial_state or mopts.get("initial_state", "first-sample")
    bias_outputs = options.biases if options.biases is not None else list(mopts.get("biases", []) or [])
    start_mode = options.start or mopts.get("start", "given")
    params = list(model.parameters)
    pnames = [p.name for p in params]
    outputs = _output_names(model)
    states = _state_names(model)

    theta0, free, lower, upper = start_parameters(model, options, where)
    for n in bias_outputs:
        if n not in outputs:
            raise TsidError(f"{where}: bias on unknown output '{n}' (outputs: {', '.join(outputs)})")

    z = np.asarray(data.z, float)
    mask = np.asarray(data.mask, bool)
    _check_measurements(z, mask, outputs, segment_names)
    s_count = z.shape[0]
    x0_count = len(options.x0_states if options.x0_states is not None else states) if initial == "estimated" else 0
    enough_samples(int(mask.sum()), int(free.sum()), s_count * x0_count, s_count * len(bias_outputs), where)

    ee_start = None
    if start_mode == "equation-error":
        from .equation_error import start_values

        if segments is None:
            raise TsidError(f"{where}: start = \"equation-error\" needs the measured segments")
        theta0, _ = start_values(model, segments, data, theta0, free)
        ee_start = theta0.copy()

    nx = len(states)
    x0_fixed = None
    x0_idx: list[tuple[int, int]] = []
    if initial in ("first-segment", "estimated"):
        x_start = np.asarray(model.initial_state(theta0[None], data), float)[0]
        if initial == "first-segment":
            x0_fixed = np.broadcast_to(x_start[0], (s_count, nx)).copy()
        else:
            which = options.x0_states if options.x0_states is not None else states
            for n in which:
                if n not in states:
                    raise TsidError(f"{where}: x0_states names unknown state '{n}' (states: {', '.join(states)})")
            x0_idx = [(s, states.index(n)) for s in range(s_count) for n in which]
            x0_fixed = x_start.copy()
            if options.x0_start is not None:
                x0_fixed = np.array(options.x0_start, dtype=float).reshape(s_count, nx)
    elif initial != mopts.get("initial_state", "first-sample"):
        raise TsidError(f"{where}: initial_state '{initial}' differs from the model file's "
                        f"[options] initial_state = \"{mopts.get('initial_state', 'first-sample')}\"; "
                        "change it there (a fit may choose 'first-segment' or 'estimated')")
    p = len(params)
    n_x0 = len(x0_idx)

    def simulate_on(d):
        def simulate(theta: np.ndarray):
            b = theta.shape[0]
            x0 = None
            if x0_fixed is not None:
                x0 = np.repeat(x0_fixed[None], b, axis=0)
                if n_x0:
                    si = np.array([s for s, _ in x0_idx])
                    ki = np.array([k for _, k in x0_idx])
                    x0[:, si, ki] = theta[:, p:]
                    return simulate_rows(model, d, theta[:, :p], x0, split=not reference)
            with np.errstate(all="ignore"):
                res = model.simulate(theta[:, :p], d, x0=x0, detail=False)
            return res.y, res.diverged

        if options.sensitivities == "exact" and not n_x0 and hasattr(model, "sensitivities"):
            simulate.jacobian = lambda theta, cols: exact_jacobian(model, d, theta, cols, x0_fixed, options.rel_step)
        return simulate

    names = pnames + [f"{states[k]}0_{segment_names[s]}" for s, k in x0_idx]
    theta_all = np.concatenate([theta0, [x0_fixed[s, k] for s, k in x0_idx]]) if n_x0 else theta0
    free_all = np.concatenate([free, np.ones(n_x0, bool)])
    lower_all = np.concatenate([lower, np.full(n_x0, -np.inf)])
    upper_all = np.concatenate([upper, np.full(n_x0, np.inf)])
    bias_mask = np.zeros((s_count, len(outputs)), bool)
    for n in bias_outputs:
        bias_mask[:, outputs.index(n)] = True
    common = dict(names=names, free=free_all, lower=lower_all, upper=upper_all, biases=bias_mask,
                  output_names=outputs, segment_names=segment_names, max_iter=options.max_iter,
                  rel_step=options.rel_step)
    start, bias0 = theta_all, None
    for frac in options.horizon:
        short = shorten(data, frac)
        r = estimate(simulate_on(short), short.z, short.mask, start, bias0=bias0, tol=max(options.tol, 1e-3),
                     **common)
        start = r.value[: len(names)]
        bias0 = np.zeros(bias_mask.shape)
        bias0[bias_mask] = r.value[len(names):]
    result = estimate(simulate_on(data), z, mask, start, bias0=bias0, tol=options.tol, colored=options.colored,
                      tol_sigma=options.tol_sigma, **common)
    nb = len(result.names) - len(names)
    kinds = ["model"] * p + ["x0"] * n_x0 + ["bias"] * nb
    state_units = _state_units(model, states)
    out_units = _output_units(model, outputs)
    biased = np.argwhere(bias_mask)
    units = [pr.unit for pr in params] + [state_units[k] for _, k in x0_idx] + [out_units[k] for _, k in biased]
    descr = ([pr.description for pr in params]
             + [f"initial {states[k]}, segment {segment_names[s]}" for s, k in x0_idx]
             + [f"bias of {outputs[k]}, segment {segment_names[s]}" for s, k in biased])
    start = np.concatenate([theta_all, np.zeros(nb)])
    u = np.asarray(data.u, float)
    in_names = _input_names(model)
    warnings = stats.excitation_warnings(u, mask, in_names) if u.size else []
    x0_final = None if x0_fixed is None else x0_fixed.copy()
    for j, (s, k) in enumerate(x0_idx):
        x0_final[s, k] = result.value[p + j]
    return Fit(
        options=options, result=result, kinds=kinds, units=units, descriptions=descr, start=start,
        output_names=outputs, segment_names=list(segment_names), input_names=in_names,
        t=np.asarray(data.t, float), u=u, z=z, mask=mask, initial_state=initial,
        warnings=warnings + result.warnings, equation_error=ee_start,
        x0=x0_final, x0_index=list(x0_idx), bias_index=biased,
    )


def exact_jacobian(model, data, theta: np.ndarray, cols: np.ndarray, x0_fixed: np.ndarray | None,
                   rel_step: float):
    """(y [S, N, ny], dy/dtheta[cols] [S, N, ny, nf], diverged [S]) from the model's exact
    sensitivities (`Model.sensitivities`), or None where it has none. The initial states'
    dependence on theta (an [initial] expression of parameters) is taken by differences of
    `initial_state` (exact for the affine expressions it usually is)."""
    if x0_fixed is not None:
        return model.sensitivities(theta, data, cols, x0=x0_fixed)
    x0 = np.asarray(model.initial_state(theta[None], data), float)[0]
    dx0 = np.zeros(x0.shape + (len(cols),))
    for c, j in enumerate(cols):
        h = rel_step * abs(theta[j]) or rel_step
        tp = theta.copy()
        tp[j] += h
        dx0[:, :, c] = (np.asarray(model.initial_state(tp[None], data), float)[0] - x0) / h
    return model.sensitivities(theta, data, cols, x0=x0, dx0=dx0)


def simulate_rows(model, data, theta: np.ndarray, x0: np.ndarray, split: bool = True):
    """Outputs of members b = 0..B-1 (model parameters theta [B, P], initial states x0 [B, S, nx])
    on every segment, simulating each distinct history once: each distinct parameter vector
    only on the distinct (segment, initial state) starts its members use, those with the same
    starts in one batched call. With estimated initial states most members of a sensitivity
    batch differ from the nominal one in a single segment, so (1 + n_model) S + n_x0 histories
    replace (1 + n_model + n_x0) S. Returns (oem.Rows, diverged [B, S]); the numbers are those
    of the dense batch (every history is the same computation). On the numpy engine, whose
    every call costs the per-step interpreter overhead, the starts are split by parameter vector
    only when that saves more than CALL_MEMBERS histories per extra call; never without `split`
    (every distinct vector on every distinct start in one call)."""
    b, s_count, nx = x0.shape
    thetas, t_inv = _distinct(theta)
    seg_of, starts = [], []
    at = np.empty((b, s_count), int)
    for s in range(s_count):
        xs, x_inv = _distinct(x0[:, s])
        at[:, s] = len(seg_of) + x_inv
        seg_of += [s] * len(xs)
        starts.append(xs)
    stacked_count = len(seg_of)
    used = np.zeros((len(thetas), stacked_count), bool)
    used[np.repeat(t_inv, s_count), at.reshape(-1)] = True
    groups: dict[bytes, list[int]] = {}
    for u in range(len(thetas)):
        groups.setdefault(np.packbits(used[u]).tobytes(), []).append(u)
    needed = sum(len(us) * int(used[us[0]].sum()) for us in groups.values())
    product = len(thetas) * stacked_count
    overhead = 0 if model.backend == "compiled" else CALL_MEMBERS
    if not split or product - needed <= overhead * (len(groups) - 1):
        groups, needed = {b"": list(range(len(thetas)))}, product
        used[:] = True
    if needed >= b * s_count:
        with np.errstate(all="ignore"):
            res = model.simulate(theta, data, x0=x0, detail=False)
        return res.y, res.diverged
    seg_of = np.array(seg_of)
    x_all = np.concatenate(starts)
    row_of = np.full((len(thetas), stacked_count), -1)
    rows = np.empty((needed,) + data.z.shape[1:])
    bad = np.empty(needed, bool)
    count = 0
    for us in groups.values():
        cols = np.flatnonzero(used[us[0]])
        size = len(us) * len(cols)
        y = rows[count:count + size].reshape(len(us), len(cols), *rows.shape[1:])
        dv = bad[count:count + size].reshape(len(us), len(cols))
        # on the compiled kernel each call may integrate only as far as its longest segment
        chunks = _by_length(np.arange(len(cols)), data.n[seg_of[cols]]) if overhead == 0 else [np.arange(len(cols))]
        for pos in chunks:
            idx = seg_of[cols[pos]]
            length = int(data.n[idx].max()) if overhead == 0 else data.N
            x0s = np.broadcast_to(x_all[cols[pos]][None], (len(us), len(pos), nx)).copy()
            with np.errstate(all="ignore"):
                res = model.simulate(thetas[us], _subset(data, idx, length), x0=x0s, detail=False)
            y[:, pos, :length] = res.y
            y[:, pos, length:] = np.nan
            dv[:, pos] = res.diverged
        row_of[np.ix_(us, cols)] = count + np.arange(size).reshape(len(us), len(cols))
        count += size
    index = row_of[t_inv[:, None], at]
    return Rows(rows, index), bad[index]


def _distinct(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of a [B, k], the first row first, and the row of each: (rows [D, k], which [B])."""
    other = np.flatnonzero(np.any(a != a[0], axis=1))
    which = np.zeros(len(a), int)
    if not len(other):
        return a[:1], which
    rest, inv = np.unique(a[other], axis=0, return_inverse=True)
    which[other] = 1 + np.asarray(inv).reshape(-1)
    return np.concatenate([a[:1], rest]), which


LENGTH_CHUNKS = 8   # calls per group of starts on the compiled kernel, by segment length


def _by_length(cols: np.ndarray, n: np.ndarray) -> list[np.ndarray]:
    """`cols` in up to LENGTH_CHUNKS parts of similar segment length n (samples, one per
    column): a call then integrates little past its segments' ends."""
    order = np.argsort(n, kind="stable")
    return [cols[np.sort(part)] for part in np.array_split(order, min(LENGTH_CHUNKS, len(cols))) if len(part)]


def _subset(data, idx: np.ndarray, length: int):
    """Segments idx of a Prepared batch (repeats allowed), cut to their first `length` samples
    (outputs past a segment's end are NaN whatever the padding, so no member's numbers change)."""
    return dataclasses.replace(
        data, t=data.t[idx, :length], u=data.u[idx, :length], z=data.z[idx, :length], mask=data.mask[idx, :length],
        n=data.n[idx], E=data.E[idx, :length], names=[data.names[i] for i in idx],
        first={k: v[idx] for k, v in data.first.items()},
        has_z=None if data.has_z is None else data.has_z[idx],
    )


def enough_samples(n: int, n_model: int, n_x0: int, n_bias: int, where: str) -> None:
    """Refuse a fit whose `n` samples of each output (all segments) are fewer than
    MIN_SAMPLES_PER_PARAMETER times its free parameters (model parameters, estimated initial
    states, output biases): its estimates and sigmas would mean nothing."""
    k = n_model + n_x0 + n_bias
    if n >= MIN_SAMPLES_PER_PARAMETER * k:
        return
    parts = [f"{c} {what}" for c, what in ((n_model, "model"), (n_x0, "initial-state"), (n_bias, "bias")) if c]
    raise TsidError(
        f"{where}: {n} samples per output for {k} free parameters ({', '.join(parts)}): a fit needs at least "
        f"{MIN_SAMPLES_PER_PARAMETER} samples per free parameter ({MIN_SAMPLES_PER_PARAMETER * k}); give it longer "
        "or more segments, or fix parameters")


def start_parameters(model, options: FitOptions, where: str) -> tuple[np.ndarray, ...]:
    """Start values, free mask, lower and upper bounds over the model's parameters with the fit's
    `values`, `fix` and `free` applied; unknown names and start values off their bounds are
    errors naming `where`."""
    params = list(model.parameters)
    pnames = [p.name for p in params]
    for n in list(options.values) + options.fix + options.free:
        if n not in pnames:
            raise TsidError(f"{where}: unknown parameter '{n}' (model parameters: {', '.join(pnames)})")
    theta0 = np.array([options.values.get(p.name, p.value) for p in params], float)
    free = np.array([(p.free or p.name in options.free) and p.name not in options.fix for p in params])
    lower = np.array([p.lower for p in params], float)
    upper = np.array([p.upper for p in params], float)
    bad = (theta0 < lower) | (theta0 > upper)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise TsidError(f"{where}: start value {theta0[i]:g} of parameter '{pnames[i]}' lies outside "
                        f"its bounds [{lower[i]:g}, {upper[i]:g}]")
    return theta0, free, lower, upper


def shorten(data, fraction: float):
    """The first `fraction` of every segment (at least 3 samples) as a Prepared batch."""
    import dataclasses

    n = np.minimum(np.maximum(np.ceil(fraction * data.n).astype(int), 3), data.n)
    m = int(n.max())
    return dataclasses.replace(data, t=data.t[:, :m], u=data.u[:, :m], z=data.z[:, :m], E=data.E[:, :m], n=n,
                               mask=np.arange(m)[None, :] < n[:, None])


def _check_measurements(z: np.ndarray, mask: np.ndarray, outputs: list[str], segments: list[str]) -> None:
    """Every output channel must be measured at every used sample of every segment."""
    bad = mask[..., None] & ~np.isfinite(z)
    if bad.any():
        s, n, k = (int(i) for i in np.argwhere(bad)[0])
        count = int(bad[s, :, k].sum())
        what = "missing" if count == int(mask[s].sum()) else f"NaN or inf at {count} samples (first: sample {n})"
        raise TsidError(f"segment {segments[s]}: output channel '{outputs[k]}' is {what}")




def _state_units(model, states: list[str]) -> list[str]:
    return [_unit_of(n) for n in states]


def _output_units(model, outputs: list[str]) -> list[str]:
    return [_unit_of(n) for n in outputs]


MODEL_UNITS = {"u": "m/s", "v": "m/s", "w": "m/s", "V": "m/s", "gamma": "rad", "thrust_total": "N"}


def _unit_of(name: str) -> str:
    """SI unit of a canonical channel (common.channels) or of a model state that is not one;
    '' otherwise."""
    return channels.unit(name) or MODEL_UNITS.get(name, "")
