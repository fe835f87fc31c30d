"""Safe expression compiler and model-file validation: correct values, clear refusals."""

from __future__ import annotations

import ast
import builtins
import contextlib
from datetime import timedelta

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tsid_cli.common.expr import Table, build, names, parse, walk
from tsid_cli.errors import TsidError
from tsid_cli.model import model_from_text

W = "model.toml: [states] q"


def ev(text, **vals):
    node = parse(text, W)
    slot = {k: i for i, k in enumerate(vals)}
    with np.errstate(all="ignore"):
        return build(node, slot, {"cl": Table("cl", [0, 1, 2], [0, 10, 40]),
                                  "t2": Table("t2", [0, 1], [0, 2], [[0, 2], [10, 12]])})(list(vals.values()))


def test_arithmetic_and_functions_match_numpy():
    a = np.linspace(-2, 2, 7)
    b = np.linspace(0.5, 3, 7)
    assert np.allclose(ev("a*b + a/b - b**2 + -a", a=a, b=b), a * b + a / b - b**2 - a)
    assert np.allclose(ev("atan2(a, b) + hypot(a, b) + sqrt(b) + exp(a) + log(b)", a=a, b=b),
                       np.arctan2(a, b) + np.hypot(a, b) + np.sqrt(b) + np.exp(a) + np.log(b))
    assert np.allclose(ev("min(a, b, 0.1) + max(a, -b)", a=a, b=b),
                       np.minimum(np.minimum(a, b), 0.1) + np.maximum(a, -b))
    assert np.allclose(ev("clip(a, -1, 1) + sign(a) + abs(a) + tanh(a)", a=a),
                       np.clip(a, -1, 1) + np.sign(a) + abs(a) + np.tanh(a))
    assert np.allclose(ev("a**3 + b**0.5 + 2*pi", a=a, b=b), a**3 + np.sqrt(b) + 2 * np.pi)


def test_comparisons_logic_and_conditionals_give_floats():
    a = np.array([-1.0, 0.0, 0.5, 2.0])
    assert ev("a > 0", a=a).tolist() == [0, 0, 1, 1]
    assert ev("0 < a < 1", a=a).tolist() == [0, 0, 1, 0]
    assert ev("not (a >= 0.5) or a == -1", a=a).tolist() == [1, 1, 0, 0]
    assert ev("-(a > 0)", a=a).tolist() == [0, 0, -1, -1]
    assert ev("where(a > 0, a, 10)", a=a).tolist() == [10, 10, 0.5, 2]
    assert ev("a if a > 0 else -5", a=a).tolist() == [-5, -5, 0.5, 2]
    assert ev("a in (0, 2, 7)", a=a).tolist() == [0, 1, 0, 1]
    assert ev("a not in (0, 2)", a=a).tolist() == [1, 0, 1, 0]
    for bad, msg in (("a in b", "parenthesised list"), ("a in ()", "parenthesised list"),
                     ("0 < a in (1, 2)", "cannot be chained")):
        with pytest.raises(TsidError, match=msg):
            parse(bad, W)


def test_tables_interpolate_and_clamp():
    x = np.array([-1.0, 0.5, 1.5, 3.0])
    assert np.allclose(ev('table("cl", x)', x=x), [0, 5, 25, 40])
    assert np.allclose(ev('table("t2", x, y)', x=np.array([0.5, 2.0, -1.0]), y=np.array([1.0, 2.0, 0.0])),
                       [0.5 * 1 + 0.5 * 11, 12, 0])


def test_numerical_faults_give_nan_not_exceptions():
    out = ev("log(a) + 1/a + sqrt(a) + a**0.3", a=np.array([-1.0, 0.0]))
    assert not np.isfinite(out).any()


BRIEF = 'model.toml: [states] q = "M_a * alpha.__class__": attribute access \'.__class__\' is not allowed'


@pytest.mark.parametrize("text, fragment", [
    ("M_a * alpha.__class__", "attribute access '.__class__' is not allowed"),
    ("__import__('os')", "name '__import__' is not allowed"),
    ("__import__('os').system('ls')", "attribute access '.system'"),
    ("().__class__.__bases__[0]", "subscript"),
    ("().__class__", "attribute access '.__class__'"),
    ("open('/etc/passwd')", "call of 'open' is not allowed"),
    ("eval('1')", "call of 'eval' is not allowed"),
    ("exec('x=1')", "call of 'exec' is not allowed"),
    ("lambda: 1", "lambda"),
    ("[x for x in y]", "comprehension"),
    ("a[0]", "subscript"),
    ("f'{a}'", "f-string"),
    ("(x := 1)", "assignment"),
    ("a // b", "operator '//'"),
    ("a % b", "operator '%'"),
    ("a @ b", "operator '@'"),
    ("~a", "operator '~'"),
    ("a is b", "comparison 'is'"),
    ("'text'", "string"),
    ("1j", "numbers only"),
    ("sin(x=1)", "keyword"),
    ("sin(*a)", "starred"),
    ("sin(a, b)", "sin() takes 1 argument, got 2"),
    ("clip(a)", "clip() takes 3 arguments, got 1"),
    ("table(alpha, beta)", "table name as a string"),
    ("delay(delay(a, 1), 1)", "delay() may not contain another delay()"),
    ("sin", "function 'sin' used without calling it"),
    ("import os", "syntax error"),
    ("a = 1", "syntax error"),
    ("", "empty expression"),
    ("(" * 500 + "1" + ")" * 500, "too many nested parentheses"),
    ("-" * 1000 + "1", "nested too deeply"),
    ("1" + "0" * 400, "is too large (not a finite float)"),
    ("1" + "0" * 20000, "expression longer than 20000 characters"),
    ("x * 1" + "0" * 5000, "a number with more than 1000 digits"),
    ("-" * 19000 + "1", "more than 1000 operators (19000); split it into definitions"),
    ("+".join(["x"] * 9000), "more than 1000 operators (8999)"),
    ("+".join(["x"] * 600), "nested too deeply (more than 400 levels)"),
    ("min(" + ", ".join(["x"] * 600) + ")", "nested too deeply (more than 400 levels)"),
    ("a * 1e400", "number '1e400' is too large"),
    ("10**10**10 * 0", "a constant part of the expression is not finite (inf)"),
    ("x + 1 / (2 - 2)", "a constant part of the expression is not finite"),
    ("\x00", "null bytes"),
])
def test_hostile_expressions_are_refused_with_a_clear_message(text, fragment):
    with pytest.raises(TsidError) as err:
        parse(text, W)
    msg = str(err.value)
    assert msg.startswith(f'{W} = "')
    assert fragment in msg
    assert "\n" not in msg


def test_a_number_that_toml_read_as_inf_is_refused():
    with pytest.raises(TsidError, match=r"^model.toml: \[states\] q: inf is not a finite number"):
        parse(float("inf"), W)
    assert parse(2, W).value == 2.0


_HOSTILE = ["-", "+", "not ", "(", ")", "x+", "1e400", "9" * 30, "10**", "min(x,", "x and ", "a if b else ",
            "sin(", ",", "**", "[", "0" * 50, " ", "_", "x*"]


@settings(max_examples=120, deadline=timedelta(milliseconds=400), suppress_health_check=[HealthCheck.too_slow])
@given(parts=st.lists(st.tuples(st.sampled_from(_HOSTILE), st.integers(1, 20000)), min_size=1, max_size=3),
       tail=st.sampled_from(["", "x", "1", ")" * 300]))
def test_long_hostile_inputs_are_refused_in_bounded_time(parts, tail):
    """Repeated fragments up to a few times the length limit: a tree or a TsidError, each within
    the deadline (parse time is linear in the length: no quadratic scan, no deep recursion)."""
    text = "".join(frag * n for frag, n in parts)[: 3 * 20000] + tail
    try:
        parse(text, W)
    except TsidError as err:
        assert str(err).startswith(W) and "\n" not in str(err)


def test_brief_example_message_is_exact():
    with pytest.raises(TsidError) as err:
        parse("M_a * alpha.__class__", W)
    assert str(err.value) == BRIEF


_ALPHABET = st.sampled_from(list("abxyz0123456789.+-*/%()[]{}<>=!,:;'\"_ \t\n@~^&|#\\") + [
    "__", "import", "lambda", "sin(", "table(", "delay(", "where(", "**", "__class__", "os", "eval(",
    "exec(", "open(", "not ", " and ", " or ", " if ", " else ", "1e308", "yield", "await", "pi",
])


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=st.one_of(st.text(max_size=60), st.lists(_ALPHABET, max_size=25).map("".join)))
def test_random_and_hostile_strings_raise_only_tsiderror_and_never_execute(text):
    with no_code_execution():
        try:
            node = parse(text, W)
        except TsidError as err:
            assert str(err).startswith(W)
            return
        nodes = list(walk(node))
        if any(n.op == "delay" for n in nodes):
            return
        vals = {n: np.array([0.3, -1.2]) for n in names(node)}
        slot = {k: i for i, k in enumerate(vals)}
        tables = {n.value: Table(n.value, [0, 1], [0, 1]) if len(n.args) == 1 else
                  Table(n.value, [0, 1], [0, 1], [[0, 1], [1, 2]]) for n in nodes if n.op == "table"}
        with np.errstate(all="ignore"):
            out = build(node, slot, tables)(list(vals.values()))
    assert np.asarray(out, dtype=float).size in (1, 2)


@contextlib.contextmanager
def no_code_execution():
    """eval/exec forbidden and compile allowed only for AST-only parsing."""
    saved = builtins.eval, builtins.exec, builtins.compile
    real_compile = builtins.compile

    def no(*a, **k):
        raise AssertionError("eval/exec called on user text")

    def ast_only(source, filename, mode, flags=0, *a, **k):
        assert flags & ast.PyCF_ONLY_AST, "compile() to code called on user text"
        return real_compile(source, filename, mode, flags, *a, **k)

    builtins.eval, builtins.exec, builtins.compile = no, no, ast_only
    try:
        yield
    finally:
        builtins.eval, builtins.exec, builtins.compile = saved


# ---------------------------------------------------------------------------------------------
# model-file validation

BASE = """
kind = "state-space"
inputs = ["de"]
[states]
q = "Mq*q + Mde*de"
[outputs]
q = "q"
[parameters]
Mq = -1.0
Mde = -2.0
"""


def bad(text: str, fragment: str):
    with pytest.raises(TsidError) as err:
        model_from_text(text)
    assert fragment in str(err.value), str(err.value)
    assert str(err.value).startswith("model.toml: ")


def test_valid_model_loads():
    m = model_from_text(BASE)
    assert m.param_names == ["Mq", "Mde"] and m.states == ["q"] and m.signals == ["de"]


@pytest.mark.parametrize("change, fragment", [
    (('"Mq*q + Mde*de"', '"Mq*q + Mde*dee"'), "[states] q: unknown name 'dee'"),
    (('"Mq*q + Mde*de"', '"M_a * alpha.__class__"'), BRIEF.removeprefix("model.toml: ")),
    (("Mde = -2.0", "Mde = -2.0\nq = 1.0"), "name 'q' is already defined in [states]"),
    (('kind = "state-space"', 'kind = "statespace"'), "kind = 'statespace'"),
    (("[states]", "[options]\nmethod = \"rk5\"\n[states]"), "[options] method = 'rk5'"),
    (("Mq = -1.0", 'Mq = { value = -1.0, lower = 0.0 }'), "[parameters] Mq: value -1.0 outside bounds"),
    (("Mq = -1.0", 'Mq = { value = -1.0, lower = 0.0, fre = true }'), "unknown key 'fre'"),
    (("[outputs]", "[definitions]\na = \"b + 1\"\nb = \"a * 2\"\n[outputs]"), "circular definitions"),
    (('q = "q"', 'q = "table(\\"nope\\", q)"'), "table 'nope' is not defined"),
    (('q = "Mq*q + Mde*de"', 'q = "delay(q, q)"'), "delay time may use parameters, constants, inputs and signals only"),
    (("[states]", "[initial]\nzz = 1.0\n[states]"), "[initial] zz: not a state"),
    (("Mde = -2.0", "Mde = -2.0\n[geometry]\nS = 1.0"), "unknown top-level key 'geometry' (aircraft kind only)"),
    (("[outputs]", "[outputs\n"), "not valid TOML"),
])
def test_model_file_errors_name_file_table_key_and_token(change, fragment):
    old, new = change
    assert old in BASE
    bad(BASE.replace(old, new, 1), fragment)


def test_tables_in_a_model_file():
    m = model_from_text("""
kind = "state-space"
inputs = ["u", "w"]
[options]
initial_state = "given"
[initial]
x = 0.0
[tables.one]
x = [0.0, 1.0, 2.0]
y = [0.0, 10.0, 40.0]
[tables.two]
x = [0.0, 1.0]
y = [0.0, 2.0]
z = [[0.0, 2.0], [10.0, 12.0]]
[states]
x = "0"
[outputs]
a = "table('one', u)"
b = "table('two', u, w)"
""")
    u = np.linspace(-0.5, 2.5, 13)
    w = np.linspace(0.0, 2.0, 13)
    res = m.simulate(np.zeros((1, 0)), m.prepare([{"t": np.arange(13) * 0.1, "u": u, "w": w}]))
    assert np.allclose(res.y[0, 0, :, 0], np.interp(u, [0, 1, 2], [0, 10, 40]))
    uc, wc = np.clip(u, 0, 1), np.clip(w, 0, 2)
    assert np.allclose(res.y[0, 0, :, 1], 10 * uc + wc)
