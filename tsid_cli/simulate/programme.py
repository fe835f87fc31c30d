"""The flight-test programme: campaign.toml -> validated tests (the campaign file's schema).

`load_campaign(path, full=False)` reads the campaign (format in docs/simulate.md) and expands it
into `Test`s: the basic system-identification grid (4 altitudes x 5 speeds x 5 flaps x 3 c.g.;
a documented default subset unless `full`), speed-brake tests (apply, hold, retract), gear tests
(gear down and the same sequence gear up), ramp-door tests (open, manoeuvres, close; and closed),
load drops, and any explicit `[[tests]]`. Errors name the file and the key. `select` picks tests
by name pattern; `test_seed` gives each test its own random stream. A test's fields are as flown:
angles in deg, speeds in kt CAS, altitudes in ft (SI from `Test.h_m`, `Mac`).
"""

from __future__ import annotations

import fnmatch
import math
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..common.files import read_toml
from ..errors import TsidError

FT = 0.3048
KT = 1852.0 / 3600.0
DEG = math.pi / 180.0
MANOEUVRES = ("elevator_3211", "elevator_pulse", "bank_to_bank", "rudder_doublet", "throttle_step",
              "elevator_step", "hold", "level_turn", "stall_approach")
PILOTED = ("level_turn", "stall_approach")   # flown closed loop by the pilot model (pilot.py)
KINDS = ("sysid", "speedbrake", "gear", "ramp", "loaddrop", "hold", "turn", "stall")
SURFACES = ("de", "da", "dr")


@dataclass(frozen=True)
class Mac:
    """The truth model's mean aerodynamic chord: length c (m) and leading edge x (m, datum)."""

    c: float
    x_le: float

    def x(self, frac: float) -> float:
        """Body x (m from the datum, positive forward) of a point at `frac` of the MAC."""
        return self.x_le - frac * self.c

    def frac(self, x: float) -> float:
        """Fraction of the MAC of a body x (m from the datum)."""
        return (self.x_le - x) / self.c


@dataclass(frozen=True)
class Doublet:
    """A doublet superimposed on a piloted manoeuvre: +A for width_s, -A for width_s, on a
    surface (de, da, dr); at_s from the start of the turn's hold or of the stall approach."""

    at_s: float
    amplitude_deg: float
    width_s: float = 1.0
    surface: str = "de"


@dataclass(frozen=True)
class Manoeuvre:
    kind: str
    at_s: float
    amplitude: float = 0.0    # deg (surfaces) or lever fraction (throttle)
    width_s: float = 1.0      # step/pulse width; "unit" of a 3-2-1-1
    auto_unit: bool = False   # 3-2-1-1 unit from the true airspeed: clip(75 / V, 0.4, 1.2) s
    max_deg: float | None = None
    min_deg: float | None = None
    # piloted manoeuvres (level_turn, stall_approach)
    bank_deg: float = 30.0          # level turn: bank held (deg), its direction, hold time (s)
    direction: str = "right"
    hold_s: float = 30.0
    roll_rate_deg_s: float = 5.0    # roll-in and roll-out rate (deg/s)
    alpha_deg: float = 10.0         # stall approach: alpha reached (deg), speed bleed (kt/s CAS)
    bleed_kt_s: float = 1.0
    recover_deg: float = 3.0        # recovery: alpha lowered by this (deg) in recover_s (s)
    recover_s: float = 3.0
    doublets: tuple[Doublet, ...] = ()


LEGACY = ("kind", "at_s", "amplitude", "width_s", "auto_unit", "max_deg", "min_deg")


def manoeuvre_record(m: Manoeuvre) -> dict:
    """The manoeuvre as the truth sidecar lists it (the open-loop kinds with their own fields only)."""
    from dataclasses import asdict

    rec = asdict(m)
    return rec if m.kind in PILOTED else {k: rec[k] for k in LEGACY}


@dataclass(frozen=True)
class Test:
    """One test: a log. Angles in the fields are deg, speeds kt CAS, altitudes ft, as flown."""

    name: str
    kind: str
    altitude_ft: float
    speed_kcas: float
    flap_deg: float = 0.0
    cg_mac: float = 0.28
    mass_kg: float = 40000.0
    fuel_kg: float = 9000.0
    duration_s: float = 140.0
    gear: float = 0.0                        # initial gear position 0..1
    ramp: float = 0.0                        # initial ramp position 0..1
    manoeuvres: tuple[Manoeuvre, ...] = ()
    sb_level: float = 0.0                    # speed brake: level, apply time, hold, rate
    sb_apply_s: float = 0.0
    sb_hold_s: float = 0.0
    sb_rate_per_s: float = 0.5
    gear_moves: tuple[tuple[float, float, float], ...] = ()   # (start s, target 0..1, travel s)
    ramp_moves: tuple[tuple[float, float, float], ...] = ()
    load_kg: float = 0.0                     # load drop (Eqs. 2-3)
    load_x0_m: float = 0.0
    load_release_s: float = 1e9
    load_travel_s: float = 1.5
    aircraft_x_m: float | None = None        # c.g. of the aircraft without the load (load tests)
    heading_deg: float = 90.0
    wind_kt: float = 0.0
    wind_from_deg: float = 0.0
    turbulence: str | float = "none"
    pilot_noise_deg: float = 0.05
    pilot_noise_pla: float = 0.002
    amplitude_qbar_pa: float = 4000.0
    test_point: int = 0

    @property
    def h_m(self) -> float:
        return self.altitude_ft * FT

    @property
    def t_load_out(self) -> float:
        return self.load_release_s + self.load_travel_s if self.load_kg > 0 else 1e9


@dataclass
class Campaign:
    path: Path
    name: str
    truth: Path
    channels: Path
    rate_hz: float
    seed: int
    clock_start_s: float
    site: dict[str, float]
    tests: list[Test]
    effects: dict[str, dict[str, float]]
    mac: Mac
    gap_s: float = 600.0


# ---------------------------------------------------------------------------- campaign file

def load_campaign(path: Path | str, full: bool = False) -> Campaign:
    """Read campaign.toml and expand its tests (the full basic grid when `full`)."""
    path = Path(path)
    if path.is_dir():
        path = path / "campaign.toml"
    doc = read_toml(path, "campaign file")
    _keys(doc, {"campaign", "defaults", "sequences", "grid", "speedbrake", "gear", "ramp", "loaddrop",
                "tests", "effects"}, path, "top level")
    head = _table(doc, "campaign", path)
    _keys(head, {"name", "truth", "channels", "rate_hz", "seed", "clock_start_s", "site", "gap_s"},
          path, "[campaign]")
    for key in ("truth", "channels"):
        if not isinstance(head.get(key), str):
            raise TsidError(f"{path}: [campaign] needs {key} = \"<file>\" (relative to the campaign file)")
    truth = (path.parent / head["truth"]).resolve()
    mac = _mac(truth, path)
    defaults = _table(doc, "defaults", path)
    sequences = {name: _sequence(spec, path, name) for name, spec in _table(doc, "sequences", path).items()}
    tests: list[Test] = []
    base = _defaults(defaults, path)
    if "grid" in doc:
        tests += _grid(doc["grid"], base, sequences, path, full)
    if "speedbrake" in doc:
        tests += _speedbrake(doc["speedbrake"], base, path)
    if "gear" in doc:
        tests += _gear(doc["gear"], base, sequences, path)
    if "ramp" in doc:
        tests += _ramp(doc["ramp"], base, sequences, path)
    if "loaddrop" in doc:
        tests += _loaddrop(doc["loaddrop"], base, sequences, path, mac)
    for i, spec in enumerate(doc.get("tests", [])):
        tests.append(_explicit(spec, base, sequences, path, i))
    names = [t.name for t in tests]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise TsidError(f"{path}: test name '{dup[0]}' appears twice")
    tests = [replace(t, test_point=i + 1) for i, t in enumerate(tests)]
    effects = {}
    for name, spec in _table(doc, "effects", path).items():
        if not isinstance(spec, dict) or not isinstance(spec.get("set"), dict):
            raise TsidError(f"{path}: [effects.{name}] needs set = {{ parameter = value, ... }}")
        _keys(spec, {"set", "description"}, path, f"[effects.{name}]")
        effects[name] = {str(k): float(v) for k, v in spec["set"].items()}
    site = head.get("site", {})
    _keys(site, {"lat_deg", "lon_deg", "terrain_ft", "mag_var_deg"}, path, "[campaign] site")
    return Campaign(
        path=path, name=str(head.get("name", path.stem)),
        truth=truth, channels=(path.parent / head["channels"]).resolve(), mac=mac,
        rate_hz=_num(head, "rate_hz", path, "[campaign]", 50.0), seed=int(head.get("seed", 0)),
        clock_start_s=_num(head, "clock_start_s", path, "[campaign]", 32400.0),
        site={"lat_deg": float(site.get("lat_deg", 48.716)), "lon_deg": float(site.get("lon_deg", 11.534)),
              "terrain_ft": float(site.get("terrain_ft", 1220.0)), "mag_var_deg": float(site.get("mag_var_deg", 2.5))},
        tests=tests, effects=effects, gap_s=_num(head, "gap_s", path, "[campaign]", 600.0),
    )


def _mac(truth: Path, path: Path) -> Mac:
    """MAC length and leading edge from the truth model's [geometry] (read as TOML, not compiled)."""
    if not truth.is_file():
        raise TsidError(f"{path}: [campaign] truth: {truth} not found")
    geo = read_toml(truth, "truth model").get("geometry", {})
    try:
        return Mac(float(geo["c"]), float(geo["x_mac_le"]))
    except (KeyError, TypeError, ValueError):
        raise TsidError(f"{truth}: [geometry] needs numbers c and x_mac_le (MAC length and leading edge)") from None


def select(tests: list[Test], only: list[str] | None, path: Path) -> list[Test]:
    """Tests whose name matches one of the patterns (fnmatch); an unmatched pattern is an error."""
    if not only:
        return tests
    chosen = []
    for pat in only:
        hit = [t for t in tests if fnmatch.fnmatchcase(t.name, pat)]
        if not hit:
            raise TsidError(f"{path}: --only '{pat}' matches no test (tests: {', '.join(t.name for t in tests[:8])}"
                            f"{', ...' if len(tests) > 8 else ''})")
        chosen += [t for t in hit if t not in chosen]
    return [t for t in tests if t in chosen]


def test_seed(seed: int, name: str) -> np.random.SeedSequence:
    """Per-test seed: the same test gets the same noise whatever else is simulated with it."""
    return np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())])


_DEFAULT_KEYS = {
    "mass_kg", "cg_mac", "fuel_kg", "heading_deg", "wind_kt", "wind_from_deg", "turbulence",
    "pilot_noise_deg", "pilot_noise_pla", "amplitude_qbar_pa",
}


def _defaults(spec: dict, path: Path) -> dict[str, Any]:
    _keys(spec, _DEFAULT_KEYS, path, "[defaults]")
    out = {}
    for k, v in spec.items():
        if k == "turbulence":
            from .turbulence import INTENSITY_M_S

            if not (isinstance(v, int | float) or v in INTENSITY_M_S):
                raise TsidError(f"{path}: [defaults] turbulence must be one of {', '.join(INTENSITY_M_S)} or m/s")
            out[k] = v
        else:
            out[k] = _num(spec, k, path, "[defaults]")
    return out


def _sequence(spec: Any, path: Path, name: str) -> tuple[float, tuple[Manoeuvre, ...]]:
    where = f"[sequences.{name}]"
    if not isinstance(spec, dict):
        raise TsidError(f"{path}: {where} must be a table")
    _keys(spec, {"duration_s", "manoeuvres"}, path, where)
    out = []
    for i, m in enumerate(spec.get("manoeuvres", [])):
        out.append(_manoeuvre(m, path, f"{where} manoeuvres[{i}]"))
    return _num(spec, "duration_s", path, where), tuple(sorted(out, key=lambda m: m.at_s))


TURN_KEYS = {"kind", "at_s", "bank_deg", "direction", "hold_s", "roll_rate_deg_s", "doublets"}
STALL_KEYS = {"kind", "at_s", "alpha_deg", "bleed_kt_s", "recover_deg", "recover_s", "doublets"}


def _manoeuvre(m: Any, path: Path, where: str) -> Manoeuvre:
    if not isinstance(m, dict):
        raise TsidError(f"{path}: {where} must be a table")
    kind = m.get("kind")
    if kind in PILOTED:
        return _piloted(m, kind, path, where)
    _keys(m, {"kind", "at_s", "amplitude_deg", "amplitude", "width_s", "unit_s", "max_deg", "min_deg"},
          path, where)
    if kind not in MANOEUVRES:
        raise TsidError(f"{path}: {where}: kind {kind!r} is not one of {', '.join(MANOEUVRES)}")
    unit = m.get("unit_s", m.get("width_s", 1.0))
    auto = unit == "auto"
    return Manoeuvre(
        kind=kind, at_s=_num(m, "at_s", path, where),
        amplitude=float(m.get("amplitude_deg", m.get("amplitude", 0.0))),
        width_s=1.0 if auto else float(unit), auto_unit=auto,
        max_deg=None if "max_deg" not in m else float(m["max_deg"]),
        min_deg=None if "min_deg" not in m else float(m["min_deg"]),
    )


def _piloted(m: dict, kind: str, path: Path, where: str) -> Manoeuvre:
    """A level turn or a stall approach (keys in docs/simulate.md), checked."""
    _keys(m, TURN_KEYS if kind == "level_turn" else STALL_KEYS, path, where)
    out = Manoeuvre(kind=kind, at_s=_num(m, "at_s", path, where))
    fields = {}
    if kind == "level_turn":
        for key, lo, hi in (("bank_deg", 15.0, 60.0), ("hold_s", 5.0, 300.0), ("roll_rate_deg_s", 1.0, 15.0)):
            fields[key] = _num(m, key, path, where, getattr(out, key))
            if not lo <= fields[key] <= hi:
                raise TsidError(f"{path}: {where} '{key}' must lie in {lo:g}..{hi:g}, got {fields[key]:g}")
        fields["direction"] = m.get("direction", "right")
        if fields["direction"] not in ("left", "right"):
            raise TsidError(f"{path}: {where} 'direction' must be \"left\" or \"right\", got {fields['direction']!r}")
        span = fields["hold_s"]
    else:
        for key, lo, hi in (("alpha_deg", 2.0, 11.0), ("bleed_kt_s", 0.2, 3.0), ("recover_deg", 0.5, 10.0),
                            ("recover_s", 1.0, 20.0)):
            fields[key] = _num(m, key, path, where, getattr(out, key))
            if not lo <= fields[key] <= hi:
                raise TsidError(f"{path}: {where} '{key}' must lie in {lo:g}..{hi:g}, got {fields[key]:g}")
        span = None
    doublets = []
    for j, d in enumerate(m.get("doublets", [])):
        w = f"{where} doublets[{j}]"
        _keys(d, {"at_s", "amplitude_deg", "width_s", "surface"}, path, w)
        surface = d.get("surface", "de")
        if surface not in SURFACES or (kind == "level_turn" and surface != "de"):
            allowed = "de" if kind == "level_turn" else ", ".join(SURFACES)
            raise TsidError(f"{path}: {w} 'surface' must be one of {allowed}, got {surface!r}")
        dbl = Doublet(_num(d, "at_s", path, w), _num(d, "amplitude_deg", path, w),
                      _num(d, "width_s", path, w, 1.0), surface)
        if dbl.at_s < 0 or dbl.width_s <= 0 or (span is not None and dbl.at_s + 2 * dbl.width_s > span):
            raise TsidError(f"{path}: {w}: the doublet ({dbl.at_s:g} s + 2 x {dbl.width_s:g} s) must lie "
                            + (f"within the hold (0..{span:g} s)" if span is not None else "after the start"))
        doublets.append(dbl)
    return replace(out, doublets=tuple(sorted(doublets, key=lambda d: d.at_s)), **fields)


def _seq(sequences: dict, name: Any, path: Path, where: str, offset: float = 0.0):
    if name not in sequences:
        raise TsidError(f"{path}: {where}: sequence {name!r} is not defined (have: {', '.join(sequences) or 'none'})")
    dur, ms = sequences[name]
    return dur + offset, tuple(replace(m, at_s=m.at_s + offset) for m in ms)


def _grid(spec: dict, base: dict, sequences: dict, path: Path, full: bool) -> list[Test]:
    where = "[grid]"
    _keys(spec, {"sequence", "altitudes_ft", "flaps_deg", "cg_mac", "speeds_kcas", "default"}, path, where)
    alts = [float(a) for a in spec.get("altitudes_ft", [])]
    flaps = [float(f) for f in spec.get("flaps_deg", [])]
    cgs = [float(c) for c in spec.get("cg_mac", [])]
    speeds = spec.get("speeds_kcas", {})
    table = {}
    for f in flaps:
        key = f"flap_{f:g}"
        row = speeds.get(key)
        if row is None:
            raise TsidError(f"{path}: [grid.speeds_kcas] needs {key} = [5 speeds] or one list per altitude")
        per_alt = row if row and isinstance(row[0], list) else [row] * len(alts)
        if len(per_alt) != len(alts):
            raise TsidError(f"{path}: [grid.speeds_kcas] {key}: {len(per_alt)} rows for {len(alts)} altitudes")
        for a, r in zip(alts, per_alt, strict=True):
            table[(a, f)] = [float(v) for v in r]
    dur, ms = _seq(sequences, spec.get("sequence", "sysid"), path, where)
    points = []
    if full:
        for a in alts:
            for f in flaps:
                for k in range(len(table[(a, f)])):
                    for c in cgs:
                        points.append((a, f, k, c))
    else:
        for i, rule in enumerate(spec.get("default", [])):
            w = f"[[grid.default]] {i + 1}"
            _keys(rule, {"altitudes_ft", "flaps_deg", "speed_index", "cg_mac"}, path, w)
            for a in rule.get("altitudes_ft", alts):
                for f in rule.get("flaps_deg", flaps):
                    if (float(a), float(f)) not in table:
                        raise TsidError(f"{path}: {w}: altitude {a} / flap {f} is not in the grid")
                    for k in rule.get("speed_index", range(len(table[(float(a), float(f))]))):
                        if not 0 <= k < len(table[(float(a), float(f))]):
                            raise TsidError(f"{path}: {w}: speed_index {k} out of range")
                        for c in rule.get("cg_mac", [0.28]):
                            p = (float(a), float(f), int(k), float(c))
                            if p not in points:
                                points.append(p)
    tests = []
    for a, f, k, c in points:
        v = table[(a, f)][k]
        name = f"sysid_h{a / 1000:02.0f}_v{v:03.0f}_f{f:02.0f}_cg{c * 100:02.0f}"
        tests.append(Test(name=name, kind="sysid", altitude_ft=a, speed_kcas=v, flap_deg=f,
                          duration_s=dur, manoeuvres=ms, **{**base, "cg_mac": c}))
    return tests


def _speedbrake(spec: dict, base: dict, path: Path) -> list[Test]:
    where = "[speedbrake]"
    _keys(spec, {"conditions", "levels", "apply_s", "hold_s", "rate_per_s", "duration_s"}, path, where)
    tests = []
    for i, c in enumerate(spec.get("conditions", [])):
        _keys(c, {"altitude_ft", "speed_kcas", "flap_deg"}, path, f"{where} conditions[{i}]")
        for lev in spec.get("levels", [0.4, 1.0]):
            a, v, f = float(c["altitude_ft"]), float(c["speed_kcas"]), float(c.get("flap_deg", 0.0))
            name = f"sb{lev * 100:03.0f}_h{a / 1000:02.0f}_v{v:03.0f}_f{f:02.0f}"
            tests.append(Test(
                name=name, kind="speedbrake", altitude_ft=a, speed_kcas=v, flap_deg=f,
                duration_s=_num(spec, "duration_s", path, where, 40.0), sb_level=float(lev),
                sb_apply_s=_num(spec, "apply_s", path, where, 5.0), sb_hold_s=_num(spec, "hold_s", path, where, 8.0),
                sb_rate_per_s=_num(spec, "rate_per_s", path, where, 0.5), **base))
    return tests


def _gear(spec: dict, base: dict, sequences: dict, path: Path) -> list[Test]:
    where = "[gear]"
    _keys(spec, {"altitude_ft", "speeds_kcas", "flap_deg", "sequence", "repeat_up"}, path, where)
    dur, ms = _seq(sequences, spec.get("sequence", "sysid"), path, where)
    a, f = _num(spec, "altitude_ft", path, where), float(spec.get("flap_deg", 0.0))
    tests = []
    for v in spec.get("speeds_kcas", []):
        for g in ((1.0, 0.0) if spec.get("repeat_up", True) else (1.0,)):
            name = f"gear{'dn' if g else 'up'}_h{a / 1000:02.0f}_v{float(v):03.0f}_f{f:02.0f}"
            tests.append(Test(name=name, kind="gear", altitude_ft=a, speed_kcas=float(v), flap_deg=f,
                              duration_s=dur, manoeuvres=ms, gear=g, **base))
    return tests


def _ramp(spec: dict, base: dict, sequences: dict, path: Path) -> list[Test]:
    where = "[ramp]"
    _keys(spec, {"altitude_ft", "speed_kcas", "flap_deg", "sequence", "open_s", "travel_s",
                 "sequence_start_s", "close_after_s", "repeat_closed"}, path, where)
    a, v = _num(spec, "altitude_ft", path, where), _num(spec, "speed_kcas", path, where)
    f = float(spec.get("flap_deg", 0.0))
    t_open, travel = _num(spec, "open_s", path, where, 5.0), _num(spec, "travel_s", path, where, 15.0)
    start = _num(spec, "sequence_start_s", path, where, t_open + travel + 5.0)
    dur, ms = _seq(sequences, spec.get("sequence", "sysid"), path, where, offset=start)
    close = dur + _num(spec, "close_after_s", path, where, 0.0)
    tag = f"h{a / 1000:02.0f}_v{v:03.0f}_f{f:02.0f}"
    tests = [Test(name=f"ramp_{tag}", kind="ramp", altitude_ft=a, speed_kcas=v, flap_deg=f,
                  duration_s=close + travel + 5.0, manoeuvres=ms,
                  ramp_moves=((t_open, 1.0, travel), (close, 0.0, travel)), **base)]
    if spec.get("repeat_closed", True):
        dur0, ms0 = _seq(sequences, spec.get("sequence", "sysid"), path, where)
        tests.append(Test(name=f"rampclosed_{tag}", kind="sysid", altitude_ft=a, speed_kcas=v, flap_deg=f,
                          duration_s=dur0, manoeuvres=ms0, **base))
    return tests


def _loaddrop(spec: dict, base: dict, sequences: dict, path: Path, mac: Mac) -> list[Test]:
    where = "[loaddrop]"
    _keys(spec, {"altitude_ft", "speed_kcas", "flap_deg", "aircraft_kg", "cg_after_mac", "load_x0_m",
                 "loads_kg", "release_s", "travel_s", "ramp_close_s", "ramp_travel_s", "duration_s",
                 "manoeuvres"}, path, where)
    a, v = _num(spec, "altitude_ft", path, where), _num(spec, "speed_kcas", path, where)
    f = float(spec.get("flap_deg", 0.0))
    m_ac = _num(spec, "aircraft_kg", path, where)
    x_ac = mac.x(_num(spec, "cg_after_mac", path, where))
    x0 = _num(spec, "load_x0_m", path, where)
    rel, travel = _num(spec, "release_s", path, where, 10.0), _num(spec, "travel_s", path, where, 1.5)
    rt = _num(spec, "ramp_travel_s", path, where, 15.0)
    ms = tuple(_manoeuvre(m, path, f"{where} manoeuvres[{i}]") for i, m in enumerate(spec.get("manoeuvres", [])))
    tests = []
    for load in spec.get("loads_kg", []):
        load = float(load)
        total = m_ac + load
        cg = mac.frac((m_ac * x_ac + load * x0) / total)
        tests.append(Test(
            name=f"drop{load:04.0f}_h{a / 1000:02.0f}_v{v:03.0f}_f{f:02.0f}", kind="loaddrop", altitude_ft=a,
            speed_kcas=v, flap_deg=f, duration_s=_num(spec, "duration_s", path, where, 60.0), ramp=1.0,
            ramp_moves=((_num(spec, "ramp_close_s", path, where, 35.0), 0.0, rt),), load_kg=load, load_x0_m=x0,
            load_release_s=rel, load_travel_s=travel, aircraft_x_m=x_ac, manoeuvres=ms,
            **{**base, "mass_kg": total, "cg_mac": cg}))
    return tests


def _explicit(spec: Any, base: dict, sequences: dict, path: Path, i: int) -> Test:
    where = f"[[tests]] {i + 1}"
    if not isinstance(spec, dict):
        raise TsidError(f"{path}: {where} must be a table")
    allowed = {"name", "kind", "altitude_ft", "speed_kcas", "flap_deg", "sequence", "duration_s", "gear",
               "ramp", "sb_level", "sb_apply_s", "sb_hold_s", "sb_rate_per_s", "manoeuvres"} | _DEFAULT_KEYS
    _keys(spec, allowed, path, where)
    if not isinstance(spec.get("name"), str):
        raise TsidError(f"{path}: {where}: needs name = \"...\"")
    kind = spec.get("kind", "sysid")
    if kind not in KINDS or kind == "loaddrop":
        raise TsidError(f"{path}: {where}: kind {kind!r} is not one of "
                        "sysid, speedbrake, gear, ramp, hold, turn, stall")
    dur, ms = (0.0, ())
    if "sequence" in spec:
        dur, ms = _seq(sequences, spec["sequence"], path, where)
    ms = ms + tuple(_manoeuvre(m, path, f"{where} manoeuvres[{j}]") for j, m in enumerate(spec.get("manoeuvres", [])))
    fields = {**base, **_defaults({k: v for k, v in spec.items() if k in _DEFAULT_KEYS}, path)}
    for k in ("gear", "ramp", "sb_level", "sb_apply_s", "sb_hold_s", "sb_rate_per_s"):
        if k in spec:
            fields[k] = _num(spec, k, path, where)
    return Test(name=spec["name"], kind=kind, altitude_ft=_num(spec, "altitude_ft", path, where),
                speed_kcas=_num(spec, "speed_kcas", path, where), flap_deg=float(spec.get("flap_deg", 0.0)),
                duration_s=_num(spec, "duration_s", path, where, dur or 60.0),
                manoeuvres=tuple(sorted(ms, key=lambda m: m.at_s)), **fields)


def _keys(table: Any, allowed: set[str], path: Path, where: str) -> None:
    if not isinstance(table, dict):
        raise TsidError(f"{path}: {where} must be a table")
    for k in table:
        if k not in allowed:
            raise TsidError(f"{path}: unknown key '{k}' in {where} (allowed: {', '.join(sorted(allowed))})")


def _table(doc: dict, key: str, path: Path) -> dict:
    val = doc.get(key, {})
    if not isinstance(val, dict):
        raise TsidError(f"{path}: [{key}] must be a table")
    return val


def _num(table: dict, key: str, path: Path, where: str, default: float | None = None) -> float:
    if key not in table:
        if default is None:
            raise TsidError(f"{path}: {where} needs '{key}'")
        return default
    val = table[key]
    if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
        raise TsidError(f"{path}: {where} '{key}' must be a number, got {val!r}")
    return float(val)


__all__ = [
    "Campaign",
    "DEG",
    "Doublet",
    "FT",
    "KINDS",
    "KT",
    "LEGACY",
    "MANOEUVRES",
    "Mac",
    "Manoeuvre",
    "PILOTED",
    "STALL_KEYS",
    "SURFACES",
    "TURN_KEYS",
    "Test",
    "load_campaign",
    "manoeuvre_record",
    "select",
    "test_seed",
]
