"""Config schemas as data, and the one validator of every stage table.

A schema is a dict of `Key`s, one per setting: its kind (bool, int, number, string, file,
choice, list, table, map), default, unit, allowed values, bounds, nested tables (`keys`) and
lists of tables (`items=Key("table", ...)`). `check(keys, table, where)` returns the table with
defaults filled in, or raises TsidError with one line naming `where` (the file and [table]), the
key (with its path: `fits[0]: 'tol'`) and what is wrong, e.g.
`pipelines/x/pipeline.toml: [point-identify] unknown key 'modle' (did you mean 'model'?)`.
`files(keys, table, base)` gives the same table with every file name made absolute against
`base`; `describe(key)` is the phrase the messages and the docs use.
"""

from __future__ import annotations

import difflib
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import TsidError


class _Sentinel:
    def __init__(self, name: str):
        self.name = name

    def __repr__(self) -> str:
        return self.name


UNSET = _Sentinel("UNSET")        # default: left out when absent (the stage's code decides)
REQUIRED = _Sentinel("REQUIRED")  # default: must be given

KINDS = ("bool", "int", "number", "string", "file", "choice", "list", "table", "map", "any")


@dataclass(frozen=True)
class Key:
    """One setting. `default` is filled in when the key is absent (UNSET: left out, REQUIRED: an
    error); numbers are bounded by gt/ge/lt/le; `items` is the schema of a list's entries,
    `keys` the fixed keys of a table, `values` the schema of a map's values (map keys from
    `choices` when given, described by `keys_are`); `any_of` accepts the first alternative that
    fits; `rule` returns a complaint (or None) about a value of the right kind; `says` replaces
    the generated description in messages; `what` names the kind of file."""

    kind: str
    default: Any = UNSET
    doc: str = ""
    unit: str = ""
    choices: tuple = ()
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    items: Key | None = None
    length: int | None = None
    nonempty: bool = False
    keys: dict[str, Key] | None = None
    values: Key | None = None
    keys_are: str = ""
    any_of: tuple[Key, ...] = ()
    rule: Callable[[Any], str | None] | None = None
    says: str = ""
    what: str = "file"

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown key kind {self.kind!r}")


def check(keys: dict[str, Key], table: Any, where: str = "", base: Path | str | None = None) -> dict[str, Any]:
    """The table checked against `keys`, with defaults filled in; with `base`, every file the
    table names must exist there (relative names are relative to `base`)."""
    if not isinstance(table, dict):
        raise TsidError(_line(where, "", "must be a table"))
    return _table(keys, table, where, "", None if base is None else Path(base), top=True)


def files(keys: dict[str, Key], table: dict[str, Any], base: Path | str) -> dict[str, Any]:
    """A checked table with every file name made absolute against `base` (an absolute name
    stays as it is), so that tables from different folders compare."""
    return _walk_files(Key("table", keys=keys), table, Path(base))


def describe(key: Key) -> str:
    """The phrase for what a key must be: 'a positive number (s)', 'one of a, b'."""
    if key.says:
        return key.says
    unit = f" ({key.unit})" if key.unit and key.kind in ("number", "int", "list") else ""
    if key.kind == "bool":
        return "true or false"
    if key.kind in ("int", "number"):
        noun = "integer" if key.kind == "int" else "number"
        return _bounded(key, noun) + unit
    if key.kind == "string":
        return "a non-empty string" if key.nonempty else "a string"
    if key.kind == "file":
        return f"a file name ({key.what})"
    if key.kind == "choice":
        return "one of " + ", ".join(map(str, key.choices))
    if key.kind == "list":
        n = f"{key.length} " if key.length else ""
        empty = "non-empty " if key.nonempty else ""
        return f"a {empty}list of {n}{_plural(key.items) if key.items else 'values'}{unit}"
    if key.kind == "table":
        return "a table"
    if key.kind == "map":
        names = key.keys_are or "name"
        return f"a table of {names} = {describe(key.values) if key.values else 'value'}"
    if key.any_of:
        return " or ".join(describe(k) for k in key.any_of)
    return "a value"


def _bounded(key: Key, noun: str, plural: bool = False) -> str:
    """'a positive number', 'an integer >= 2', 'numbers > 0 and < 1' (plural)."""
    word = noun + "s" if plural else ("an " if noun[0] in "aeiou" else "a ") + noun
    only = [op for op, v in (("gt", key.gt), ("ge", key.ge), ("lt", key.lt), ("le", key.le)) if v is not None]
    if only == ["gt"] and key.gt == 0:
        return f"{'' if plural else 'a '}positive {noun}{'s' if plural else ''}"
    if only == ["ge"] and key.ge == 0:
        return f"{'' if plural else 'a '}non-negative {noun}{'s' if plural else ''}"
    parts = [f"{op} {v:g}" for op, v in ((">", key.gt), (">=", key.ge), ("<", key.lt), ("<=", key.le))
             if v is not None]
    return word + (" " + " and ".join(parts) if parts else "")


def _plural(key: Key) -> str:
    if key.says:
        return key.says
    unit = f" ({key.unit})" if key.unit else ""
    if key.kind in ("int", "number"):
        return _bounded(key, "integer" if key.kind == "int" else "number", plural=True) + unit
    return {"bool": "true or false values", "string": "strings", "file": f"file names ({key.what})",
            "choice": "values from " + ", ".join(map(str, key.choices)), "table": "tables",
            "map": "tables", "list": "lists"}.get(key.kind, "values")


def _line(where: str, ctx: str, text: str) -> str:
    return " ".join(p for p in (where, ctx + text) if p)


def _table(keys: dict[str, Key], table: dict[str, Any], where: str, ctx: str, base: Path | None,
           top: bool = False, name: str = "") -> dict[str, Any]:
    for k in table:
        if k not in keys:
            raise TsidError(_line(where, ctx, unknown(str(k), list(keys), None if top else name)))
    out: dict[str, Any] = {}
    for k, key in keys.items():
        if k in table and table[k] is None and key.default is None:
            out[k] = None  # a default of None given back (a checked table checks again)
        elif k in table:
            out[k] = _value(key, table[k], where, ctx, k, base)
        elif key.default is REQUIRED:
            raise TsidError(_line(where, ctx, f"'{k}' ({key.doc or describe(key)}) is required"))
        elif key.default is not UNSET:
            out[k] = _copy(key.default)
    return out


def unknown(k: str, allowed: list[str], table: str | None = None, are: str = "") -> str:
    """'unknown key 'k' (did you mean ...?)', listing what `table` allows when there is no close match."""
    near = difflib.get_close_matches(k, allowed, n=1, cutoff=0.6)
    hint = f"did you mean '{near[0]}'?" if near else ""
    if table is None:
        return f"unknown key '{k}' ({hint or 'allowed: ' + ', '.join(allowed)})"
    listed = f"'{table}' keys are {are + ': ' if are else ''}{', '.join(allowed)}"
    return f"unknown key '{k}' ({hint + ' ' if hint else ''}{listed})"


def _copy(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _copy(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_copy(x) for x in v]
    return v


def _value(key: Key, v: Any, where: str, ctx: str, name: str, base: Path | None) -> Any:
    """One key's value checked (nested tables and lists descend with their path in `ctx`)."""
    def bad(text: str | None = None) -> TsidError:
        got = f" (got {v!r})" if isinstance(v, str | int | float | bool) and len(repr(v)) <= 40 else ""
        return TsidError(_line(where, ctx, f"'{name}' must be {text or describe(key)}{got}"))

    if key.any_of:
        for alt in key.any_of:
            try:
                return _value(alt, v, where, ctx, name, base)
            except TsidError:
                continue
        raise bad()
    kind = key.kind
    if kind == "bool":
        if not isinstance(v, bool):
            raise bad()
    elif kind in ("int", "number"):
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or (kind == "int" and not isinstance(v, int)) or not _within(key, v):
            raise bad()
    elif kind in ("string", "file"):
        if not isinstance(v, str) or ((key.nonempty or kind == "file") and not v.strip()):
            raise bad()
        if kind == "file" and base is not None:
            path = Path(os.path.abspath(base / v))
            if not path.is_file():
                named = f" ({where} {ctx}'{name}')" if where and not where.startswith("[") else ""
                found = "is a folder, not a file" if path.is_dir() else "not found"
                raise TsidError(f"{path}: {key.what} {found}{named}")
    elif kind == "choice":
        if v not in key.choices:
            raise TsidError(_line(where, ctx, f"'{name}' must be {describe(key)} (got {v!r})"))
    elif kind == "list":
        if not isinstance(v, list) or (key.length is not None and len(v) != key.length) or (key.nonempty and not v):
            raise bad()
        if key.items is not None:
            if key.items.kind == "table":
                if not all(isinstance(x, dict) for x in v):
                    raise bad()
                v = [_table_item(key.items, x, where, f"{ctx}{name}[{i}]: ", base, name) for i, x in enumerate(v)]
            else:
                try:
                    v = [_value(key.items, x, where, ctx, name, base) for x in v]
                except TsidError as err:
                    if key.items.kind in ("choice", "file"):
                        raise
                    raise bad() from err
    elif kind == "table":
        if not isinstance(v, dict):
            raise bad()
        v = _table(key.keys or {}, v, where, f"{ctx}{name}: ", base, name=name)
    elif kind == "map":
        if not isinstance(v, dict):
            raise bad()
        for k in v:
            if key.choices and k not in key.choices:
                raise TsidError(_line(where, f"{ctx}{name}: ", unknown(str(k), list(key.choices), name,
                                                                         key.keys_are)))
        if key.values is not None:
            v = {k: _value(key.values, x, where, f"{ctx}{name}: ", str(k), base) for k, x in v.items()}
    if key.rule is not None:
        complaint = key.rule(v)
        if complaint:
            raise TsidError(_line(where, ctx, f"'{name}' {complaint}"))
    return _copy(v)


def _table_item(key: Key, v: Any, where: str, ctx: str, base: Path | None, name: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise TsidError(_line(where, "", f"{ctx.removesuffix(': ')} must be a table"))
    return _table(key.keys or {}, v, where, ctx, base, name=name)


def _within(key: Key, v: float) -> bool:
    return ((key.gt is None or v > key.gt) and (key.ge is None or v >= key.ge)
            and (key.lt is None or v < key.lt) and (key.le is None or v <= key.le))


def _walk_files(key: Key, v: Any, base: Path) -> Any:
    if key.kind == "file" and isinstance(v, str):
        return os.path.abspath(base / v)
    if key.any_of:
        for alt in key.any_of:
            if alt.kind == "file" and isinstance(v, str):
                return os.path.abspath(base / v)
        return v
    if key.kind == "list" and isinstance(v, list) and key.items is not None:
        return [_walk_files(key.items, x, base) for x in v]
    if key.kind == "table" and isinstance(v, dict):
        keys = key.keys or {}
        return {k: _walk_files(keys[k], x, base) if k in keys else x for k, x in v.items()}
    if key.kind == "map" and isinstance(v, dict) and key.values is not None:
        return {k: _walk_files(key.values, x, base) for k, x in v.items()}
    return v
