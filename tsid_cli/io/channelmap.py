"""Channel maps: the TOML file that says how a log's raw columns become canonical channels.

`load_map(path)` validates the whole file once (unknown keys, types, units, canonical names,
derived-channel expressions) and returns a `ChannelMap`; every error names the file and the key
or channel. The format is documented in docs/channel-maps.md. Derived channels (`expr`) are
parsed by the one safe expression language, `common.expr` (that of model files, without
table() and delay()), and evaluated on SI arrays by `evaluate`; nothing is ever passed to eval.
A canonical channel (`common.channels`) must have its registered SI unit.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..common import channels
from ..common import expr as E
from ..common.files import read_toml
from ..errors import TsidError
from . import units as U

FORMATS = ("auto", "csv", "asc", "mat", "parquet")
HEADERS = ("none", "names", "names+units")
NAME = re.compile(r"^[a-z][a-z0-9_]*$")

MAP_KEYS = {
    "aircraft", "format", "sample_rate_hz", "header", "skip_lines", "mat_variable",
    "repair_max_gap_s", "stuck_min_s", "configuration", "delimiter", "flight",
}
CHANNEL_KEYS = {
    "source", "expr", "unit", "required", "range", "calibration", "description", "sensor", "stuck_min_s",
}


@dataclass(frozen=True)
class Channel:
    """One canonical channel: where it comes from (`source` column or `expr`), its raw unit
    (None: take it from the log's units row), and checks. `range` is in SI after conversion;
    `calibration` is c0 + c1 x + ... applied to the raw value before unit conversion."""

    name: str
    source: int | str | None = None
    expr: str | None = None
    unit: U.Unit | None = None
    required: bool = True
    range: tuple[float, float] | None = None
    calibration: tuple[float, ...] | None = None
    description: str = ""
    stuck_min_s: float | None = None  # None: the map's value; 0: no stuck check for this channel
    tree: E.Node | None = None
    needs: tuple[str, ...] = ()


@dataclass(frozen=True)
class ChannelMap:
    path: Path
    sha256: str
    aircraft: str = ""
    format: str = "auto"
    sample_rate_hz: float | None = None
    header: str | None = None  # None: the format's default
    skip_lines: int = 0
    mat_variable: str = ""
    delimiter: str = ","
    repair_max_gap_s: float = 0.5
    stuck_min_s: float = 2.0
    configuration: tuple[str, ...] = ()
    flight: str | None = None  # flight-name pattern with {stem} and {parent} (readers.flight_name)
    channels: tuple[Channel, ...] = ()  # source channels first, then derived ones in dependency order

    def channel(self, name: str) -> Channel:
        return next(c for c in self.channels if c.name == name)


def load_map(path: Path | str) -> ChannelMap:
    """Read and validate a channel-map TOML file; raises TsidError naming the file and key."""
    path = Path(path)
    doc, raw = read_toml(path, "channel map", raw=True)
    return parse_map(doc, path, hashlib.sha256(raw).hexdigest())


def parse_map(doc: dict[str, Any], path: Path, sha256: str = "") -> ChannelMap:
    """Validate a decoded channel-map document (see `load_map`)."""
    _unknown(doc, {"map", "channels"}, path, "top level")
    settings = doc.get("map", {})
    if not isinstance(settings, dict):
        raise TsidError(f"{path}: [map] must be a table")
    _unknown(settings, MAP_KEYS, path, "[map]")
    table = doc.get("channels")
    if not isinstance(table, dict) or not table:
        raise TsidError(f"{path}: no [channels.<name>] tables; at least [channels.t] is needed")
    channels = [_channel(name, spec, path) for name, spec in table.items()]
    names = {c.name for c in channels}
    if "t" not in names:
        raise TsidError(f"{path}: no [channels.t]; the time channel t is required")
    t = next(c for c in channels if c.name == "t")
    if t.source is None or not t.required:
        raise TsidError(f"{path}: [channels.t] must have a 'source' and be required")
    for c in channels:
        missing = [n for n in c.needs if n not in names]
        if missing:
            raise TsidError(f"{path}: [channels.{c.name}] expr '{_one_line(c.expr)}' names unknown channel "
                            f"'{missing[0]}'")
    config = settings.get("configuration", [])
    if not isinstance(config, list) or not all(isinstance(s, str) for s in config):
        raise TsidError(f"{path}: [map] configuration must be a list of channel names")
    for s in config:
        if s not in names:
            raise TsidError(f"{path}: [map] configuration names '{s}', which has no [channels.{s}]")
    return ChannelMap(
        path=path,
        sha256=sha256,
        aircraft=_typed(settings, "aircraft", str, "", path),
        format=_choice(settings, "format", FORMATS, "auto", path),
        sample_rate_hz=_positive(settings, "sample_rate_hz", None, path),
        header=_choice(settings, "header", HEADERS, None, path),
        skip_lines=_count(settings, "skip_lines", path),
        mat_variable=_typed(settings, "mat_variable", str, "", path),
        delimiter=_delimiter(settings, path),
        repair_max_gap_s=_positive(settings, "repair_max_gap_s", 0.5, path, zero=True),
        stuck_min_s=_positive(settings, "stuck_min_s", 2.0, path),
        configuration=tuple(config),
        flight=_flight_pattern(settings, path),
        channels=tuple(_ordered(channels, path)),
    )


def _channel(name: str, spec: Any, path: Path) -> Channel:
    where = f"{path}: [channels.{name}]"
    if not NAME.match(name):
        raise TsidError(f"{where}: channel names are snake_case (a-z, 0-9, _), starting with a letter")
    if not isinstance(spec, dict):
        raise TsidError(f"{where} must be a table")
    _unknown(spec, CHANNEL_KEYS, path, f"[channels.{name}]")
    if "sensor" in spec and not isinstance(spec["sensor"], dict):
        raise TsidError(f"{where}: 'sensor' must be a table")
    if ("source" in spec) == ("expr" in spec):
        raise TsidError(f"{where}: give exactly one of 'source' (a column) or 'expr' (a derived channel)")
    source = spec.get("source")
    if source is not None:
        if isinstance(source, bool) or not isinstance(source, int | str):
            raise TsidError(f"{where}: 'source' must be a 1-based column index or a column name")
        if isinstance(source, int) and source < 1:
            raise TsidError(f"{where}: 'source' column index {source} must be >= 1 (indices are 1-based)")
        if isinstance(source, str) and not source.strip():
            raise TsidError(f"{where}: 'source' is an empty column name")
    unit = None
    if "unit" in spec:
        text = spec["unit"]
        if not isinstance(text, str):
            raise TsidError(f"{where}: 'unit' must be a string")
        try:
            unit = U.lookup(text)
        except U.UnknownUnit:
            raise TsidError(f"{where}: unknown unit '{text}' (docs/channel-maps.md lists known units)") from None
    tree, needs, expr = None, (), spec.get("expr")
    if expr is not None:
        if not isinstance(expr, str):
            raise TsidError(f"{where}: 'expr' must be a string")
        tree, needs = _parse_expr(expr, where)
        if unit is None:
            unit = U.lookup(channels.unit(name) or "1")
        elif (unit.scale, unit.offset) != (1.0, 0.0):
            raise TsidError(f"{where}: a derived channel is computed in SI; its unit is '{unit.si}', not '{unit.name}'")
    if unit is not None:
        check_unit(name, unit, where)
    required = spec.get("required", True)
    if not isinstance(required, bool):
        raise TsidError(f"{where}: 'required' must be true or false")
    rng = spec.get("range")
    if rng is not None:
        if not (isinstance(rng, list) and len(rng) == 2 and all(_number(v) for v in rng) and rng[0] < rng[1]):
            raise TsidError(f"{where}: 'range' must be [low, high] with low < high (SI units)")
        rng = (float(rng[0]), float(rng[1]))
    cal = spec.get("calibration")
    if cal is not None:
        if not (isinstance(cal, list) and cal and all(_number(v) for v in cal)):
            raise TsidError(f"{where}: 'calibration' must be a list of polynomial coefficients [c0, c1, ...]")
        if expr is not None:
            raise TsidError(f"{where}: 'calibration' applies to a raw column, not to an 'expr' channel")
        cal = tuple(float(v) for v in cal)
    desc = spec.get("description", "")
    if not isinstance(desc, str):
        raise TsidError(f"{where}: 'description' must be a string")
    stuck = spec.get("stuck_min_s")
    if stuck is not None and (not _number(stuck) or stuck < 0):
        raise TsidError(f"{where}: 'stuck_min_s' must be a number >= 0 (0 turns the stuck check off)")
    stuck = None if stuck is None else float(stuck)
    return Channel(name, source, expr, unit, required, rng, cal, desc, stuck, tree, needs)


def _ordered(channels: list[Channel], path: Path) -> list[Channel]:
    """Source channels in map order, then derived channels so that each follows its inputs."""
    done = [c for c in channels if c.expr is None]
    have = {c.name for c in done}
    todo = [c for c in channels if c.expr is not None]
    while todo:
        ready = [c for c in todo if all(n in have for n in c.needs)]
        if not ready:
            raise TsidError(f"{path}: [channels.{todo[0].name}] derived channels depend on each other in a cycle")
        done += ready
        have |= {c.name for c in ready}
        todo = [c for c in todo if c not in ready]
    return done


def check_unit(name: str, unit: U.Unit, where: str) -> None:
    """A canonical channel's unit must convert to its registered SI unit (common.channels)."""
    want = channels.unit(name)
    if want and unit.si != want:
        raise TsidError(f"{where}: '{name}' is a canonical channel in {want} (docs/conventions.md); unit "
                        f"'{unit.name}' is in {unit.si}")


def _parse_expr(text: str, where: str) -> tuple[E.Node, tuple[str, ...]]:
    """The expression tree of a derived channel (common.expr, without table() and delay()) and
    the channels it reads, in first-use order."""
    tree = E.parse(text, f"{where} expr")
    for op in ("table", "delay"):
        if E.uses(tree, op):
            raise TsidError(f'{where} expr = "{_one_line(text)}": {op}() is not available in a channel map')
    return tree, _reads(tree)


def _one_line(text: str, n: int = 120) -> str:
    """An expression on one line, cut to `n` characters, for messages."""
    text = " ".join(text.splitlines())
    return text if len(text) <= n else text[: n - 3] + "..."


def _reads(tree: E.Node) -> tuple[str, ...]:
    """Names the tree reads, left to right (iterative)."""
    out, stack = [], [tree]
    while stack:
        n = stack.pop()
        if n.op == "name" and n.value not in out:
            out.append(n.value)
        stack.extend(reversed(n.args))
    return tuple(out)


def evaluate(tree: E.Node, signals: dict[str, Any]):
    """Value of a parsed derived-channel expression over SI arrays in `signals`."""
    needs = _reads(tree)
    return E.build(tree, {n: i for i, n in enumerate(needs)}, {})([signals[n] for n in needs])


def _number(v: Any) -> bool:
    """A finite number (TOML's 1e400 reads as inf: refused like any other non-number)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _unknown(table: dict[str, Any], allowed: set[str], path: Path, where: str) -> None:
    for key in table:
        if key not in allowed:
            raise TsidError(f"{path}: unknown key '{key}' in {where} (allowed: {', '.join(sorted(allowed))})")


def _typed(table: dict[str, Any], key: str, kind: type, default: Any, path: Path) -> Any:
    value = table.get(key, default)
    if not isinstance(value, kind):
        raise TsidError(f"{path}: [map] {key} must be a {kind.__name__}")
    return value


def _choice(table: dict[str, Any], key: str, choices: tuple[str, ...], default: str | None, path: Path) -> str | None:
    value = table.get(key, default)
    if value is not default and value not in choices:
        raise TsidError(f"{path}: [map] {key} = {value!r}; expected one of {', '.join(choices)}")
    return value


def _positive(table: dict[str, Any], key: str, default: float | None, path: Path, zero: bool = False) -> float | None:
    if key not in table:
        return default
    value = table[key]
    if not _number(value) or value < 0 or (value == 0 and not zero):
        raise TsidError(f"{path}: [map] {key} must be a {'non-negative' if zero else 'positive'} number")
    return float(value)


def _count(table: dict[str, Any], key: str, path: Path) -> int:
    value = table.get(key, 0)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise TsidError(f"{path}: [map] {key} must be a whole number >= 0")
    return value


def _flight_pattern(table: dict[str, Any], path: Path) -> str | None:
    """[map] flight: a flight name or a pattern of the log's path, fields {stem} and {parent}."""
    import string

    if "flight" not in table:
        return None
    value = table["flight"]
    where = f"{path}: [map] flight"
    if not isinstance(value, str) or not value.strip():
        raise TsidError(f"{where} must be a non-empty string such as \"{{parent}}\" or \"{{parent}}_{{stem}}\"")
    try:
        fields = [(f, spec, conv) for _, f, spec, conv in string.Formatter().parse(value) if f is not None]
    except ValueError as err:
        raise TsidError(f"{where} = {value!r}: not a valid pattern ({err})") from None
    for f, spec, conv in fields:
        if f not in ("stem", "parent"):
            raise TsidError(f"{where} = {value!r}: unknown field '{{{f}}}' (allowed: {{stem}}, {{parent}})")
        if spec or conv:
            raise TsidError(f"{where} = {value!r}: '{{{f}}}' takes no format spec or conversion")
    return value


def _delimiter(table: dict[str, Any], path: Path) -> str:
    value = table.get("delimiter", ",")
    if not isinstance(value, str) or len(value) != 1 or value in "\r\n\"":
        raise TsidError(f"{path}: [map] delimiter must be one character such as ',' ';' or '\\t'")
    return value
