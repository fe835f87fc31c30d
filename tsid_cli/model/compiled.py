"""Compiled backend (numba): a state-space model's equations as one machine-code kernel.

`kernel_source(spec) -> str | None` writes Python source for numba from the validated expression
trees of the spec (never from the file's text: names become generated identifiers, numbers their
exact repr, functions come from a fixed table), for the state-space kind without `delay(...)`;
None (with `unsupported(spec)` saying why) otherwise. The kernel integrates every member
(B parameter vectors x S segments) with the file's Runge-Kutta method and input hold, scalar code
per member, and evaluates the outputs (and with `detail` the definitions) at every sample, in
the same operation order as the numpy runtime (system.py), so the two agree to rounding.
`Kernel(spec)` loads the kernel: compiled once and cached on disk under `cache_dir()`
(`TSID_CACHE`, else the user's cache folder, `tsid/kernels/<sha256 of the source>.py`), so a
second process loads machine code instead of compiling. `Kernel.run(theta [B, P], E [S, N, nw],
t0 [S] s, dt s, x0 [M, nx], n [S], detail) -> X [M, N, nx], Y [M, N, ny], D [M, N, nd],
first [M]`, masked as system.py's SimResult (a diverged member stops integrating there).
`backend(spec)` is the backend a model asks for: `options.backend` of the file, else the
`TSID_BACKEND` environment variable, else "numpy"; `wanted(spec)` whether it gets it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from pathlib import Path

import numpy as np

from ..common.expr import COMPARE, Node, fold, substitute, walk
from ..errors import TsidError
from .spec import BACKENDS, Spec

DIVERGED = 1e10      # |state| beyond which a member has diverged (system.DIVERGED)

VERSION = "2"        # bump when the generated code changes meaning: new cache keys

# expression function -> numba-supported scalar function (the same numpy functions the numpy
# runtime calls, so special values behave alike: sqrt(-1) -> nan, log(0) -> -inf)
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


@njit(cache=True, error_model="numpy")
def _interp1(xg, yg, x):
    return np.interp(x, xg, yg)


@njit(cache=True, error_model="numpy")
def _cell(grid, x):
    n = grid.shape[0]
    xc = min(max(x, grid[0]), grid[n - 1])
    i = np.searchsorted(grid, xc, side="right") - 1
    i = min(max(i, 0), n - 2)
    return i, (xc - grid[i]) / (grid[i + 1] - grid[i])


@njit(cache=True, error_model="numpy")
def _interp2(xg, yg, z, x, y):
    i, fx = _cell(xg, x)
    j, fy = _cell(yg, y)
    z00, z01, z10, z11 = z[i, j], z[i, j + 1], z[i + 1, j], z[i + 1, j + 1]
    return (z00 * (1 - fx) + z10 * fx) * (1 - fy) + (z01 * (1 - fx) + z11 * fx) * fy
'''


def backend(spec: Spec) -> str:
    """The backend the model asks for: options.backend, else TSID_BACKEND, else 'numpy'."""
    b = spec.options.get("backend")
    if b is None:
        b = os.environ.get("TSID_BACKEND", "").strip() or "numpy"
        if b not in BACKENDS:
            raise TsidError(f"TSID_BACKEND = {b!r}: expected one of {', '.join(map(repr, BACKENDS))}")
    return b


def wanted(spec: Spec) -> bool:
    """True when the model runs on the compiled backend: asked for (`backend`) and supported. A
    file asking for it (options.backend) that it cannot serve is an error; the environment's
    TSID_BACKEND is a preference, so such a model stays on numpy."""
    if backend(spec) != "compiled":
        return False
    why = unsupported(spec)
    if why is None:
        return True
    if spec.options.get("backend") == "compiled":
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
    if spec.kind != "state-space":
        return f"kind '{spec.kind}' (the compiled backend covers the state-space kind)"
    exprs = [*spec.definitions.values(), *spec.states.values(), *spec.outputs.values()]
    if any(n.op == "delay" for e in exprs for n in walk(e)):
        return "delay() (the compiled backend has no delay buffers)"
    return None


class _Emitter:
    """Expression tree -> Python expression text over generated identifiers only."""

    def __init__(self, ids: dict[str, str], tables: dict[str, int], spec: Spec):
        self.ids = ids
        self.tables = tables
        self.spec = spec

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
        if op == "table":
            i = self.tables.setdefault(node.value, len(self.tables))
            if len(a) == 1:
                return f"_interp1(_TX{i}, _TY{i}, {a[0]})"
            return f"_interp2(_TX{i}, _TY{i}, _TZ{i}, {a[0]}, {a[1]})"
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


def kernel_source(spec: Spec) -> str | None:
    """Numba source of the model's kernel (module text), or None when `unsupported(spec)`."""
    if unsupported(spec) is not None:
        return None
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
    tables: dict[str, int] = {}
    em = _Emitter(ids, tables, spec)
    defs = [f"    d{i} = {em(prep(e))}" for i, e in enumerate(spec.definitions.values())]
    dx = [f"    dx[{i}] = {em(prep(e))}" for i, e in enumerate(spec.states.values())]
    ys = [f"    y[{i}] = {em(prep(e))}" for i, e in enumerate(spec.outputs.values())]
    dv = [f"    dv[{i}] = d{i}" for i in range(len(spec.definitions))]
    nx, ny, nd = len(states), len(spec.outputs), len(spec.definitions)
    method, hold = spec.options["method"], spec.options["input_hold"]
    lines = ["import numpy as np", "from numba import njit", "", f"# tsid kernel v{VERSION}: "
             f"{method}, {hold} hold, {nx} states, {ny} outputs", HELPERS]
    for name, i in tables.items():
        tab = spec.tables[name]
        lines.append(f"_TX{i} = {_array_literal(tab.x)}")
        lines.append(f"_TY{i} = {_array_literal(tab.y)}")
        if tab.z is not None:
            lines.append(f"_TZ{i} = {_array_literal(tab.z)}")
    dec = '@njit(cache=True, error_model="numpy")'
    lines += ["", "", dec, "def rhs(x, w, p, t, dx):", *defs, *dx, "    return", "", "",
              dec, "def out(x, w, p, t, y, dv, detail):", *defs, *ys,
              "    if detail:", *("    " + s for s in dv), "        pass", "    return", ""]
    lines += _driver(method, hold, nx, ny, nd)
    return "\n".join(lines) + "\n"


def _driver(method: str, hold: str, nx: int, ny: int, nd: int) -> list[str]:
    """The integration loop: every member, the method's stages with the hold's stage inputs."""
    cs = TABLEAU_C[method]

    def win(c: float) -> str:
        if hold == "zoh":
            return "w0"
        if hold == "average" or c == 0.5:
            return "wm"
        return "w0" if c == 0.0 else "w1"

    body = [
        '@njit(cache=True, error_model="numpy")',
        "def run(theta, E, t0, dt, x0, n, detail):",
        "    B = theta.shape[0]",
        "    S, N, nw = E.shape",
        "    M = B * S",
        f"    X = np.empty((M, N, {nx}))",
        f"    Y = np.empty((M, N, {ny}))",
        f"    D = np.empty((M, N if detail else 0, {nd}))",
        "    first = np.full(M, N)",
        f"    x = np.empty({nx})",
        f"    xs = np.empty({nx})",
        *(f"    k{i + 1} = np.empty({nx})" for i in range(len(cs))),
        f"    y = np.empty({ny})",
        f"    dv = np.empty({nd})",
        "    wm = np.empty(nw)",
        "    h = dt",
        "    h2 = 0.5 * dt",
        "    h6 = dt / 6.0",
        "    for m in range(M):",
        "        s = m % S",
        "        p = theta[m // S]",
        "        T0 = t0[s]",
        "        Es = E[s]",
        "        ns = n[s]",
        f"        for j in range({nx}):",
        "            x[j] = x0[m, j]",
        "        for k in range(N):",
        "            w0 = Es[k]",
        "            bad = False",
        f"            for j in range({nx}):",
        "                X[m, k, j] = x[j]",
        f"                if not (abs(x[j]) <= {DIVERGED!r}):",
        "                    bad = True",
        "            if bad and k < ns:",
        "                first[m] = k",
        "                X[m, k:] = np.nan",
        "                Y[m, k:] = np.nan",
        "                if detail:",
        "                    D[m, k:] = np.nan",
        "                break",
        "            if k < ns:",
        "                out(x, w0, p, T0 + (k + 0.0) * h, y, dv, detail)",
        f"                for j in range({ny}):",
        "                    Y[m, k, j] = y[j]",
        "                if detail:",
        f"                    for j in range({nd}):",
        "                        D[m, k, j] = dv[j]",
        "            else:",
        "                Y[m, k] = np.nan",
        "                if detail:",
        "                    D[m, k] = np.nan",
        "            if k == N - 1:",
        "                break",
        "            w1 = Es[k + 1]",
        "            for j in range(nw):",
        "                wm[j] = 0.5 * (w0[j] + w1[j])",
    ]
    if method == "rk4":
        body += [
            f"            rhs(x, {win(0.0)}, p, T0 + (k + 0.0) * h, k1)",
            f"            for j in range({nx}):",
            "                xs[j] = x[j] + h2 * k1[j]",
            f"            rhs(xs, {win(0.5)}, p, T0 + (k + 0.5) * h, k2)",
            f"            for j in range({nx}):",
            "                xs[j] = x[j] + h2 * k2[j]",
            f"            rhs(xs, {win(0.5)}, p, T0 + (k + 0.5) * h, k3)",
            f"            for j in range({nx}):",
            "                xs[j] = x[j] + h * k3[j]",
            f"            rhs(xs, {win(1.0)}, p, T0 + (k + 1.0) * h, k4)",
            f"            for j in range({nx}):",
            "                x[j] = x[j] + h6 * ((k1[j] + (k2[j] + k3[j]) * 2.0) + k4[j])",
        ]
    elif method == "rk2":
        body += [
            f"            rhs(x, {win(0.0)}, p, T0 + (k + 0.0) * h, k1)",
            f"            for j in range({nx}):",
            "                xs[j] = x[j] + h2 * k1[j]",
            f"            rhs(xs, {win(0.5)}, p, T0 + (k + 0.5) * h, k2)",
            f"            for j in range({nx}):",
            "                x[j] = x[j] + h * k2[j]",
        ]
    else:
        body += [
            f"            rhs(x, {win(0.0)}, p, T0 + (k + 0.0) * h, k1)",
            f"            for j in range({nx}):",
            "                x[j] = x[j] + h * k1[j]",
        ]
    body += ["    return X, Y, D, first", ""]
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
    """A state-space model's compiled kernel (loaded lazily: numba imported on first run)."""

    def __init__(self, spec: Spec):
        why = unsupported(spec)
        if why is not None:
            raise TsidError(f"{spec.path}: options.backend = 'compiled' does not support {why}")
        self.source = kernel_source(spec)
        self.nd = len(spec.definitions)
        self._mod = None

    def module(self):
        if self._mod is None:
            try:
                import numba  # noqa: F401
            except ImportError:
                raise TsidError("the compiled backend needs numba: pip install 'tsid-cli[fast]' "
                                "(or set options.backend / TSID_BACKEND to 'numpy')") from None
            self._mod = _load(self.source)
        return self._mod

    def run(self, theta: np.ndarray, E: np.ndarray, t0: np.ndarray, dt: float, x0: np.ndarray,
            n: np.ndarray, detail: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """X [M, N, nx] (NaN from a member's divergence on), Y [M, N, ny] and D [M, N, nd] (NaN
        also past its segment's n samples), first [M] sample of divergence (N: none)."""
        mod = self.module()
        return mod.run(np.ascontiguousarray(theta, dtype=float), np.ascontiguousarray(E, dtype=float),
                       np.ascontiguousarray(t0, dtype=float), float(dt),
                       np.ascontiguousarray(x0, dtype=float), np.ascontiguousarray(n, dtype=np.int64),
                       bool(detail and self.nd > 0))
