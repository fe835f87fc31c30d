"""The canonical channel registry: every channel name tsid knows, its SI unit, angle or not.

One `Channel` per name (`name`, SI `unit`, `angle`: an angle in rad that reports show in deg,
`description`); a name with `<n>` is a pattern for numbered instances (`thrust_<n>`: thrust_1,
thrust_2, ...), and `<channel>_meas` (a measured copy kept by calibrate) has its channel's unit.
Conventions (axes, signs, reference points) are in docs/conventions.md, whose channel table is
checked against this one.

- `channel(name)`: the `Channel` of a canonical name or pattern instance, None otherwise.
- `unit(name)`: its SI unit ("" when the name is not canonical); `is_angle(name)`;
  `is_canonical(name)`; `display(name)`: (factor, unit) that shows an SI value at the edges
  (rad -> deg, rad/s -> deg/s, rad/s^2 -> deg/s^2, else 1 and the SI unit).
- `CANONICAL` the exact names, `PATTERNS` the numbered ones (`PATTERN_RE` matches an instance),
  `ANGLES` the exact angle names.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

DEG = math.pi / 180.0  # rad per deg


@dataclass(frozen=True)
class Channel:
    name: str
    unit: str
    angle: bool
    description: str


def _c(name: str, unit: str, description: str) -> Channel:
    return Channel(name, unit, unit == "rad", description)


# name, SI unit, description; every unit "rad" is an angle
_ENTRIES = (
    _c("t", "s", "time of the log's time base, as recorded"),
    # flow angles, airspeed and air data at the c.g. (after calibrate) or as the log gives them
    _c("v_tas", "m/s", "true airspeed"),
    _c("alpha", "rad", "angle of attack, atan2(w, u)"),
    _c("beta", "rad", "angle of sideslip, asin(v / V)"),
    _c("alpha_vane", "rad", "angle-of-attack vane, local flow at the vane"),
    _c("beta_vane", "rad", "sideslip vane, local flow at the vane"),
    _c("alpha_fus", "rad", "fuselage angle-of-attack vane, local flow"),
    _c("beta_dot", "rad/s", "rate of sideslip"),
    _c("h", "m", "pressure altitude"),
    _c("h_2", "m", "standby (alternate-source) pressure altitude"),
    _c("h_gps", "m", "GPS altitude"),
    _c("h_radio", "m", "height above the terrain (radio altimeter)"),
    _c("hdot", "m/s", "barometric vertical speed, up positive"),
    _c("v_cas", "m/s", "calibrated airspeed"),
    _c("v_cas_2", "m/s", "standby calibrated airspeed"),
    _c("mach", "1", "Mach number"),
    _c("qbar", "Pa", "dynamic pressure"),
    _c("qc", "Pa", "impact pressure (pitot minus static)"),
    _c("p_static", "Pa", "static pressure"),
    _c("rho", "kg/m^3", "air density"),
    _c("sat", "K", "static air temperature"),
    _c("tat", "K", "total air temperature"),
    # body rates, attitudes, specific force
    _c("p", "rad/s", "roll rate, body x"),
    _c("q", "rad/s", "pitch rate, body y"),
    _c("r", "rad/s", "yaw rate, body z"),
    _c("pdot", "rad/s^2", "roll acceleration"),
    _c("qdot", "rad/s^2", "pitch acceleration"),
    _c("rdot", "rad/s^2", "yaw acceleration"),
    _c("phi", "rad", "bank angle (Euler 3-2-1)"),
    _c("theta", "rad", "pitch attitude (Euler 3-2-1)"),
    _c("psi", "rad", "true heading (Euler 3-2-1), continuous"),
    _c("psi_mag", "rad", "magnetic heading"),
    _c("ax", "m/s^2", "specific force x at the accelerometer (about 0 in level flight)"),
    _c("ay", "m/s^2", "specific force y at the accelerometer"),
    _c("az", "m/s^2", "specific force z at the accelerometer (about -9.81 in level flight)"),
    _c("ax_cg", "m/s^2", "specific force x at the c.g."),
    _c("ay_cg", "m/s^2", "specific force y at the c.g."),
    _c("az_cg", "m/s^2", "specific force z at the c.g."),
    _c("ay_cockpit", "m/s^2", "specific force y at the cockpit accelerometer"),
    _c("az_cockpit", "m/s^2", "specific force z at the cockpit accelerometer"),
    # navigation and wind
    _c("v_north", "m/s", "north ground velocity"),
    _c("v_east", "m/s", "east ground velocity"),
    _c("v_down", "m/s", "down ground velocity"),
    _c("v_ground", "m/s", "ground speed"),
    _c("track", "rad", "ground track angle, true"),
    _c("wind_speed", "m/s", "wind speed"),
    _c("wind_dir", "rad", "wind direction (from), true"),
    _c("lat", "rad", "latitude"),
    _c("lon", "rad", "longitude"),
    # controls (surface trailing edge down positive unless said) and configuration
    _c("de", "rad", "elevator, trailing edge down positive"),
    _c("de_l", "rad", "left elevator, trailing edge down positive"),
    _c("de_r", "rad", "right elevator, trailing edge down positive"),
    _c("de_tab", "rad", "elevator trim tab"),
    _c("ih_trim", "rad", "horizontal stabiliser trim, leading edge up positive"),
    _c("da", "rad", "aileron (right - left) / 2, trailing edge down positive"),
    _c("da_l", "rad", "left aileron, trailing edge down positive"),
    _c("da_r", "rad", "right aileron, trailing edge down positive"),
    _c("dr", "rad", "rudder, trailing edge left positive"),
    _c("sp_l", "rad", "left spoiler, up positive"),
    _c("sp_r", "rad", "right spoiler, up positive"),
    _c("dlc_l", "rad", "left direct-lift-control flap"),
    _c("dlc_r", "rad", "right direct-lift-control flap"),
    _c("flap", "rad", "flap deflection (left)"),
    _c("flap_r", "rad", "right flap deflection"),
    _c("flap_select", "rad", "flap selector detent"),
    _c("dsb", "1", "speed brake, fraction 0 (in) .. 1 (out)"),
    _c("dsb_r", "1", "right speed brake, fraction 0..1"),
    _c("gear", "1", "landing gear, fraction 0 (up) .. 1 (down)"),
    _c("gear_nose", "1", "nose gear, fraction 0..1 down"),
    _c("gear_right", "1", "right main gear, fraction 0..1 down"),
    _c("gear_down", "1", "all gear down and locked, 0/1"),
    _c("ramp", "1", "ramp door, fraction 0 (closed) .. 1 (open)"),
    _c("ramp_open", "1", "ramp door fully open, 0/1"),
    _c("load_release", "1", "load released, 0/1"),
    _c("load_exit", "1", "load out of the aircraft, 0/1"),
    _c("column", "m", "control column position, aft positive"),
    _c("wheel", "rad", "control wheel angle, right positive"),
    _c("pedal", "m", "rudder pedal position, right pedal forward positive"),
    _c("f_column", "N", "column force, pull positive"),
    _c("f_wheel", "N", "wheel force, right positive"),
    _c("f_pedal", "N", "pedal force, right pedal positive"),
    # engines
    _c("thrust", "N", "total net thrust"),
    _c("thrust_<n>", "N", "net thrust of engine n"),
    _c("pla_<n>", "rad", "power lever angle of engine n"),
    _c("torque_<n>", "1", "torque of engine n, fraction of its reference"),
    _c("rpm_<n>", "1", "propeller or shaft speed of engine n, fraction of its reference"),
    _c("fuel_flow_<n>", "kg/s", "fuel flow of engine n"),
    _c("tgt_<n>", "K", "turbine gas temperature of engine n"),
    _c("blade_<n>", "rad", "propeller blade angle of engine n"),
    _c("oil_temp_<n>", "K", "oil temperature of engine n"),
    _c("n1_l", "1", "left engine N1, fraction"),
    _c("n1_r", "1", "right engine N1, fraction"),
    # mass and balance
    _c("mass", "kg", "gross mass"),
    _c("fuel_qty", "kg", "fuel on board"),
    _c("fuel_used", "kg", "fuel used since the record start"),
    _c("xcg", "m", "c.g. x, body axes from the reference point (forward positive)"),
    _c("ycg", "m", "c.g. y, body axes from the reference point"),
    _c("zcg", "m", "c.g. z, body axes from the reference point"),
    _c("xcg_mac", "1", "c.g. as a fraction of the MAC (% MAC at the edges)"),
    _c("ixx", "kg*m^2", "roll moment of inertia"),
    _c("iyy", "kg*m^2", "pitch moment of inertia"),
    _c("izz", "kg*m^2", "yaw moment of inertia"),
    _c("ixz", "kg*m^2", "product of inertia Ixz"),
    # discretes and record keeping
    _c("event", "1", "pilot event button, 0/1"),
    _c("test_point", "1", "test point number"),
    _c("stall_warning", "1", "stall warning, 0/1"),
    _c("weight_on_wheels", "1", "weight on wheels, 0/1"),
    _c("time_of_day", "s", "time of day (UTC)"),
)

CHANNELS: dict[str, Channel] = {c.name: c for c in _ENTRIES if "<n>" not in c.name}
PATTERNS: dict[str, Channel] = {c.name: c for c in _ENTRIES if "<n>" in c.name}
CANONICAL = frozenset(CHANNELS)
PATTERN_RE = re.compile("^(" + "|".join(re.escape(p[: -len("_<n>")]) for p in PATTERNS) + r")_\d+$")
ANGLES = frozenset(n for n, c in CHANNELS.items() if c.angle)
_NUMBERED = re.compile(r"^(.*)_(\d+)$")
MEASURED = "_meas"


def channel(name: str) -> Channel | None:
    """The registry entry of a canonical name (a pattern's entry for `thrust_2`, the
    channel's for `alpha_meas`); None when the name is not canonical."""
    c = CHANNELS.get(name)
    if c is not None:
        return c
    m = _NUMBERED.match(name)
    if m:
        c = PATTERNS.get(f"{m.group(1)}_<n>")
        if c is not None:
            return c
    if name.endswith(MEASURED) and len(name) > len(MEASURED):
        return channel(name[: -len(MEASURED)])
    return None


def unit(name: str) -> str:
    """SI unit of a canonical channel; "" when the name is not canonical."""
    c = channel(name)
    return c.unit if c is not None else ""


def is_angle(name: str) -> bool:
    c = channel(name)
    return c is not None and c.angle


def is_canonical(name: str) -> bool:
    return channel(name) is not None


_SHOWN = {"rad": (180.0 / math.pi, "deg"), "rad/s": (180.0 / math.pi, "deg/s"), "rad/s^2": (180.0 / math.pi, "deg/s^2")}


def display(name: str) -> tuple[float, str]:
    """(factor, unit) to show a channel's SI value at the edges (reports, figures, tables)."""
    return shown(unit(name))


def shown(si: str) -> tuple[float, str]:
    """(factor, unit) to show a value in SI unit `si`: rad as deg, rad/s as deg/s, the rest as is."""
    return _SHOWN.get(si, (1.0, si))


def table() -> list[tuple[str, str, str]]:
    """(name, SI unit, description) of every entry, patterns included, in registry order."""
    return [(c.name, c.unit, c.description) for c in _ENTRIES]
