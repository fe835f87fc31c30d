"""Engineering units to SI: a fixed table, no guessing.

`lookup(text)` returns the `Unit` (SI unit string, scale, offset) for a unit as written in a
channel map or a log's units row; `si = raw * scale + offset`. Angles go to rad, speeds to m/s,
pressures to Pa, temperatures to K, `%` to a fraction 0..1, `g` (load factor / acceleration in
standard gravities, 9.80665 m/s^2) to m/s^2, masses to kg, moments of inertia to kg m^2, moments
to N m, areas to m^2. The imperial units are those of SIDPAC's data (fds_init: sec, fps, deg, dps,
dps2, g, psf, slug/ft3, ft, in, lbf, slug, slug-ft2, ft2) and of US flight-test records (knots,
inHg, lbf ft, degR); they derive from the exact foot, pound and standard gravity (slug =
lbf s^2/ft). An unknown unit raises `UnknownUnit`; the caller names the channel and file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..common.physics import G0  # m/s^2, standard gravity

FT = 0.3048  # m
LB = 0.45359237  # kg
LBF = LB * G0  # N
IN = 0.0254  # m
SLUG = LBF / FT  # kg (lbf s^2 / ft)
KT = 1852.0 / 3600.0  # m/s
DEG = math.pi / 180.0  # rad


@dataclass(frozen=True)
class Unit:
    """A unit: `si = raw * scale + offset`, giving values in `si` (an SI unit string)."""

    name: str
    si: str
    scale: float
    offset: float = 0.0

    def same_as(self, other: Unit) -> bool:
        return self.si == other.si and math.isclose(self.scale, other.scale, rel_tol=1e-12) and (
            math.isclose(self.offset, other.offset, rel_tol=1e-12, abs_tol=1e-12)
        )


class UnknownUnit(ValueError):
    """The unit string is not in the table."""


# name: (SI unit, scale, offset, aliases)
_TABLE: dict[str, tuple[str, float, float, tuple[str, ...]]] = {
    # time
    "s": ("s", 1.0, 0.0, ("sec", "second", "seconds")),
    "ms": ("s", 1e-3, 0.0, ("msec",)),
    "min": ("s", 60.0, 0.0, ()),
    "h": ("s", 3600.0, 0.0, ("hr",)),
    # length
    "m": ("m", 1.0, 0.0, ("meter", "metre", "meters", "metres")),
    "mm": ("m", 1e-3, 0.0, ()),
    "cm": ("m", 1e-2, 0.0, ()),
    "km": ("m", 1e3, 0.0, ()),
    "ft": ("m", FT, 0.0, ("feet", "foot")),
    "in": ("m", 0.0254, 0.0, ("inch",)),
    "nmi": ("m", 1852.0, 0.0, ()),
    # speed
    "m/s": ("m/s", 1.0, 0.0, ("m/sec",)),
    "kt": ("m/s", KT, 0.0, ("kts", "knot", "knots", "KTAS", "KCAS", "KIAS")),
    "km/h": ("m/s", 1.0 / 3.6, 0.0, ("kph", "kmh")),
    "ft/s": ("m/s", FT, 0.0, ("ft/sec", "fps")),
    "ft/min": ("m/s", FT / 60.0, 0.0, ("fpm",)),
    "mph": ("m/s", 0.44704, 0.0, ()),
    # angle and angular rates
    "rad": ("rad", 1.0, 0.0, ("radian", "radians")),
    "mrad": ("rad", 1e-3, 0.0, ()),
    "deg": ("rad", DEG, 0.0, ("degree", "degrees", "°")),
    "rad/s": ("rad/s", 1.0, 0.0, ("rad/sec",)),
    "deg/s": ("rad/s", DEG, 0.0, ("deg/sec", "°/s", "dps")),
    "rpm": ("rad/s", 2.0 * math.pi / 60.0, 0.0, ("1/min", "rev/min")),
    "rad/s^2": ("rad/s^2", 1.0, 0.0, ("rad/s2", "rad/sec^2", "rad/sec2")),
    "deg/s^2": ("rad/s^2", DEG, 0.0, ("deg/s2", "deg/sec^2", "deg/sec2", "dps2")),
    # acceleration
    "m/s^2": ("m/s^2", 1.0, 0.0, ("m/s2", "m/sec^2", "m/sec2")),
    "g": ("m/s^2", G0, 0.0, ("g0",)),
    "ft/s^2": ("m/s^2", FT, 0.0, ("ft/s2", "ft/sec^2", "ft/sec2", "fps2")),
    # force, mass
    "N": ("N", 1.0, 0.0, ("newton", "newtons")),
    "kN": ("N", 1e3, 0.0, ()),
    "lbf": ("N", LBF, 0.0, ("pound-force",)),
    "daN": ("N", 10.0, 0.0, ()),
    "kg": ("kg", 1.0, 0.0, ()),
    "lb": ("kg", LB, 0.0, ("lbs", "lbm")),
    "slug": ("kg", SLUG, 0.0, ("slugs",)),
    # area, moment of inertia
    "m^2": ("m^2", 1.0, 0.0, ("m2",)),
    "ft^2": ("m^2", FT**2, 0.0, ("ft2", "sq ft", "sqft")),
    "in^2": ("m^2", IN**2, 0.0, ("in2", "sq in")),
    "kg*m^2": ("kg*m^2", 1.0, 0.0, ("kg m^2", "kg*m2", "kg m2", "kg-m^2", "kg-m2", "kg.m^2", "kgm2")),
    "slug*ft^2": ("kg*m^2", SLUG * FT**2, 0.0, ("slug ft^2", "slug-ft^2", "slug-ft2", "slug*ft2", "slug ft2",
                                                "slug.ft^2", "slugft2")),
    "lbm*ft^2": ("kg*m^2", LB * FT**2, 0.0, ("lbm ft^2", "lbm-ft2", "lb*ft^2", "lb ft^2", "lb-ft2")),
    "lbm*in^2": ("kg*m^2", LB * IN**2, 0.0, ("lbm in^2", "lbm-in2", "lb*in^2", "lb in^2", "lb-in2")),
    # pressure
    "Pa": ("Pa", 1.0, 0.0, ()),
    "hPa": ("Pa", 100.0, 0.0, ()),
    "kPa": ("Pa", 1e3, 0.0, ()),
    "mbar": ("Pa", 100.0, 0.0, ("mb",)),
    "bar": ("Pa", 1e5, 0.0, ()),
    "psf": ("Pa", LBF / FT**2, 0.0, ("lbf/ft^2", "lbf/ft2", "lb/ft^2", "lb/ft2")),
    "psi": ("Pa", LBF / 0.0254**2, 0.0, ("lbf/in^2", "lb/in^2", "lb/in2")),
    "inHg": ("Pa", 3386.389, 0.0, ("in Hg", "in-Hg")),
    # temperature
    "K": ("K", 1.0, 0.0, ("kelvin",)),
    "degC": ("K", 1.0, 273.15, ("C", "°C", "celsius")),
    "degF": ("K", 5.0 / 9.0, 273.15 - 32.0 * 5.0 / 9.0, ("F", "°F", "fahrenheit")),
    "degR": ("K", 5.0 / 9.0, 0.0, ("°R", "rankine")),
    # density
    "kg/m^3": ("kg/m^3", 1.0, 0.0, ("kg/m3",)),
    "slug/ft^3": ("kg/m^3", SLUG / FT**3, 0.0, ("slug/ft3", "slugs/ft^3", "slugs/ft3")),
    # dimensionless
    "1": ("1", 1.0, 0.0, ("-", "", "none", "fraction", "ratio")),
    "%": ("1", 0.01, 0.0, ("percent", "pct")),
    "bool": ("1", 1.0, 0.0, ("boolean", "flag", "on/off")),
    # moment, power, flow
    "N*m": ("N*m", 1.0, 0.0, ("Nm", "N.m", "N m")),
    "ft*lbf": ("N*m", FT * LBF, 0.0, ("ft.lbf", "lbf*ft", "ft-lbf", "lbf ft", "ft lbf", "lbf-ft", "lbf.ft",
                                     "ft-lb", "lb-ft", "ft*lb", "lb*ft", "ft lb", "lb ft")),
    "in*lbf": ("N*m", IN * LBF, 0.0, ("in.lbf", "lbf*in", "in-lbf", "lbf in", "in lbf", "lbf-in", "in-lb",
                                         "lb-in")),
    "W": ("W", 1.0, 0.0, ()),
    "kW": ("W", 1e3, 0.0, ()),
    "shp": ("W", 745.69987158227022, 0.0, ("hp",)),
    "kg/s": ("kg/s", 1.0, 0.0, ()),
    "kg/h": ("kg/s", 1.0 / 3600.0, 0.0, ("kg/hr",)),
    "lb/h": ("kg/s", LB / 3600.0, 0.0, ("lb/hr", "pph")),
    "lb/s": ("kg/s", LB, 0.0, ("lbm/s", "lb/sec")),
}

SI_UNITS = frozenset(v[0] for v in _TABLE.values())
_EXACT_ONLY = frozenset({"kn"})  # "KN" may mean knots or kilonewtons: spell it kN or kt


def _build() -> tuple[dict[str, Unit], dict[str, Unit]]:
    exact: dict[str, Unit] = {}
    for name, (si, scale, offset, aliases) in _TABLE.items():
        unit = Unit(name, si, scale, offset)
        for key in (name, *aliases):
            exact[key] = unit
    folded: dict[str, Unit | None] = {}
    for key, unit in exact.items():
        k = key.lower()
        if k in _EXACT_ONLY:
            continue
        if k in folded and folded[k] is not None and folded[k].name != unit.name:
            folded[k] = None  # ambiguous when case is ignored: exact spelling only
        else:
            folded.setdefault(k, unit)
    return exact, {k: u for k, u in folded.items() if u is not None}


_EXACT, _FOLDED = _build()


def lookup(text: str) -> Unit:
    """The unit written as `text` (exact spelling or an explicit alias; case is ignored only
    where that is unambiguous). Raises UnknownUnit."""
    key = " ".join(str(text).split())
    unit = _EXACT.get(key) or _FOLDED.get(key.lower())
    if unit is None:
        raise UnknownUnit(text)
    return unit


def known() -> list[str]:
    """Unit names in the table (without aliases), for error messages and docs."""
    return list(_TABLE)


def to_si(values, unit: Unit, inplace: bool = False):
    """Values (float numpy array) in `unit` converted to SI. SI values are returned as they are;
    with `inplace` the conversion overwrites `values` (the caller owns the array)."""
    if unit.scale == 1.0 and unit.offset == 0.0:
        return values
    if not inplace:
        return values * unit.scale + unit.offset
    values *= unit.scale
    if unit.offset:
        values += unit.offset
    return values
