"""State-space kind: x' = f(x, u, theta, t), y = h(x, u, theta, t) from the model file's
[states], [definitions] and [outputs], compiled into a `System` (see system.py).

The exogenous vector is the declared inputs, the data channels the equations read directly, then
the [references] (one value per segment). When every state and output equation is affine in states
and exogenous inputs, an `affine(theta)` hook returns the matrices A, B, c, C, D, e per parameter
vector so the exact discrete recurrence replaces the stage-by-stage integration.
"""

from __future__ import annotations

import numpy as np

from ..common.expr import names
from .compiled import Kernel, wanted
from .spec import Spec
from .system import Builder, NotAffine, Program, System, affine_forms


def equation_signals(spec: Spec, exprs) -> list[str]:
    """Data channels read directly by equations (not through [inputs]), in first-use order."""
    taken = set(spec.states) | set(spec.inputs) | set(spec.definitions) | set(spec.constants)
    taken |= {p.name for p in spec.parameters} | {"t"}
    out: list[str] = []
    for e in exprs:
        for n in sorted(names(e)):
            if n not in taken and n not in out and n in spec.signals:
                out.append(n)
    return out


def build_statespace(spec: Spec) -> tuple[System, list[str]]:
    """Compiled system and its exogenous channel names (inputs, then directly read signals)."""
    exprs = list(spec.states.values()) + list(spec.definitions.values()) + list(spec.outputs.values())
    sig = equation_signals(spec, exprs)
    exo = list(spec.inputs) + sig + list(spec.references)
    states = list(spec.states)
    b = Builder(spec, {}, states, exo, [])
    defs = Program()
    b.definitions(defs)
    dnodes = [b.prep(e, f"{spec.path}: [states] {k}") for k, e in spec.states.items()]
    ynodes = [b.prep(e, f"{spec.path}: [outputs] {k}") for k, e in spec.outputs.items()]
    delays = Program()
    b.state_delay_steps(delays)
    rest = Program()
    dslots = [b.add(f"_dx_{k}") for k in spec.states]
    for s, node in zip(dslots, dnodes, strict=True):
        rest.add(s, b.build(node))
    deriv = Program()
    deriv.steps = delays.steps + defs.steps + rest.steps
    tail = Program()
    yslots = [b.add(f"_y_{k}") for k in spec.outputs]
    for s, node in zip(yslots, ynodes, strict=True):
        tail.add(s, b.build(node))
    extras = {"definitions": {k: b.slot[k] for k in spec.definitions}, "coefficients": {}}
    system = System(b, deriv, tail, dslots, yslots, extras, spec.options["method"],
                    spec.options["input_hold"])

    def affine(theta: np.ndarray):
        if b.delays:
            return None
        v, _ = system.fresh(theta)
        dyn = [(k, b.def_nodes[k]) for k in spec.definitions if k in b.dyn_defs]
        try:
            forms = affine_forms(b, v, dyn, dnodes + ynodes, states + exo)
        except NotAffine:
            return None
        B = theta.shape[0]
        nx, nw, ny = len(states), len(exo), len(ynodes)

        def mats(fs, rows):
            K = np.zeros((B, rows, nx + nw))
            c = np.zeros((B, rows))
            for i, (c0, d) in enumerate(fs):
                c[:, i] = c0
                for j, n in enumerate(states + exo):
                    if n in d:
                        K[:, i, j] = d[n]
            return K, c

        Kx, c = mats(forms[:nx], nx)
        Ky, e = mats(forms[nx:], ny)
        return Kx[:, :, :nx], Kx[:, :, nx:], c, Ky[:, :, :nx], Ky[:, :, nx:], e

    system.affine = affine
    if wanted(spec):
        system.kernel = Kernel(spec, system)
    return system, exo
