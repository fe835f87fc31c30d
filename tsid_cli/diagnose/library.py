"""The candidate library: unmodelled effects as data (candidates.toml, shipped; extendable).

`load_library(extra=None) -> dict[name, Candidate]` reads the shipped `candidates.toml` (with
`importlib.resources`) and, when given, a user's file whose candidates are added or replace one
of the same name. Every key is checked once here; errors name the file, the candidate and the
key. A candidate holds: description; `signals` (canonical channels that must vary in the fit
data); `values` (numbers from the model or the data: `constant(NAME)`, `mean(CHANNEL)`,
`rise(CHANNEL)`, `drop(CHANNEL, EVENT)`, `dt()`); `model` (local name -> a model entry such as
`mass.xcg`); `parameters` (value, lower, upper: numbers or expressions of the values; free,
unit, description); `definitions`; `terms` {target: {term: expression}} with targets written
as `Model.with_terms` takes them, `A|B` for alternatives; `substitute` {signal: expression}
(the model reads the expression wherever it read the signal). Format: docs/diagnose.md.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from ..common.expr import names, parse
from ..errors import TsidError

NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
VALUE = re.compile(r"^\s*(constant|mean|rise|drop|dt)\s*\(\s*([A-Za-z0-9_]*)\s*(?:,\s*([A-Za-z0-9_]+)\s*)?\)\s*$")
KEYS = {"description", "signals", "values", "model", "parameters", "definitions", "terms", "substitute"}
PARAM_KEYS = {"value", "lower", "upper", "free", "unit", "description"}
MODEL_REFS = re.compile(r"^mass\.(mass|xcg|ycg|zcg|ixx|iyy|izz|ixz)$")


@dataclass
class Candidate:
    """One candidate effect as the library file states it (local names)."""

    name: str
    description: str
    signals: list[str]
    values: dict[str, tuple[str, str, str]]          # name -> (function, argument, event)
    model: dict[str, str]                            # local name -> model entry ("mass.xcg")
    parameters: dict[str, dict]
    definitions: dict[str, str]
    terms: dict[str, dict[str, str]]
    substitute: dict[str, str]
    source: str = ""
    local: set[str] = field(default_factory=set)     # every name the candidate defines


def load_library(extra: str | Path | None = None) -> dict[str, Candidate]:
    """The shipped candidates, plus (added or replacing by name) those of `extra`."""
    text = resources.files(__package__).joinpath("candidates.toml").read_text(encoding="utf-8")
    out = parse_library(text, "tsid_cli/diagnose/candidates.toml")
    if extra is not None:
        path = Path(extra)
        try:
            own = path.read_text(encoding="utf-8")
        except OSError as err:
            raise TsidError(f"{path}: cannot read candidate file ({err.strerror or err})") from None
        out.update(parse_library(own, str(path)))
    return out


def parse_library(text: str, label: str) -> dict[str, Candidate]:
    """Candidates of one file's text; every error names `label`, the candidate and the key."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise TsidError(f"{label}: TOML syntax error: {err}") from None
    extra = set(doc) - {"candidates"}
    if extra:
        raise TsidError(f"{label}: unknown top-level key '{sorted(extra)[0]}' (candidates are [candidates.<name>])")
    tab = doc.get("candidates", {})
    if not isinstance(tab, dict) or not tab:
        raise TsidError(f"{label}: no [candidates.<name>] table")
    return candidates_of(tab, label)


def candidates_of(tab: dict, label: str) -> dict[str, Candidate]:
    """Candidates of a parsed [candidates] table (a candidate file's, or an increments file's)."""
    if not isinstance(tab, dict):
        raise TsidError(f"{label}: [candidates] must be a table of [candidates.<name>] tables")
    return {name: _candidate(name, c, label) for name, c in tab.items()}


def _candidate(name: str, c, label: str) -> Candidate:
    where = f"{label}: [candidates.{name}]"

    def fail(msg: str):
        raise TsidError(f"{where} {msg}")

    if not NAME.match(name):
        fail("name: letters, digits and '_', starting with a letter")
    if not isinstance(c, dict):
        fail("must be a table")
    unknown = set(c) - KEYS
    if unknown:
        fail(f"unknown key '{sorted(unknown)[0]}' (keys: {', '.join(sorted(KEYS))})")
    if not isinstance(c.get("description", ""), str):
        fail("description: expected a string")
    signals = c.get("signals", [])
    if not (isinstance(signals, list) and all(isinstance(s, str) and NAME.match(s) for s in signals)):
        fail("signals: expected a list of channel names")
    values = {}
    for k, v in _table(c, "values", fail).items():
        m = VALUE.match(v) if isinstance(v, str) else None
        if not NAME.match(k) or m is None:
            fail(f"values.{k}: expected constant(NAME), mean(CHANNEL), rise(CHANNEL), drop(CHANNEL, EVENT) or dt()")
        fn, arg, event = m.group(1), m.group(2), m.group(3) or ""
        if (fn == "dt") != (arg == "") or (fn == "drop") != bool(event):
            takes = {"dt": "no argument", "drop": "CHANNEL, EVENT"}.get(fn, "one name")
            fail(f"values.{k}: '{v}': {fn}() takes {takes}")
        values[k] = (fn, arg, event)
    model = {}
    for k, v in _table(c, "model", fail).items():
        if not NAME.match(k) or not (isinstance(v, str) and MODEL_REFS.match(v)):
            fail(f"model.{k}: expected a model entry 'mass.<key>' (mass xcg ycg zcg ixx iyy izz ixz)")
        model[k] = v
    params = {}
    for k, p in _table(c, "parameters", fail).items():
        if not NAME.match(k):
            fail(f"parameters.{k}: not a valid name")
        p = p if isinstance(p, dict) else {"value": p}
        bad = set(p) - PARAM_KEYS
        if bad:
            fail(f"parameters.{k}: unknown key '{sorted(bad)[0]}' ({', '.join(sorted(PARAM_KEYS))})")
        if "value" not in p:
            fail(f"parameters.{k}: missing 'value'")
        for key in ("value", "lower", "upper"):
            if key in p:
                _number_or_expression(p[key], set(values), f"parameters.{k}.{key}", fail)
        if not isinstance(p.get("free", True), bool):
            fail(f"parameters.{k}.free: expected true or false")
        params[k] = dict(p)
    defs = {}
    for k, e in _table(c, "definitions", fail).items():
        if not NAME.match(k):
            fail(f"definitions.{k}: not a valid name")
        defs[k] = _expression(e, f"definitions.{k}", fail)
    terms = {}
    for target, added in _table(c, "terms", fail).items():
        if not isinstance(added, dict) or not added:
            fail(f"terms.{target}: expected a table term = \"expression\"")
        alts = target.split("|")
        if not all(re.match(r"^([A-Za-z]+\.)?[A-Za-z][A-Za-z0-9_]*$", a) for a in alts):
            fail(f"terms: target '{target}': expected a name, table.name, or alternatives A|B")
        terms[target] = {}
        for term, e in added.items():
            if not NAME.match(term):
                fail(f"terms.{target}.{term}: not a valid name")
            terms[target][term] = _expression(e, f"terms.{target}.{term}", fail)
    subst = {}
    for sig, e in _table(c, "substitute", fail).items():
        if not NAME.match(sig):
            fail(f"substitute.{sig}: not a valid name")
        subst[sig] = _expression(e, f"substitute.{sig}", fail)
    if not terms and not subst:
        fail("adds nothing: give terms or substitute")
    local = set(values) | set(model) | set(params) | set(defs)
    clash = [n for n in local if sum(n in g for g in (values, model, params, defs)) > 1]
    if clash:
        fail(f"'{clash[0]}' is defined twice (values, model, parameters, definitions)")
    return Candidate(name, c.get("description", ""), list(signals), values, model, params, defs, terms, subst,
                     label, local)


def _table(c: dict, key: str, fail) -> dict:
    v = c.get(key, {})
    if not isinstance(v, dict):
        fail(f"{key}: expected a table")
    return v


def _expression(e, where: str, fail) -> str:
    if not isinstance(e, str):
        fail(f"{where}: expected an expression string, got {e!r}")
    try:
        parse(e, where)
    except TsidError as err:
        fail(str(err))
    return e


def _number_or_expression(v, values: set[str], where: str, fail) -> None:
    if isinstance(v, bool):
        fail(f"{where}: expected a number or an expression of the values")
    if isinstance(v, int | float):
        return
    if not isinstance(v, str):
        fail(f"{where}: expected a number or an expression of the values")
    node = parse(v, where)
    unknown = sorted(n for n in names(node) if n not in values)
    if unknown:
        fail(f"{where}: '{unknown[0]}' is not one of the candidate's values ({', '.join(sorted(values)) or 'none'})")
