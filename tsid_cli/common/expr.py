"""Safe expression compiler: model-file text -> validated expression tree -> numpy closures.

`parse(text, where)` reads one expression with `ast` and accepts only the whitelist of
docs/models.md (numbers, names, arithmetic, comparisons, and/or/not, conditional expressions and
calls of the listed functions); anything else raises `TsidError("<where>: <problem>")`, where
`where` names the file, table and key. The same language serves model files, channel maps and
--where filters. Limits, checked in time linear in the text: at most MAX_LENGTH characters and
MAX_OPERATORS operators and numbers of at most MAX_DIGITS digits (before Python's parser sees
the text), nesting at most MAX_DEPTH
levels, every number and every constant part (`10**400`) a finite float. The result is a small
tree of `Node`s, never Python code.
`build(node, slot, tables)` turns a tree into a closure `f(v) -> value` over a list `v` of numpy
arrays (one slot per named variable); values broadcast, so one call evaluates every batch member.
User text is never passed to eval, exec or compile.
"""

from __future__ import annotations

import ast
import re
import warnings
from collections.abc import Callable, Iterable

import numpy as np

from ..errors import TsidError

MAX_LENGTH = 20000
MAX_OPERATORS = 1000
MAX_DEPTH = 400
MAX_DIGITS = 1000
_DIGITS = re.compile(r"\d{" + str(MAX_DIGITS + 1) + ",}")
_OPERATOR = re.compile(r"[-+*/%@&|^<>=!,~]|\b(?:and|or|not|if)\b")

# name -> (min args, max args or None, numpy function or None for special forms)
FUNCTIONS: dict[str, tuple[int, int | None, Callable | None]] = {
    "abs": (1, 1, np.abs),
    "sqrt": (1, 1, np.sqrt),
    "exp": (1, 1, np.exp),
    "log": (1, 1, np.log),
    "sin": (1, 1, np.sin),
    "cos": (1, 1, np.cos),
    "tan": (1, 1, np.tan),
    "asin": (1, 1, np.arcsin),
    "acos": (1, 1, np.arccos),
    "atan": (1, 1, np.arctan),
    "tanh": (1, 1, np.tanh),
    "sign": (1, 1, np.sign),
    "atan2": (2, 2, np.arctan2),
    "hypot": (2, 2, np.hypot),
    "min": (2, None, np.minimum),
    "max": (2, None, np.maximum),
    "clip": (3, 3, None),
    "where": (3, 3, None),
    "table": (2, 3, None),
    "delay": (2, 2, None),
}
ALIASES = {"arctan2": "atan2", "minimum": "min", "maximum": "max"}   # numpy's names, for channel maps

BINARY = {ast.Add: "add", ast.Sub: "sub", ast.Mult: "mul", ast.Div: "div", ast.Pow: "pow"}
COMPARE = {ast.Lt: "lt", ast.LtE: "le", ast.Gt: "gt", ast.GtE: "ge", ast.Eq: "eq", ast.NotEq: "ne"}
UFUNC = {
    "add": np.add, "sub": np.subtract, "mul": np.multiply, "div": np.divide, "pow": np.power,
    "lt": np.less, "le": np.less_equal, "gt": np.greater, "ge": np.greater_equal,
    "eq": np.equal, "ne": np.not_equal,
}
BUILTIN_CONSTANTS = {"pi": float(np.pi)}


class Node:
    """One expression node: op is 'num' (value: float), 'name' (value: str), 'table' (value:
    table name, args: coordinates), 'delay' (args: expression, tau), or an operator/function name
    with its argument nodes."""

    __slots__ = ("op", "args", "value")

    def __init__(self, op: str, args: tuple[Node, ...] = (), value=None):
        self.op = op
        self.args = args
        self.value = value

    def __repr__(self) -> str:
        if self.op in ("num", "name"):
            return f"{self.op}({self.value!r})"
        return f"{self.op}({', '.join(map(repr, self.args))})"


def num(x: float) -> Node:
    return Node("num", (), float(x))


def name(n: str) -> Node:
    return Node("name", (), n)


def parse(text, where: str) -> Node:
    """Validated expression tree of `text`; `where` prefixes every error message."""
    if isinstance(text, bool) or not isinstance(text, str | int | float):
        raise TsidError(f"{where}: expected an expression string or a number, got {type(text).__name__}")
    if not isinstance(text, str):
        if not np.isfinite(text):
            raise TsidError(f"{where}: {text!r} is not a finite number (a literal beyond the float range?)")
        return num(text)
    shown = f'{where} = "{_short(text)}"'
    if len(text) > MAX_LENGTH:
        raise TsidError(f"{shown}: expression longer than {MAX_LENGTH} characters")
    if not text.strip():
        raise TsidError(f"{shown}: empty expression")
    ops = sum(1 for _ in _OPERATOR.finditer(text))
    if ops > MAX_OPERATORS:
        raise TsidError(f"{shown}: more than {MAX_OPERATORS} operators ({ops}); split it into definitions")
    if _DIGITS.search(text):
        raise TsidError(f"{shown}: a number with more than {MAX_DIGITS} digits")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as err:
        at = f"at column {err.offset}" if err.offset else "at the end"  # Python gives 0 for an unfinished text
        raise TsidError(f"{shown}: syntax error {at} ({err.msg})") from None
    except (ValueError, RecursionError, MemoryError, OverflowError) as err:
        raise TsidError(f"{shown}: cannot parse ({type(err).__name__})") from None
    try:
        node = _Converter(text.strip(), shown).node(tree.body, 0)
    except RecursionError:
        raise TsidError(f"{shown}: expression nested too deeply (more than {MAX_DEPTH} levels)") from None
    if depth(node) > MAX_DEPTH:
        raise TsidError(f"{shown}: expression nested too deeply (more than {MAX_DEPTH} levels)")
    _finite_constants(node, shown)
    return node


def depth(node: Node) -> int:
    """Levels of the tree (a leaf is 1), found without recursion."""
    deepest, stack = 0, [(node, 1)]
    while stack:
        n, d = stack.pop()
        deepest = max(deepest, d)
        stack.extend((a, d + 1) for a in n.args)
    return deepest


def _finite_constants(node: Node, shown: str) -> None:
    """Refuse a constant part (numbers only, e.g. 10**10**10) whose value is not finite."""
    value: dict[int, float] = {}
    for n in reversed(list(walk(node))):          # every node after its arguments
        if n.op == "num":
            value[id(n)] = n.value
        elif n.args and n.op not in ("table", "delay") and all(id(a) in value for a in n.args):
            with np.errstate(all="ignore"):
                v = float(np.asarray(build(Node(n.op, tuple(num(value[id(a)]) for a in n.args)), {}, {})([]), float))
            if not np.isfinite(v):
                raise TsidError(f"{shown}: a constant part of the expression is not finite ({v}): overflow or "
                                "division by zero")
            value[id(n)] = v


def _short(text: str, n: int = 120) -> str:
    text = text.replace("\n", " ")
    return text if len(text) <= n else text[: n - 3] + "..."


class _Converter:
    def __init__(self, text: str, shown: str):
        self.text = text
        self.shown = shown

    def fail(self, problem: str):
        raise TsidError(f"{self.shown}: {problem}")

    def token(self, node: ast.AST) -> str:
        try:
            seg = ast.get_source_segment(self.text, node)
        except Exception:  # noqa: BLE001 - only used to quote the offending token
            seg = None
        return _short(seg or type(node).__name__, 60)

    def node(self, a: ast.AST, depth: int) -> Node:
        if depth > MAX_DEPTH:
            self.fail(f"expression nested too deeply (more than {MAX_DEPTH} levels)")
        d = depth + 1
        if isinstance(a, ast.Constant):
            v = a.value
            if isinstance(v, bool):
                return num(float(v))
            if isinstance(v, int | float):
                try:
                    x = float(v)
                except OverflowError:
                    x = float("inf")
                if not np.isfinite(x):
                    self.fail(f"number '{self.token(a)}' is too large (not a finite float)")
                return num(x)
            if isinstance(v, str):
                self.fail(f"string '{_short(v, 40)}' is only allowed as the table name in table(...)")
            self.fail(f"constant '{self.token(a)}' is not allowed (numbers only)")
        if isinstance(a, ast.Name):
            return self.ident(a.id)
        if isinstance(a, ast.BinOp):
            op = BINARY.get(type(a.op))
            if op is None:
                self.fail(f"operator '{_opsym(a.op)}' is not allowed")
            return Node(op, (self.node(a.left, d), self.node(a.right, d)))
        if isinstance(a, ast.UnaryOp):
            if isinstance(a.op, ast.USub):
                return Node("neg", (self.node(a.operand, d),))
            if isinstance(a.op, ast.UAdd):
                return self.node(a.operand, d)
            if isinstance(a.op, ast.Not):
                return Node("not", (self.node(a.operand, d),))
            self.fail(f"operator '{_opsym(a.op)}' is not allowed")
        if isinstance(a, ast.Compare):
            if any(isinstance(op, ast.In | ast.NotIn) for op in a.ops):
                return self.member(a, d)
            parts = []
            left = self.node(a.left, d)
            for op, comp in zip(a.ops, a.comparators, strict=True):
                kind = COMPARE.get(type(op))
                if kind is None:
                    self.fail(f"comparison '{_opsym(op)}' is not allowed")
                right = self.node(comp, d)
                parts.append(Node(kind, (left, right)))
                left = right
            out = parts[0]
            for p in parts[1:]:
                out = Node("and", (out, p))
            return out
        if isinstance(a, ast.BoolOp):
            kind = "and" if isinstance(a.op, ast.And) else "or"
            vals = [self.node(x, d) for x in a.values]
            out = vals[0]
            for x in vals[1:]:
                out = Node(kind, (out, x))
            return out
        if isinstance(a, ast.IfExp):
            return Node("where", (self.node(a.test, d), self.node(a.body, d), self.node(a.orelse, d)))
        if isinstance(a, ast.Call):
            return self.call(a, d)
        if isinstance(a, ast.Attribute):
            self.fail(f"attribute access '.{a.attr}' is not allowed")
        if isinstance(a, ast.Subscript):
            self.fail(f"subscript '{self.token(a)}' is not allowed (use table(\"name\", x) for tables)")
        kinds = {
            ast.Lambda: "lambda", ast.ListComp: "comprehension", ast.SetComp: "comprehension",
            ast.DictComp: "comprehension", ast.GeneratorExp: "comprehension",
            ast.NamedExpr: "assignment ':='", ast.JoinedStr: "f-string", ast.Await: "await",
            ast.Yield: "yield", ast.YieldFrom: "yield", ast.Starred: "starred expression",
            ast.List: "list", ast.Tuple: "tuple", ast.Set: "set", ast.Dict: "dict", ast.Slice: "slice",
        }
        what = kinds.get(type(a), type(a).__name__)
        self.fail(f"{what} '{self.token(a)}' is not allowed")
        raise AssertionError  # unreachable: fail raises

    def member(self, a: ast.Compare, d: int) -> Node:
        """`x in (a, b, ...)` as (x == a or x == b ...), `x not in (...)` as (x != a and ...)."""
        if len(a.ops) > 1:
            self.fail(f"'in' cannot be chained with another comparison in '{self.token(a)}'")
        group = a.comparators[0]
        if not isinstance(group, ast.Tuple | ast.List) or not group.elts:
            self.fail(f"'in' needs a parenthesised list of values, e.g. x in (1, 2), not '{self.token(group)}'")
        left = self.node(a.left, d)
        negated = isinstance(a.ops[0], ast.NotIn)
        out = None
        for e in group.elts:
            part = Node("ne" if negated else "eq", (left, self.node(e, d)))
            out = part if out is None else Node("and" if negated else "or", (out, part))
        return out

    def ident(self, n: str) -> Node:
        if n.startswith("_"):
            self.fail(f"name '{n}' is not allowed (names may not start with '_')")
        if n in FUNCTIONS:
            self.fail(f"function '{n}' used without calling it")
        if n in BUILTIN_CONSTANTS:
            return num(BUILTIN_CONSTANTS[n])
        return name(n)

    def call(self, a: ast.Call, d: int) -> Node:
        if not isinstance(a.func, ast.Name):
            if isinstance(a.func, ast.Attribute):
                self.fail(f"attribute access '.{a.func.attr}' is not allowed")
            self.fail(f"call of '{self.token(a.func)}' is not allowed")
        fn = ALIASES.get(a.func.id, a.func.id)
        if fn.startswith("_"):
            self.fail(f"name '{fn}' is not allowed (names may not start with '_')")
        if fn not in FUNCTIONS:
            self.fail(f"call of '{fn}' is not allowed (functions: {', '.join(FUNCTIONS)})")
        if a.keywords:
            self.fail(f"{fn}() takes no keyword arguments")
        if any(isinstance(x, ast.Starred) for x in a.args):
            self.fail(f"{fn}() takes no starred arguments")
        lo, hi, _ = FUNCTIONS[fn]
        n = len(a.args)
        if n < lo or (hi is not None and n > hi):
            want = str(lo) if lo == hi else (f"{lo} or more" if hi is None else f"{lo} to {hi}")
            self.fail(f"{fn}() takes {want} argument{'s' if want != '1' else ''}, got {n}")
        if fn == "table":
            first = a.args[0]
            if not (isinstance(first, ast.Constant) and isinstance(first.value, str)):
                self.fail("table() needs the table name as a string first argument, e.g. table(\"CL_wb\", alpha)")
            return Node("table", tuple(self.node(x, d) for x in a.args[1:]), first.value)
        args = tuple(self.node(x, d) for x in a.args)
        if fn == "delay":
            if any(x.op == "delay" for x in walk(args[0])) or any(x.op == "delay" for x in walk(args[1])):
                self.fail("delay() may not contain another delay()")
        if fn in ("min", "max") and len(args) > 2:
            out = Node(fn, args[:2])
            for x in args[2:]:
                out = Node(fn, (out, x))
            return out
        return Node(fn, args)


def _opsym(op: ast.AST) -> str:
    return {
        ast.FloorDiv: "//", ast.Mod: "%", ast.MatMult: "@", ast.BitAnd: "&", ast.BitOr: "|",
        ast.BitXor: "^", ast.LShift: "<<", ast.RShift: ">>", ast.Invert: "~", ast.Is: "is",
        ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in",
    }.get(type(op), type(op).__name__)


def walk(node: Node) -> Iterable[Node]:
    """Every node of the tree, depth first (iterative, so deep trees are fine)."""
    stack = [node]
    while stack:
        n = stack.pop()
        yield n
        stack.extend(n.args)


def names(node: Node) -> set[str]:
    """Variable names read by the tree (table names excluded)."""
    return {n.value for n in walk(node) if n.op == "name"}


def uses(node: Node, op: str) -> bool:
    return any(n.op == op for n in walk(node))


def substitute(node: Node, repl: Callable[[Node], Node | None]) -> Node:
    """Copy of the tree where `repl(n)` (when not None) replaces node n (checked top-down)."""
    r = repl(node)
    if r is not None:
        return r
    if not node.args:
        return node
    return Node(node.op, tuple(substitute(a, repl) for a in node.args), node.value)


def fold(node: Node) -> Node:
    """Constant folding of number-only subtrees (numpy float semantics, no warnings)."""
    if not node.args:
        return node
    args = tuple(fold(a) for a in node.args)
    node = Node(node.op, args, node.value)
    if node.op not in ("table", "delay") and all(a.op == "num" for a in args):
        with np.errstate(all="ignore"):
            val = build(node, {}, {})([])
        return num(float(np.asarray(val, dtype=float)))
    return node


# ---------------------------------------------------------------------------------------------
# closures

def build(node: Node, slot: dict[str, int], tables: dict[str, Table]) -> Callable:
    """Closure f(v) evaluating the tree with variable `name` read from v[slot[name]].

    Numbers are held as 0-d arrays: numpy combines those with arrays faster than Python floats.
    """
    op = node.op
    if op == "num":
        c = np.array(node.value)
        return lambda v: c
    if op == "name":
        i = slot[node.value]
        return lambda v: v[i]
    args = [build(a, slot, tables) for a in node.args]
    if op == "neg":
        (f,) = args
        return lambda v: -f(v)
    if op == "pow" and node.args[1].op == "num" and node.args[1].value in (2.0, 3.0, 0.5, 1.0):
        f = args[0]
        e = node.args[1].value
        if e == 2.0:
            return lambda v: _sq(f(v))
        if e == 3.0:
            return lambda v: _cube(f(v))
        if e == 0.5:
            return lambda v: np.sqrt(f(v))
        return f
    if op in ("add", "sub", "mul", "div", "pow"):
        return _binary(UFUNC[op], node.args, args, slot)
    if op in COMPARE.values():
        fa, fb = args
        u = UFUNC[op]
        return lambda v: _flt(u(fa(v), fb(v)))
    if op == "and":
        fa, fb = args
        return lambda v: _flt(np.logical_and(fa(v) != 0, fb(v) != 0))
    if op == "or":
        fa, fb = args
        return lambda v: _flt(np.logical_or(fa(v) != 0, fb(v) != 0))
    if op == "not":
        (f,) = args
        return lambda v: _flt(f(v) == 0)
    if op == "where":
        fc, fa, fb = args
        return lambda v: np.where(fc(v) != 0, fa(v), fb(v))
    if op == "clip":
        fx, flo, fhi = args
        return lambda v: np.minimum(np.maximum(fx(v), flo(v)), fhi(v))
    if op == "table":
        tab = tables[node.value]
        if len(args) == 1:
            (fx,) = args
            return lambda v: tab.lookup1(fx(v))
        fx, fy = args
        return lambda v: tab.lookup2(fx(v), fy(v))
    if op == "delay":
        raise TsidError("internal: delay() must be resolved by the model builder before build()")
    fn = FUNCTIONS[op][2]
    if len(args) == 1:
        (f,) = args
        if node.args[0].op == "name":
            i = slot[node.args[0].value]
            return lambda v: fn(v[i])
        return lambda v: fn(f(v))
    return _binary(fn, node.args, args, slot)


def _binary(u: Callable, nodes: tuple[Node, ...], fns: list[Callable], slot: dict[str, int]) -> Callable:
    """u(a, b) with slot reads and numbers inlined (one Python call less per plain operand)."""
    a, b = nodes
    fa, fb = fns
    if a.op == "name" and b.op == "name":
        ia, ib = slot[a.value], slot[b.value]
        return lambda v: u(v[ia], v[ib])
    if a.op == "name" and b.op == "num":
        ia, cb = slot[a.value], np.array(b.value)
        return lambda v: u(v[ia], cb)
    if a.op == "num" and b.op == "name":
        ca, ib = np.array(a.value), slot[b.value]
        return lambda v: u(ca, v[ib])
    if a.op == "name":
        ia = slot[a.value]
        return lambda v: u(v[ia], fb(v))
    if b.op == "name":
        ib = slot[b.value]
        return lambda v: u(fa(v), v[ib])
    if b.op == "num":
        cb = np.array(b.value)
        return lambda v: u(fa(v), cb)
    if a.op == "num":
        ca = np.array(a.value)
        return lambda v: u(ca, fb(v))
    return lambda v: u(fa(v), fb(v))


def _sq(x):
    return x * x


def _cube(x):
    return x * x * x


def _flt(b):
    return np.asarray(b, dtype=np.float64)


class Table:
    """A 1-D (x, y) or 2-D (x, y, z[i][j]) table with linear / bilinear interpolation, clamped."""

    def __init__(self, name: str, x, y, z=None):
        self.name = name
        self.x = np.asarray(x, dtype=float)
        self.y = np.asarray(y, dtype=float)
        self.z = None if z is None else np.asarray(z, dtype=float)
        self.dims = 1 if z is None else 2

    def lookup1(self, x):
        return np.interp(x, self.x, self.y)

    def lookup2(self, x, y):
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        i, fx = _cell(self.x, x)
        j, fy = _cell(self.y, y)
        z = self.z
        z00, z01, z10, z11 = z[i, j], z[i, j + 1], z[i + 1, j], z[i + 1, j + 1]
        return (z00 * (1 - fx) + z10 * fx) * (1 - fy) + (z01 * (1 - fx) + z11 * fx) * fy


def _cell(grid: np.ndarray, x: np.ndarray):
    """Cell index and clamped fraction of x in an increasing grid (len >= 2)."""
    xc = np.clip(x, grid[0], grid[-1])
    i = np.clip(np.searchsorted(grid, xc, side="right") - 1, 0, len(grid) - 2)
    return i, (xc - grid[i]) / (grid[i + 1] - grid[i])
