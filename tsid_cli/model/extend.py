"""A model with added terms: `with_terms(model, terms, parameters, definitions, signals, candidate)`.

The model file's TOML (`Spec.source`) is read as tables, the additions are written into them, and
the result is written back as TOML text (`dumps`) and compiled: the new model's `spec.source` is a
valid model file (workers rebuild models from it; comments of the original are not kept).
- `terms` {target: {term: expression}}. Aircraft kind, target a coefficient (`CL CD CY Cl Cm Cn`,
  or `CX CY CZ` with body axes): the term joins `[aero.<coef>]` and is read as `<coef>.<term>`.
  Any kind, target a definition, a state equation or an output (`definitions.CN`, `states.q`,
  `outputs.q` when the bare name is taken by more than one): the term becomes a definition named
  `term` and the target's expression `(<expression>) + term`.
- `parameters` {name: value or {value, free, lower, upper, unit, description}} (or `Parameter`s),
  after the model's own: the new theta is the old theta followed by the added values.
- `definitions` {name: expression}; `signals`: data channels to declare (`signals = [...]`).
Aircraft kind: a target `mass.<key>` (`mass.xcg`, `mass.iyy`, ...) adds to a [mass] entry.
Errors are one-line TsidErrors labelled `<model file> + candidate '<candidate>'`, naming the term.

`with_values(model, values, std, identified)`: the model file with parameter values replaced,
their standard deviations written as `std` and an `[identified]` table (docs/models.md).
`dumps(doc)` writes a table as TOML text (public as `tsid_cli.model.toml_text`).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import asdict

from ..errors import TsidError
from .spec import Parameter

BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
INLINE_MAX = 160          # characters of an inline table that is still written inline
TARGET_TABLES = ("definitions", "states", "outputs", "mass")
MASS_DEFAULTS = {"xcg": 0.0, "ycg": 0.0, "zcg": 0.0, "ixz": 0.0}   # [mass] keys a file may leave out


def with_terms(model, terms: dict, parameters: dict | None = None, definitions: dict | None = None,
               signals: list[str] | None = None, candidate: str = "candidate"):
    """The model with the additions of the module doc, compiled (a new `Model`)."""
    from .core import model_from_text

    spec = model.spec
    if not isinstance(candidate, str) or not candidate:
        raise TsidError(f"{spec.path}: a candidate needs a name, got {candidate!r}")
    label = f"{spec.path} + candidate '{candidate}'"

    def fail(msg: str):
        raise TsidError(f"{label}: {msg}")

    doc = tomllib.loads(spec.source)
    for target, added in _table(terms, "terms", fail).items():
        if not isinstance(added, dict) or not added:
            fail(f"terms of '{target}': expected a table term = \"expression\"")
        for term, expr in added.items():
            if not isinstance(term, str) or not isinstance(expr, str | int | float) or isinstance(expr, bool):
                fail(f"term '{term}' of '{target}': expected an expression string, got {expr!r}")
            _add_term(doc, spec, target, term, expr, fail)
    params = doc.setdefault("parameters", {})
    for name, p in _table(parameters, "parameters", fail).items():
        if name in params:
            fail(f"parameter '{name}' already exists")
        params[name] = _parameter(name, p, fail)
    defs = doc.setdefault("definitions", {})
    for name, expr in _table(definitions, "definitions", fail).items():
        if name in defs:
            fail(f"definition '{name}' already exists")
        defs[name] = expr
    if signals is not None:
        if not (isinstance(signals, list | tuple) and all(isinstance(s, str) for s in signals)):
            fail(f"signals: expected a list of channel names, got {signals!r}")
        doc["signals"] = list(dict.fromkeys([*doc.get("signals", []), *signals]))
    return model_from_text(dumps(doc), label)


def _table(x, what: str, fail) -> dict:
    if x is None:
        return {}
    if not isinstance(x, dict):
        fail(f"{what}: expected a table (dict), got {type(x).__name__}")
    return x


def _add_term(doc: dict, spec, target: str, term: str, expr, fail) -> None:
    if spec.kind == "aircraft" and target in spec.aircraft.aero:
        aero = doc["aero"]
        cur = aero.get(target)
        cur = {} if cur is None else (dict(cur) if isinstance(cur, dict) else {target: cur})
        if term in cur:
            fail(f"term '{target}.{term}' already exists")
        cur[term] = expr
        aero[target] = cur
        return
    table, key = _target(doc, target, spec.kind, fail)
    orig = doc[table][key]
    if isinstance(orig, dict):
        fail(f"term '{term}' of '{target}': output '{key}' is a sensor table, not an expression")
    if isinstance(orig, bool) or not isinstance(orig, str | int | float):
        fail(f"term '{term}' of '{target}': '{key}' is not an expression")
    defs = doc.setdefault("definitions", {})
    if term in defs:
        fail(f"term '{term}' of '{target}': a definition '{term}' already exists")
    defs[term] = expr
    doc[table][key] = f"({orig}) + {term}"


def _target(doc: dict, target: str, kind: str, fail) -> tuple[str, str]:
    if not isinstance(target, str):
        fail(f"term target {target!r}: expected a name")
    if "." in target:
        table, key = target.split(".", 1)
        if table == "mass" and kind == "aircraft" and key in MASS_DEFAULTS and key not in doc.get("mass", {}):
            doc["mass"][key] = MASS_DEFAULTS[key]
        if table not in TARGET_TABLES or key not in doc.get(table, {}):
            fail(f"'{target}' is not a definition, state or output ({', '.join(t + '.<name>' for t in TARGET_TABLES)})")
        return table, key
    found = [t for t in TARGET_TABLES if t != "mass" and target in doc.get(t, {})]
    if not found:
        what = "coefficient, definition, state or output" if kind == "aircraft" else "definition, state or output"
        fail(f"'{target}' is not a {what} of the model")
    if len(found) > 1:
        fail(f"'{target}' is both in [{found[0]}] and in [{found[1]}]: write '{found[0]}.{target}' or "
             f"'{found[1]}.{target}'")
    return found[0], target


def with_values(model, values: dict | None = None, std: dict | None = None, identified: dict | None = None,
                references: dict | None = None):
    """The model with parameter `values` {name: number} replaced, `std` {name: sigma in the
    parameter's unit} written into each parameter's table, `identified` as the [identified]
    table (replacing one already there) and the shared [references] in `references` {name:
    number} fixed to those values, compiled (a new `Model`; `spec.source` is the file)."""
    from .core import model_from_text

    spec = model.spec
    label = f"{spec.path} (identified)"
    doc = tomllib.loads(spec.source)
    params = doc.setdefault("parameters", {})
    for what, given in (("values", values), ("std", std)):
        for name, v in (given or {}).items():
            if name not in params:
                raise TsidError(f"{label}: {what}: '{name}' is not a parameter")
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                continue
            entry = params[name] if isinstance(params[name], dict) else {"value": params[name]}
            entry["value" if what == "values" else "std"] = float(v)
            params[name] = entry
    refs = doc.get("references", {})
    for name, v in (references or {}).items():
        if name not in refs:
            raise TsidError(f"{label}: references: '{name}' is not a reference")
        entry = refs[name] if isinstance(refs[name], dict) else {"column": refs[name]}
        refs[name] = {**entry, "shared": True, "value": float(v)}
    if identified is not None:
        doc.pop("identified", None)
        doc["identified"] = identified
    return model_from_text(dumps(doc), spec.path)


def correlation_table(names: list[str], cov) -> dict:
    """[identified.correlation] of parameters `names` from their covariance [n, n]: the
    correlation matrix rounded to 4 decimals (what the model file shows)."""
    import numpy as np

    c = np.nan_to_num(np.asarray(cov, float))
    sd = np.sqrt(np.maximum(np.diag(c), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(np.outer(sd, sd) > 0, c / np.outer(sd, sd), 0.0)
    np.fill_diagonal(r, 1.0)
    return {"parameters": list(names), "matrix": [[round(float(x), 4) for x in row] for row in np.clip(r, -1, 1)]}


def calibration_table(names: list[str], errors: list[str], jacobian, sigma) -> dict:
    """[identified.calibration] of parameters `names`: how each moves per unit of each sensor or
    channel error it was propagated from (d parameter / d error [n, n_e]) and each error's sigma
    [n_e] (which tells one calibration's errors from another's of the same name), 6 significant
    digits, so a fit on this model that shares those errors can carry them jointly
    (increment-identify)."""
    import numpy as np

    j = np.nan_to_num(np.asarray(jacobian, float))
    return {"parameters": list(names), "errors": list(errors),
            "sigma": [float(f"{x:.6g}") for x in np.asarray(sigma, float)],
            "jacobian": [[float(f"{x:.6g}") for x in row] for row in j]}


def _parameter(name: str, p, fail):
    if isinstance(p, Parameter):
        entry = {k: v for k, v in asdict(p).items() if k != "name"}
        for k in ("lower", "upper"):
            if not math.isfinite(entry[k]):
                del entry[k]
        if not math.isfinite(entry["std"]):
            del entry["std"]
        return {k: v for k, v in entry.items() if v != ""}
    if isinstance(p, dict):
        return dict(p)
    if isinstance(p, int | float) and not isinstance(p, bool):
        return float(p)
    fail(f"parameter '{name}': expected a value or a table {{value, free, lower, upper, unit, description}}, "
         f"got {p!r}")


# -- TOML text -------------------------------------------------------------------------------------
def dumps(doc: dict) -> str:
    """TOML text of a table of str, int, float, bool, lists and tables (what tomllib gives for a
    model file); key order is kept inside every table (top level: values before tables)."""
    lines: list[str] = []
    top = sorted(doc.items(), key=lambda kv: _is_section(kv[1]))
    _write(dict(top), [], lines)
    return "\n".join(lines).strip("\n") + "\n"


def _is_section(v) -> bool:
    return isinstance(v, dict) or (isinstance(v, list) and bool(v) and all(isinstance(e, dict) for e in v))


def _write(tab: dict, path: list[str], lines: list[str]) -> None:
    items = list(tab.items())
    j = len(items)
    while j > 0 and _is_section(items[j - 1][1]):
        j -= 1
    head, tail = items[:j], items[j:]
    if path and all(isinstance(v, dict) and _flat(v) and len(_value(v)) <= INLINE_MAX for _, v in tail):
        head, tail = items, []
    for k, v in head:
        lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in tail:
        sub = path + [k]
        name = ".".join(_key(p) for p in sub)
        if isinstance(v, dict):
            lines += ["", f"[{name}]"]
            _write(v, sub, lines)
        else:
            for e in v:
                lines += ["", f"[[{name}]]"]
                _write(e, sub, lines)


def _flat(d: dict) -> bool:
    return not any(_is_section(v) for v in d.values())


def _key(k: str) -> str:
    return k if BARE_KEY.match(k) else _string(k)


def _string(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(e) for e in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }" if v else "{}"
    raise TsidError(f"cannot write {type(v).__name__} value {v!r} as TOML in a model file")
