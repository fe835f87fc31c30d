"""Stage `trim`: trim points and manoeuvres of every flight, in one segment table.

Needs `flights` (the last stage before trim that makes them, or the one `source` names). Config
(pipeline.toml [trim] or `tsid trim --config FILE`; every key optional, the schema in
STAGE.config, defaults and units in docs/trim.md): source, roles, surface thresholds (deg),
thrust thresholds (fraction of trim), grouping and classification limits, margins (s),
steadiness thresholds, turn and stall-approach limits, flap detents (deg), geometry
{x_mac_le, c} (m), require_trim.
Makes `segments`, WORK/trim/segments.parquet: one row per segment (flight, segment, kind, t0,
t1, t_input0, t_input1, duration s, channel, pulses, amplitude, h m, v_tas m/s, mach, qbar Pa,
alpha_trim rad, flap rad, flap_deg, xcg_mac %, mass kg, dsb, gear, ramp (+ _max) fractions,
load_state, trim_<channel> SI) with units in the field metadata.
A flight without a trim point is a warning naming the flight and the channel that kept it from
being steady (an error with require_trim = true).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ..common import channels
from ..common.files import write_parquet
from ..errors import TsidError
from ..schema import Key
from ..segment.find import POST_S, ROLES
from ..workspace import StageContext, StageRequest, Workspace
from . import Artefact, Need, Part, Stage

NAME = "trim"
DEG_KEYS = {"surface_high_deg": "surface_high", "surface_low_deg": "surface_low", "turn_phi_deg": "turn_phi",
            "stall_rise_deg": "stall_rise"}
NUM_KEYS = {"noise_high": "1", "noise_low": "1", "thrust_high": "1", "thrust_low": "1", "min_pulse_s": "s",
            "join_rel": "1", "join_abs_s": "s", "amp_ratio": "1", "pulse_max_s": "s", "baseline_s": "s",
            "move_rate": "1/s", "move_min": "1", "load_travel_s": "s", "pre_s": "s", "turn_min_s": "s",
            "stall_min_s": "s"}
STEADY_KEYS = {"rate_max_deg_s": ("rate_max", math.pi / 180.0, "deg/s"), "phi_max_deg": ("phi_max", math.pi / 180.0,
               "deg"), "hdot_max": ("hdot_max", 1.0, "m/s"), "vdot_max": ("vdot_max", 1.0, "m/s^2"),
               "min_s": ("min_s", 1.0, "s"), "smooth_s": ("smooth_s", 1.0, "s"), "guard_s": ("guard_s", 1.0, "s")}
DOCS = {  # default in docs/trim.md
    "surface_high_deg": "a control pulse reaches this deviation from trim", "surface_low_deg": "and lasts while "
    "beyond this", "noise_high": "or this many noise sigmas (the larger)", "noise_low": "and lasts while beyond "
    "this many", "thrust_high": "a thrust input reaches this fraction of the trim value", "thrust_low": "and lasts "
    "while beyond this fraction", "min_pulse_s": "shortest pulse", "join_rel": "pulses join when the gap is at most "
    "this times the previous pulse width", "join_abs_s": "or at most this", "amp_ratio": "largest amplitude ratio of "
    "joined pulses", "pulse_max_s": "longest pulse (longer: a step input)", "baseline_s": "window of the control's "
    "trim baseline", "move_rate": "a configuration channel moves at this rate", "move_min": "by at least this "
    "fraction", "load_travel_s": "load travel time without a load-exit channel", "pre_s": "margin before a "
    "manoeuvre's input", "turn_phi_deg": "a turn holds |phi| above this", "turn_min_s": "for at least this",
    "stall_rise_deg": "a stall approach raises alpha by this", "stall_min_s": "over at least this",
    "rate_max_deg_s": "|p|, |q|, |r| below", "phi_max_deg": "|phi| below", "hdot_max": "|climb rate| below",
    "vdot_max": "|airspeed rate| below", "min_s": "shortest trim point", "smooth_s": "smoothing window",
    "guard_s": "kept clear of an input",
}
# segment-table columns that are not channels, or not in the channel's SI unit (xcg_mac in %)
UNITS = {"t0": "s", "t1": "s", "t_input0": "s", "t_input1": "s", "duration": "s", "alpha_trim": "rad",
         "flap_deg": "deg", "xcg_mac": "%", "dsb_max": "1", "gear_max": "1", "ramp_max": "1", "pulses": "1",
         **{c: channels.unit(c) for c in ("h", "v_tas", "mach", "qbar", "flap", "mass", "dsb", "gear", "ramp")}}
SEGMENTS = Artefact("segments", "the manoeuvre table: one row per trim point or manoeuvre", {
    "table": Part("segments.parquet", "flight, segment, kind, channel (text); times, flight condition and "
                  "configuration at the start; trim_<channel> (SI) the trim values; units in the field metadata",
                  columns={"flight": "", "segment": "", "kind": "", **UNITS}),
})


def _size(unit: str, doc: str) -> Key:
    return Key("number", ge=0, unit=unit, doc=doc)


STAGE = Stage(
    name=NAME,
    doc="trim points and manoeuvres of every flight, in one segment table",
    needs=(Need("flights", key="source"),),
    makes=(SEGMENTS,),
    config={
        "source": Key("string", doc="the stage whose flights are cut (default: the last stage before trim that "
                      "makes flights)"),
        "roles": Key("map", choices=tuple(ROLES), keys_are="role", values=Key(
            "any", any_of=(Key("string"), Key("list", items=Key("string")))),
            says="a channel name or a list of them (the first found is used)", doc="channels of each role"),
        **{k: _size("deg", DOCS[k]) for k in DEG_KEYS},
        **{k: _size(u, DOCS[k]) for k, u in NUM_KEYS.items()},
        "post_s": Key("map", choices=tuple(POST_S), keys_are="manoeuvre kinds", values=_size("s", "margin"),
                      doc="margin after a manoeuvre's input, per kind"),
        "steady": Key("table", keys={k: _size(u, DOCS[k]) for k, (_, _, u) in STEADY_KEYS.items()},
                      doc="steadiness thresholds of a trim point"),
        "detents_deg": Key("list", items=Key("number", unit="deg"), doc="flap detents"),
        "geometry": Key("table", keys={"x_mac_le": _size("m", "leading edge of the MAC"), "c": _size("m", "MAC")},
                        doc="leading edge of the MAC and its length, for xcg_mac"),
        "require_trim": Key("bool", doc="a flight without a trim point is an error, not a warning"),
    },
)


def plan(work: Workspace, config: dict[str, Any], base: Path | None, chain: list[str] | None = None
         ) -> StageRequest:
    from . import check, inputs

    cfg = check(NAME, config)
    found = inputs(work, NAME, chain, cfg)
    flights = found["flights"]
    if not flights["tables"]:
        raise TsidError(f"{work.root}: the {flights.stage} stage wrote no flight; run it first")
    cfg["source"] = flights.stage
    return StageRequest(NAME, params=cfg, inputs=flights["tables"], base=base, artefacts=found,
                        makes=STAGE.patterns())


def config_from(raw: dict[str, Any]):
    """segment.find.Config from the stage table (degrees where the key says so); errors name the key."""
    from ..segment.find import Config
    from ..segment.steady import Thresholds
    from . import check

    table = check(NAME, raw)
    cfg = Config()
    for key, attr in DEG_KEYS.items():
        if key in table:
            setattr(cfg, attr, math.radians(table[key]))
    for key in NUM_KEYS:
        if key in table:
            setattr(cfg, key, float(table[key]))
    for k, v in table.get("roles", {}).items():
        cfg.roles[k] = tuple([v] if isinstance(v, str) else v)
    for k, v in table.get("post_s", {}).items():
        cfg.post_s[k] = float(v)
    th = Thresholds()
    for k, (attr, f, _) in STEADY_KEYS.items():
        if k in table.get("steady", {}):
            setattr(th, attr, float(table["steady"][k]) * f)
    cfg.steady = th
    cfg.detents_deg = [float(d) for d in table.get("detents_deg", [])]
    cfg.geometry = {k: float(v) for k, v in table.get("geometry", {}).items()}
    return cfg


def trim_flight(path: str, cfg) -> tuple[list[dict], list[str], dict[str, str]]:
    """One flight's segments (a work unit): its rows of the segment table, the warnings, and the
    units of its trim_* columns."""
    from ..io import read_flight
    from ..segment.find import find_segments

    cols, meta, flds = read_flight(Path(path))
    name = meta.get("flight", Path(path).stem)
    missing = [c for c in ("p", "q", "r", "phi", "h", "v_tas") if c not in cols]
    if missing:
        raise TsidError(f"flight {name}: channel '{missing[0]}' is missing; trim needs p q r phi h v_tas")
    found, warnings = find_segments(name, cols, cfg)
    return found, warnings, {f"trim_{c}": f.get("unit", "") for c, f in flds.items()}


def run(ctx: StageContext) -> None:
    import pyarrow as pa

    from ..common import executor

    cfg = config_from({k: v for k, v in ctx.params.items() if k != "source"})
    rows: list[dict] = []
    units = dict(UNITS)
    paths = [str(p) for p in ctx.artefacts["flights"]["tables"]]
    ctx.progress.task("flights", len(paths))
    for found, warnings, fields in executor.current().map(trim_flight, [(p, cfg) for p in paths], ctx.progress,
                                                          items=[Path(p).stem for p in paths]):
        units.update(fields)
        for w in warnings:
            if ctx.params.get("require_trim"):
                raise TsidError(w)
            ctx.warn(w)
        rows += found
    if not rows:
        raise TsidError("no segment found in any flight")
    names = list(dict.fromkeys(k for r in rows for k in r))
    columns, types = {}, {}
    for k in names:
        vals = [r.get(k) for r in rows]
        text = isinstance(next(v for v in vals if v is not None), str)
        types[k] = pa.string() if text else pa.float64()
        columns[k] = [v if v is not None else (None if text else float("nan")) for v in vals]
    out = ctx.out("segments.parquet")
    write_parquet(out, columns, units, types=types, metadata={"stage": NAME}, encode=False)
    ctx.rows("segments.parquet", len(rows))
    kinds: dict[str, int] = {}
    for r in rows:
        kinds[r["kind"]] = kinds.get(r["kind"], 0) + 1
    ctx.record("kinds", kinds)


def summary(work: Workspace, where: str | None = None) -> list[dict[str, Any]]:
    """Rows of segments.parquet (optionally filtered with a safe --where expression)."""
    import numpy as np
    import pyarrow.parquet as pq

    from ..segment.select import where as select

    path = work.stage_dir(NAME) / "segments.parquet"
    if not path.is_file():
        return []
    table = pq.read_table(path).to_pydict()
    keep = select({k: np.asarray(v) for k, v in table.items()}, where) if where else None
    rows = [dict(zip(table, vals, strict=True)) for vals in zip(*table.values(), strict=True)]
    return [r for r, k in zip(rows, keep, strict=True) if k] if keep is not None else rows
