"""Compiled model runtime: a `System` evaluated at points and integrated over batches.

A `System` holds one slot per named variable and programs of compiled closures (built by the
compiler, compiler.py, driven by the kind modules): `static` (parameter-only subexpressions, run
once per simulation), `exo_prog` (data-only subexpressions: inputs, signals, t and parameters;
computed for all samples before the loop when memory allows), `deriv` (state derivatives at one
integration stage), `tail` (outputs and what they need) and optionally `derived` (values no output
needs: run for points on demand and for detail histories). Values in slots are numpy arrays over
the batch members ([M], or time-major [N, M] when whole histories are evaluated), so one program
run evaluates every member.
`System.simulate(theta [B, P], E, t0, dt, n, x0)` integrates all B x S members (parameter vectors
x segments) at once, with the exact linear recurrence when the model is affine, delay buffers for
`delay(...)`, and per-member divergence detection, into a `SimResult`; `System.point` evaluates
M points (steady history for delays), wrapped by `Model.evaluate` as a `Point`.
The compiler's names (`Builder`, `Program`, `Delay`, `NotAffine`, `affine_forms`) are re-exported
here, so `from .system import ...` serves both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..dynamics.integrate import discretize, integrate, recur
from .compiler import Builder, Delay, NotAffine, Program, affine_forms

__all__ = ["CHUNK", "DIVERGED", "EXO_BUDGET", "EXO_MAX_MEMBERS", "Builder", "Ctx", "Delay", "NotAffine",
           "Point", "Program", "SimResult", "System", "affine_forms"]

DIVERGED = 1e10
EXO_BUDGET = 256e6       # bytes for precomputed data-only values
EXO_MAX_MEMBERS = 256    # batch members up to which data-only values are precomputed
CHUNK = 1 << 17          # elements per output-phase chunk


class Ctx:
    """Per-simulation state read by delay steps: phase, step index, stage time, buffers."""

    __slots__ = ("mode", "k", "c", "hist", "taun", "members", "post_k", "last", "overrides")

    def __init__(self):
        self.mode = "loop"          # "loop" | "post" | "point"
        self.k = 0
        self.c = 0.0
        self.hist: list[np.ndarray] = []
        self.taun: list[np.ndarray] = []
        self.members = None
        self.post_k = None
        self.last = 0
        self.overrides: list[tuple[int, object]] = []


@dataclass
class SimResult:
    """Simulation of B parameter vectors x S segments.

    y [B, S, N, ny] outputs (NaN after divergence and outside the segment), x [B, S, N, nx],
    diverged [B, S], coefficients / definitions: name -> [B, S, N], linear: fast path used.
    """

    y: np.ndarray
    x: np.ndarray
    diverged: np.ndarray
    coefficients: dict[str, np.ndarray] = field(default_factory=dict)
    definitions: dict[str, np.ndarray] = field(default_factory=dict)
    linear: bool = False

    def terms(self, coef: str) -> dict[str, np.ndarray]:
        """Each named term of coefficient `coef` (aircraft kind, e.g. "CL"): term -> [B, S, N], in
        file order; they sum to `coefficients[coef]`. Needs a simulation with detail=True."""
        if coef not in self.coefficients:
            raise KeyError(f"no coefficient {coef!r} in this result (known: {', '.join(self.coefficients)}; "
                           "simulate with detail=True)")
        head = coef + "."
        return {k[len(head):]: a for k, a in self.coefficients.items() if k.startswith(head)}


class Point:
    """A compiled model evaluated at M points (`Model.evaluate`; delays at their steady value).

    `point[name]` -> [M] float: a state, exogenous channel, parameter, `t`, definition, built-in
    (air data, mass properties, forces, accelerations), coefficient or term (`CL.tail`), or, when
    no variable has that name, an output. `xdot` [M, nx]: state derivatives in state order;
    `y` [M, ny]: outputs in model order (the output equations run on first use); `terms(coef)`.
    """

    def __init__(self, system: System, v: list, M: int, outputs: list[str]):
        self._system = system
        self._v = v
        self.M = M
        self._outputs = dict(zip(outputs, system.yslots, strict=True))
        self._tail_done = False

    def _value(self, slot: int, name: str) -> np.ndarray:
        val = self._v[slot]
        if val is None and not self._tail_done:
            with np.errstate(all="ignore"):
                self._system.tail.run(self._v)
                self._system.derived.run(self._v)
            self._tail_done = True
            val = self._v[slot]
        if val is None:
            raise KeyError(f"'{name}' is not computed by this model")
        if type(val) is np.ndarray and val.shape == (self.M,) and val.dtype == np.float64:
            out = val.view()                     # read-only, like the broadcast of a scalar
            out.flags.writeable = False
            return out
        return np.broadcast_to(np.asarray(val, dtype=float), (self.M,))

    def _stack(self, slots: list[int], names: list[str]) -> np.ndarray:
        out = np.empty((self.M, len(slots)))
        for j, (s, n) in enumerate(zip(slots, names, strict=True)):
            out[:, j] = self._value(s, n)
        return out

    def _slot(self, name: str) -> int | None:
        if name.startswith("_"):
            return None
        return self._system.slot.get(name)

    def __contains__(self, name: str) -> bool:
        return self._slot(name) is not None or name in self._outputs

    def __getitem__(self, name: str) -> np.ndarray:
        slot = self._slot(name)
        if slot is None:
            slot = self._outputs.get(name)
            if slot is None:
                raise KeyError(f"'{name}' is not a variable or output of the model")
        return self._value(slot, name)

    @property
    def names(self) -> list[str]:
        """Every name `point[name]` accepts."""
        own = [n for n in self._system.slot if not n.startswith("_")]
        return own + [n for n in self._outputs if n not in self._system.slot]

    @property
    def xdot(self) -> np.ndarray:
        """[M, nx] state derivatives, state order."""
        return self._stack(self._system.dslots, self._system.b.states)

    @property
    def y(self) -> np.ndarray:
        """[M, ny] outputs, model order."""
        return self._stack(list(self._outputs.values()), list(self._outputs))

    def output(self, name: str) -> np.ndarray:
        """[M] the output `name` (also when a variable has the same name)."""
        if name not in self._outputs:
            raise KeyError(f"'{name}' is not an output of the model")
        return self._value(self._outputs[name], name)

    def terms(self, coef: str) -> dict[str, np.ndarray]:
        """Each named term of coefficient `coef` (aircraft kind): term -> [M], in file order."""
        head = coef + "."
        return {n[len(head):]: self._value(s, n) for n, s in self._system.slot.items() if n.startswith(head)}


class System:
    """A compiled model ready to simulate; built by the kind modules via `Builder`."""

    def __init__(self, b: Builder, deriv: Program, tail: Program, dslots: list[int],
                 yslots: list[int], extras: dict[str, dict[str, int]], method: str, hold: str,
                 affine: Callable | None = None, stacked: int | None = None, derived: Program | None = None):
        self.b = b
        self.slot = b.slot
        self.nslots = len(b.slot)
        self.static = b.static
        self.deriv = deriv
        self.tail = tail                 # outputs (and derived values) after the derivatives
        self.exo_prog = b.exo_prog       # data-only values, precomputed when memory allows
        self.exo_outputs = b.exo_outputs
        # the data-only values the stage programs read (set per stage when precomputed; None: all);
        # with detail histories every one is set, as the histories may read any
        self.exo_read: list[int] | None = None
        self.deriv_full = Program()
        self.deriv_full.steps = b.exo_prog.steps + deriv.steps
        self.derived = derived or Program()   # values no output needs (points, detail histories)
        self.out = Program()
        self.out.steps = self.deriv_full.steps + tail.steps
        self.out_detail = Program()
        self.out_detail.steps = self.out.steps + self.derived.steps
        self.dslots = dslots
        self.yslots = yslots
        self.extras = extras
        self.method = method
        self.hold = hold
        self.state_slots = [b.slot[s] for s in b.states]
        self.exo_slots = [b.slot[s] for s in b.exo]
        self.param_slots = [b.slot[p] for p in b.params]
        self.delays = b.delays
        self.data_delays = [d for d in b.delays if d.data]
        self.affine = affine
        self.stacked = stacked           # slot receiving the whole state array [nx, ...]
        self.linear_fast_path = True     # False: always the generic integration (tests compare both)
        self._linear_ok: bool | None = None   # the affine hook's verdict, once asked
        self.kernel = None               # compiled backend (compiled.Kernel): replaces the generic integration
        self.codegen: dict = {}          # what the kind module tells compiled.py's generator

    # -- set-up ------------------------------------------------------------------------------
    def fresh(self, thetaM: np.ndarray, overrides: dict[str, float] | None = None) -> tuple[list, Ctx]:
        """Slot list with parameters [M] and static values set; thetaM is [M, P]. `overrides`
        (slot name -> value, e.g. mass at a trim condition) replace computed values."""
        v: list = [None] * self.nslots
        ctx = Ctx()
        if overrides:
            ctx.overrides = [(self.slot[k], val) for k, val in overrides.items()]
        v[self.slot["_ctx"]] = ctx
        cols = np.ascontiguousarray(thetaM.T)
        for j, s in enumerate(self.param_slots):
            v[s] = cols[j]
        with np.errstate(all="ignore"):
            self.static.run(v)
        for d in self.delays:
            tau = 0.0 if d.tau_fn is not None else v[d.tau_slot]   # from signals: set by first_sample_taus
            v[d.tau_slot] = np.broadcast_to(_tau_of(d, np.asarray(tau, dtype=float)), (thetaM.shape[0],)).copy()
        return v, ctx

    def first_sample_taus(self, v: list, w0: np.ndarray, t0M: np.ndarray) -> None:
        """Delay times that read signals, per member from its segment's first sample:
        w0 [nw, M] exogenous data at sample 0, t0M [M] start times (s)."""
        taus = [d for d in self.delays if d.tau_fn is not None]
        if not taus:
            return
        vv = list(v)
        for j, s in enumerate(self.exo_slots):
            vv[s] = w0[j]
        vv[self.slot["t"]] = t0M
        with np.errstate(all="ignore"):
            for d in taus:
                tau = np.nan_to_num(np.asarray(d.tau_fn(vv), dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
                v[d.tau_slot] = np.broadcast_to(_tau_of(d, tau), (len(t0M),)).copy()

    def point(self, thetaM: np.ndarray, x: np.ndarray, w: np.ndarray, t: float | np.ndarray = 0.0,
              overrides: dict[str, float] | None = None, outputs: bool = False) -> list:
        """Slot values at M points (steady history for delays): thetaM [M, P], x [nx, M],
        w [nw, M], t (s) scalar or [M]; the derivatives, and with `outputs` also the outputs."""
        v, ctx = self.fresh(thetaM, overrides)
        ctx.mode = "point"
        for j, s in enumerate(self.state_slots):
            v[s] = x[j]
        if self.stacked is not None:
            v[self.stacked] = x
        for j, s in enumerate(self.exo_slots):
            v[s] = w[j]
        M = thetaM.shape[0]
        v[self.slot["t"]] = np.full(M, float(t)) if np.ndim(t) == 0 else np.broadcast_to(
            np.asarray(t, dtype=float), (M,))
        with np.errstate(all="ignore"):
            for d in self.data_delays:
                v[d.slot] = d.fn(v)
            (self.out if outputs else self.deriv_full).run(v)
        return v

    # -- simulation ----------------------------------------------------------------------------
    def simulate(self, theta: np.ndarray, E: np.ndarray, t0: np.ndarray, dt: float,
                 n: np.ndarray, x0: np.ndarray, detail: bool = True) -> SimResult:
        """theta [B, P], E exogenous data [S, N, nw], t0 [S] (s), n [S] samples, x0 [B, S, nx]."""
        B = theta.shape[0]
        S, N, _ = E.shape
        if self.linear_fast_path and self.affine is not None and self._linear_ok is not False:
            res = self._linear(theta, E, t0, dt, n, x0, detail)
            if res is not None:
                return res
        if self.kernel is not None:
            return self._compiled(theta, E, t0, dt, n, x0, detail)
        M = B * S
        seg = np.tile(np.arange(S), B)
        thetaM = np.repeat(theta, S, axis=0)
        v, ctx = self.fresh(thetaM)
        ctx.members = np.arange(M)
        Et = np.ascontiguousarray(E.transpose(1, 2, 0))         # [N, nw, S]
        if B > 1:
            Et = Et[:, :, seg]                                   # [N, nw, M]
        self.first_sample_taus(v, Et[0] if Et.shape[2] == M else Et[0][:, seg], t0[seg].astype(float))
        Dt = self._data_delays(v, ctx, Et, t0[seg], dt, N, seg)  # [N, nd, M] or None
        W = Et if Dt is None else np.concatenate([Et, Dt], axis=1)
        Wmid = 0.5 * (W[:-1] + W[1:]) if N > 1 else W
        wslots = self.exo_slots + [d.slot for d in self.data_delays]
        ctx.hist = [np.zeros((N, M)) for _ in self.delays]
        ctx.taun = [v[d.tau_slot] / dt for d in self.delays]
        t0M = t0[seg].astype(float)
        ts = self.slot["t"]
        sslots = self.state_slots
        dslots = self.dslots
        nx = len(sslots)
        average = self.hold == "average"
        zoh = self.hold == "zoh"                                 # u_k over the whole step
        eslots = self.exo_outputs if detail or self.exo_read is None else self.exo_read
        # precomputing pays when the per-stage cost is Python overhead (small batches); for large
        # batches the whole-history arrays fall out of cache and evaluating per stage is faster
        pre = bool(eslots) and M <= EXO_MAX_MEMBERS and len(eslots) * N * M * 8 * 3 <= EXO_BUDGET
        if pre:
            kk = np.arange(N)[:, None] * dt
            ser = lambda Wx, tt: self._exo_series(v, wslots, Wx, tt, eslots)  # noqa: E731
            if average:
                S0 = ser(Wmid, t0M + kk[:-1])
                Sm = ser(Wmid, t0M + kk[:-1] + 0.5 * dt)
                S1 = ser(Wmid, t0M + kk[1:])
            elif zoh:
                S0 = ser(W, t0M + kk)
                Sm = ser(W[:-1], t0M + kk[:-1] + 0.5 * dt)
                S1 = ser(W[:-1], t0M + kk[1:])
            else:
                S0 = ser(W, t0M + kk)
                Sm = ser(Wmid, t0M + kk[:-1] + 0.5 * dt)
                S1 = [a[1:] for a in S0]
        deriv = self.deriv if pre else self.deriv_full
        stk = self.stacked
        dtc = np.array(dt)
        # with linear (or zoh) hold, stage 1 of step k is exactly sample k: outputs are taken from there
        capture = not average
        if capture:
            Y = np.empty((N, len(self.yslots), M))
            keep = self.extras if detail else {}
            EX = {k: np.empty((N, M)) for group in keep.values() for k in group}
            tail, yslots = self.tail, self.yslots
            xslots = [(EX[k], s) for group in keep.values() for k, s in group.items()]
            derived = self.derived if detail else None

            def grab(k):
                tail.run(v)
                if derived is not None:
                    derived.run(v)
                for j, s in enumerate(yslots):
                    Y[k, j] = v[s]
                for arr, s in xslots:
                    arr[k] = v[s]

        def rhs(x, k, c):
            for j, s in enumerate(sslots):
                v[s] = x[j]
            if stk is not None:
                v[stk] = x
            w = W[k] if zoh else Wmid[k] if (average or c == 0.5) else (W[k] if c == 0.0 else W[k + 1])
            for j, s in enumerate(wslots):
                v[s] = w[j]
            v[ts] = t0M + (k + c) * dtc
            if pre:
                ev = S0 if c == 0.0 else (Sm if c == 0.5 else S1)
                for j, s in enumerate(eslots):
                    v[s] = ev[j][k]
            ctx.k = k
            ctx.c = c
            deriv.run(v)
            K = np.empty((nx, M))
            for j, s in enumerate(dslots):
                K[j] = v[s]
            if capture and c == 0.0:
                grab(k)
            return K

        X = integrate(rhs, np.ascontiguousarray(x0.reshape(M, nx).T, dtype=float), N - 1, dt,
                      self.method)                               # [N, nx, M]
        if not capture:
            return self._finish(v, ctx, X, W, wslots, t0M, dt, n[seg], B, S, detail)
        with np.errstate(all="ignore"):
            rhs(X[N - 1], N - 1, 0.0)
        return self._package(Y.transpose(2, 0, 1), X.transpose(2, 0, 1), n[seg], B, S, keep,
                             {k: a.T for k, a in EX.items()}, False)

    def exact_sensitivities(self) -> bool:
        """True when the compiled kernel integrates this model (not the linear fast path), so its
        forward-mode sensitivities (compiled.Kernel.sensitivities) match what simulate gives."""
        linear = self.linear_fast_path and self.affine is not None and self._linear_ok is not False
        return self.kernel is not None and self.kernel.sensitive and not linear

    def _compiled(self, theta, E, t0, dt, n, x0, detail) -> SimResult:
        """The generic integration by the compiled kernel (compiled.py): same members, same
        order, masked in the kernel as `_package` masks. The delay times per member are this
        runtime's (from parameters, or signals at each segment's first sample)."""
        B = theta.shape[0]
        S, N, _ = E.shape
        M = B * S
        TN = None
        if self.delays:
            seg = np.tile(np.arange(S), B)
            v, _ = self.fresh(np.repeat(theta, S, axis=0))
            self.first_sample_taus(v, E[seg, 0, :].T, t0[seg].astype(float))
            TN = np.stack([np.broadcast_to(v[d.tau_slot] / dt, (M,)) for d in self.delays], axis=1)
        X, Y, D, first = self.kernel.run(theta, E, t0, dt, x0.reshape(M, -1), n, detail, TN)
        groups: dict[str, dict[str, np.ndarray]] = {"definitions": {}, "coefficients": {}}
        if detail and D.shape[2]:
            for i, (g, k) in enumerate(self.kernel.detail_names):
                groups[g][k] = D[:, :, i].reshape(B, S, N)
        return SimResult(y=Y.reshape(B, S, N, -1), x=X.reshape(B, S, N, -1),
                         diverged=(first < N).reshape(B, S), coefficients=groups["coefficients"],
                         definitions=groups["definitions"])

    def _exo_series(self, v, wslots, Wx, tt, eslots) -> np.ndarray:
        """Exogenous values at K points: Wx [K, nw, M] data, tt [K, M] times -> [K, n_exo, M]."""
        vv = list(v)
        for j, s in enumerate(wslots):
            vv[s] = Wx[:, j, :]
        vv[self.slot["t"]] = tt
        with np.errstate(all="ignore"):
            self.exo_prog.run(vv)
        shape = (Wx.shape[0], Wx.shape[2])
        return [np.broadcast_to(vv[s], shape) for s in eslots]

    def _data_delays(self, v, ctx, Et, t0M, dt, N, seg):
        if not self.data_delays:
            return None
        M = len(seg)
        vv = list(v)
        Efull = Et if Et.shape[2] == M else Et[:, :, seg]
        for j, s in enumerate(self.exo_slots):
            vv[s] = Efull[:, j, :]
        vv[self.slot["t"]] = t0M[None, :] + np.arange(N)[:, None] * dt
        out = np.empty((N, len(self.data_delays), M))
        m = np.arange(M)
        with np.errstate(all="ignore"):
            for i, d in enumerate(self.data_delays):
                series = np.broadcast_to(d.fn(vv), (N, M))
                f = np.clip(np.arange(N)[:, None] - v[d.tau_slot][None, :] / dt, 0.0, N - 1)
                i0 = f.astype(np.intp)
                fr = f - i0
                i1 = np.minimum(i0 + 1, N - 1)
                out[:, i, :] = series[i0, m] + fr * (series[i1, m] - series[i0, m])
        return out

    def _finish(self, v, ctx, X, W, wslots, t0M, dt, nM, B, S, detail) -> SimResult:
        N, nx, M = X.shape
        ny = len(self.yslots)
        Y = np.empty((N, ny, M))
        keep = self._extra_names() if detail else {}
        EX = {k: np.empty((N, M)) for group in keep.values() for k in group}
        ctx.mode = "post"
        ctx.last = N - 1
        step = max(1, CHUNK // max(M, 1))
        ts = self.slot["t"]
        with np.errstate(all="ignore"):
            for k0 in range(0, N, step):
                k1 = min(N, k0 + step)
                kk = np.arange(k0, k1)
                ctx.post_k = kk
                for j, s in enumerate(self.state_slots):
                    v[s] = X[k0:k1, j, :]
                if self.stacked is not None:
                    v[self.stacked] = X[k0:k1].transpose(1, 0, 2)
                for j, s in enumerate(wslots):
                    v[s] = W[k0:k1, j, :]
                v[ts] = t0M[None, :] + kk[:, None] * dt
                (self.out_detail if detail else self.out).run(v)
                for j, s in enumerate(self.yslots):
                    Y[k0:k1, j, :] = v[s]
                for group in keep.values():
                    for k, s in group.items():
                        EX[k][k0:k1] = v[s]
        y = Y.transpose(2, 0, 1)                                  # [M, N, ny]
        x = X.transpose(2, 0, 1)
        return self._package(y, x, nM, B, S, keep, {k: a.T for k, a in EX.items()}, False)

    def _extra_names(self) -> dict[str, dict[str, int]]:
        return self.extras

    def _package(self, y, x, nM, B, S, keep, EX, linear) -> SimResult:
        M, N, _ = y.shape
        inside = np.arange(N)[None, :] < nM[:, None]              # [M, N]
        with np.errstate(invalid="ignore"):
            bad = ~(np.abs(x).max(axis=2) <= DIVERGED) & inside
        diverged = bad.any(axis=1)
        first = np.where(diverged, bad.argmax(axis=1), N)
        after = np.arange(N)[None, :] >= first[:, None]
        dead = after | ~inside
        any_dead, any_after = bool(dead.any()), bool(diverged.any())
        y = np.ascontiguousarray(np.where(dead[:, :, None], np.nan, y) if any_dead else y)
        x = np.ascontiguousarray(np.where(after[:, :, None], np.nan, x) if any_after else x)
        shape = (B, S, N)
        groups = {g: {k: (np.where(dead, np.nan, EX[k]) if any_dead else EX[k]).reshape(shape)
                      for k in names_} for g, names_ in keep.items()}
        return SimResult(
            y=y.reshape(B, S, N, -1), x=x.reshape(B, S, N, -1), diverged=diverged.reshape(B, S),
            coefficients=groups.get("coefficients", {}), definitions=groups.get("definitions", {}),
            linear=linear)

    # -- linear fast path -------------------------------------------------------------------
    def _linear(self, theta, E, t0, dt, n, x0, detail) -> SimResult | None:
        mats = self.affine(theta) if self.affine is not None else None
        if mats is None:
            self._linear_ok = False
            return None
        self._linear_ok = True
        A, Bw, c, C, D, e = mats
        B = theta.shape[0]
        S, N, _ = E.shape
        Phi, G0, G1, g = discretize(A, Bw, c, dt, self.method, self.hold)
        Ef = E.reshape(1, S * N, -1)
        f0 = (Ef @ G0.transpose(0, 2, 1)).reshape(B, S, N, -1)              # G0 u_k, all k
        f1 = (Ef @ G1.transpose(0, 2, 1)).reshape(B, S, N, -1)
        F = f0[:, :, :-1] + f1[:, :, 1:] + g[:, None, None, :]              # [B, S, N-1, nx]
        F = np.ascontiguousarray(F.transpose(2, 0, 1, 3))
        X = recur(Phi, F, np.asarray(x0, dtype=float))                       # [N, B, S, nx]
        x = X.transpose(1, 2, 0, 3)                                          # [B, S, N, nx]
        with np.errstate(all="ignore"):
            y = (x @ C.transpose(0, 2, 1)[:, None]
                 + (Ef @ D.transpose(0, 2, 1)).reshape(B, S, N, -1) + e[:, None, None, :])
        M = B * S
        seg = np.tile(np.arange(S), B)
        if detail and any(self.extras.values()):
            v, ctx = self.fresh(np.repeat(theta, S, axis=0))
            ctx.members = np.arange(M)
            Xt = x.reshape(M, N, -1).transpose(1, 2, 0)
            Et = E.transpose(1, 2, 0)[:, :, seg]
            self.first_sample_taus(v, Et[0], t0[seg].astype(float))
            res = self._finish(v, ctx, Xt, Et, self.exo_slots, t0[seg].astype(float), dt, n[seg],
                               B, S, True)
            res.linear = True
            return res
        return self._package(y.reshape(M, N, -1), x.reshape(M, N, -1), n[seg], B, S, {}, {}, True)


def _tau_of(d, tau: np.ndarray) -> np.ndarray:
    """A delay's time (s): a delay of data reads its recorded series ahead for a negative tau (an
    advance, held at the segment's last sample); a delay of states cannot, so its tau is at least 0."""
    return tau if d.data else np.maximum(tau, 0.0)
