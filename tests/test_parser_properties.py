"""Property-based tests of the two parsers around the expression language (tests/test_expr.py
has those of `common.expr.parse`, the model files' one): channel-map `expr` channels
(io/channelmap.parse_map) and `--where` filters (segment/select.where, which first replaces
quoted strings by a lexer pass).

For any text: a parse either succeeds (a channel map whose derived channels evaluate to arrays
of the right length; a boolean mask of the table's length) or raises the documented
`TsidError`, whose one line starts with the file and channel or with `--where "..."`; never
another exception, never a code execution. Texts far beyond the length limits (repeated hostile
fragments) are answered within a deadline: the checks before Python's parser are linear in the
length (benchmarks/expr.py prints the time per character for the three parsers).
"""

from __future__ import annotations

import json
from datetime import timedelta
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_expr import no_code_execution

from tsid_cli.errors import TsidError
from tsid_cli.io.channelmap import evaluate, parse_map
from tsid_cli.segment.select import where

MAP_PATH = Path("maps/test.toml")
COLUMNS = {
    "flight": np.array(["f1", "f1", "f2", "f3"]),
    "kind": np.array(["elevator_3211", "doublet", "elevator_3211", "steady"]),
    "t0": np.array([0.0, 10.0, 20.0, 30.0]),
    "duration": np.array([12.5, 4.0, 30.0, 0.0]),
    "flap_deg": np.array([0.0, 0.0, 20.0, 40.0]),
}
_TOKENS = ["q", "de", "alpha", "t", "alpha_dot", "flight", "kind", "t0", "duration", "flap_deg", "nope",
           "'elevator_3211'", "'f1'", "'f9'", '"doublet"', "'''x'''", "'a\\'b'", "f'{q}'", "b'x'",
           "0", "1", "2.5", "1e308", "1e400", "9" * 40, "-", "+", "*", "/", "**", "%", "//", "(", ")", "[", "]",
           ",", ".", ":", ";", "==", "!=", "<", ">=", " and ", " or ", "not ", " if ", " else ", " is ", " in ",
           "sin(", "atan2(", "min(", "max(", "clip(", "where(", "table(", "delay(", "lambda", "__import__",
           "__class__", "os", "eval(", "#", "\\", "\n", "\t", " ", "\x00", "\u00e9", "{", "}", "@", "~", "&"]
TEXT = st.one_of(st.text(max_size=50), st.lists(st.sampled_from(_TOKENS), max_size=30).map("".join))
_HOSTILE = ["-", "+", "not ", "(", ")", "q+", "1e400", "9" * 30, "10**", "min(q,", "q and ", "q if q else ",
            "sin(", ",", "**", "'x' == ", "flight == 'f1' or ", "'", '"', "0" * 50, " ", "\n", "t0*"]
LONG = st.tuples(st.lists(st.tuples(st.sampled_from(_HOSTILE), st.integers(1, 30000)), min_size=1, max_size=3),
                 st.sampled_from(["", "q", "1", ")" * 300, " > 0", "'"]))


def channel_map(expr) -> dict:
    return {"map": {"sample_rate_hz": 10.0}, "channels": {
        "t": {"source": "time", "unit": "s"}, "q": {"source": "Q", "unit": "deg/s"},
        "de": {"source": "DE", "unit": "deg"}, "alpha": {"source": "A", "unit": "deg"},
        "alpha_dot": {"expr": expr, "unit": "rad/s"}}}


def check_map(expr) -> None:
    """parse_map refuses with a TsidError naming the file (and the channel, for a bad expr) or
    gives a derived channel that evaluates to one value per sample."""
    try:
        cmap = parse_map(channel_map(expr), MAP_PATH)
    except TsidError as err:
        assert str(err).startswith(f"{MAP_PATH}: ") and "\n" not in str(err), str(err)
        return
    signals = {"t": np.arange(5.0), "q": np.linspace(-1, 1, 5), "de": np.full(5, 0.1), "alpha": np.linspace(0, .2, 5)}
    derived = cmap.channel("alpha_dot")
    with np.errstate(all="ignore"):
        out = np.broadcast_to(np.asarray(evaluate(derived.tree, signals), dtype=float), (5,))
    assert out.shape == (5,)


def check_where(text: str) -> None:
    """where() refuses with a TsidError starting with the filter, or gives a boolean mask."""
    try:
        mask = where(COLUMNS, text)
    except TsidError as err:
        assert str(err).startswith("--where ") and "\n" not in str(err), str(err)
        return
    assert mask.dtype == bool and mask.shape == (4,)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(expr=TEXT)
def test_channel_map_expr_raises_only_tsiderror_and_never_executes(expr):
    with no_code_execution():
        check_map(expr)


@settings(max_examples=100, deadline=None)
@given(value=st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.lists(st.integers(), max_size=3),
                       st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)))
def test_channel_map_expr_of_any_toml_value(value):
    if value is not None:
        check_map(value)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=TEXT)
def test_where_raises_only_tsiderror_and_never_executes(text):
    with no_code_execution():
        check_where(text)


@settings(max_examples=40, deadline=timedelta(milliseconds=800), suppress_health_check=[HealthCheck.too_slow])
@given(long=LONG)
def test_long_hostile_channel_map_expr_is_answered_in_bounded_time(long):
    parts, tail = long
    check_map("".join(frag * n for frag, n in parts)[:60000] + tail)


@settings(max_examples=40, deadline=timedelta(milliseconds=800), suppress_health_check=[HealthCheck.too_slow])
@given(long=LONG)
def test_long_hostile_where_is_answered_in_bounded_time(long):
    parts, tail = long
    check_where("".join(frag * n for frag, n in parts)[:60000] + tail)


def test_where_examples_select_what_they_say():
    assert where(COLUMNS, "kind == 'elevator_3211' and flap_deg == 0").tolist() == [True, False, False, False]
    assert where(COLUMNS, "flight != 'f1' or duration > 10").tolist() == [True, False, True, True]
    assert where(COLUMNS, "t0 >= 10 and t0 < 30").tolist() == [False, True, True, False]


def test_channel_map_expr_examples():
    cmap = parse_map(channel_map("q * 2 + atan2(de, 1)"), MAP_PATH)
    signals = {"q": np.array([1.0, 2.0]), "de": np.array([0.0, 1.0])}
    assert np.allclose(evaluate(cmap.channel("alpha_dot").tree, signals), [2.0, 4.0 + np.arctan2(1.0, 1.0)])
    for expr, fragment in (("1" + "0" * 400, "too large"), ("+".join(["q"] * 9000), "more than 1000 operators"),
                           ("-" * 19000 + "q", "more than 1000 operators"), ("q.__class__", "attribute access")):
        try:
            parse_map(channel_map(expr), MAP_PATH)
        except TsidError as err:
            assert str(err).startswith(f"{MAP_PATH}: [channels.alpha_dot] expr") and fragment in str(err), str(err)
        else:
            raise AssertionError(f"{json.dumps(expr[:40])} parsed")
