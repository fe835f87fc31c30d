"""One flight's segment table: trim points and manoeuvres with margins, kinds and tags.

`find_segments(flight, cols, cfg)` takes a flight's calibrated channels (SI, `t` in s) and a
`Config` and returns (rows, warnings): one dict per segment with flight, segment (id), kind, t0,
t1 (s, the cut with margins), t_input0, t_input1 (s, the input activity itself; NaN for trim
points), channel (the input channel), pulses, amplitude (peak deviation from trim, SI), the
flight-condition and configuration tags (`condition`) and trim_<channel> values. Inputs by role:
elevator, aileron, rudder, thrust (power lever or thrust), speed brake, gear, ramp door, load
release (+ load exit) and the pilot's event mark; a role whose channel is missing is skipped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import classify as C
from . import cut
from .condition import condition, trims
from .steady import Thresholds, steady

ROLES = {
    "elevator": ("de",), "aileron": ("da",), "rudder": ("dr",), "thrust": ("pla", "pla_1", "thrust"),
    "speed_brake": ("dsb",), "gear": ("gear",), "ramp": ("ramp",), "load": ("load_release",),
    "load_exit": ("load_exit",), "event": ("event",), "bank": ("phi",), "alpha": ("alpha", "alpha_vane"),
    "airspeed": ("v_tas",), "stall_warning": ("stall_warning",),
}
CONTROLS = ("elevator", "aileron", "rudder", "thrust")
MOVES = ("speed_brake", "gear", "ramp")
POST_S = {
    "elevator_3211": 6.0, "elevator_pulse": 25.0, "bank_to_bank": 6.0, "rudder_doublet": 10.0,
    "thrust_input": 10.0, "speed_brake": 5.0, "gear": 5.0, "ramp_door": 5.0, "load_drop": 10.0,
    "turn": 5.0, "stall_approach": 3.0, "other": 5.0,
}


@dataclass
class Config:
    """Trim-stage thresholds (defaults documented in docs/trim.md)."""

    roles: dict[str, tuple[str, ...]] = field(default_factory=lambda: dict(ROLES))
    surface_high: float = np.deg2rad(0.3)   # rad, a pulse must reach this deviation from trim
    surface_low: float = np.deg2rad(0.1)    # rad, and extends while beyond this
    noise_high: float = 6.0                 # ... or this many noise sigmas, whichever is larger
    noise_low: float = 2.5
    thrust_high: float = 0.03               # fraction of the trim value of the thrust channel
    thrust_low: float = 0.01
    min_pulse_s: float = 0.2
    join_rel: float = 2.2
    join_abs_s: float = 0.6
    amp_ratio: float = 2.0
    pulse_max_s: float = 5.0
    baseline_s: float = 60.0
    move_rate: float = 0.02                 # 1/s, configuration channels
    move_min: float = 0.05                  # fraction
    load_travel_s: float = 1.5              # s, when there is no load-exit channel
    pre_s: float = 1.0
    post_s: dict[str, float] = field(default_factory=lambda: dict(POST_S))
    turn_phi: float = np.deg2rad(15.0)
    turn_min_s: float = 10.0
    stall_rise: float = np.deg2rad(3.0)
    stall_min_s: float = 10.0
    steady: Thresholds = field(default_factory=Thresholds)
    detents_deg: list[float] = field(default_factory=list)
    geometry: dict[str, float] = field(default_factory=dict)


def channel_for(cols: dict, cfg: Config, role: str) -> str | None:
    return next((c for c in cfg.roles.get(role, ()) if c in cols), None)


def activities(t: np.ndarray, cols: dict[str, np.ndarray], cfg: Config) -> tuple[list[cut.Activity], np.ndarray]:
    """Every manoeuvre's input activity (classified) and a per-sample 'input active' mask."""
    ev = channel_for(cols, cfg, "event")
    events = cut.edges(t, cols[ev]) if ev else np.array([])
    found: list[cut.Activity] = []
    active = np.zeros(t.size, bool)
    aileron_active = np.zeros(t.size, bool)
    aileron: list[cut.Activity] = []
    for role in CONTROLS:
        ch = channel_for(cols, cfg, role)
        if ch is None:
            continue
        x = cols[ch]
        if role == "thrust":
            ref = max(float(np.median(np.abs(x))), 1e-9)
            high, low = cfg.thrust_high * ref, cfg.thrust_low * ref
            stepped = []
        else:
            high, low = cfg.surface_high, cfg.surface_low
            stepped = cut.steps(t, x, ch, 2.0 * high, 2.0 * cfg.pulse_max_s)
        dev = x - cut.piecewise_baseline(x, t, stepped, cfg.baseline_s)
        for m in stepped:
            m.kind = "other"
            dev[(t >= m.t0 - 0.5) & (t <= m.t1 + 0.5)] = 0.0
            active[(t >= m.t0) & (t <= m.t1)] = True
        found += stepped
        sigma = cut.noise_level(dev, high)
        high, low = max(high, cfg.noise_high * sigma), max(low, cfg.noise_low * sigma)
        ps = cut.pulses(t, dev, high, low, cfg.min_pulse_s, amp_ratio=cfg.amp_ratio, events=events)
        for p in ps:
            active[p.i0:p.i1] = True
            if role == "aileron":
                aileron_active[p.i0:p.i1] = True
        for act in cut.group(ch, ps, events, cfg.join_rel, cfg.join_abs_s, cfg.amp_ratio):
            act.kind = C.classify(act, role, cfg.pulse_max_s)
            active[(t >= act.t0) & (t <= act.t1)] = True
            found.append(act)
            if role == "aileron":
                aileron.append(act)
    for role in MOVES:
        ch = channel_for(cols, cfg, role)
        if ch is None:
            continue
        mv = cut.moves(t, cols[ch], ch, cfg.move_rate, cfg.move_min)
        if role == "speed_brake":
            mv = _pair(mv)
        for m in mv:
            m.kind = C.classify(m, role)
            active[(t >= m.t0) & (t <= m.t1)] = True
        found += mv
    ld = channel_for(cols, cfg, "load")
    if ld is not None:
        ex = channel_for(cols, cfg, "load_exit")
        exits = cut.edges(t, cols[ex]) if ex else np.array([])
        for t0 in cut.edges(t, cols[ld]):
            later = exits[exits > t0]
            t1 = float(later[0]) if later.size else t0 + cfg.load_travel_s
            found.append(cut.Activity(ld, float(t0), t1, kind="load_drop"))
            active[(t >= t0) & (t <= t1)] = True
    flown = []
    bank, alpha, speed = (channel_for(cols, cfg, r) for r in ("bank", "alpha", "airspeed"))
    if bank:
        flown += C.turns(t, cols[bank], aileron_active, cfg.turn_phi, cfg.turn_min_s, aileron)
    if alpha and speed:
        de, warn = channel_for(cols, cfg, "elevator"), channel_for(cols, cfg, "stall_warning")
        flown += C.stall_approaches(t, cols[alpha], cols[speed], cols[de] if de else None,
                                    cols[warn] if warn else None, cfg.stall_rise, cfg.stall_min_s)
    for m in flown:
        active[(t >= m.t0) & (t <= m.t1)] = True
    # a turn or stall approach owns every input inside it (roll-in and -out, doublets, corrections)
    found = [a for a in found if not any(a.t0 <= m.t1 and a.t1 >= m.t0 for m in flown)] + flown
    found.sort(key=lambda a: a.t0)
    return found, active


def _pair(mv: list[cut.Activity]) -> list[cut.Activity]:
    """Speed brake: an extension followed by the retraction back to where it started is one test."""
    out: list[cut.Activity] = []
    paired: list[bool] = []
    for m in mv:
        if out and not paired[-1] and out[-1].change > 0 > m.change and abs(m.after - out[-1].before) < 0.05:
            a = out[-1]
            out[-1] = cut.Activity(a.channel, a.t0, m.t1, change=a.change, before=a.before, after=m.after)
            paired[-1] = True
            continue
        out.append(m)
        paired.append(False)
    return out


def find_segments(flight: str, cols: dict[str, np.ndarray], cfg: Config) -> tuple[list[dict], list[str]]:
    """Segment rows of one flight and warnings (see module doc)."""
    t = cols["t"]
    found, active = activities(t, cols, cfg)
    starts = np.array([a.t0 for a in found if a.kind not in ("turn", "stall_approach")])
    drop = any(a.kind == "load_drop" for a in found)
    rows: list[dict] = []
    for a in found:
        t0 = max(float(t[0]), a.t0 - cfg.pre_s)
        later = starts[starts > a.t1]
        t1 = min(float(t[-1]), a.t1 + cfg.post_s.get(a.kind, 5.0), float(later[0]) if later.size else np.inf)
        window = (t >= t0) & (t < a.t0) if a.t0 > t0 else (t <= t0 + 0.5)
        rows.append(_row(flight, a.kind, t0, t1, a.t0, a.t1, a, cols, window, cfg, drop))
    trims_found, failed = steady(t, cols, active, cfg.steady)
    for t0, t1 in trims_found:
        window = (t >= t0) & (t <= t1)
        rows.append(_row(flight, "trim", t0, t1, np.nan, np.nan, None, cols, window, cfg, drop))
    warnings = []
    if not trims_found:
        chans = [k for k in failed if k != "inputs"] or ["inputs"]
        worst = max(chans, key=lambda k: failed[k][::-1])
        warnings.append(
            f"{flight}: no trim segment (steady level flight of at least {cfg.steady.min_s:g} s); channel "
            f"'{worst}' is beyond its threshold in {100 * failed[worst][0]:.0f} % of the flight "
            f"({100 * failed[worst][1]:.0f} % where everything else is steady)")
    rows.sort(key=lambda r: (r["t0"], r["kind"] != "trim"))
    for k, r in enumerate(rows):
        r["segment"] = f"{flight}.{k:02d}"
    return rows, warnings


def _row(flight, kind, t0, t1, ti0, ti1, act, cols, window, cfg, drop) -> dict:
    t = cols["t"]
    whole = (t >= t0) & (t <= t1)
    if not window.any():
        window = whole
    pulses = act.pulses if act is not None else []
    amp = max((abs(p.peak) for p in pulses), default=abs(act.change) if act is not None else 0.0)
    row = {"flight": flight, "segment": "", "kind": kind, "t0": float(t0), "t1": float(t1),
           "t_input0": float(ti0), "t_input1": float(ti1), "duration": float(t1 - t0),
           "channel": act.channel if act is not None else "", "pulses": len(pulses), "amplitude": float(amp)}
    row.update(condition(cols, window, whole, cfg.geometry, cfg.detents_deg, drop))
    row.update(trims(cols, window))
    return row
