"""The public model API (tsid_cli.model): code outside the package uses only it; evaluation at
points against hand computations; per-term contributions; local derivatives against analytic
derivatives; models with added terms (both kinds); trim through the API.

The reach-in rule, checked on every module that ships outside the model package (tsid_cli/**
except tsid_cli/model/**, and benchmarks/*.py; tests are white-box and exempt):
1. imports: only the package `tsid_cli.model` itself, and from it only the names in its
   `__all__`; no submodule (`tsid_cli.model.system`, `from ..model.core import ...`,
   `from ..model import trim`), no private name;
2. private names: no attribute `x._name` (one leading underscore, not a dunder) whose name the
   model package defines (function, class, method, attribute, field or variable), unless the
   accessing module defines that name itself (then it is that module's own);
3. private slots: no subscript with a literal key starting with '_' (`slot["_wbx"]`,
   `slot[f"_dx_{s}"]`): those are the compiled model's private slot names;
4. the compiled runtime: no attribute from INTERNAL (`model.system`, its slot tables, `point`,
   `fresh`, the aircraft helper's `add_wind` ...) unless a module outside the package defines
   an attribute of that name (then the name is not the model's alone).
"""

from __future__ import annotations

import ast
import pickle
from pathlib import Path

import numpy as np
import pytest
from test_aircraft import aircraft, manoeuvre

import tsid_cli.model as public
from tsid_cli.common.physics import G, isa
from tsid_cli.errors import TsidError
from tsid_cli.model import model_from_text

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "tsid_cli"
MODEL = PKG / "model"
INTERNAL = {"system", "slot", "dslots", "yslots", "state_slots", "exo_slots", "param_slots", "point", "fresh",
            "deriv_full", "exo_prog", "exo_outputs", "static_names", "add_wind", "initial_channels",
            "extra_states", "linear_fast_path"}


def shipped() -> list[Path]:
    return [p for p in sorted(PKG.rglob("*.py")) if MODEL not in p.parents] + sorted((ROOT / "benchmarks").glob("*.py"))


def defined(tree: ast.AST) -> set[str]:
    """Names a module defines: functions, classes, methods, assigned names and attributes."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            out.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            out.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            out.add(node.id)
    return out


def _private(n: str) -> bool:
    return n.startswith("_") and not n.startswith("__") and n != "_"


MODEL_PRIVATE = {n for p in MODEL.rglob("*.py") for n in defined(ast.parse(p.read_text())) if _private(n)}
SUBMODULES = {p.stem for p in MODEL.glob("*.py")} | {p.name for p in MODEL.iterdir() if (p / "__init__.py").is_file()}


def module_name(path: Path) -> str | None:
    if PKG not in path.parents:
        return None
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_module(node: ast.ImportFrom, module: str | None, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def reach_ins(source: str, module: str | None, is_package: bool = False, outside: set[str] = frozenset()) -> list[str]:
    """Violations of the module doc's rule in one module's source (`outside`: attribute names
    defined by modules outside the model package)."""
    tree = ast.parse(source)
    own = defined(tree)
    out = []
    for node in ast.walk(tree):
        where = f"line {getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Import):
            out += [f"{where}: import {a.name}" for a in node.names if a.name.startswith("tsid_cli.model.")]
        elif isinstance(node, ast.ImportFrom):
            mod = imported_module(node, module, is_package)
            if mod.startswith("tsid_cli.model."):
                out.append(f"{where}: from {mod} import ...")
            elif mod == "tsid_cli.model":
                out += [f"{where}: from tsid_cli.model import {a.name} (not in __all__)" for a in node.names
                        if a.name not in public.__all__]
        elif isinstance(node, ast.Attribute):
            if _private(node.attr) and node.attr in MODEL_PRIVATE and node.attr not in own:
                out.append(f"{where}: .{node.attr} is private to tsid_cli.model")
            if node.attr in INTERNAL and node.attr not in outside:
                out.append(f"{where}: .{node.attr} is the compiled model's internals")
        elif isinstance(node, ast.Subscript):
            key = node.slice
            if isinstance(key, ast.JoinedStr) and key.values:
                key = key.values[0]
            if isinstance(key, ast.Constant) and isinstance(key.value, str) and key.value.startswith("_"):
                out.append(f"{where}: [{key.value!r}...] is a private slot name")
    return out


def scan() -> list[str]:
    """Every reach-in of the shipped modules, one line each."""
    files = shipped()
    assert len(files) > 30 and not any(MODEL in p.parents for p in files)
    trees = {p: p.read_text() for p in files}
    outside = set().union(*(defined(ast.parse(t)) for t in trees.values()))
    return [f"{p.relative_to(ROOT)}: {v}" for p, t in trees.items()
            for v in reach_ins(t, module_name(p), p.name == "__init__.py", outside)]


def test_nothing_outside_the_model_package_reaches_in():
    """Scanned in a fresh interpreter: after a RecursionError inside ast.parse (the parser
    property tests feed it deep expressions) CPython 3.11 may fail later parses with
    'AST constructor recursion depth mismatch' (python/cpython#106905)."""
    import json
    import subprocess
    import sys

    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); import test_model_api as t; "
            "print(json.dumps(t.scan()))")
    res = subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent)], capture_output=True, text=True,
                         cwd=ROOT)
    assert res.returncode == 0, res.stderr
    bad = json.loads(res.stdout.strip().splitlines()[-1])
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("src", [
    "from tsid_cli.model.system import System",
    "import tsid_cli.model.trim",
    "from ..model.core import Model",
    "from ..model import spec",
    "from tsid_cli.model import _rows",
    "from .. import model\nmodel.system.linear_fast_path = False",
    "def f(model):\n    return model._const",
    "def f(v, slot):\n    return v[slot['_wbx']]",
    "def f(v, slot, s):\n    return v[slot[f'_dx_{s}']]",
    "def f(model, x, w):\n    return model.system.point(x, w)",
])
def test_the_rule_refuses_each_kind_of_reach_in(src):
    assert reach_ins(src, "tsid_cli.stages.example")


def test_the_rule_allows_the_public_api_and_a_modules_own_privates():
    src = ("from ..model import Model, Point, load_model\nfrom tsid_cli.model import model_from_text\n"
           "class A:\n    def __init__(self):\n        self._x = 1\n    def f(self, m, s):\n"
           "        return self._x, m.evaluate(0, 0, 0)['CL.tail'], s['key']\n")
    assert reach_ins(src, "tsid_cli.stages.example") == []


# -- evaluate --------------------------------------------------------------------------------
STATESPACE = """
kind = "state-space"
inputs = ["u1"]
signals = ["s1"]
[states]
x1 = "a * x1 + b * u1 + tail"
x2 = "x1 - c * x2 * s1"
[definitions]
tail = "d * x2 * x2"
[outputs]
y1 = "x1 + 2 * x2"
x2 = "x2 * t"
[parameters]
a = -1.5
b = 2.0
c = 0.5
d = 0.1
"""


def test_evaluate_state_space_by_hand():
    m = model_from_text(STATESPACE)
    assert m.states == ["x1", "x2"] and m.exo == ["u1", "s1"] and m.terms == {}
    theta = np.array([[-1.5, 2.0, 0.5, 0.1], [-1.0, 1.0, 0.2, 0.3], [-2.0, 0.5, 0.1, -0.2]])
    x = np.array([[0.3, -0.7], [1.2, 0.4], [-0.5, 2.0]])
    w = np.array([[0.1, 3.0], [-0.4, 1.0], [0.8, -2.0]])
    t = np.array([0.0, 1.5, 3.0])
    p = m.evaluate(theta, x, w, t)
    a, b, c, d = theta.T
    tail = d * x[:, 1] ** 2
    xdot = np.stack([a * x[:, 0] + b * w[:, 0] + tail, x[:, 0] - c * x[:, 1] * w[:, 1]], axis=1)
    np.testing.assert_allclose(p.xdot, xdot, rtol=1e-15)
    np.testing.assert_allclose(p["tail"], tail, rtol=1e-15)
    np.testing.assert_allclose(p.y, np.stack([x[:, 0] + 2 * x[:, 1], x[:, 1] * t], axis=1), rtol=1e-15)
    assert p["x2"].tolist() == x[:, 1].tolist()              # the state: a variable wins over an output
    np.testing.assert_allclose(p.output("x2"), x[:, 1] * t, rtol=1e-15)
    np.testing.assert_allclose(p["y1"], x[:, 0] + 2 * x[:, 1], rtol=1e-15)
    assert p["c"].tolist() == c.tolist() and p["t"].tolist() == t.tolist()
    one = m.evaluate(theta[1], {"x1": 1.2, "x2": 0.4}, {"u1": -0.4, "s1": 1.0, "other": 9.0}, 1.5)
    np.testing.assert_allclose(one.xdot[0], xdot[1], rtol=1e-15)
    with pytest.raises(ValueError, match="no value for 's1'"):
        m.evaluate(theta[0], x[0], {"u1": 1.0})
    with pytest.raises(ValueError, match="batch sizes"):
        m.evaluate(theta[:2], x, w)
    with pytest.raises(KeyError, match="'nope'"):
        p["nope"]


def test_evaluate_aircraft_by_hand():
    m = aircraft()
    rng = np.random.default_rng(2)
    M = 4
    V, alpha, theta_ = 70 + 20 * rng.random(M), 0.1 * rng.random(M), 0.05 * rng.random(M)
    q, h, de = 0.05 * rng.standard_normal(M), 1000 + 3000 * rng.random(M), 0.05 * rng.standard_normal(M)
    x = np.zeros((M, len(m.states)))
    ix = {s: i for i, s in enumerate(m.states)}
    x[:, ix["u"]], x[:, ix["w"]] = V * np.cos(alpha), V * np.sin(alpha)
    x[:, ix["q"]], x[:, ix["theta"]], x[:, ix["h"]] = q, theta_, h
    exo = {"de": de, "da": 0.0, "dr": 0.0, "thrust": 0.0}
    P = dict(zip(m.param_names, m.theta0, strict=True))
    p = m.evaluate(m.theta0, x, exo)
    rho = isa(h)[2]
    qbar = 0.5 * rho * V**2
    q_hat = q * 4.2 / (2 * V)
    CL = P["CL0"] + P["CL_alpha"] * alpha + P["CL_q"] * q_hat + P["CL_de"] * de
    CD = P["CD0"] + P["k_CD"] * (P["CL0"] + P["CL_alpha"] * alpha) ** 2
    CX, CZ = CL * np.sin(alpha) - CD * np.cos(alpha), -CL * np.cos(alpha) - CD * np.sin(alpha)
    Cm = P["Cm0"] + P["Cm_alpha"] * alpha + P["Cm_q"] * q_hat + P["Cm_de"] * de
    np.testing.assert_allclose(p["qbar"], qbar, rtol=1e-12)
    np.testing.assert_allclose(p["CL"], CL, rtol=1e-12)
    np.testing.assert_allclose(p["CL.q"], P["CL_q"] * q_hat, rtol=1e-12)
    np.testing.assert_allclose(p["CZ"], CZ, rtol=1e-12)
    X, Z = qbar * 160 * CX, qbar * 160 * CZ
    np.testing.assert_allclose(p["udot"], -q * x[:, ix["w"]] + X / 42000 - G * np.sin(theta_), rtol=1e-12)
    np.testing.assert_allclose(p["wdot"], q * x[:, ix["u"]] + Z / 42000 + G * np.cos(theta_), rtol=1e-12)
    # pitching moment about the c.g. (0.05, 0, 0.3) from the reference point at the datum
    Mc = qbar * 160 * 4.2 * Cm + 0.05 * Z - 0.3 * X
    np.testing.assert_allclose(p["qdot"], Mc / 2.2e6, rtol=1e-12)
    np.testing.assert_allclose(p.xdot[:, ix["theta"]], q, rtol=1e-15)
    np.testing.assert_allclose(p["ax"], X / 42000, rtol=1e-12)          # the output ax = ax_cg
    assert "alpha_dot" in p.names and {"CL.basic", "Cm.de", "m_ac", "x_cg_mac"} <= set(m.variables)


def test_terms_sum_to_their_coefficient():
    m = aircraft()
    tr, seg = manoeuvre(m, duration=6.0, dt=0.02)
    res = m.simulate(m.theta0, m.prepare([seg]))
    assert list(m.terms) == ["CL", "CD", "CY", "Cl", "Cm", "Cn"]
    for coef, names in m.terms.items():
        terms = res.terms(coef)
        assert list(terms) == names
        total = sum(terms.values())
        scale = np.max(np.abs(res.coefficients[coef]))
        np.testing.assert_allclose(total, res.coefficients[coef], rtol=0, atol=1e-14 * max(scale, 1.0))
    assert np.ptp(res.terms("Cl")["da"]) > 0.01                 # the aileron doublet is in its term
    p = m.evaluate(m.theta0, res.x[0, 0, 100], {k: seg[k][100] for k in m.exo}, seg["t"][100])
    np.testing.assert_allclose(sum(p.terms("Cm").values()), p["Cm"], rtol=1e-14)
    np.testing.assert_allclose(p["Cm"], res.coefficients["Cm"][0, 0, 100], rtol=1e-12)
    with pytest.raises(KeyError, match="no coefficient 'CQ'"):
        res.terms("CQ")


# -- local derivatives -----------------------------------------------------------------------
DERIV_AIRCRAFT = """
kind = "aircraft"
inputs = ["de", "da", "dr", "thrust"]
[geometry]
S = 30.0
b = 16.0
c = 2.0
mrp = [0.5, 0.0, 0.0]
[mass]
mass = 5000.0
xcg = 0.1
ixx = 2.0e4
iyy = 3.0e4
izz = 4.5e4
[[engines]]
thrust = "thrust"
position = [0.1, 0.0, 0.0]
[wind]
north = 6.0
east = -4.0
[parameters]
CL0 = 0.2
CLa = 5.0
CLq = 6.0
CLde = 0.5
CD0 = 0.03
k = 0.06
CDsb = 0.04
CDgear = 0.02
CYb = -0.6
CYdr = 0.15
Clb = -0.08
Clp = -0.45
Clr = 0.1
Clda = -0.12
Cm0 = 0.04
Cma = -0.9
Cmq = -15.0
Cmde = -1.3
Cnb = 0.09
Cnp = -0.02
Cnr = -0.15
Cndr = -0.07
[aero.CL]
basic = "CL0 + CLa*alpha"
q = "CLq*q_hat"
de = "CLde*de"
[aero.CD]
basic = "CD0 + k*(CL0 + CLa*alpha)**2"
sb = "CDsb*dsb"
gear = "CDgear*gear"
[aero.CY]
beta = "CYb*beta"
dr = "CYdr*dr"
[aero.Cl]
beta = "Clb*beta"
p = "Clp*p_hat"
r = "Clr*r_hat"
da = "Clda*da"
[aero.Cm]
basic = "Cm0 + Cma*alpha"
q = "Cmq*q_hat"
de = "Cmde*de"
[aero.Cn]
beta = "Cnb*beta"
p = "Cnp*p_hat"
r = "Cnr*r_hat"
dr = "Cndr*dr"
[outputs]
alpha = "alpha"
[trim]
alpha = [-0.1, 0.3]
thrust_range = [0.0, 50000.0]
"""


def test_local_derivatives_equal_the_analytic_derivatives():
    """Linear terms give their parameters; drag's CL^2 and the moment transfer from the reference
    point (0.5 m ahead of the c.g.) give their analytic derivatives; the steady wind stays put."""
    m = model_from_text(DERIV_AIRCRAFT, "deriv.toml")
    tr = m.trim({"h": 1500.0, "v_tas": 75.0, "psi": 0.4, "gear": 1.0})
    d = m.local_derivatives(tr)
    P = dict(zip(m.param_names, m.theta0, strict=True))
    a, dx, c, b = tr.alpha, 0.5 - 0.1, 2.0, 16.0
    CLw = P["CL0"] + P["CLa"] * a
    CL, CD = CLw + P["CLde"] * tr.elevator, P["CD0"] + P["k"] * CLw**2 + P["CDgear"]
    CDa = 2 * P["k"] * CLw * P["CLa"]
    dCZ_da = -(P["CLa"] * np.cos(a) - CL * np.sin(a)) - (CDa * np.sin(a) + CD * np.cos(a))
    want = {
        "CL_alpha": P["CLa"], "CD_alpha": CDa, "Cm_alpha": P["Cma"] - dx / c * dCZ_da,
        "CY_beta": P["CYb"], "Cl_beta": P["Clb"], "Cn_beta": P["Cnb"] + dx / b * P["CYb"],
        "CL_q": P["CLq"], "Cm_q": P["Cmq"] + dx / c * P["CLq"] * np.cos(a),
        "Cl_p": P["Clp"], "Cn_p": P["Cnp"], "CY_p": 0.0, "Cl_r": P["Clr"], "Cn_r": P["Cnr"],
        "CL_de": P["CLde"], "Cm_de": P["Cmde"] + dx / c * P["CLde"] * np.cos(a), "CD_de": 0.0,
        "Cl_da": P["Clda"], "CY_dr": P["CYdr"], "Cn_dr": P["Cndr"] + dx / b * P["CYdr"],
        "CD_dsb": P["CDsb"], "CL_dsb": 0.0, "CD_gear": P["CDgear"],
    }
    for k, v in want.items():
        assert d[k] == pytest.approx(v, rel=1e-6, abs=1e-9), k
    assert not any(k.endswith("_flap") or k.endswith("_thrust") for k in d)
    assert set(m.local_derivatives(tr, controls=["de"])) == {k for k in d if not k.endswith(
        ("_da", "_dr", "_dsb", "_gear"))}
    with pytest.raises(TsidError, match="kind = \"aircraft\""):
        model_from_text(STATESPACE).local_derivatives(tr)


# -- with_terms: aircraft ----------------------------------------------------------------------
SB = {"CD": {"sb": "dCD_sb*dsb"}, "Cm": {"sb": "dCm_sb*dsb"}}
SB_PARAMS = {"dCD_sb": {"value": 0.0, "unit": "1", "description": "speed-brake drag"}, "dCm_sb": 0.0}


def test_a_zero_term_changes_nothing_and_a_nonzero_one_exactly_its_share():
    m = aircraft()
    new = m.with_terms(SB, SB_PARAMS, candidate="speed brake")
    assert new.param_names == m.param_names + ["dCD_sb", "dCm_sb"]
    assert new.terms["CD"] == m.terms["CD"] + ["sb"] and "dsb" in new.exo
    assert new.parameters[-2].description == "speed-brake drag"
    tr, seg = manoeuvre(m, duration=6.0, dt=0.02)
    seg["dsb"] = np.clip(seg["t"] - 2.0, 0.0, 1.0)
    base = m.simulate(m.theta0, m.prepare([seg]))
    theta = np.r_[m.theta0, 0.0, 0.0]
    same = new.simulate(theta, new.prepare([seg]))
    np.testing.assert_allclose(same.y, base.y, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(same.x, base.x, rtol=1e-12, atol=1e-12)
    # at a point: CD grows by dCD_sb dsb, nothing else aerodynamic moves, the forces by qbar S of it
    k, dsb = 150, 0.6
    ex = {n: seg[n][k] for n in m.exo} | {"dsb": dsb}
    before = m.evaluate(m.theta0, base.x[0, 0, k], ex)
    after = new.evaluate(np.r_[m.theta0, 0.05, 0.0], base.x[0, 0, k], ex)
    assert after["CD.sb"][0] == pytest.approx(0.03, rel=1e-14)
    assert after["CD"][0] - before["CD"][0] == pytest.approx(0.03, rel=1e-12)
    for name in ("CL", "CY", "Cl", "Cm", "Cn", "V", "alpha", "qbar"):
        assert after[name][0] == before[name][0], name
    a, qS = before["alpha"][0], before["qbar"][0] * 160.0
    dX, dZ = -qS * 0.03 * np.cos(a), -qS * 0.03 * np.sin(a)
    assert after["udot"][0] - before["udot"][0] == pytest.approx(dX / 42000.0, rel=1e-9)
    assert after["wdot"][0] - before["wdot"][0] == pytest.approx(dZ / 42000.0, rel=1e-9)
    dM = 0.05 * dZ - 0.3 * dX                         # about the c.g. (0.05, 0, 0.3) from the datum
    assert after["qdot"][0] - before["qdot"][0] == pytest.approx(dM / 2.2e6, rel=1e-9)
    moved = new.simulate(np.r_[m.theta0, 0.05, 0.0], new.prepare([seg]))
    assert np.allclose(moved.terms("CD")["sb"][0, 0], 0.05 * seg["dsb"], rtol=1e-12, atol=1e-15)
    assert np.abs(moved.x - base.x).max() > 0.1


def test_an_extended_models_text_is_a_model_file():
    m = aircraft()
    new = m.with_terms(SB, SB_PARAMS, candidate="sb")
    again = model_from_text(new.spec.source, "again.toml")
    assert again.param_names == new.param_names and again.terms == new.terms
    unpickled = pickle.loads(pickle.dumps(new))
    assert unpickled.path == new.path == f"{m.path} + candidate 'sb'"
    tr, seg = manoeuvre(m, duration=2.0, dt=0.02)
    seg["dsb"] = np.full(seg["t"].size, 0.5)
    theta = np.r_[m.theta0, 0.02, -0.01]
    ref = new.simulate(theta, new.prepare([seg]))
    for other in (again, unpickled):
        assert np.array_equal(other.simulate(theta, other.prepare([seg])).y, ref.y)
    twice = new.with_terms({"CL": {"sb": "dCL_sb*dsb"}}, {"dCL_sb": 0.0}, candidate="lift")
    assert twice.param_names[-3:] == ["dCD_sb", "dCm_sb", "dCL_sb"] and "candidate 'lift'" in twice.path


def test_the_toml_writer_round_trips_every_file_and_odd_values():
    import tomllib

    from test_aircraft import docs_models

    from tsid_cli.model.extend import dumps

    texts = [p.read_text() for p in sorted((ROOT / "pipelines").glob("*/*.toml"))] + docs_models()
    assert len(texts) > 15
    odd = {"a b": 'say "hi" \\ \n\t\u0001 é', "x": [1, 2.5, -0.0, float("inf"), -1e-300, [True, False]],
           "t": {"inline": {"k": 1}, "deep": {"more": {"v": "w"}}}, "arr": [{"p": 1}, {"p": 2, "q": {"r": 3}}],
           "late": 1.0}
    for doc in [tomllib.loads(t) for t in texts] + [odd]:
        back = tomllib.loads(dumps(doc))
        assert back == doc
        assert list(back.get("parameters", {})) == list(doc.get("parameters", {}))
    nan = tomllib.loads(dumps({"v": float("nan")}))["v"]
    assert nan != nan


def test_trim_through_the_api_is_unchanged_by_a_zero_term():
    m = aircraft()
    tr = m.trim({"h": 2400.0, "v_tas": 80.0})
    new = m.with_terms(SB, SB_PARAMS)
    tr2 = new.trim({"h": 2400.0, "v_tas": 80.0})
    assert (tr2.alpha, tr2.elevator, tr2.thrust) == (tr.alpha, tr.elevator, tr.thrust)
    assert np.array_equal(tr2.x0, tr.x0)
    assert isinstance(tr, public.TrimResult)
    p = m.evaluate(m.theta0, tr.x0, tr.signals)
    assert max(abs(p["udot"][0]), abs(p["wdot"][0]), abs(p["qdot"][0])) < 1e-8
    assert p["alpha"][0] == pytest.approx(tr.alpha, abs=1e-12)


@pytest.mark.parametrize("terms, params, message", [
    ({"CL": {"basic": "0.1"}}, None, "candidate 'c1': term 'CL.basic' already exists"),
    ({"CD": {"sb": "dCD_sb*nosuch"}}, {"dCD_sb": 0.0}, r"candidate 'c1': \[aero.CD\] sb: unknown name 'nosuch'"),
    ({"CQ": {"x": "1"}}, None, "candidate 'c1': 'CQ' is not a coefficient, definition, state or output"),
    ({"ax_s": {"x": "1"}}, None, "candidate 'c1': term 'x' of 'ax_s': output 'ax_s' is a sensor table"),
    ({"CD": {"sb": "dCD_sb*dsb"}}, {"CL0": 0.1}, "candidate 'c1': parameter 'CL0' already exists"),
    ({"CD": {"sb": "dCD_sb*dsb"}}, {"dCD_sb": {"value": 2.0, "upper": 1.0}},
     r"candidate 'c1': \[parameters\] dCD_sb: value 2.0 outside bounds"),
    ({"CD": {"sb": 3}}, {"CD0": 0.1}, "parameter 'CD0' already exists"),
    ({"CD": "dCD*dsb"}, None, "terms of 'CD': expected a table"),
])
def test_with_terms_errors_name_the_candidate_and_the_term(terms, params, message):
    with pytest.raises(TsidError, match=message):
        aircraft().with_terms(terms, params, candidate="c1")


# -- with_terms: state-space ---------------------------------------------------------------------
POINT = """
kind = "state-space"
inputs = ["de", "qbar", "v_tas"]
[constants]
S = 30.0
c = 2.0
m = 5000.0
Iyy = 3.0e4
[definitions]
CN = "CN0 + CN_alpha*alpha + CN_de*de"
Cm = "Cm0 + Cm_alpha*alpha + Cm_q*q*c/(2*v_tas) + Cm_de*de"
[states]
alpha = "q - qbar*S*CN/(m*v_tas)"
q = "qbar*S*c*Cm/Iyy"
[outputs]
alpha = "alpha"
q = "q"
az = "-qbar*S*CN/m"
[parameters]
CN0 = 0.3
CN_alpha = 5.0
CN_de = 0.4
Cm0 = 0.02
Cm_alpha = -0.8
Cm_q = -12.0
Cm_de = -1.1
"""


def point_segment():
    t = np.arange(0, 8.0, 0.02)
    return {"t": t, "de": 0.02 * np.sin(1.7 * t) + 0.01 * np.sin(3.1 * t), "qbar": np.full(t.size, 3000.0),
            "v_tas": np.full(t.size, 70.0), "dsb": np.clip(t - 3.0, 0.0, 1.0), "alpha": np.full(t.size, 0.01),
            "q": np.zeros(t.size)}


def test_state_space_terms_on_a_definition_a_state_and_an_output():
    m = model_from_text(POINT, "point.toml")
    new = m.with_terms({"CN": {"CN_sb": "dCN_sb*dsb"}, "Cm": {"Cm_sb": "dCm_sb*dsb"}},
                       {"dCN_sb": 0.0, "dCm_sb": 0.0}, signals=["dsb"], candidate="sb")
    seg = point_segment()
    base = m.simulate(m.theta0, m.prepare([seg]))
    zero = new.simulate(np.r_[m.theta0, 0.0, 0.0], new.prepare([seg]))
    np.testing.assert_allclose(zero.y, base.y, rtol=1e-12, atol=1e-15)
    # a nonzero term equals the same term written into the file by hand
    by_hand = model_from_text(POINT.replace('de*de"\nCm', 'de*de + dCN_sb*dsb"\nCm').replace(
        "Cm_de*de\"", "Cm_de*de + dCm_sb*dsb\"").replace("Cm_de = -1.1", "Cm_de = -1.1\ndCN_sb = 0.0\ndCm_sb = 0.0"))
    theta = np.r_[m.theta0, 0.05, -0.02]
    got = new.simulate(theta, new.prepare([seg]))
    want = by_hand.simulate(theta, by_hand.prepare([seg]))
    np.testing.assert_allclose(got.y, want.y, rtol=1e-12, atol=1e-15)
    assert np.abs(got.y - base.y).max() > 1e-3
    np.testing.assert_allclose(got.definitions["CN_sb"][0, 0], 0.05 * seg["dsb"], rtol=1e-14)
    # a state equation and an output: the bare name 'q' is both, so it is written qualified
    with pytest.raises(TsidError, match=r"'q' is both in \[states\] and in \[outputs\]: write 'states.q'"):
        m.with_terms({"q": {"q_gust": "0.0"}})
    q2 = m.with_terms({"states.q": {"q_bias": "qb"}, "az": {"az_bias": "azb"}}, {"qb": 0.001, "azb": 0.2})
    p0 = m.evaluate(m.theta0, [0.02, 0.01], [0.01, 3000.0, 70.0])
    p1 = q2.evaluate(np.r_[m.theta0, 0.001, 0.2], [0.02, 0.01], [0.01, 3000.0, 70.0])
    assert p1.xdot[0, 1] - p0.xdot[0, 1] == pytest.approx(0.001, rel=1e-9)
    assert p1.xdot[0, 0] == p0.xdot[0, 0]
    assert p1.output("az")[0] - p0.output("az")[0] == pytest.approx(0.2, rel=1e-12)
    assert p1.output("q")[0] == p0.output("q")[0]


def test_equation_error_reads_the_measured_table_of_the_spec():
    text = POINT.replace("[parameters]", '[estimation]\nmeasured = { alpha = "alpha_vane" }\n\n[parameters]')
    m = model_from_text(text)
    assert m.spec.estimation["measured"] == {"alpha": "alpha_vane"}
    assert model_from_text(POINT).spec.estimation == {"measured": {}}
    for bad, message in (("measured = { beta = \"x\" }", "'beta' is not a state"),
                         ("measured = 3", "expected a table state")):
        with pytest.raises(TsidError, match=message):
            model_from_text(POINT.replace("[parameters]", f"[estimation]\n{bad}\n\n[parameters]"))
    from tsid_cli.estimation.equation_error import start_values

    seg = point_segment()
    sim = m.simulate(m.theta0, m.prepare([seg]))
    meas = dict(seg, alpha_vane=sim.y[0, 0, :, 0], q=sim.y[0, 0, :, 1])
    meas.pop("alpha")
    data = m.prepare([meas])
    rough = m.theta0 * 1.3
    est, _ = start_values(m, [meas], data, rough, m.free)
    # qdot is the Savitzky-Golay derivative of q, alphadot that of alpha_vane: close, not exact
    assert np.abs(est[3:] / m.theta0[3:] - 1).max() < 0.02


def test_the_public_names():
    assert set(public.__all__) >= {"Model", "Point", "SimResult", "TrimResult", "Parameter", "Prepared", "Spec",
                                   "load_model", "model_from_text"}
    assert all(hasattr(public, n) for n in public.__all__)
