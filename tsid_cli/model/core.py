"""The public model object: load a model file, prepare data segments, simulate batches, evaluate
points, trim, extend.

`load_model(path) -> Model`. `Model.prepare(segments)` turns a list of segments (dict of
canonical channel -> array, or DataFrames, each with uniformly sampled 't' in s) into a `Prepared`
batch padded to the longest segment: t [S, N], inputs u [S, N, nu], measured outputs z [S, N, ny],
mask [S, N], dt (s), n [S]. `Model.simulate(theta [B, P], prepared, x0=None)` integrates all
B x S members at once and returns a `SimResult` (system.py). `Model.evaluate(theta, states, exo)`
gives a `Point` (every named variable and the state derivatives at M points). `Model.trim(condition)`
(aircraft kind) solves level-flight trim (trim.py), `Model.local_derivatives(trim)` differentiates
the coefficients there (derivatives.py), `Model.with_terms(...)` compiles the model with added terms
and parameters (extend.py). Bad data raises a one-line `TsidError` naming segment and channel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..common.expr import build, names, substitute
from ..errors import TsidError
from .spec import Parameter, Spec, load_spec, model_files, spec_from_text
from .statespace import build_statespace
from .system import Point, SimResult

__all__ = ["TRIM_ROW", "Model", "Point", "Prepared", "SimResult", "load_model", "model_files", "model_from_text"]

DT_TOL = 1e-3
# key of a segment (dict; DataFrame: .attrs) holding its row of the trim stage's segment table,
# a mapping column -> value; [references] read their columns there
TRIM_ROW = "trim_row"


@dataclass
class Prepared:
    """Segments ready to simulate (padded to the longest; see `mask`)."""

    t: np.ndarray                 # [S, N] s (continued linearly past each segment's end)
    u: np.ndarray                 # [S, N, nu] declared inputs
    z: np.ndarray                 # [S, N, ny] measured outputs (NaN where missing or padded)
    mask: np.ndarray              # [S, N] True for real samples
    dt: float                     # s
    n: np.ndarray                 # [S] samples per segment
    names: list[str]              # segment labels
    E: np.ndarray                 # [S, N, nw] exogenous data: inputs, then signals read directly
    first: dict[str, np.ndarray] = field(default_factory=dict)   # channel -> [S] at first sample
    has_z: np.ndarray | None = None                              # [S, ny] output channel present

    @property
    def S(self) -> int:
        return self.t.shape[0]

    @property
    def N(self) -> int:
        return self.t.shape[1]


def load_model(path: str | Path) -> Model:
    """Read, validate and compile a model file (docs/models.md)."""
    return Model(load_spec(path))


def model_from_text(text: str, label: str = "model.toml", base: str | Path | None = None) -> Model:
    """Model from TOML text; errors are labelled `label`; `include` paths are relative to `base`
    (default: the folder of `label`)."""
    return Model(spec_from_text(text, label, base))


class Model:
    """A compiled model file: metadata, `prepare`, `simulate`, `trim`."""

    def __init__(self, spec: Spec):
        self.spec = spec
        self.kind = spec.kind
        self.name = spec.name
        self.parameters: list[Parameter] = spec.parameters
        self.param_names = [p.name for p in spec.parameters]
        self.theta0 = np.array([p.value for p in spec.parameters], dtype=float)
        self.free = np.array([p.free for p in spec.parameters], dtype=bool)
        self.lower = np.array([p.lower for p in spec.parameters], dtype=float)
        self.upper = np.array([p.upper for p in spec.parameters], dtype=float)
        self.inputs = list(spec.inputs)
        self.outputs = list(spec.outputs)
        self.signals = list(spec.signals)
        self.options = dict(spec.options)
        self.aircraft = None
        if spec.kind == "state-space":
            self.system, self.exo = build_statespace(spec)
            self.states = list(spec.states)
        elif spec.aircraft.integrate is not None:
            from .reduced import build_reduced

            self.system, self.exo, self.aircraft = build_reduced(spec)
            self.states = self.aircraft.states
        else:
            from .aircraft import build_aircraft

            self.system, self.exo, self.aircraft = build_aircraft(spec)
            self.states = self.aircraft.states
        self.path = spec.path
        self._initial = {k: substitute(e, self._const) for k, e in spec.initial.items()}

    def _const(self, node):
        from ..common.expr import num

        if node.op == "name" and node.value in self.spec.constants:
            return num(self.spec.constants[node.value])
        return None

    def __reduce__(self):
        """Pickled (for process pools) as the file's text: the worker recompiles it."""
        return (model_from_text, (self.spec.source, self.spec.path))

    def __repr__(self) -> str:
        return (f"Model({self.name!r}, kind={self.kind!r}, states={self.states}, "
                f"outputs={self.outputs}, parameters={len(self.parameters)})")

    # -- data --------------------------------------------------------------------------------
    def first_sample_channels(self) -> list[str]:
        """Channels whose first sample sets initial states (first-sample/estimated modes)."""
        if self.options["initial_state"] == "given":
            return []
        params = set(self.param_names)
        chans: list[str] = []
        if self.kind == "aircraft":
            chans += self.aircraft.initial_channels()
            statelist = list(self.spec.states)
        else:
            statelist = self.states
        for s in statelist:
            if s in self._initial:
                chans += [m for m in sorted(names(self._initial[s])) if m not in params]
            else:
                chans.append(s)
        out = []
        for c in chans:
            if c not in out and c != "t":
                out.append(c)
        return out

    def prepare(self, segments, names: list[str] | None = None, dt: float | None = None) -> Prepared:
        """Evaluate inputs and collect outputs for a list of segments (dicts or DataFrames).

        With `dt` (s) given, samples are taken as spaced by dt whatever 't' says (records that
        join manoeuvres with time gaps, as the published ATTAS files do); 't' then only gives
        each segment's start time, and time expressions see t0 + k dt.
        """
        if not isinstance(segments, list | tuple) or not segments:
            raise TsidError(f"{self.path}: prepare() needs a non-empty list of segments")
        labels = list(names) if names is not None else [f"segment {i}" for i in range(len(segments))]
        if len(labels) != len(segments):
            raise TsidError(f"{self.path}: {len(segments)} segments but {len(labels)} names")
        segs = [_as_dict(s, lab) for s, lab in zip(segments, labels, strict=True)]
        ts, dts = [], []
        for seg, lab in zip(segs, labels, strict=True):
            t, step = _time(seg, lab, dt)
            ts.append(t)
            dts.append(step)
        dt = float(np.mean(dts))
        for d, lab in zip(dts, labels, strict=True):
            if abs(d - dt) > 1e-6 * dt:
                raise TsidError(f"{lab}: sample time {d:.6g} s differs from the other segments ({dts[0]:.6g} s); "
                                "resample to one rate")
        S = len(segs)
        n = np.array([len(t) for t in ts])
        N = int(n.max())
        nu, ny = len(self.inputs), len(self.outputs)
        E = np.empty((S, N, len(self.exo)))
        z = np.full((S, N, ny), np.nan)
        tt = np.empty((S, N))
        mask = np.arange(N)[None, :] < n[:, None]
        has_z = np.zeros((S, ny), dtype=bool)
        first: dict[str, np.ndarray] = {c: np.full(S, np.nan) for c in self.first_sample_channels()}
        in_nodes = self.spec.inputs
        refs = self._reference_values(segs, labels)
        for i, (seg, lab) in enumerate(zip(segs, labels, strict=True)):
            ni = n[i]
            tt[i] = ts[i][0] + np.arange(N) * dt
            tt[i, :ni] = ts[i]
            for j, x in enumerate(self.exo):
                if x in in_nodes:
                    col = self._eval_input(x, in_nodes[x], seg, lab, ni)
                elif x in refs:
                    col = np.full(ni, refs[x][i])
                else:
                    col = _channel(seg, x, lab, f"read by the model equations ({self.path})")
                bad = ~np.isfinite(col)
                if bad.any():
                    k = int(np.argmax(bad))
                    what = f"input '{x}'" if x in in_nodes else f"channel '{x}'"
                    raise TsidError(f"{lab}: {what} is not finite at sample {k} (t = {ts[i][k]:.6g} s)")
                E[i, :ni, j] = col
                E[i, ni:, j] = col[-1]
            for j, y in enumerate(self.outputs):
                if y in seg:
                    z[i, :ni, j] = _numeric(seg[y], y, lab)
                    has_z[i, j] = True
            for c in first:
                if c in seg:
                    first[c][i] = _numeric(seg[c], c, lab)[0]
        return Prepared(t=tt, u=E[:, :, :nu], z=z, mask=mask, dt=dt, n=n, names=labels, E=E,
                        first=first, has_z=has_z)

    def shared_references(self, segments: list[dict], names: list[str] | None = None) -> dict[str, float]:
        """The shared [references]' values over these segments (what a fit on them used)."""
        labels = names or [f"segment {i + 1}" for i in range(len(segments))]
        vals = self._reference_values(segments, labels)
        return {n: float(vals[n][0]) for n, r in self.spec.references.items() if r.shared}

    def _reference_values(self, segs: list[dict], labels: list[str]) -> dict[str, np.ndarray]:
        """[references] name -> [S] values from each segment's trim-table row (shared ones: the
        mean over the segments, or their fixed value)."""
        out = {}
        for n, ref in self.spec.references.items():
            if ref.value is not None:
                out[n] = np.full(len(segs), ref.value)
                continue
            vals = np.empty(len(segs))
            what = f"{self.path}: [references] {n} = '{ref.column}'"
            for i, (seg, lab) in enumerate(zip(segs, labels, strict=True)):
                row = seg.get(TRIM_ROW)
                if row is None:
                    raise TsidError(f"{lab}: {what}: the segment has no row in the trim stage's segment table "
                                    "(segments given by hand?); select segments of the trim table, or give the "
                                    f"segment a '{TRIM_ROW}' mapping with column '{ref.column}'")
                if ref.column not in row:
                    raise TsidError(f"{lab}: {what}: the segment's trim-table row has no column '{ref.column}' "
                                    f"(columns: {', '.join(map(str, row))})")
                try:
                    vals[i] = float(row[ref.column])
                except (TypeError, ValueError):
                    vals[i] = np.nan
                if not np.isfinite(vals[i]):
                    raise TsidError(f"{lab}: {what}: column '{ref.column}' is {row[ref.column]!r} for this segment, "
                                    "not a finite number")
            out[n] = np.full(len(segs), vals.mean()) if ref.shared else vals
        return out

    def _eval_input(self, name: str, node, seg: dict, lab: str, ni: int) -> np.ndarray:
        chans = sorted(m for m in names(node) if m not in self.spec.constants and m != "t")
        node = substitute(node, self._const)
        slot = {c: i for i, c in enumerate(chans)}
        slot["t"] = len(chans)
        vals = [_channel(seg, c, lab, f"needed by input '{name}'") for c in chans]
        vals.append(_numeric(seg["t"], "t", lab))
        with np.errstate(all="ignore"):
            out = build(node, slot, self.spec.tables)(vals)
        return np.broadcast_to(np.asarray(out, dtype=float), (ni,)).astype(float)

    # -- simulation --------------------------------------------------------------------------
    def initial_state(self, theta: np.ndarray, data: Prepared) -> np.ndarray:
        """x0 [B, S, nx] from the model's initial-state option."""
        theta = self._theta(theta)
        if self.kind == "aircraft":
            return self.aircraft.initial_state(self, theta, data)
        B, S = theta.shape[0], data.S
        x0 = np.empty((B, S, len(self.states)))
        for j, s in enumerate(self.states):
            x0[:, :, j] = self.initial_value(s, theta, data)
        return x0

    def initial_value(self, s: str, theta: np.ndarray, data: Prepared, default=None) -> np.ndarray:
        """[B, S] initial value of state s: [initial] expression, else the channel s (first sample)."""
        B, S = theta.shape[0], data.S
        mode = self.options["initial_state"]
        if s in self._initial:
            node = self._initial[s]
            used = sorted(names(node))
            slot = {m: i for i, m in enumerate(used)}
            vals = []
            for m in used:
                if m in self.param_names:
                    vals.append(theta[:, self.param_names.index(m)][:, None])
                else:
                    vals.append(self._first(data, m, s)[None, :])
            with np.errstate(all="ignore"):
                out = build(node, slot, self.spec.tables)(vals)
            return np.broadcast_to(out, (B, S))
        if mode == "given":
            raise TsidError(f"{self.path}: [initial] {s} missing")
        if default is not None and np.isnan(data.first.get(s, np.array([np.nan]))).any():
            col = data.first.get(s, np.full(S, np.nan))
            return np.broadcast_to(np.where(np.isnan(col), default, col), (B, S))
        return np.broadcast_to(self._first(data, s, s), (B, S))

    def _first(self, data: Prepared, channel: str, state: str) -> np.ndarray:
        col = data.first.get(channel)
        if col is None or np.isnan(col).any():
            i = 0 if col is None else int(np.argmax(np.isnan(col)))
            raise TsidError(f"{data.names[i]}: missing channel '{channel}' for the initial value of state "
                            f"'{state}' (options.initial_state = '{self.options['initial_state']}'; "
                            "pass x0, or give an [initial] entry)")
        return col

    def _theta(self, theta) -> np.ndarray:
        theta = np.asarray(theta, dtype=float)
        if theta.ndim == 1:
            theta = theta[None, :]
        if theta.ndim != 2 or theta.shape[1] != len(self.param_names):
            raise ValueError(f"theta must be [B, {len(self.param_names)}], got {theta.shape}")
        return theta

    # -- backends ------------------------------------------------------------------------------
    @property
    def backend(self) -> str:
        """'compiled' when the compiled kernel integrates this model (compiled.py), else 'numpy'."""
        return "compiled" if self.system.kernel is not None else "numpy"

    def use_backend(self, name: str) -> Model:
        """Switch this model to backend `name` ('numpy' | 'compiled'); returns the model. A model
        the compiled backend cannot serve raises TsidError saying why."""
        from .compiled import BACKENDS, Kernel, unsupported

        if name not in BACKENDS:
            raise TsidError(f"unknown backend {name!r} (known: {', '.join(BACKENDS)})")
        if name == "numpy":
            self.system.kernel = None
        elif self.system.kernel is None:
            why = unsupported(self.spec)
            if why is not None:
                raise TsidError(f"{self.path}: the compiled backend does not support {why}")
            self.system.kernel = Kernel(self.spec, self.system)
        return self

    def compile(self) -> Model:
        """Compile the kernel that integrates this model (or load it from the disk cache) now
        rather than at the first simulation; nothing on the numpy backend or where the exact
        affine recurrence integrates the model. Returns the model."""
        s = self.system
        if s.kernel is not None and not (s.linear_fast_path and s.affine is not None and s._linear_ok is not False):
            s.kernel.warm()
        return self

    def sensitivities(self, theta, data: Prepared, cols, x0=None, dx0=None):
        """Outputs and their exact derivatives for one parameter vector, or None where this model
        has none (numpy backend, or the affine fast path integrates it).

        theta [P]; cols [nf] indices of the parameters to differentiate by; x0 [S, nx] (default
        the model's initial state) and dx0 [S, nx, nf] its derivative (default 0) -> (y [S, N, ny],
        dy [S, N, ny, nf], diverged [S]); y and dy NaN from divergence on and past each segment's
        end. The derivative is that of the discrete Runge-Kutta map (forward mode through every
        stage), so it is what differences of `simulate` tend to as the step shrinks."""
        if not self.system.exact_sensitivities():
            return None
        theta = np.asarray(theta, dtype=float).reshape(-1)
        cols = np.asarray(cols, dtype=np.int64).reshape(-1)
        if x0 is None:
            x0 = self.initial_state(theta[None], data)[0]
        x0 = np.asarray(x0, dtype=float)
        dx0 = np.zeros(x0.shape + (len(cols),)) if dx0 is None else np.asarray(dx0, dtype=float)
        y, dy, first = self.system.kernel.sensitivities(theta, data.E, data.t[:, 0].copy(), data.dt, x0, dx0,
                                                        cols, data.n)
        return y, dy, first < data.N

    def simulate(self, theta, data: Prepared, x0=None, detail: bool = True) -> SimResult:
        """Simulate parameter vectors theta [B, P] on every segment; x0 [B, S, nx] or None.

        detail=False skips the definition/coefficient histories (faster for estimation loops).
        """
        theta = self._theta(theta)
        B = theta.shape[0]
        if x0 is None:
            x0 = self.initial_state(theta, data)
        x0 = np.asarray(x0, dtype=float)
        if x0.ndim == 2:
            x0 = np.broadcast_to(x0[None], (B,) + x0.shape)
        want = (B, data.S, len(self.states))
        if x0.shape != want:
            raise ValueError(f"x0 must be {want}, got {x0.shape}")
        return self.system.simulate(theta, data.E, data.t[:, 0].copy(), data.dt, data.n, x0, detail)

    # -- points ------------------------------------------------------------------------------
    @property
    def variables(self) -> list[str]:
        """Names a `Point` holds: states, exogenous channels, parameters, t, definitions, and for
        the aircraft kind the built-ins, coefficients and terms (outputs come on top)."""
        return [n for n in self.system.slot if not n.startswith("_")]

    @property
    def terms(self) -> dict[str, list[str]]:
        """Aerodynamic terms per coefficient, file order (aircraft kind; {} for state-space)."""
        if self.kind != "aircraft":
            return {}
        return {c: list(t) for c, t in self.spec.aircraft.aero.items()}

    def evaluate(self, theta, states, exo, t=0.0, overrides: dict | None = None) -> Point:
        """The model at M points (delays at their steady value): theta [P] or [M, P]; states
        [M, nx] or [nx] in `states` order, or a mapping state -> value; exo [M, nw] or [nw] in
        `exo` order, or a mapping name -> value (every exogenous channel; other keys ignored);
        t (s) scalar or [M]; overrides {variable: value} replace computed values (e.g. m_ac,
        x_cg). Rows of size 1 broadcast to M. The engine works on the [nx, M] transposes (views)."""
        th = self._theta(theta)
        x = _rows(states, self.states, "states", strict=True)
        w = _rows(exo, self.exo, "exo", strict=False)
        sizes = {th.shape[0], x.shape[0], w.shape[0]} | ({np.size(t)} if np.ndim(t) else set())
        M = max(sizes)
        if not sizes <= {1, M}:
            raise ValueError(f"evaluate: batch sizes {sorted(sizes)} do not broadcast")
        if th.shape[0] != M:
            th = np.broadcast_to(th, (M, th.shape[1]))
        if x.shape[0] != M:
            x = np.broadcast_to(x, (M, x.shape[1]))
        if w.shape[0] != M:
            w = np.broadcast_to(w, (M, w.shape[1]))
        if overrides:
            bad = [k for k in overrides if k.startswith("_") or k not in self.system.slot]
            if bad:
                raise ValueError(f"evaluate: override '{bad[0]}' is not a variable of {self.path}")
        v = self.system.point(th, x.T, w.T, t, overrides)
        return Point(self.system, v, M, self.outputs)

    def at_points(self, theta, states, exo, t=0.0, names=()) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """State derivatives [M, nx] and the variables `names` ({name: [M]}) at M points, as
        `evaluate(theta, states, exo, t)` gives them (arrays only: theta [P] or [M, P], states
        [M, nx], exo [M, nw], t scalar or [M]), by the compiled kernel where the model runs on
        it and every name is a state, an exogenous channel or one of its point variables; for
        loops that evaluate a model at a few points many times (the simulator's pilot)."""
        ker = self.system.kernel
        if ker is None or not all(n in ker.point_index or n in self.states or n in self.exo for n in names):
            pt = self.evaluate(theta, states, exo, t)
            return pt.xdot, {n: pt[n] for n in names}
        x = np.asarray(states, dtype=float)
        w = np.asarray(exo, dtype=float)
        M = x.shape[0]
        th = np.broadcast_to(self._theta(theta), (M, len(self.param_names)))
        xdot, pv = ker.points(th, x, w, np.broadcast_to(np.asarray(t, dtype=float), (M,)))
        out = {}
        for n in names:
            if n in ker.point_index:
                out[n] = pv[:, ker.point_index[n]]
            else:
                out[n] = x[:, self.states.index(n)] if n in self.states else w[:, self.exo.index(n)]
        return xdot, out

    # -- services ----------------------------------------------------------------------------
    def trim(self, condition: dict, theta=None):
        """Level-flight trim (aircraft kind); see trim.py."""
        if self.kind != "aircraft":
            raise TsidError(f"{self.path}: trim needs kind = \"aircraft\"")
        from .trim import trim

        return trim(self, condition, self.theta0 if theta is None else np.asarray(theta, dtype=float))

    def local_derivatives(self, trim, theta=None, controls=None) -> dict[str, float]:
        """Stability and control derivatives at a trim point (aircraft kind); see derivatives.py."""
        if self.kind != "aircraft":
            raise TsidError(f"{self.path}: local derivatives need kind = \"aircraft\"")
        if self.spec.aircraft.integrate is not None:
            raise TsidError(f"{self.path}: local derivatives need the full 6-DoF form (no options.integrate); "
                            "evaluate the reduced-order model's coefficients with Model.evaluate")
        from .derivatives import CONTROLS, local_derivatives

        theta = self.theta0 if theta is None else np.asarray(theta, dtype=float)
        return local_derivatives(self, theta, trim, CONTROLS if controls is None else tuple(controls))

    def with_terms(self, terms: dict, parameters: dict | None = None, definitions: dict | None = None,
                   signals: list[str] | None = None, candidate: str = "candidate") -> Model:
        """A new compiled model with added terms and parameters; see extend.py."""
        from .extend import with_terms

        return with_terms(self, terms, parameters, definitions, signals, candidate)

    def covariance(self, names: list[str] | None = None) -> tuple[list[str], np.ndarray]:
        """The parameters with a finite `std` (or `names`) and their covariance [n, n] (parameter
        units): std and the [identified.correlation] the identifying stage wrote (parameters it
        does not name uncorrelated)."""
        by = {p.name: p for p in self.spec.parameters}
        names = [n for n in (names or list(by)) if n in by and math.isfinite(by[n].std)]
        sd = np.array([by[n].std for n in names])
        corr = np.eye(len(names))
        tab = self.spec.identified.get("correlation")
        if tab:
            at = {n: i for i, n in enumerate(tab["parameters"])}
            m = np.asarray(tab["matrix"], float)
            idx = [at.get(n) for n in names]
            for a, i in enumerate(idx):
                for b, j in enumerate(idx):
                    if i is not None and j is not None and a != b:
                        corr[a, b] = m[i, j]
        return names, corr * np.outer(sd, sd)

    def calibration_jacobian(self) -> tuple[list[str], list[str], np.ndarray, np.ndarray] | None:
        """The [identified.calibration] the identifying stage wrote: parameter names, error names,
        d parameter / d error [n, n_e] (the calibration share of the covariance) and the errors'
        sigmas [n_e], or None."""
        tab = self.spec.identified.get("calibration")
        if not tab:
            return None
        return (list(tab["parameters"]), list(tab["errors"]), np.asarray(tab["jacobian"], float),
                np.asarray(tab["sigma"], float))

    def with_values(self, values: dict | None = None, std: dict | None = None,
                    identified: dict | None = None, references: dict | None = None) -> Model:
        """A new compiled model with parameter values (and their std, an [identified] table, the
        shared references' fixed values) written into the file; see extend.py."""
        from .extend import with_values

        return with_values(self, values, std, identified, references)


def _rows(values, order: list[str], what: str, strict: bool) -> np.ndarray:
    """[M, n] float rows in `order` from an array ([M, n] or [n]) or a mapping name -> value."""
    if isinstance(values, dict):
        missing = [k for k in order if k not in values]
        if missing:
            raise ValueError(f"evaluate: {what} has no value for '{missing[0]}'")
        extra = [k for k in values if k not in order]
        if strict and extra:
            raise ValueError(f"evaluate: '{extra[0]}' is not one of the {what} ({', '.join(order)})")
        cols = [np.asarray(values[k], dtype=float) for k in order]
        M = max([c.size for c in cols], default=1)
        if not cols:
            return np.zeros((1, 0))
        return np.stack([np.broadcast_to(c.reshape(-1), (M,)) for c in cols], axis=1).reshape(M, len(order))
    a = np.asarray(values, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != len(order):
        raise ValueError(f"evaluate: {what} must be [M, {len(order)}] ({', '.join(order)}), got {a.shape}")
    return a


def _as_dict(seg, lab: str) -> dict:
    if isinstance(seg, dict):
        return seg
    if hasattr(seg, "columns") and hasattr(seg, "__getitem__"):
        out = {str(c): seg[c].to_numpy() for c in seg.columns}
        row = getattr(seg, "attrs", {}).get(TRIM_ROW)
        if row is not None:
            out[TRIM_ROW] = row
        return out
    raise TsidError(f"{lab}: expected a dict of channel -> array or a DataFrame, got {type(seg).__name__}")


def _numeric(x, ch: str, lab: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise TsidError(f"{lab}: channel '{ch}' is not numeric") from None
    if a.ndim != 1:
        raise TsidError(f"{lab}: channel '{ch}' must be one-dimensional, got shape {a.shape}")
    return a


def _channel(seg: dict, ch: str, lab: str, why: str) -> np.ndarray:
    if ch not in seg:
        raise TsidError(f"{lab}: missing channel '{ch}' ({why})")
    a = _numeric(seg[ch], ch, lab)
    if len(a) != len(seg["t"]):
        raise TsidError(f"{lab}: channel '{ch}' has {len(a)} samples, 't' has {len(seg['t'])}")
    return a


def _time(seg: dict, lab: str, given: float | None = None) -> tuple[np.ndarray, float]:
    if "t" not in seg:
        raise TsidError(f"{lab}: missing channel 't' (time, s)")
    t = _numeric(seg["t"], "t", lab)
    if len(t) < 2:
        raise TsidError(f"{lab}: needs at least 2 samples, got {len(t)}")
    if not np.isfinite(t).all():
        raise TsidError(f"{lab}: time 't' is not finite at sample {int(np.argmax(~np.isfinite(t)))}")
    if given is not None:
        if not given > 0:
            raise TsidError(f"{lab}: dt must be positive, got {given}")
        return t, float(given)
    steps = np.diff(t)
    dt = (t[-1] - t[0]) / (len(t) - 1)
    if dt <= 0:
        raise TsidError(f"{lab}: time 't' does not increase")
    dev = np.abs(steps - dt)
    if dev.max() > DT_TOL * dt:
        k = int(np.argmax(dev))
        raise TsidError(f"{lab}: time 't' is not uniformly sampled (step {steps[k]:.6g} s at sample {k}, "
                        f"mean {dt:.6g} s)")
    return t, float(dt)
