"""Units table (known conversions from their definitions) and channel-map validation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tsid_cli.errors import TsidError
from tsid_cli.io import units as U
from tsid_cli.io.channelmap import evaluate, load_map

# (unit, raw value, SI value): each from a definition, not from the table
KNOWN = [
    ("s", 2.0, 2.0), ("ms", 250.0, 0.25), ("m", 3.0, 3.0), ("ft", 1.0, 0.3048), ("km", 1.5, 1500.0),
    ("m/s", 7.0, 7.0), ("kt", 1.0, 1852 / 3600), ("knots", 100.0, 51.4444444444), ("km/h", 36.0, 10.0),
    ("ft/s", 10.0, 3.048), ("ft/min", 1000.0, 5.08), ("deg", 180.0, math.pi), ("rad", 1.0, 1.0),
    ("deg/s", 90.0, math.pi / 2), ("deg/sec", 90.0, math.pi / 2), ("rad/s", 0.1, 0.1),
    ("deg/s^2", 1.0, math.pi / 180), ("rad/s^2", 2.0, 2.0), ("g", 1.0, 9.80665), ("m/s^2", 9.0, 9.0),
    ("ft/s^2", 32.174049, 9.80665), ("N", 5.0, 5.0), ("kN", 1.0, 1000.0), ("lbf", 1.0, 4.4482216152605),
    ("kg", 2.0, 2.0), ("lb", 1.0, 0.45359237), ("Pa", 101325.0, 101325.0), ("hPa", 1013.25, 101325.0),
    ("mbar", 1013.25, 101325.0), ("psf", 2116.2166, 101325.0), ("psi", 14.695949, 101325.0),
    ("inHg", 29.921260, 101325.0), ("K", 288.15, 288.15), ("degC", 15.0, 288.15), ("degF", 59.0, 288.15),
    ("degF", -40.0, 233.15), ("kg/m^3", 1.225, 1.225), ("slug/ft^3", 0.002376892, 1.225), ("%", 55.0, 0.55),
    ("1", 0.3, 0.3), ("rpm", 60.0, 2 * math.pi), ("N*m", 4.0, 4.0), ("W", 10.0, 10.0), ("kW", 1.0, 1000.0),
    ("shp", 1.0, 745.699872), ("kg/s", 1.0, 1.0), ("kg/h", 3600.0, 1.0), ("lb/h", 3600.0, 0.45359237),
    ("bool", 1.0, 1.0), ("DEG/S", 180.0, math.pi), ("RAD/S2", 1.0, 1.0), ("M/S", 2.0, 2.0),
]


@pytest.mark.parametrize(("unit", "raw", "si"), KNOWN)
def test_known_conversions(unit, raw, si):
    u = U.lookup(unit)
    assert U.to_si(np.array([raw]), u)[0] == pytest.approx(si, rel=2e-6)


def test_si_units_and_refusals():
    assert U.lookup("deg/s").si == "rad/s" and U.lookup("hPa").si == "Pa" and U.lookup("%").si == "1"
    for bad in ("furlong", "KN", "deg/hr", "degs", "x"):
        with pytest.raises(U.UnknownUnit):
            U.lookup(bad)
    assert U.lookup("kN").si == "N" and U.lookup("kt").si == "m/s"
    assert U.lookup("deg").same_as(U.lookup("DEG")) and not U.lookup("deg").same_as(U.lookup("rad"))


def _map(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "map.toml"
    p.write_text(text)
    return p


GOOD = """
[map]
aircraft = "X"
sample_rate_hz = 50.0
configuration = ["gear"]
[channels.t]
source = "time"
unit = "ms"
[channels.da_l]
source = 2
unit = "deg"
[channels.da_r]
source = 3
unit = "deg"
calibration = [0.5, 2.0]
range = [-0.5, 0.5]
[channels.da_r.sensor]
noise = 0.01
bias = 0.0
[channels.da]
expr = "(da_r - da_l) / 2"
unit = "rad"
[channels.mix]
expr = "sqrt(abs(da * 2)) + atan2(da_l, 1.0) - -3"
[channels.gear]
source = "GEAR"
unit = "bool"
required = false
"""


def test_good_map_parses(tmp_path):
    m = load_map(_map(tmp_path, GOOD))
    assert [c.name for c in m.channels] == ["t", "da_l", "da_r", "gear", "da", "mix"]
    assert m.sample_rate_hz == 50.0 and m.configuration == ("gear",) and m.aircraft == "X"
    assert m.channel("da_r").calibration == (0.5, 2.0) and m.channel("da_r").range == (-0.5, 0.5)
    assert m.channel("gear").required is False and m.channel("t").unit.name == "ms"
    sig = {"da_l": np.array([0.1, -0.2]), "da_r": np.array([0.3, 0.2])}
    sig["da"] = evaluate(m.channel("da").tree, sig)
    np.testing.assert_allclose(sig["da"], [0.1, 0.2])
    got = evaluate(m.channel("mix").tree, sig)
    np.testing.assert_allclose(got, np.sqrt(np.abs(sig["da"] * 2)) + np.arctan2(sig["da_l"], 1.0) + 3)


BAD = [
    ('[map]\nfoo = 1\n[channels.t]\nsource = 1\nunit = "s"\n', "unknown key 'foo' in [map]"),
    ('[channels.t]\nsource = 1\nunit = "s"\nunits = "s"\n', "unknown key 'units' in [channels.t]"),
    ('[channel.t]\nsource = 1\n', "unknown key 'channel' in top level"),
    ('[channels.q]\nsource = 1\nunit = "deg/s"\n', "no [channels.t]"),
    ('[channels.t]\nsource = 1\nunit = "fortnight"\n', "[channels.t]: unknown unit 'fortnight'"),
    ('[channels.t]\nsource = 0\nunit = "s"\n', "must be >= 1"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.Q]\nsource = 2\nunit = "rad"\n', "[channels.Q]: channel names"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.q]\nsource = 2\nexpr = "t"\n', "exactly one of"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.q]\nexpr = "__import__(\'os\')"\n', "'__import__' is not"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.q]\nexpr = "t.real"\n', "access '.real' is not allowed"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.q]\nexpr = "w * 2"\n', "unknown channel 'w'"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.a]\nexpr = "b"\n[channels.b]\nexpr = "a"\n', "cycle"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.q]\nexpr = "t*2"\nunit = "deg"\n', "its unit is 'rad'"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.q]\nsource = 2\nunit = "rad/s"\nrange = [1, 0]\n', "'range'"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.q]\nsource = 2\nunit = "rad/s"\nrange = [0, 1e400]\n', "'range'"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.q]\nsource = 2\nunit = "rad/s"\ncalibration = [0, 1e999]\n',
     "'calibration'"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.alpha]\nsource = 2\nunit = "m/s"\n',
     "[channels.alpha]: 'alpha' is a canonical channel in rad (docs/conventions.md); unit 'm/s' is in m/s"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.x]\nexpr = "t * 1e400"\n', "number '1e400' is too large"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.x]\nexpr = "t + 10**10**10 * 0"\n',
     "[channels.x] expr = \"t + 10**10**10 * 0\": a constant part of the expression is not finite"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.x]\nexpr = "-' + '-' * 18999 + 't"\n',
     "more than 1000 operators"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.x]\nexpr = "table(\'cl\', t)"\n',
     "table() is not available in a channel map"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.x]\nexpr = "delay(t, 1)"\n',
     "delay() is not available in a channel map"),
    ('[channels.t]\nsource = 1\nunit = "s"\nrequired = false\n', "must have a 'source' and be required"),
    ('[map]\nformat = "xlsx"\n[channels.t]\nsource = 1\nunit = "s"\n', "format = 'xlsx'"),
    ('[map]\nsample_rate_hz = -5\n[channels.t]\nsource = 1\nunit = "s"\n', "sample_rate_hz must be a positive"),
    ('[map]\nconfiguration = ["flap"]\n[channels.t]\nsource = 1\nunit = "s"\n', "configuration names 'flap'"),
    ('[channels.t]\nsource = 1\nunit = "s"\n[channels.q]\nsource = 2\nunit = "rad/s"\nsensor = 3\n', "'sensor' must"),
    ('[channels.t\nsource = 1\n', "not valid TOML"),
]


@pytest.mark.parametrize(("text", "message"), BAD)
def test_bad_maps_name_file_and_key(tmp_path, text, message):
    path = _map(tmp_path, text)
    with pytest.raises(TsidError) as err:
        load_map(path)
    assert message in str(err.value)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


def test_map_expressions_use_the_model_language_with_numpy_names(tmp_path):
    text = GOOD + ('[channels.alias]\nexpr = "arctan2(da_l, 1.0) + minimum(da_l, da_r) + maximum(da_l, 0.0)"\n'
                   '[channels.cond]\nexpr = "where(da_l > 0, 1, 0) + (2 if da_r < 0.25 else 3)"\n')
    m = load_map(_map(tmp_path, text))
    sig = {"da_l": np.array([0.1, -0.2]), "da_r": np.array([0.3, 0.2])}
    np.testing.assert_allclose(evaluate(m.channel("alias").tree, sig),
                               np.arctan2(sig["da_l"], 1.0) + np.minimum(sig["da_l"], sig["da_r"]) +
                               np.maximum(sig["da_l"], 0.0))
    np.testing.assert_array_equal(evaluate(m.channel("cond").tree, sig), [4.0, 2.0])
    assert m.channel("alias").needs == ("da_l", "da_r")
