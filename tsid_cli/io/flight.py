"""One flight log to canonical SI channels, its quality report, and its Parquet file.

`load(path, cmap, repair)` reads a raw log with the channel map, applies calibration
polynomials and unit conversion (SI, angles in rad, `t` in s), computes derived channels,
checks the time base and every channel, optionally repairs short holes, and returns a `Flight`.
Fatal findings raise TsidError with one line naming the file, line/row and channel.
`write_parquet(flight, path)` writes float64 columns with field metadata (unit, source,
raw_unit) and JSON-encoded schema metadata (no paths or hashes: the file depends only on the
data); `read_flight(path)` reads one back.
"""

from __future__ import annotations

import json
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..common import files
from ..common.files import sha256_file
from ..errors import TsidError
from . import quality as Q
from . import units as U
from .channelmap import Channel, ChannelMap, check_unit, evaluate
from .readers import RawLog, flight_name, read_log


@dataclass
class Flight:
    name: str
    source: Path
    source_sha256: str
    columns: dict[str, np.ndarray]  # canonical name -> float64 SI values
    fields: dict[str, dict[str, str]]  # canonical name -> {unit, source, raw_unit, description}
    declared_hz: float | None
    measured_hz: float
    aircraft: str
    configuration: list[str]
    map_path: str
    map_sha256: str
    findings: list[Q.Finding] = field(default_factory=list)
    repairs: list[dict[str, Any]] = field(default_factory=list)
    skipped: list[dict[str, str]] = field(default_factory=list)
    discrete: list[str] = field(default_factory=list)  # on/off and configuration channels

    @property
    def rows(self) -> int:
        return int(self.columns["t"].size)

    def metadata(self) -> dict[str, Any]:
        return {  # what the data is, not where it came from (the ingest manifest names the log and map)
            "flight": self.name,
            "sample_rate_hz_declared": self.declared_hz,
            "sample_rate_hz_measured": self.measured_hz,
            "aircraft": self.aircraft,
            "configuration": self.configuration,
            "repairs": len(self.repairs),
            "tsid_version": __version__,
        }

    def quality(self) -> dict[str, Any]:
        return {
            "source": str(self.source),
            "rows": self.rows,
            "sample_rate_hz": {"declared": self.declared_hz, "measured": self.measured_hz},
            "channels": {n: Q.stats(x) for n, x in self.columns.items()},
            "findings": [f.as_dict() for f in self.findings],
            "skipped": self.skipped,
            "repairs": self.repairs,
        }


def load(path: Path, cmap: ChannelMap, repair: bool = False, name: str | None = None) -> Flight:
    """Read, convert, check (and with `repair` fill short holes in) one log; see module doc.
    `name`: the flight name (default readers.flight_name of the path)."""
    path = Path(path)
    sources = list(dict.fromkeys(c.source for c in cmap.channels if c.source is not None))
    with ThreadPoolExecutor(1) as pool:  # hash the source while it is parsed (hashlib frees the GIL)
        digest = pool.submit(sha256_file, path)
        raw = read_log(path, cmap, sources)
        source_sha256 = digest.result()
    columns, fields, skipped = _convert(raw, cmap)
    t = columns["t"]
    fatal = Q.time_base(t)
    if fatal:
        _raise(path, raw, fatal[0])
    step = Q.nominal_step(t)
    hold = {c.name for c in cmap.channels if c.unit is not None and c.unit.name == "bool"} | set(cmap.configuration)
    repairs: list[dict[str, Any]] = []
    row_t = t  # time of each original data row, to locate findings in the file after repairs
    if repair:
        t, columns, repairs = _repair(columns, step, cmap.repair_max_gap_s, hold)
    findings = Q.rate(cmap.sample_rate_hz, 1.0 / step) + Q.gaps(t, step)
    max_step = float(np.max(np.diff(t)))
    for c in cmap.channels:
        if c.name == "t" or c.name not in columns:
            continue
        stuck = None if c.name in hold or c.stuck_min_s == 0 else (c.stuck_min_s or cmap.stuck_min_s)
        findings += Q.channel(c.name, columns[c.name], t, c.required, c.range, stuck, max_step)
    for f in findings:
        if f.row is not None:
            f.row = int(min(np.searchsorted(row_t, t[f.row]), raw.nrows - 1)) if repair else f.row
            f.line = raw.where(f.row)
    fatal = [f for f in findings if f.severity == "fatal"]
    if fatal:
        _raise(path, raw, fatal[0])
    name = name or flight_name(path)
    return Flight(
        name=name, source=path, source_sha256=source_sha256, columns=columns, fields=fields,
        declared_hz=cmap.sample_rate_hz, measured_hz=1.0 / step, aircraft=cmap.aircraft,
        configuration=[c for c in cmap.configuration if c in columns], map_path=str(cmap.path),
        map_sha256=cmap.sha256, findings=findings,
        repairs=[{"flight": name, **r} for r in repairs], skipped=skipped,
        discrete=[n for n in columns if n in hold],
    )


def _convert(raw: RawLog, cmap: ChannelMap) -> tuple[dict[str, np.ndarray], dict[str, dict[str, str]], list[dict]]:
    """Calibrated SI columns of every channel the log has; missing optional ones are skipped."""
    columns: dict[str, np.ndarray] = {}
    fields: dict[str, dict[str, str]] = {}
    skipped: list[dict[str, str]] = []
    uses = Counter(c.source for c in cmap.channels if c.source is not None)
    for c in cmap.channels:
        if c.expr is not None:
            absent = [n for n in c.needs if n not in columns]
            if absent:
                if c.required:
                    raise TsidError(f"{raw.path}: channel '{c.name}': needs '{absent[0]}', which this log lacks")
                skipped.append({"channel": c.name, "source": c.expr, "reason": f"needs absent channel '{absent[0]}'"})
                continue
            with np.errstate(all="ignore"):  # x/0 and the like become inf/NaN, reported by the checks
                value = np.asarray(evaluate(c.tree, columns), dtype=np.float64)
            columns[c.name] = np.broadcast_to(value, (raw.nrows,)).copy() if value.ndim == 0 else value
            fields[c.name] = _field(c, f"expr: {c.expr}", c.unit.name)
            continue
        if c.source not in raw.columns:
            if c.required:
                raise TsidError(f"{raw.path}: channel '{c.name}': {_absent(raw, c)}")
            skipped.append({"channel": c.name, "source": str(c.source), "reason": _absent(raw, c)})
            continue
        unit = _unit(raw, c, cmap)
        x = raw.columns[c.source]
        owned = x.flags.writeable and uses[c.source] == 1  # reader arrays are private to this load
        if c.calibration is not None:
            x, owned = np.polynomial.polynomial.polyval(x, c.calibration), True
        columns[c.name] = U.to_si(x, unit, inplace=owned)
        fields[c.name] = _field(c, raw.labels[c.source], unit.name)
    return columns, fields, skipped


def _field(c: Channel, source: str, raw_unit: str) -> dict[str, str]:
    si = c.unit.si if c.unit is not None else U.lookup(raw_unit).si
    return {"unit": si, "source": source, "raw_unit": raw_unit}  # a description is the map's, not the data's


def _absent(raw: RawLog, c: Channel) -> str:
    if isinstance(c.source, int):
        return f"source column {c.source} does not exist (the file has {raw.ncols} columns)"
    shown = ", ".join(raw.names[:12]) + (" ..." if raw.names and len(raw.names) > 12 else "") if raw.names else ""
    kind = "variable" if raw.format == "mat" else "column"
    return f"source {kind} '{c.source}' not found" + (f" (it has: {shown})" if shown else " (the file has no names)")


def _unit(raw: RawLog, c: Channel, cmap: ChannelMap) -> U.Unit:
    """The channel's raw unit: from the map, checked against the log's units row when both exist."""
    text = raw.unit_of(c.source)
    row = None
    if text is not None:
        try:
            row = U.lookup(text)
        except U.UnknownUnit:
            if c.unit is None:
                raise TsidError(f"{raw.path}: channel '{c.name}': unknown unit '{text}' in the units row "
                                f"(column {raw.labels[c.source]}); give 'unit' in {cmap.path}") from None
    if c.unit is None:
        if row is None:
            raise TsidError(f"{cmap.path}: [channels.{c.name}] has no 'unit' and {raw.path} has no units row")
        check_unit(c.name, row, f"{raw.path}: channel '{c.name}' (units row)")
        return row
    if row is not None and not row.same_as(c.unit):
        raise TsidError(f"{raw.path}: channel '{c.name}': units row says '{text}' for column "
                        f"{raw.labels[c.source]} but {cmap.path} says '{c.unit.name}'")
    return c.unit


def _repair(columns: dict[str, np.ndarray], step: float, max_gap: float, hold: set[str]):
    t = columns["t"]
    others = {n: x for n, x in columns.items() if n != "t"}
    t, others, repairs = Q.fill_gaps(t, others, step, max_gap, hold)
    out = {"t": t}
    for n, x in others.items():
        out[n], r = Q.fill_nonfinite(n, x, t, max_gap, n in hold)
        repairs += r
    return t, out, repairs


def _raise(path: Path, raw: RawLog, f: Q.Finding) -> None:
    where = raw.where(f.row) + ", " if f.row is not None else ""
    raise TsidError(f"{path}: {where}channel '{f.channel}': {f.message}")


def write_parquet(flight: Flight, path: Path) -> None:
    """Write the flight as Parquet: float64 SI columns, field and schema metadata (JSON values)."""
    # dictionary encoding only where values repeat (on/off, configuration); on measured floats
    # it costs ten times the write time and gives a larger file
    files.write_parquet(path, flight.columns, fields=flight.fields, metadata=flight.metadata(),
                        use_dictionary=flight.discrete or False)


def read_flight(path: Path | str) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, dict[str, str]]]:
    """Read an ingest Parquet file: (columns name -> float64 array, schema metadata decoded from
    JSON, field metadata name -> {unit, source, raw_unit, description})."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    meta = {k.decode(): json.loads(v) for k, v in (table.schema.metadata or {}).items()
            if not k.startswith(b"ARROW:") and k != b"pandas"}
    fields = {f.name: {k.decode(): v.decode() for k, v in (f.metadata or {}).items()} for f in table.schema}
    columns = {n: table.column(n).to_numpy() for n in table.column_names}
    return columns, meta, fields
