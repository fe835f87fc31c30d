"""Model compiler: expressions of a validated `Spec` -> slots and programs of numpy closures.

`Builder` registers one slot per named variable and prepares expressions (constants substituted,
`delay(...)` resolved to slots, folded, parameter-only subtrees hoisted into the `static` program,
data-only subtrees into the `exo_prog` program). A `Program` is an ordered list of steps run over
a slot list whose values are arrays over the batch members. `affine_forms` reads the affine
structure of equations (the linear fast path of the runtime). The kind modules (statespace.py,
aircraft.py) drive the builder; system.py runs what it builds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..common.expr import Node, build, fold, name, names, num, substitute, walk
from ..errors import TsidError
from .spec import Spec

if TYPE_CHECKING:
    from .system import Ctx


class Program:
    """Ordered steps: (slot, f) stores f(v) in v[slot]; (None, f) lets f write slots itself."""

    def __init__(self):
        self.steps: list[tuple[int | None, Callable]] = []

    def add(self, slot: int | None, fn: Callable) -> None:
        self.steps.append((slot, fn))

    def run(self, v: list) -> None:
        for s, f in self.steps:
            if s is None:
                f(v)
            else:
                v[s] = f(v)


@dataclass
class Delay:
    key: str
    arg: Node            # prepared argument (definitions inlined)
    tau_slot: int        # static slot holding tau (s) per member
    slot: int            # slot receiving the delayed value
    data: bool           # True: argument depends on data only (interpolated series)
    fn: Callable | None = None
    tau_fn: Callable | None = None   # tau from signals: evaluated at the segment's first sample


class Builder:
    """Slot registry and expression preparation (constants, delays, folding, static hoisting)."""

    def __init__(self, spec: Spec, constants: dict[str, float], states: list[str],
                 exo: list[str], dynamic_builtins: list[str]):
        self.spec = spec
        self.consts = dict(spec.constants) | constants
        self.slot: dict[str, int] = {}
        self.states = list(states)
        self.exo = list(exo)
        self.params = [p.name for p in spec.parameters]
        for n in ["_ctx", "t"] + self.states + self.exo + self.params + dynamic_builtins:
            self.add(n)
        self.static_names = set(self.params)
        self.state_like = set(self.states) | set(dynamic_builtins)
        self.static = Program()
        # exogenous: depends on data (inputs, signals, data delays), t and parameters only;
        # such values can be computed for all samples before the integration loop
        self.exo_set = set(self.exo) | {"t"}
        self.exo_prog = Program()
        self.exo_outputs: list[int] = []
        self.exo_nodes: dict[str, Node] = {}
        self.n_exo = 0
        self.delays: list[Delay] = []
        self.raw_defs = {k: substitute(e, self.const_sub) for k, e in spec.definitions.items()}
        self.dyn_defs: set[str] = set()
        self.def_nodes: dict[str, Node] = {}
        self.n_static = 0

    def add(self, n: str) -> int:
        if n not in self.slot:
            self.slot[n] = len(self.slot)
        return self.slot[n]

    def const_sub(self, node: Node) -> Node | None:
        if node.op == "name" and node.value in self.consts:
            return num(self.consts[node.value])
        return None

    def prep(self, node: Node, where: str) -> Node:
        """Constants substituted, delays resolved to slots, folded, static subtrees hoisted."""
        node = substitute(node, self.const_sub)
        node = substitute(node, lambda n: self.delay(n, where) if n.op == "delay" else None)
        node = fold(node)
        return self.hoist_exo(self.hoist(node))

    def is_static(self, node: Node) -> bool:
        return all(m in self.static_names for m in names(node)) and not any(
            n.op == "delay" for n in walk(node))

    def hoist(self, node: Node) -> Node:
        if node.op in ("num", "name"):
            return node
        if self.is_static(node):
            s = f"_s{self.n_static}"
            self.n_static += 1
            self.static.add(self.add(s), build(node, self.slot, self.spec.tables))
            self.static_names.add(s)
            return name(s)
        return Node(node.op, tuple(self.hoist(a) for a in node.args), node.value)

    def is_exo(self, node: Node) -> bool:
        return all(m in self.exo_set or m in self.static_names for m in names(node)) and not any(
            n.op == "delay" for n in walk(node))

    def hoist_exo(self, node: Node) -> Node:
        """Maximal data-only subexpressions -> exogenous slots (precomputed over all samples)."""
        if node.op in ("num", "name"):
            return node
        if self.is_exo(node) and not self.is_static(node):
            s = f"_e{self.n_exo}"
            self.n_exo += 1
            self.add_exo(s, build(node, self.slot, self.spec.tables), node=node)
            return name(s)
        return Node(node.op, tuple(self.hoist_exo(a) for a in node.args), node.value)

    def add_exo(self, n: str | None, fn: Callable, outputs: list[str] | None = None,
                node: Node | None = None) -> None:
        """An exogenous step: fn(v) -> value of slot n, or (n None) a step writing `outputs`;
        `node` (the expression) lets the affine analysis look through the slot."""
        if n is None:
            self.exo_prog.add(None, fn)
            for o in outputs:
                self.exo_outputs.append(self.add(o))
                self.exo_set.add(o)
            return
        self.exo_prog.add(self.add(n), fn)
        self.exo_outputs.append(self.slot[n])
        self.exo_set.add(n)
        if node is not None:
            self.exo_nodes[n] = node

    def override_hook(self) -> Callable:
        """A step re-applying the context's overrides (trim conditions) after values are computed."""
        ctx_slot = self.slot["_ctx"]

        def hook(v):
            for s, val in v[ctx_slot].overrides:
                v[s] = val
        return hook

    def inline(self, node: Node, depth: int = 0) -> Node:
        if depth > 50:
            raise TsidError(f"{self.spec.path}: definitions nested too deeply inside delay()")
        return substitute(node, lambda n: self.inline(self.raw_defs[n.value], depth + 1)
                          if n.op == "name" and n.value in self.raw_defs else None)

    def delay(self, node: Node, where: str) -> Node:
        arg = fold(self.inline(node.args[0]))
        tau = fold(node.args[1])
        key = f"{arg!r}|{tau!r}"
        for d in self.delays:
            if d.key == key:
                return name(f"_d{self.delays.index(d)}")
        bad = names(arg) - set(self.slot) - self.static_names
        if bad:
            raise TsidError(f"{where}: delay() of '{sorted(bad)[0]}' is not supported; delay arguments may use "
                            "states, air data, inputs, signals, definitions, parameters and t")
        data = not (names(arg) & self.state_like)
        ts = self.add(f"_tau{len(self.delays)}")
        tau_fn = None
        if names(tau) <= self.static_names:
            tau_node = self.hoist(tau) if tau.op != "num" else tau
            self.static.add(ts, build(tau_node, self.slot, self.spec.tables))
        else:
            tau_fn = build(self.hoist(tau), self.slot, self.spec.tables)
        slot = self.add(f"_d{len(self.delays)}")
        if data:
            self.exo_set.add(f"_d{len(self.delays)}")
        d = Delay(key, arg, ts, slot, data, tau_fn=tau_fn)
        d.fn = build(self.hoist(arg), self.slot, self.spec.tables)
        self.delays.append(d)
        return name(f"_d{len(self.delays) - 1}")

    def build(self, node: Node) -> Callable:
        return build(node, self.slot, self.spec.tables)

    def closure(self, node: Node, where: str) -> Callable:
        return build(self.prep(node, where), self.slot, self.spec.tables)

    def definitions(self, prog: Program) -> None:
        """Add [definitions] (dependency order): parameter-only ones to the static program."""
        for k, e in self.spec.definitions.items():
            node = self.prep(e, f"{self.spec.path}: [definitions] {k}")
            self.def_nodes[k] = node
            s = self.add(k)
            if self.is_static(node):
                self.static.add(s, build(node, self.slot, self.spec.tables))
                self.static_names.add(k)
            elif self.is_exo(node):
                self.add_exo(k, build(node, self.slot, self.spec.tables), node=node)
            else:
                prog.add(s, build(node, self.slot, self.spec.tables))
                self.dyn_defs.add(k)
                self.state_like.add(k)

    def state_delay_steps(self, prog: Program) -> None:
        """History-buffer steps for delays of state-dependent arguments (placed before definitions)."""
        ctx_slot = self.slot["_ctx"]
        for i, d in enumerate(self.delays):
            if not d.data:
                prog.add(d.slot, _state_delay_step(i, d.fn, ctx_slot))


def _state_delay_step(i: int, fn: Callable, ctx_slot: int) -> Callable:
    def step(v):
        ctx: Ctx = v[ctx_slot]
        val = fn(v)
        if ctx.mode == "point":
            return val
        hist = ctx.hist[i]
        taun = ctx.taun[i]
        m = ctx.members
        if ctx.mode == "loop":
            k = ctx.k
            if ctx.c == 0.0:
                hist[k] = val
            c = ctx.c
            f = np.maximum(k + c - taun, 0.0)
            fk = np.minimum(f, k)
            i0 = fk.astype(np.intp)
            fr = fk - i0
            i1 = np.minimum(i0 + 1, k)
            h0 = hist[i0, m]
            out = h0 + fr * (hist[i1, m] - h0)
            if c > 0.0:
                hk = hist[k]
                out = np.where(f > k, hk + (f - k) * (1.0 / c) * (val - hk), out)
            return out
        kk = ctx.post_k                       # [Nc] sample indices of this chunk
        if kk[-1] == ctx.last:
            hist[ctx.last] = np.broadcast_to(val, (len(kk),) + hist.shape[1:])[-1]
        f = np.maximum(kk[:, None] - taun[None, :], 0.0)
        i0 = f.astype(np.intp)
        fr = f - i0
        i1 = np.minimum(i0 + 1, kk[:, None])
        h0 = hist[i0, m]
        return h0 + fr * (hist[i1, m] - h0)
    return step


class NotAffine(Exception):
    pass


def affine_forms(b: Builder, v: list, dyn_exprs: list[tuple[str, Node]], targets: list[Node],
                 variables: list[str]):
    """Affine forms (const, {var: coef}) of `targets`, with definitions in `dyn_exprs` resolved in
    order; raises NotAffine when a target is not affine in `variables`."""
    forms: dict[str, tuple] = {}
    var = set(variables)

    def form(node: Node):
        op = node.op
        if op == "num":
            return node.value, {}
        if op == "name":
            n = node.value
            if n in var:
                return 0.0, {n: 1.0}
            if n in forms:
                return forms[n]
            if n in b.exo_nodes:
                forms[n] = form(b.exo_nodes[n])
                return forms[n]
            if n in b.static_names:
                return v[b.slot[n]], {}
            raise NotAffine(n)
        if op == "neg":
            c0, d0 = form(node.args[0])
            return -c0, {k: -x for k, x in d0.items()}
        if op in ("add", "sub"):
            c0, d0 = form(node.args[0])
            c1, d1 = form(node.args[1])
            sgn = 1.0 if op == "add" else -1.0
            d = dict(d0)
            for k, x in d1.items():
                d[k] = d[k] + sgn * x if k in d else sgn * x
            return c0 + sgn * c1, d
        if op == "mul":
            c0, d0 = form(node.args[0])
            c1, d1 = form(node.args[1])
            if d0 and d1:
                raise NotAffine("product")
            if not d0:
                return c0 * c1, {k: c0 * x for k, x in d1.items()}
            return c0 * c1, {k: c1 * x for k, x in d0.items()}
        if op == "div":
            c0, d0 = form(node.args[0])
            c1, d1 = form(node.args[1])
            if d1:
                raise NotAffine("division")
            return c0 / c1, {k: x / c1 for k, x in d0.items()}
        raise NotAffine(op)

    for k, e in dyn_exprs:
        forms[k] = form(e)
    return [form(t) for t in targets]
