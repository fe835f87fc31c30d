"""Prototype (measurement only): the HFB-320 kernel in JAX, for the backend choice of issue 13.

The model's expression trees written out as jax.numpy expressions (as the compiled backend,
tsid_cli/model/compiled.py, writes them for numba; the arithmetic and functions the HFB-320 file
uses), RK4 with linear hold as a lax.scan over time, vmap over members,
jit; and forward-mode sensitivities (jacfwd) of one member's outputs over every parameter.
Prints the import time, the first call (compile) and warm call per batch size, the agreement with
the numpy runtime, and jacfwd's cost. The HFB-320 equations have no comparison or where(), which
this prototype does not write. Needs jax, which is not a dependency
(pip install jax jaxlib); without it, says so and exits.
Run: .venv/bin/python benchmarks/jax_prototype.py
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

INFIX = {"add": "+", "sub": "-", "mul": "*", "div": "/", "pow": "**"}
FUNCS = {"sin": "np.sin", "cos": "np.cos", "sqrt": "np.sqrt", "exp": "np.exp", "tan": "np.tan", "abs": "np.abs"}


def emit(node, ids: dict[str, str]) -> str:
    """A validated expression tree as jax.numpy text over generated identifiers."""
    if node.op == "num":
        return f"({float(node.value)!r})"
    if node.op == "name":
        return ids[node.value]
    a = [emit(x, ids) for x in node.args]
    if node.op == "neg":
        return f"(-{a[0]})"
    if node.op in INFIX:
        return f"({a[0]} {INFIX[node.op]} {a[1]})"
    if node.op in FUNCS:
        return f"{FUNCS[node.op]}({a[0]})"
    raise SystemExit(f"the prototype does not write '{node.op}'")


def main() -> None:
    if importlib.util.find_spec("jax") is None:
        print("jax is not installed: skipped (pip install jax jaxlib)")
        return
    from engine import hfb_data

    from tsid_cli.common.expr import Node, fold, substitute

    t0 = time.perf_counter()
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    print(f"import jax: {time.perf_counter() - t0:.2f} s")
    with tempfile.TemporaryDirectory() as tmp:
        m, data, _ = hfb_data(Path(tmp))
    spec = m.spec
    exo = m.exo
    consts = spec.constants

    def prep(e):
        return fold(substitute(e, lambda n: Node("num", (), float(consts[n.value]))
                               if n.op == "name" and n.value in consts else None))

    ids = {"t": "t"} | {n: f"x[{i}]" for i, n in enumerate(spec.states)}
    ids |= {n: f"w[{i}]" for i, n in enumerate(exo)} | {n: f"p[{i}]" for i, n in enumerate(m.param_names)}
    ids |= {n: f"d{i}" for i, n in enumerate(spec.definitions)}

    def em(e):
        return emit(e, ids)

    defs = "".join(f"    d{i} = {em(prep(e))}\n" for i, e in enumerate(spec.definitions.values()))
    src = ("def rhs(x, w, p, t):\n" + defs + "    return np.stack([" +
           ", ".join(em(prep(e)) for e in spec.states.values()) + "])\n")
    src += ("def out(x, w, p, t):\n" + defs + "    return np.stack([" +
            ", ".join(em(prep(e)) for e in spec.outputs.values()) + "])\n")
    scope = {"np": jnp}
    exec(compile(src, "<generated from the expression tree>", "exec"), scope)   # generated, not user text
    rhs, out = scope["rhs"], scope["out"]

    def member(p, E, t0, x0, dt):
        h2, h6 = 0.5 * dt, dt / 6.0

        def step(x, k):
            w0, w1 = E[k], E[k + 1]
            wm = 0.5 * (w0 + w1)
            T = t0 + k * dt
            k1 = rhs(x, w0, p, T)
            k2 = rhs(x + h2 * k1, wm, p, T + h2)
            k3 = rhs(x + h2 * k2, wm, p, T + h2)
            k4 = rhs(x + dt * k3, w1, p, T + dt)
            return x + h6 * ((k1 + (k2 + k3) * 2.0) + k4), x

        N = E.shape[0]
        last, X = jax.lax.scan(step, x0, jnp.arange(N - 1))
        X = jnp.concatenate([X, last[None]], 0)
        Y = jax.vmap(lambda x, w, t: out(x, w, p, t))(X, E, t0 + jnp.arange(N) * dt)
        return X, Y

    sim = jax.jit(jax.vmap(member, in_axes=(0, None, None, 0, None)))
    E = jnp.asarray(data.E[0])
    ts, dt = float(data.t[0, 0]), data.dt
    x0 = m.initial_state(m.theta0[None], data)[:, 0]
    print(f"{'batch':>6} {'first call (compile) s':>23} {'warm ms':>9} {'us/member-step':>15} "
          f"{'numpy us/member-step':>21} {'numpy/jax':>10}")
    for B in (1, 12, 64, 256, 1024):
        thn = np.repeat(m.theta0[None], B, 0)
        th = jnp.asarray(thn)
        X0 = jnp.asarray(np.repeat(x0, B, 0))
        t0 = time.perf_counter()
        sim(th, E, ts, X0, dt)[1].block_until_ready()
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(3):
            sim(th, E, ts, X0, dt)[1].block_until_ready()
        warm = (time.perf_counter() - t0) / 3 / (B * (data.N - 1))
        m.simulate(thn[:1], data, detail=False)
        t0 = time.perf_counter()
        m.simulate(thn, data, detail=False)
        ref = (time.perf_counter() - t0) / (B * (data.N - 1))
        print(f"{B:>6} {first:>23.2f} {warm * B * (data.N - 1) * 1e3:>9.2f} {warm * 1e6:>15.3f} {ref * 1e6:>21.3f} "
              f"{ref / warm:>10.1f}")
    ref = m.simulate(m.theta0, data, detail=False).y[0, 0]
    got = np.asarray(sim(jnp.asarray(m.theta0[None]), E, ts, jnp.asarray(x0), dt)[1][0])
    print(f"largest relative difference from the numpy runtime: {np.nanmax(np.abs(got - ref) / np.abs(ref)):.1e}")
    jac = jax.jit(jax.jacfwd(lambda p: member(p, E, ts, jnp.asarray(x0[0]), dt)[1]))
    t0 = time.perf_counter()
    J = jac(jnp.asarray(m.theta0)).block_until_ready()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jac(jnp.asarray(m.theta0)).block_until_ready()
    warm = time.perf_counter() - t0
    print(f"jacfwd dy/dtheta {tuple(J.shape)}: first call {first:.2f} s, warm {warm * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
