"""Stage `ingest`: raw flight logs + a channel map -> canonical Parquet, one file per log.

Config (pipeline.toml [ingest] or CLI): `channels` (channel-map path, relative to the pipeline
folder), `logs` (log paths; a pipeline's top-level `logs`), `names` (optional flight names, one per
log; default the map's `flight` pattern or the file names, readers.flight_names), `repair` (bool, default false).
Makes `flights` in WORK/ingest/: `<flight>.parquet` (float64 SI columns, `t` in s, units in
field metadata) and `flights.json` (flight, parquet, rows, t0, t1 in s, sample_rate_hz,
warnings, sensors: channel -> location [x, y, z] m from the map), and `quality` (quality.json:
per flight, per-channel stats and findings). The outputs depend only on the data: where the
logs and the map are, and their sha256, are in the manifest (`logs`: flight -> log), with the
repairs done with `repair`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import TsidError
from ..schema import REQUIRED, UNSET, Key
from ..workspace import StageContext, StageRequest, Workspace, abspath, recorded
from . import Artefact, Part, Stage

FLIGHTS = Artefact("flights", "one table per flight, SI channels, and their index", {
    "tables": Part("*.parquet", "<flight>.parquet: float64 SI channels (angles in rad), as recorded; each column's "
                   "unit in its field metadata, schema metadata: flight, aircraft, sample rates (Hz), "
                   "configuration channels", columns={"t": "s"}),
    "index": Part("flights.json", "list of {flight, parquet, rows, t0 s, t1 s, sample_rate_hz (measured), "
                  "warnings (count), sensors (channel -> location [x, y, z] m)}"),
})
QUALITY = Artefact("quality", "what the checks found in each log", {
    "report": Part("quality.json", "{flights: {<flight>: {rows, sample_rate_hz {declared, measured}, channels "
                   "{<name>: {min, max, mean, std, nan_count}}, findings, skipped, repairs}}}"),
})


def _rules(cfg: dict[str, Any], where: str, base: Path | None) -> dict[str, Any]:
    from ..io.channelmap import load_map

    if base is not None:
        load_map(abspath(base / cfg["channels"]))
    return cfg


STAGE = Stage(
    name="ingest",
    doc="raw flight logs and a channel map to canonical SI Parquet, one file per log, with a quality report",
    needs=(),
    makes=(FLIGHTS, QUALITY),
    config={
        "channels": Key("file", REQUIRED, "the channel map (TOML), docs/channel-maps.md", what="channel map"),
        "logs": Key("list", [], "raw logs: .csv, .csv.gz, .asc, .mat (v4/v5), .parquet",
                    items=Key("file", what="log file")),
        "names": Key("list", UNSET, "flight names, one per log (default: the map's flight pattern or the file names)",
                     items=Key("string")),
        "repair": Key("bool", False, "fill NaN runs and time gaps up to the map's repair_max_gap_s"),
    },
    rules=_rules,
)


def plan(work: Workspace, config: dict[str, Any], base: Path | None, chain: list[str] | None = None
         ) -> StageRequest:
    from ..io.channelmap import load_map
    from ..io.readers import flight_names
    from . import check

    folder = Path(base or Path.cwd())
    cfg = check("ingest", config, base=folder)
    cmap = abspath(folder / cfg["channels"])
    # as given, symlinks not followed: the flight name comes from the path the user wrote
    logs = [abspath(folder / p) for p in cfg["logs"]]
    if not logs:
        raise TsidError("ingest: no logs given")
    given = cfg.get("names")
    if given is not None and len(given) != len(logs):
        raise TsidError(f"[ingest] 'names' must be a list of {len(logs)} flight names, one per log")
    keep = [i for i, p in enumerate(logs) if p not in logs[:i]]
    logs = [logs[i] for i in keep]
    given = None if given is None else [given[i] for i in keep]
    flight_names(logs, load_map(cmap).flight, given)
    params = {"repair": cfg["repair"]} | ({} if given is None else {"names": given})
    return StageRequest("ingest", params=params, configs=[cmap], inputs=logs, base=base, makes=STAGE.patterns())


@dataclass
class Ingested:
    """What the stage records of a log once its Parquet is written (the columns stay on disk)."""

    name: str
    rows: int
    t0: float
    t1: float
    measured_hz: float
    channels: list[str]
    findings: list
    quality: dict[str, Any]
    repairs: list[dict[str, Any]]
    skipped: list[dict[str, str]]


def ingest_log(log: str, cmap, repair: bool, name: str, out: str) -> Ingested:
    """One log (a work unit): read, convert, check, and write its Parquet to `out` (the stage's
    temporary name for it, on storage the worker reaches), so only the summary travels back."""
    from ..io.flight import load, write_parquet

    flight = load(Path(log), cmap, repair=repair, name=name)
    write_parquet(flight, Path(out))
    t = flight.columns["t"]
    return Ingested(flight.name, flight.rows, float(t[0]), float(t[-1]), flight.measured_hz, list(flight.columns),
                    flight.findings, {k: v for k, v in flight.quality().items() if k != "source"}, flight.repairs,
                    flight.skipped)


def run(ctx: StageContext) -> None:
    from ..calibrate.apply import sensor_positions
    from ..common import executor
    from ..io.channelmap import load_map
    from ..io.readers import flight_names

    cmap = load_map(ctx.request.configs[0])
    located = sensor_positions(ctx.request.configs[0])
    repair = bool(ctx.params.get("repair", False))
    flights, quality, repairs, sources = [], {}, [], {}
    names = flight_names([Path(p) for p in ctx.request.inputs], cmap.flight, ctx.params.get("names"))
    ctx.progress.task("logs", len(names))
    jobs = [(str(log), cmap, repair, n, str(ctx.out(f"{n}.parquet"))) for log, n in zip(ctx.request.inputs, names,
                                                                                        strict=True)]
    done = executor.current().map(ingest_log, jobs, ctx.progress, items=names)
    for log, flight in zip(ctx.request.inputs, done, strict=True):
        name = f"{flight.name}.parquet"
        ctx.rows(name, flight.rows)
        warnings = [f for f in flight.findings if f.severity == "warning"]
        flights.append({
            "flight": flight.name, "parquet": name, "rows": flight.rows,
            "t0": flight.t0, "t1": flight.t1, "sample_rate_hz": flight.measured_hz,
            "warnings": len(warnings),
            "sensors": {c: list(xyz) for c, xyz in located.items() if c in flight.channels},
        })
        quality[flight.name] = flight.quality
        sources[flight.name] = recorded(ctx.work, ctx.request.base, log)[1]
        repairs += flight.repairs
        for f in warnings:
            at = f" ({f.line})" if f.line else ""
            ctx.warn(f"{flight.name}: channel '{f.channel}'{at}: {f.message}")
        for s in flight.skipped:
            ctx.warn(f"{flight.name}: optional channel '{s['channel']}' skipped: {s['reason']}")
    _json(ctx, "flights.json", flights)
    _json(ctx, "quality.json", {"flights": quality})
    ctx.rows("flights.json", len(flights))
    ctx.record("logs", sources)
    if repair:
        ctx.record("repairs", repairs)


def _json(ctx: StageContext, name: str, obj: Any) -> None:
    ctx.out(name).write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n", encoding="utf-8")
