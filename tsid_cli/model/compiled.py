"""Compiled backend (numba): a model's equations as one machine-code kernel.

`kernel_source(spec, system) -> str | None` writes Python source for numba from the validated
expression trees of the spec (never from the file's text: names become generated identifiers,
numbers their exact repr, functions come from a fixed table), for both kinds (the aircraft
kind's engine equations: compiled_aircraft.py) with `delay(...)`; None (with
`unsupported(spec)` saying why) otherwise. `Gen` writes one stage function (state derivatives;
outputs and detail values where asked); the driver integrates every member (B parameter vectors
x S segments) with the file's Runge-Kutta method and input hold, scalar code per member, in the
same operation order as the numpy runtime (system.py), so the two agree to rounding. Data-only
delays are each member's argument series at the samples, interpolated; state delays a per-member
history (the runtime's rules); their times come from the runtime (System._compiled).
`Kernel(spec, system)` loads the kernel: compiled once and cached on disk under `cache_dir()`
(`TSID_CACHE`, else the user's cache folder, `tsid/kernels/<sha256 of the source>.py`), so a
second process loads machine code instead of compiling. `Kernel.run(theta [B, P], E [S, N, nw],
t0 [S] s, dt s, x0 [M, nx], n [S], detail, TN [M, n_delays]) -> X [M, N, nx], Y [M, N, ny],
D [M, N, nd], first [M]`, masked as system.py's SimResult (a diverged member stops integrating
there); D holds `detail_names` (definitions and variables, coefficients and terms).
`Kernel.sensitivities(theta [P], E, t0, dt, x0 [S, nx], S0 [S, nx, nf], cols [nf], n)` (where
`Kernel.sensitive`: the state-space kind without delays) gives the outputs and their exact
derivatives by the parameters `cols`: forward mode through every Runge-Kutta stage (`diff`
differentiates the expression trees symbolically; the tangents are integrated with the states),
i.e. the derivative of the discrete simulation, in a second kernel compiled and cached the same
way.
`backend(spec)` is the backend a model asks for: `options.backend` of the file, else the
`TSID_BACKEND` environment variable, else "compiled" (`DEFAULT`); `wanted(spec)` whether it gets
it (without numba installed, only where asked for, which then fails naming the install).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import multiprocessing
import os
import re
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..common.expr import COMPARE, Node, fold, substitute, walk
from ..errors import BackendFailed, TsidError
from .spec import BACKENDS, Spec

_LOCAL = re.compile(r"v\d+")   # a generated local's identifier
DEFAULT = "compiled"  # the backend of a model that names none, without TSID_BACKEND
DIVERGED = 1e10      # |state| beyond which a member has diverged (system.DIVERGED)

VERSION = "4"        # bump when the generated code changes meaning: new cache keys
MIN_MEMBERS_PER_THREAD = 4   # a kernel run splits over threads only with this many members per thread

# expression function -> numba-supported scalar function (the same numpy functions the numpy
# runtime calls, so special values behave alike: sqrt(-1) -> nan, log(0) -> -inf; tables: np.interp's
# rule in scalar code, which allocates nothing)
UNARY = {"abs": "np.abs", "sqrt": "np.sqrt", "exp": "np.exp", "log": "np.log", "sin": "np.sin",
         "cos": "np.cos", "tan": "np.tan", "asin": "np.arcsin", "acos": "np.arccos",
         "atan": "np.arctan", "tanh": "np.tanh", "sign": "_sign"}
BINARY_FN = {"atan2": "np.arctan2", "hypot": "np.hypot", "min": "_fmin", "max": "_fmax"}
INFIX = {"add": "+", "sub": "-", "mul": "*", "div": "/"}
CMP = {"lt": "<", "le": "<=", "gt": ">", "ge": ">=", "eq": "==", "ne": "!="}
TABLEAU_C = {"euler": (0.0,), "rk2": (0.0, 0.5), "rk4": (0.0, 0.5, 0.5, 1.0)}

HELPERS = '''
@njit(cache=True, error_model="numpy", inline="always")
def _fmin(a, b):
    if a != a or b != b:
        return a + b
    return a if a <= b else b


@njit(cache=True, error_model="numpy", inline="always")
def _fmax(a, b):
    if a != a or b != b:
        return a + b
    return a if a >= b else b


@njit(cache=True, error_model="numpy", inline="always")
def _sign(a):
    if a > 0.0:
        return 1.0
    if a < 0.0:
        return -1.0
    return a


@njit(cache=True, error_model="numpy", inline="always")
def _below(grid, x):
    lo = 0
    hi = grid.shape[0]
    while lo < hi:
        mid = (lo + hi) >> 1
        if grid[mid] <= x:
            lo = mid + 1
        else:
            hi = mid
    return lo - 1


@njit(cache=True, error_model="numpy")
def _interp1(xg, yg, x):
    n = xg.shape[0]
    if x != x:
        return x
    if x < xg[0]:
        return yg[0]
    if x >= xg[n - 1]:
        return yg[n - 1]
    j = _below(xg, x)
    if xg[j] == x:
        return yg[j]
    slope = (yg[j + 1] - yg[j]) / (xg[j + 1] - xg[j])
    r = slope * (x - xg[j]) + yg[j]
    if r != r:
        r = slope * (x - xg[j + 1]) + yg[j + 1]
        if r != r and yg[j] == yg[j + 1]:
            r = yg[j]
    return r


@njit(cache=True, error_model="numpy")
def _cell(grid, x):
    n = grid.shape[0]
    xc = x
    if xc < grid[0]:
        xc = grid[0]
    if xc > grid[n - 1]:
        xc = grid[n - 1]
    i = n - 1 if xc != xc else _below(grid, xc)
    i = min(max(i, 0), n - 2)
    return i, (xc - grid[i]) / (grid[i + 1] - grid[i])


@njit(cache=True, error_model="numpy")
def _interp2(xg, yg, z, x, y):
    i, fx = _cell(xg, x)
    j, fy = _cell(yg, y)
    z00, z01, z10, z11 = z[i, j], z[i, j + 1], z[i + 1, j], z[i + 1, j + 1]
    return (z00 * (1 - fx) + z10 * fx) * (1 - fy) + (z01 * (1 - fx) + z11 * fx) * fy


@njit(cache=True, error_model="numpy")
def _dinterp1(xg, yg, x):
    n = xg.shape[0]
    if not (x > xg[0] and x < xg[n - 1]):
        return 0.0
    i = np.searchsorted(xg, x, side="right") - 1
    return (yg[i + 1] - yg[i]) / (xg[i + 1] - xg[i])


@njit(cache=True, error_model="numpy")
def _dinterp2(xg, yg, z, x, y, wrt_y):
    i, fx = _cell(xg, x)
    j, fy = _cell(yg, y)
    z00, z01, z10, z11 = z[i, j], z[i, j + 1], z[i + 1, j], z[i + 1, j + 1]
    if wrt_y:
        if not (y > yg[0] and y < yg[yg.shape[0] - 1]):
            return 0.0
        return ((z01 * (1 - fx) + z11 * fx) - (z00 * (1 - fx) + z10 * fx)) / (yg[j + 1] - yg[j])
    if not (x > xg[0] and x < xg[xg.shape[0] - 1]):
        return 0.0
    return ((z10 - z00) * (1 - fy) + (z11 - z01) * fy) / (xg[i + 1] - xg[i])
'''


def backend(spec: Spec) -> str:
    """The backend the model asks for: options.backend, else TSID_BACKEND, else 'compiled'."""
    return spec.options.get("backend") or chosen()


def chosen() -> str:
    """The backend the environment asks for: TSID_BACKEND, else 'compiled' (also for code
    without a model file: calibrate's reconstruction)."""
    b = os.environ.get("TSID_BACKEND", "").strip() or DEFAULT
    if b not in BACKENDS:
        raise TsidError(f"TSID_BACKEND = {b!r}: expected one of {', '.join(map(repr, BACKENDS))}")
    return b


@functools.cache
def available() -> bool:
    """True when numba can be imported (looked up once, not imported)."""
    return importlib.util.find_spec("numba") is not None


def compiled_by_default() -> bool:
    """True when code without a model file (calibrate's reconstruction) runs compiled: the
    environment's backend (`chosen`) is 'compiled' and numba is installed."""
    return chosen() == "compiled" and available()


def wanted(spec: Spec) -> bool:
    """True when the model runs on the compiled backend: asked for (`backend`, the default) and
    supported. A file asking for it (options.backend) that it cannot serve is an error; the
    environment's TSID_BACKEND and the default are preferences, so such a model stays on numpy
    (as every model does where numba is not installed and nobody asked for it)."""
    if backend(spec) != "compiled":
        return False
    why = unsupported(spec)
    if why is None and (available() or spec.options.get("backend") or os.environ.get("TSID_BACKEND", "").strip()):
        return True
    if why is not None and spec.options.get("backend") == "compiled":
        raise TsidError(f"{spec.path}: [options] backend = 'compiled' does not support {why}; "
                        "use backend = 'numpy'")
    return False


def cache_dir() -> Path:
    """Folder of compiled kernels: $TSID_CACHE/kernels, else <user cache>/tsid/kernels."""
    root = os.environ.get("TSID_CACHE")
    if root:
        return Path(root) / "kernels"
    base = os.environ.get("XDG_CACHE_HOME") or (Path.home() / ".cache")
    return Path(base) / "tsid" / "kernels"


def unsupported(spec: Spec) -> str | None:
    """Why the compiled backend cannot run this model (None: it can)."""
    exprs = [*spec.definitions.values(), *spec.states.values(),
             *(e for e in spec.outputs.values() if isinstance(e, Node))]
    if spec.aircraft is not None:
        ac = spec.aircraft
        exprs += [*ac.mass.values(), *(e.thrust for e in ac.engines), *ac.wind.values(),
                  *(n for terms in ac.aero.values() for n in terms.values())]
    delayed: set[str] = set()                 # definitions that read a delay, directly or not
    for k, e in spec.definitions.items():
        if any(n.op == "delay" or (n.op == "name" and n.value in delayed) for n in walk(e)):
            delayed.add(k)
    for e in exprs:
        for n in walk(e):
            if n.op == "delay" and any(m.op == "name" and m.value in delayed for m in walk(n.args[0])):
                return "a delay() inside another delay()'s argument (through a definition)"
    return None


class _Emitter:
    """Expression tree -> Python expression text over generated identifiers only."""

    def __init__(self, ids: dict[str, str], tables: dict[str, int], spec: Spec, prefix: str = "_T"):
        self.ids = ids
        self.tables = tables
        self.spec = spec
        self.p = prefix              # of the module-level table arrays: <prefix>X<i>, <prefix>Y<i>, <prefix>Z<i>

    def __call__(self, node: Node) -> str:
        op = node.op
        if op == "num":
            return f"({float(node.value)!r})"
        if op == "name":
            return self.ids[node.value]
        a = [self(x) for x in node.args]
        if op == "neg":
            return f"(-{a[0]})"
        if op == "pow":
            e = node.args[1]
            if e.op == "num" and e.value == 2.0:
                return f"({a[0]} * {a[0]})"
            if e.op == "num" and e.value == 3.0:
                return f"({a[0]} * {a[0]} * {a[0]})"
            if e.op == "num" and e.value == 0.5:
                return f"np.sqrt({a[0]})"
            if e.op == "num" and e.value == 1.0:
                return a[0]
            return f"({a[0]} ** {a[1]})"
        if op in INFIX:
            return f"({a[0]} {INFIX[op]} {a[1]})"
        if op in COMPARE.values():
            return f"(1.0 if {a[0]} {CMP[op]} {a[1]} else 0.0)"
        if op == "and":
            return f"(1.0 if ({a[0]} != 0.0) and ({a[1]} != 0.0) else 0.0)"
        if op == "or":
            return f"(1.0 if ({a[0]} != 0.0) or ({a[1]} != 0.0) else 0.0)"
        if op == "not":
            return f"(1.0 if {a[0]} == 0.0 else 0.0)"
        if op == "where":
            return f"({a[1]} if {a[0]} != 0.0 else {a[2]})"
        if op == "clip":
            return f"_fmin(_fmax({a[0]}, {a[1]}), {a[2]})"
        if op in ("dtable1", "dtable2x", "dtable2y"):
            i = self.tables.setdefault(node.value, len(self.tables))
            t = self.p
            if op == "dtable1":
                return f"_dinterp1({t}X{i}, {t}Y{i}, {a[0]})"
            return f"_dinterp2({t}X{i}, {t}Y{i}, {t}Z{i}, {a[0]}, {a[1]}, {op == 'dtable2y'})"
        if op == "table":
            i = self.tables.setdefault(node.value, len(self.tables))
            t = self.p
            if len(a) == 1:
                return f"_interp1({t}X{i}, {t}Y{i}, {a[0]})"
            return f"_interp2({t}X{i}, {t}Y{i}, {t}Z{i}, {a[0]}, {a[1]})"
        if op in UNARY:
            return f"{UNARY[op]}({a[0]})"
        if op in BINARY_FN:
            return f"{BINARY_FN[op]}({a[0]}, {a[1]})"
        raise TsidError(f"{self.spec.path}: internal: no compiled form of '{op}'")


def _array_literal(a: np.ndarray) -> str:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        return "np.array([" + ", ".join(repr(float(x)) for x in a) + "])"
    return "np.array([" + ", ".join("[" + ", ".join(repr(float(x)) for x in row) + "]" for row in a) + "])"


def _names(spec: Spec):
    """The kernel's names: exogenous, states and parameters in their vector order, the constant
    folding of an expression, and each name's identifier in the generated source."""
    from .statespace import equation_signals

    exprs = list(spec.states.values()) + list(spec.definitions.values()) + list(spec.outputs.values())
    exo = list(spec.inputs) + equation_signals(spec, exprs) + list(spec.references)
    states = list(spec.states)
    params = [p.name for p in spec.parameters]
    consts = dict(spec.constants)

    def prep(e: Node) -> Node:
        return fold(substitute(e, lambda n: Node("num", (), float(consts[n.value]))
                               if n.op == "name" and n.value in consts else None))

    ids: dict[str, str] = {"t": "t"}
    ids |= {n: f"x[{i}]" for i, n in enumerate(states)}
    ids |= {n: f"w[{i}]" for i, n in enumerate(exo)}
    ids |= {n: f"p[{i}]" for i, n in enumerate(params)}
    ids |= {n: f"d{i}" for i, n in enumerate(spec.definitions)}
    return exo, states, params, prep, ids


HEADER = '''import numpy as np
from numba import njit

# tsid kernel v{version}: {what}, {method}, {hold} hold, {nx} states, {ny} outputs
''' + HELPERS.replace("{", "{{").replace("}", "}}")


def _has_delay(spec: Spec) -> bool:
    exprs = [*spec.definitions.values(), *spec.states.values(), *spec.outputs.values()]
    return any(n.op == "delay" for e in exprs if isinstance(e, Node) for n in walk(e))


class Gen:
    """The body of a kernel's stage function, line by line: every name of the model an identifier
    (states x[j], exogenous w[j] with the data-only delays last, parameters p[j], locals v<i>),
    expressions emitted from the prepared trees (constants substituted, each delay(...) replaced
    by its buffer's name as the runtime's Builder keyed it, folded). `stage` lines run at every
    Runge-Kutta stage, `outs` lines only where outputs are taken."""

    def __init__(self, spec: Spec, system):
        self.spec = spec
        self.b = system.b
        self.ids: dict[str, str] = {"t": "t"}
        self.ids |= {n: f"x[{i}]" for i, n in enumerate(self.b.states)}
        self.data_delays = [i for i, d in enumerate(self.b.delays) if d.data]
        self.state_delays = [i for i, d in enumerate(self.b.delays) if not d.data]
        exo = list(self.b.exo) + [f"_d{i}" for i in self.data_delays]
        self.ids |= {n: f"w[{i}]" for i, n in enumerate(exo)}
        self.nw = len(self.b.exo)
        self.ids |= {n: f"p[{i}]" for i, n in enumerate(self.b.params)}
        self.tables: dict[str, int] = {}
        self.em = _Emitter(self.ids, self.tables, spec)
        self.stage: list[str] = []
        self.outs: list[str] = []
        self.n_local = 0
        self._keys = {d.key: i for i, d in enumerate(self.b.delays)}

    def var(self, name: str) -> str:
        """The identifier of a local (a new one the first time)."""
        if name not in self.ids:
            self.ids[name] = f"v{self.n_local}"
            self.n_local += 1
        return self.ids[name]

    def let(self, name: str, text: str, out: bool = False) -> str:
        (self.outs if out else self.stage).append(f"    {self.var(name)} = {text}")
        return self.ids[name]

    def prep(self, node: Node) -> Node:
        b = self.b

        def delay(n: Node) -> Node | None:
            if n.op != "delay":
                return None
            key = f"{fold(b.inline(n.args[0]))!r}|{fold(n.args[1])!r}"
            return Node("name", (), f"_d{self._keys[key]}")

        return fold(substitute(substitute(node, b.const_sub), delay))

    def expr(self, node: Node) -> str:
        return self.em(self.prep(node))

    def delays(self) -> None:
        """The state-dependent delays at this point of the stage: the argument's value is
        recorded at each sample (stage c = 0, `rec`) in the member's history H [N, nsd] and read
        back linearly interpolated tau (tn [n_delays], in samples) earlier; within the current
        step (tau shorter than the stage's offset) between the sample and the stage's own value:
        the runtime's rule (compiler._state_delay_step)."""
        for j, i in enumerate(self.state_delays):
            val = self.let(f"_val{i}", self.em(fold(self.b.delays[i].arg)))
            d = self.var(f"_d{i}")
            self.stage += [
                "    if rec:",
                f"        H[k, {j}] = {val}",
                f"    f = max(k + c - tn[{i}], 0.0)",
                "    fk = min(f, k + 0.0)",
                "    i0 = int(fk)",
                "    fr = fk - i0",
                "    i1 = min(i0 + 1, k)",
                f"    h0 = H[i0, {j}]",
                f"    {d} = h0 + fr * (H[i1, {j}] - h0)",
                "    if c > 0.0 and f > k:",
                f"        hk = H[k, {j}]",
                f"        {d} = hk + (f - k) * (1.0 / c) * ({val} - hk)",
            ]

    def table_lines(self) -> list[str]:
        lines = []
        for name, i in self.tables.items():
            tab = self.spec.tables[name]
            lines.append(f"_TX{i} = {_array_literal(tab.x)}")
            lines.append(f"_TY{i} = {_array_literal(tab.y)}")
            if tab.z is not None:
                lines.append(f"_TZ{i} = {_array_literal(tab.z)}")
        return lines


def _statespace_body(g: Gen, spec: Spec) -> tuple[list[str], list[str]]:
    """State-space kind: delays, definitions, derivatives; outputs. -> (dx, y) identifiers."""
    g.delays()
    for k, e in spec.definitions.items():
        g.let(k, g.expr(e))
    dx = [g.let(f"_dx_{k}", g.expr(e)) for k, e in spec.states.items()]
    ys = [g.let(f"_y_{k}", g.expr(e), out=True) for k, e in spec.outputs.items()]
    return dx, ys


def kernel_source(spec: Spec, system=None) -> str | None:
    """Numba source of the model's kernel (module text), or None when `unsupported(spec)`.
    `system` is the model's compiled System (model/system.py; built from the spec when None)."""
    if unsupported(spec) is not None:
        return None
    return _generate(spec, system)[0]


def _generate(spec: Spec, system=None) -> tuple[str, list[str]]:
    """(kernel source, the variables its `points` function returns, in order)."""
    if system is None:
        from .core import Model

        system = Model(spec).system
    g = Gen(spec, system)
    if spec.kind == "state-space":
        dx, ys = _statespace_body(g, spec)
    else:
        from .compiled_aircraft import aircraft_body

        dx, ys = aircraft_body(g, spec, system)
    detail = [g.ids.get(n, "np.nan") for group in ("definitions", "coefficients")
              for n in system.extras.get(group, {})]
    pvars = [n for n, ident in g.ids.items() if not n.startswith("_") and _LOCAL.fullmatch(ident)]
    method, hold = spec.options["method"], spec.options["input_hold"]
    lines = [HEADER.format(version=VERSION, what=spec.kind, method=method, hold=hold, nx=len(dx), ny=len(ys)),
             *g.table_lines(), "", "",
             '@njit(cache=True, error_model="numpy")',
             "def stage(x, w, p, t, k, c, rec, H, tn, dx, y, dv, mode):",
             *g.stage,
             *(f"    dx[{j}] = {e}" for j, e in enumerate(dx)),
             "    if mode == 0:",
             "        return",
             *g.outs,
             *(f"    y[{j}] = {e}" for j, e in enumerate(ys)),
             "    if mode == 2:",
             *(f"        dv[{j}] = {e}" for j, e in enumerate(detail)),
             "        pass",
             "    if mode == 3:",
             *(f"        dv[{j}] = {g.ids[n]}" for j, n in enumerate(pvars)),
             "        pass",
             "    return", "", ""]
    lines += ['@njit(cache=True, error_model="numpy")', "def data_delays(w, p, t, out):",
              *(f"    out[{j}] = {g.em(fold(system.b.delays[i].arg))}" for j, i in enumerate(g.data_delays)),
              "    return", "", ""]
    lines += _driver(method, hold, len(dx), len(ys), len(detail), g.nw, g.data_delays,
                     len(g.state_delays), len(system.b.delays))
    lines += _points_driver(len(dx), len(ys), max(len(detail), len(pvars), 1), len(pvars), g.nw,
                            len(g.data_delays), len(g.state_delays), len(system.b.delays))
    return "\n".join(lines) + "\n", pvars


def _points_driver(nx: int, ny: int, nd: int, npv: int, nw: int, ndd: int, nsd: int, n_delays: int) -> list[str]:
    """The model at M points (delays at their steady value: a state delay reads its argument's
    value at the point, a data-only delay its argument evaluated on the point's data; the
    numpy runtime's point mode): the state derivatives and the `points` variables."""
    return [
        '@njit(cache=True, error_model="numpy", nogil=True)',
        "def points(theta, X, W, T):",
        "    M = X.shape[0]",
        "    yes, zero = M >= 0, M * 0      # the types of run's stage calls: the same specialisation",
        "    three = zero + 3",
        f"    DX = np.empty((M, {nx}))",
        f"    PV = np.empty((M, {npv}))",
        f"    dx = np.empty({nx})",
        f"    y = np.empty({ny})",
        f"    dv = np.empty({nd})",
        f"    w = np.empty({nw + ndd})",
        f"    dsv = np.empty({ndd})",
        f"    H = np.zeros((1, {max(nsd, 1)}))",
        f"    tn = np.zeros({max(n_delays, 1)})",
        "    for m in range(M):",
        "        p = theta[m]",
        "        t = T[m]",
        f"        for j in range({nw}):",
        "            w[j] = W[m, j]",
        *([] if not ndd else ["        data_delays(W[m], p, t, dsv)",
                              f"        for j in range({ndd}):",
                              f"            w[{nw} + j] = dsv[j]"]),
        "        stage(X[m], w, p, t, zero, 0.0, yes, H, tn, dx, y, dv, three)",
        f"        for j in range({nx}):",
        "            DX[m, j] = dx[j]",
        f"        for j in range({npv}):",
        "            PV[m, j] = dv[j]",
        "    return DX, PV", ""]


def _window(hold: str, c: float) -> str:
    """The input vector a Runge-Kutta stage at fraction c of the step reads under the hold:
    w0 (start), wm (midpoint or step average), w1 (end)."""
    if hold == "zoh":
        return "w0"
    if hold == "average" or c == 0.5:
        return "wm"
    return "w0" if c == 0.0 else "w1"


def _driver(method: str, hold: str, nx: int, ny: int, nd: int, nw: int, data: list[int], nsd: int,
            n_delays: int) -> list[str]:
    """The integration loop: every member, the method's stages with the hold's stage inputs. The
    outputs at sample k come from the stage at c = 0 of step k where that stage reads the
    sample's inputs (linear and zoh holds), else from a call of their own after it. TN
    [M, n_delays] are the delay times in samples; the data-only delays (`data`: their indices)
    extend the exogenous vector, from each member's series of their arguments at the samples
    interpolated tau earlier (system._data_delays' rule); `nsd` state delays keep a history."""
    own_call = hold == "average"
    ndd = len(data)
    nwt = nw + ndd

    def call(w: str, c: float, xs: str, kk: str, mode: str, rec: str) -> str:
        return f"stage({xs}, {w}, p, T0 + (k + {c!r}) * h, k, {c!r}, {rec}, H, tn, {kk}, y, dv, {mode})"

    def inputs(b: str, kk: str, ind: str) -> list[str]:
        if ndd == 0:
            return [f"{ind}{b} = Es[{kk}]"]
        return [f"{ind}for j in range({nw}):", f"{ind}    {b}[j] = Es[{kk}, j]",
                f"{ind}for j in range({ndd}):", f"{ind}    {b}[{nw} + j] = Dm[{kk}, j]"]

    def take(ind: str) -> list[str]:
        return [f"{ind}if k < ns:",
                f"{ind}    for j in range({ny}):",
                f"{ind}        Y[m, k, j] = y[j]",
                f"{ind}    if detail:",
                f"{ind}        for j in range({nd}):",
                f"{ind}            D[m, k, j] = dv[j]",
                f"{ind}else:",
                f"{ind}    Y[m, k] = np.nan",
                f"{ind}    if detail:",
                f"{ind}        D[m, k] = np.nan"]

    ind = " " * 12
    stages = {"rk4": [("h2", 0.0), ("h2", 0.5), ("h", 0.5), (None, 1.0)],
              "rk2": [("h2", 0.0), (None, 0.5)], "euler": [(None, 0.0)]}[method]
    body = [
        '@njit(cache=True, error_model="numpy", nogil=True)',
        "def run(theta, E, TN, t0, dt, x0, n, detail):",
        "    B = theta.shape[0]",
        "    S, N, nw = E.shape",
        "    M = B * S",
        "    yes, no, zero = M >= 0, M < 0, M * 0      # bool, bool, int64, not literals: one stage type",
        f"    X = np.empty((M, N, {nx}))",
        f"    Y = np.empty((M, N, {ny}))",
        f"    D = np.empty((M, N if detail else 0, {nd}))",
        "    first = np.full(M, N)",
        f"    x = np.empty({nx})",
        f"    xs = np.empty({nx})",
        *(f"    k{i + 1} = np.empty({nx})" for i in range(len(stages))),
        f"    kx = np.empty({nx})",
        f"    y = np.empty({ny})",
        f"    dv = np.empty({nd})",
        f"    wm = np.empty({nwt})",
        *([f"    w0 = np.empty({nwt})", f"    w1 = np.empty({nwt})"] if ndd else []),
        f"    H = np.zeros((N, {max(nsd, 1)}))",
        f"    Dm = np.empty((N, {ndd}))",
        f"    DS = np.empty((N, {ndd}))",
        f"    dsv = np.empty({ndd})",
        "    h = dt",
        "    h2 = 0.5 * dt",
        "    h6 = dt / 6.0",
        "    out = 2 if detail else 1",
        "    for m in range(M):",
        "        s = m % S",
        "        p = theta[m // S]",
        "        T0 = t0[s]",
        "        Es = E[s]",
        "        tn = TN[m]",
        "        ns = n[s]",
        *([] if not ndd else [
            "        for k in range(N):",
            "            data_delays(Es[k], p, T0 + (k + 0.0) * h, dsv)",
            f"            for j in range({ndd}):",
            "                DS[k, j] = dsv[j]",
            "        for k in range(N):",
            *(ln for j, i in enumerate(data) for ln in (
                f"            f = min(max(k - tn[{i}], 0.0), N - 1.0)",
                "            i0 = int(f)",
                "            fr = f - i0",
                "            i1 = min(i0 + 1, N - 1)",
                f"            Dm[k, {j}] = DS[i0, {j}] + fr * (DS[i1, {j}] - DS[i0, {j}])"))]),
        f"        for j in range({nx}):",
        "            x[j] = x0[m, j]",
        "        for k in range(N):",
        *inputs("w0", "k", ind),
        f"{ind}bad = False",
        f"{ind}for j in range({nx}):",
        f"{ind}    X[m, k, j] = x[j]",
        f"{ind}    if not (abs(x[j]) <= {DIVERGED!r}):",
        f"{ind}        bad = True",
        f"{ind}if bad and k < ns:",
        f"{ind}    first[m] = k",
        f"{ind}    X[m, k:] = np.nan",
        f"{ind}    Y[m, k:] = np.nan",
        f"{ind}    if detail:",
        f"{ind}        D[m, k:] = np.nan",
        f"{ind}    break",
        f"{ind}mode = out if k < ns else 0",
        f"{ind}if k == N - 1:",
        f"{ind}    {call('w0', 0.0, 'x', 'kx', 'mode', 'yes')}",
        *take(ind + "    "),
        f"{ind}    break",
        *inputs("w1", "k + 1", ind),
        f"{ind}for j in range({nwt}):",
        f"{ind}    wm[j] = 0.5 * (w0[j] + w1[j])",
    ]
    for i, (coef, c) in enumerate(stages):
        xs, kk = ("x", "k1") if i == 0 else ("xs", f"k{i + 1}")
        if i == 0:
            body.append(ind + call(_window(hold, c), c, xs, kk, "zero" if own_call else "mode", "yes"))
            if own_call:
                body.append(ind + call("w0", 0.0, "x", "kx", "mode", "no"))
            body += take(ind)
        else:
            body.append(ind + call(_window(hold, c), c, xs, kk, "zero", "no"))
        if coef is not None:
            body += [f"{ind}for j in range({nx}):", f"{ind}    xs[j] = x[j] + {coef} * k{i + 1}[j]"]
    update = {"rk4": "x[j] + h6 * ((k1[j] + (k2[j] + k3[j]) * 2.0) + k4[j])", "rk2": "x[j] + h * k2[j]",
              "euler": "x[j] + h * k1[j]"}[method]
    body += [f"{ind}for j in range({nx}):", f"{ind}    x[j] = {update}", "    return X, Y, D, first", ""]
    return body


def _load(source: str):
    """The kernel module for `source`, from the disk cache (written on first use)."""
    key = hashlib.sha256(source.encode()).hexdigest()[:32]
    folder = cache_dir()
    path = folder / f"k_{key}.py"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if not path.exists() or path.read_text() != source:
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(source)
            os.replace(tmp, path)
    except OSError as err:
        raise TsidError(f"compiled backend: cannot write the kernel cache {folder} ({err.strerror}); "
                        "set TSID_CACHE to a writable folder") from None
    name = f"tsid_kernel_{key}"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


class Kernel:
    """A model's compiled kernel (loaded lazily: numba imported on first run). `system` is the
    model's System (built from the spec when None); `sensitive` whether exact sensitivities
    exist (the state-space kind without delay())."""

    def __init__(self, spec: Spec, system=None):
        why = unsupported(spec)
        if why is not None:
            raise TsidError(f"{spec.path}: options.backend = 'compiled' does not support {why}")
        if system is None:
            from .core import Model

            system = Model(spec).system
        self.source, self.point_names = _generate(spec, system)
        self.point_index = {n: i for i, n in enumerate(self.point_names)}
        self.detail_names = [(group, n) for group in ("definitions", "coefficients")
                             for n in system.extras.get(group, {})]
        self.delays = bool(system.delays)
        self.sensitive = spec.kind == "state-space" and not self.delays
        self.spec = spec
        self.shape = (len(system.b.params), len(system.b.exo), len(system.b.states), len(system.delays))
        self._mod = None
        self._sens = None

    def _call(self, fn, *args):
        """fn(*args) of the kernel module; numba refusing the generated code is BackendFailed."""
        try:
            return fn(*args)
        except Exception as err:
            from numba.core.errors import NumbaError

            if not isinstance(err, NumbaError):
                raise
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise BackendFailed(f"{self.spec.path}: the compiled backend could not compile this model's kernel "
                                f"({type(err).__name__}: {first}); a tsid bug: please report it, and run with "
                                "TSID_BACKEND=numpy (the reference backend) meanwhile") from err

    def warm(self) -> None:
        """Compile `run` and `points` (or load their machine code from the disk cache) now, by
        calling them once on two samples of zeros with the argument types of every real call."""
        P, nw, nx, nd = self.shape
        mod = self.module()
        with np.errstate(all="ignore"):
            self._call(mod.run, np.zeros((1, P)), np.zeros((1, 2, nw)), np.zeros((1, nd)), np.zeros(1), 0.02,
                       np.zeros((1, nx)), np.full(1, 2, dtype=np.int64), False)
            self._call(mod.points, np.zeros((1, P)), np.zeros((1, nx)), np.zeros((1, nw)), np.zeros(1))

    def module(self):
        if self._mod is None:
            try:
                import numba  # noqa: F401
            except ImportError:
                raise TsidError("the compiled backend needs numba (a dependency of tsid-cli): pip install numba "
                                "(or set options.backend / TSID_BACKEND to 'numpy')") from None
            self._mod = _load(self.source)
        return self._mod

    def sensitivities(self, theta: np.ndarray, E: np.ndarray, t0: np.ndarray, dt: float, x0: np.ndarray,
                      S0: np.ndarray, cols: np.ndarray, n: np.ndarray):
        """Outputs and their exact derivatives for one parameter vector theta [P] on S segments:
        x0 [S, nx], S0 [S, nx, nf] d x0 / d theta[cols], cols [nf] parameter indices ->
        y [S, N, ny], dy [S, N, ny, nf] (NaN from divergence and past each segment's end),
        first [S] sample of divergence (N: none). The derivative is that of the discrete
        Runge-Kutta map (forward mode through every stage), not of the continuous solution."""
        if self._sens is None:
            self.module()
            self._sens = _load(sensitivity_source(self.spec))
        col = np.full(len(theta), -1, dtype=np.int64)
        col[np.asarray(cols, dtype=np.int64)] = np.arange(len(cols))
        f = np.ascontiguousarray
        return self._call(self._sens.run_sens, f(theta, dtype=float), f(E, dtype=float), f(t0, dtype=float),
                          float(dt), f(x0, dtype=float), f(S0, dtype=float), col, f(n, dtype=np.int64))

    def points(self, theta: np.ndarray, X: np.ndarray, W: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model at M points, delays steady: theta [M, P], states X [M, nx], exogenous W
        [M, nw], times T [M] (s) -> state derivatives [M, nx] and the `point_names` [M, npv]
        (the numpy runtime's System.point, to rounding)."""
        f = np.ascontiguousarray
        return self._call(self.module().points, f(theta, dtype=float), f(X, dtype=float), f(W, dtype=float),
                          f(T, dtype=float))

    def run(self, theta: np.ndarray, E: np.ndarray, t0: np.ndarray, dt: float, x0: np.ndarray,
            n: np.ndarray, detail: bool, TN: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """X [M, N, nx] (NaN from a member's divergence on), Y [M, N, ny] and D [M, N, nd] (NaN
        also past its segment's n samples; nd the `detail_names`), first [M] sample of
        divergence (N: none). TN [M, n_delays]: each member's delay times in samples
        (System._compiled computes them as the runtime does). The members are integrated in
        `threads()` parts at once (the kernel releases the GIL), split by segment (or, with
        fewer segments than threads, by parameter vector); every member's numbers are those of
        one serial run."""
        mod = self.module()
        B, S = theta.shape[0], E.shape[0]
        M = B * S
        TN = np.zeros((M, 0)) if TN is None else np.ascontiguousarray(TN, dtype=float)
        theta = np.ascontiguousarray(theta, dtype=float)
        E = np.ascontiguousarray(E, dtype=float)
        t0 = np.ascontiguousarray(t0, dtype=float)
        x0 = np.ascontiguousarray(x0, dtype=float)
        n = np.ascontiguousarray(n, dtype=np.int64)
        detail = bool(detail and self.detail_names)
        parts = min(threads(), S if S > 1 else B)
        if parts < 2 or M < MIN_MEMBERS_PER_THREAD * parts:
            return self._call(mod.run, theta, E, TN, t0, dt, x0, n, detail)
        by_segment = S > 1
        cuts = np.linspace(0, S if by_segment else B, parts + 1).round().astype(int)
        x0b, TNb = x0.reshape(B, S, -1), TN.reshape(B, S, -1)

        def part(i):
            a, b = cuts[i], cuts[i + 1]
            if by_segment:
                return self._call(mod.run, theta, E[a:b], np.ascontiguousarray(TNb[:, a:b].reshape((b - a) * B, -1)),
                                  t0[a:b], dt, np.ascontiguousarray(x0b[:, a:b].reshape((b - a) * B, -1)), n[a:b],
                                  detail)
            return self._call(mod.run, theta[a:b], E, TN[a * S:b * S], t0, dt, x0[a * S:b * S], n, detail)

        with ThreadPoolExecutor(parts) as pool:
            got = list(pool.map(part, range(parts)))
        if not by_segment:
            return tuple(np.concatenate(arrays) for arrays in zip(*got, strict=True))
        out = []
        for arrays in zip(*got, strict=True):
            shaped = [a.reshape(B, a.shape[0] // B, *a.shape[1:]) for a in arrays]
            out.append(np.concatenate(shaped, axis=1).reshape(M, *arrays[0].shape[1:]))
        return tuple(out)


def threads() -> int:
    """Threads a kernel run uses: TSID_THREADS, else one in a worker process (the pool shares
    the cores), else the cores this process may run on."""
    raw = os.environ.get("TSID_THREADS", "")
    if raw.strip():
        try:
            return max(1, int(raw))
        except ValueError:
            raise TsidError(f"TSID_THREADS must be a positive integer (got {raw!r})") from None
    if multiprocessing.parent_process() is not None:
        return 1
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


# -- exact sensitivities: forward mode through the same Runge-Kutta step --------------------------

def _n(x: float) -> Node:
    return Node("num", (), float(x))


def _zero(a: Node) -> bool:
    return a.op == "num" and a.value == 0.0


def _one(a: Node) -> bool:
    return a.op == "num" and a.value == 1.0


def _add(a: Node, b: Node) -> Node:
    if _zero(a):
        return b
    if _zero(b):
        return a
    return Node("add", (a, b))


def _sub(a: Node, b: Node) -> Node:
    if _zero(b):
        return a
    if _zero(a):
        return Node("neg", (b,))
    return Node("sub", (a, b))


def _mul(a: Node, b: Node) -> Node:
    if _zero(a) or _zero(b):
        return _n(0.0)
    if _one(a):
        return b
    if _one(b):
        return a
    return Node("mul", (a, b))


def _div(a: Node, b: Node) -> Node:
    return _n(0.0) if _zero(a) else Node("div", (a, b))


def _f(op: str, *args: Node) -> Node:
    return Node(op, tuple(args))


def diff(node: Node, v: str) -> Node:
    """d node / d v (v a name; other names held constant), an expression tree; comparisons,
    sign and where's condition have derivative 0, min/max/clip/abs the branch taken's."""
    op, a = node.op, node.args
    if op == "num":
        return _n(0.0)
    if op == "name":
        return _n(1.0 if node.value == v else 0.0)
    if op in ("lt", "le", "gt", "ge", "eq", "ne", "and", "or", "not", "sign"):
        return _n(0.0)
    d = [diff(x, v) for x in a]
    if all(_zero(x) for x in d):
        return _n(0.0)
    if op == "neg":
        return _f("neg", d[0]) if not _zero(d[0]) else d[0]
    if op == "add":
        return _add(d[0], d[1])
    if op == "sub":
        return _sub(d[0], d[1])
    if op == "mul":
        return _add(_mul(d[0], a[1]), _mul(a[0], d[1]))
    if op == "div":
        return _sub(_div(d[0], a[1]), _mul(_div(a[0], _mul(a[1], a[1])), d[1]))
    if op == "pow":
        base, ex = a
        if ex.op == "num":
            return _mul(_mul(_n(ex.value), _f("pow", base, _n(ex.value - 1.0))), d[0])
        return _mul(node, _add(_mul(d[1], _f("log", base)), _mul(ex, _div(d[0], base))))
    x = a[0]
    if op == "sqrt":
        return _div(_mul(_n(0.5), d[0]), _f("sqrt", x))
    if op == "exp":
        return _mul(node, d[0])
    if op == "log":
        return _div(d[0], x)
    if op == "sin":
        return _mul(_f("cos", x), d[0])
    if op == "cos":
        return _mul(_f("neg", _f("sin", x)), d[0])
    if op == "tan":
        return _mul(_add(_n(1.0), _mul(node, node)), d[0])
    if op == "asin":
        return _div(d[0], _f("sqrt", _sub(_n(1.0), _mul(x, x))))
    if op == "acos":
        return _f("neg", _div(d[0], _f("sqrt", _sub(_n(1.0), _mul(x, x)))))
    if op == "atan":
        return _div(d[0], _add(_n(1.0), _mul(x, x)))
    if op == "tanh":
        return _mul(_sub(_n(1.0), _mul(node, node)), d[0])
    if op == "abs":
        return _mul(_f("sign", x), d[0])
    if op == "atan2":
        y, xx = a
        return _div(_sub(_mul(xx, d[0]), _mul(y, d[1])), _add(_mul(xx, xx), _mul(y, y)))
    if op == "hypot":
        return _div(_add(_mul(a[0], d[0]), _mul(a[1], d[1])), node)
    if op == "min":
        return _f("where", _f("le", a[0], a[1]), d[0], d[1])
    if op == "max":
        return _f("where", _f("ge", a[0], a[1]), d[0], d[1])
    if op == "clip":
        return diff(_f("min", _f("max", a[0], a[1]), a[2]), v)
    if op == "where":
        return _f("where", a[0], d[1], d[2])
    if op == "table":
        if len(a) == 1:
            return _mul(Node("dtable1", a, node.value), d[0])
        return _add(_mul(Node("dtable2x", a, node.value), d[0]), _mul(Node("dtable2y", a, node.value), d[1]))
    raise TsidError(f"internal: no derivative of '{op}'")


def _tangent(target: str, e: Node, em: _Emitter, tangents: dict[str, str], params: dict[str, int],
             indent: str) -> list[str]:
    """Lines setting target[..., c] (c over the nf tangent columns; target and the tangents are
    the text of an index before its last, e.g. 'Sx[2') to the derivative of e along them."""
    from ..common.expr import names

    out = [f"{indent}for c in range(nf):", f"{indent}    {target}, c] = 0.0"]
    for v in sorted(names(e)):
        if v not in tangents and v not in params:
            continue
        pe = fold(diff(e, v))
        if _zero(pe):
            continue
        out.append(f"{indent}pe = {em(pe)}")
        if v in params:
            out += [f"{indent}c = col[{params[v]}]", f"{indent}if c >= 0:", f"{indent}    {target}, c] += pe"]
        else:
            out += [f"{indent}for c in range(nf):", f"{indent}    {target}, c] += pe * {tangents[v]}, c]"]
    return out


def sensitivity_source(spec: Spec) -> str | None:
    """Numba source of the kernel with exact output sensitivities (None when unsupported)."""
    if spec.kind != "state-space" or _has_delay(spec):
        return None
    base = HEADER.format(version=VERSION, what="sensitivities", method=spec.options["method"],
                         hold=spec.options["input_hold"], nx=len(spec.states), ny=len(spec.outputs))
    exo, states, names, prep, ids = _names(spec)
    params = {n: i for i, n in enumerate(names)}
    tangents = {n: f"Sx[{i}" for i, n in enumerate(states)}
    tangents |= {n: f"TD[{i}" for i, n in enumerate(spec.definitions)}
    em = _Emitter(ids, {}, spec, prefix="_U")
    dnodes = [prep(e) for e in spec.definitions.values()]
    body = []
    for i, e in enumerate(dnodes):
        body.append(f"    d{i} = {em(e)}")
        body += _tangent(f"TD[{i}", e, em, tangents, params, "    ")
    rhs = ['@njit(cache=True, error_model="numpy")', "def rhs_t(x, Sx, w, p, t, col, nf, dx, Sdx, TD):", *body]
    for i, e in enumerate(spec.states.values()):
        e = prep(e)
        rhs.append(f"    dx[{i}] = {em(e)}")
        rhs += _tangent(f"Sdx[{i}", e, em, tangents, params, "    ")
    rhs += ["    return", "", ""]
    out = ['@njit(cache=True, error_model="numpy")', "def out_t(x, Sx, w, p, t, col, nf, y, Sy, TD):", *body]
    for i, e in enumerate(spec.outputs.values()):
        e = prep(e)
        out.append(f"    y[{i}] = {em(e)}")
        out += _tangent(f"Sy[{i}", e, em, tangents, params, "    ")
    out += ["    return", "", ""]
    tables = ""
    for name, i in em.tables.items():
        tab = spec.tables[name]
        tables += f"_UX{i} = {_array_literal(tab.x)}\n_UY{i} = {_array_literal(tab.y)}\n"
        if tab.z is not None:
            tables += f"_UZ{i} = {_array_literal(tab.z)}\n"
    nx, ny, nd = len(states), len(spec.outputs), len(spec.definitions)
    return (base + "\n" + tables + "\n" + "\n".join(rhs + out)
            + "\n".join(_sens_driver(spec.options["method"], spec.options["input_hold"], nx, ny, nd)) + "\n")


def _sens_driver(method: str, hold: str, nx: int, ny: int, nd: int) -> list[str]:
    """RK stages of states and tangents: the exact derivative of the discrete step."""
    cs = TABLEAU_C[method]

    def stage(i: int, c: float, xs: str, Ss: str) -> str:
        return f"            rhs_t({xs}, {Ss}, {_window(hold, c)}, p, T0 + (k + {c!r}) * h, col, nf, k{i}, K{i}, TD)"

    def advance(coef: str, kk: str, KK: str) -> list[str]:
        return [f"            for j in range({nx}):",
                f"                xs[j] = x[j] + {coef} * {kk}[j]",
                "                for c in range(nf):",
                f"                    Ss[j, c] = Sx[j, c] + {coef} * {KK}[j, c]"]

    body = [
        "",
        '@njit(cache=True, error_model="numpy")',
        "def run_sens(theta, E, t0, dt, x0, S0, col, n):",
        "    S, N, nw = E.shape",
        "    nf = S0.shape[2]",
        f"    Y = np.empty((S, N, {ny}))",
        f"    SY = np.zeros((S, N, {ny}, nf))",
        "    first = np.full(S, N)",
        f"    x = np.empty({nx})",
        f"    xs = np.empty({nx})",
        f"    Sx = np.empty(({nx}, nf))",
        f"    Ss = np.empty(({nx}, nf))",
        *(f"    k{i + 1} = np.empty({nx})" for i in range(len(cs))),
        *(f"    K{i + 1} = np.empty(({nx}, nf))" for i in range(len(cs))),
        f"    TD = np.empty(({nd}, nf))",
        f"    y = np.empty({ny})",
        f"    Sy = np.empty(({ny}, nf))",
        "    wm = np.empty(nw)",
        "    h = dt",
        "    h2 = 0.5 * dt",
        "    h6 = dt / 6.0",
        "    p = theta",
        "    for s in range(S):",
        "        T0 = t0[s]",
        "        Es = E[s]",
        "        ns = n[s]",
        f"        for j in range({nx}):",
        "            x[j] = x0[s, j]",
        "            for c in range(nf):",
        "                Sx[j, c] = S0[s, j, c]",
        "        for k in range(N):",
        "            w0 = Es[k]",
        "            bad = False",
        f"            for j in range({nx}):",
        f"                if not (abs(x[j]) <= {DIVERGED!r}):",
        "                    bad = True",
        "            if bad and k < ns:",
        "                first[s] = k",
        "                Y[s, k:] = np.nan",
        "                SY[s, k:] = np.nan",
        "                break",
        "            if k < ns:",
        "                out_t(x, Sx, w0, p, T0 + (k + 0.0) * h, col, nf, y, Sy, TD)",
        f"                for j in range({ny}):",
        "                    Y[s, k, j] = y[j]",
        "                    for c in range(nf):",
        "                        SY[s, k, j, c] = Sy[j, c]",
        "            else:",
        "                Y[s, k] = np.nan",
        "                SY[s, k] = np.nan",
        "            if k == N - 1:",
        "                break",
        "            w1 = Es[k + 1]",
        "            for j in range(nw):",
        "                wm[j] = 0.5 * (w0[j] + w1[j])",
    ]
    if method == "rk4":
        body += [stage(1, 0.0, "x", "Sx"), *advance("h2", "k1", "K1"), stage(2, 0.5, "xs", "Ss"),
                 *advance("h2", "k2", "K2"), stage(3, 0.5, "xs", "Ss"), *advance("h", "k3", "K3"),
                 stage(4, 1.0, "xs", "Ss"),
                 f"            for j in range({nx}):",
                 "                x[j] = x[j] + h6 * ((k1[j] + (k2[j] + k3[j]) * 2.0) + k4[j])",
                 "                for c in range(nf):",
                 "                    Sx[j, c] = Sx[j, c] + h6 * ((K1[j, c] + (K2[j, c] + K3[j, c]) * 2.0) + K4[j, c])"]
    elif method == "rk2":
        body += [stage(1, 0.0, "x", "Sx"), *advance("h2", "k1", "K1"), stage(2, 0.5, "xs", "Ss"),
                 f"            for j in range({nx}):",
                 "                x[j] = x[j] + h * k2[j]",
                 "                for c in range(nf):",
                 "                    Sx[j, c] = Sx[j, c] + h * K2[j, c]"]
    else:
        body += [stage(1, 0.0, "x", "Sx"),
                 f"            for j in range({nx}):",
                 "                x[j] = x[j] + h * k1[j]",
                 "                for c in range(nf):",
                 "                    Sx[j, c] = Sx[j, c] + h * K1[j, c]"]
    body += ["    return Y, SY, first", ""]
    return body
