"""Simulator parts without the engine: campaign expansion and errors, input schedules, spoiler
schedule, sensor geometry and air-data formulas, time skew, Dryden turbulence, the channel map."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tsid_cli.common.physics import isa
from tsid_cli.errors import TsidError
from tsid_cli.io.channelmap import load_map
from tsid_cli.simulate import campaign as C
from tsid_cli.simulate import sensors as SN
from tsid_cli.simulate.turbulence import dryden, steady_wind_ned

ROOT = Path(__file__).resolve().parents[1]
TRANSALL = ROOT / "pipelines" / "transall"


def test_default_campaign_covers_the_programme():
    camp = C.load_campaign(TRANSALL / "campaign.toml")
    kinds = {t.kind for t in camp.tests}
    assert kinds == {"sysid", "speedbrake", "gear", "ramp", "loaddrop", "turn", "stall"}
    names = [t.name for t in camp.tests]
    assert len(names) == len(set(names))
    sb = [t for t in camp.tests if t.kind == "speedbrake"]
    assert {(t.altitude_ft, t.speed_kcas, t.flap_deg, t.sb_level) for t in sb} == {
        (a, v, f, lev) for a, v, f in ((8000, 110, 30), (8000, 100, 60), (16000, 195, 0)) for lev in (0.4, 1.0)}
    gear = [t for t in camp.tests if t.kind == "gear"]
    assert sorted((t.speed_kcas, t.gear) for t in gear) == [(v, g) for v in (120, 140, 160) for g in (0.0, 1.0)]
    drops = {t.load_kg: t for t in camp.tests if t.kind == "loaddrop"}
    assert set(drops) == {4600.0, 4000.0}
    assert drops[4600.0].cg_mac == pytest.approx(0.23, abs=0.005)
    ramp = next(t for t in camp.tests if t.kind == "ramp")
    assert ramp.altitude_ft == 8000 and ramp.speed_kcas == 130
    assert [m[1] for m in ramp.ramp_moves] == [1.0, 0.0]
    assert ramp.manoeuvres[0].at_s > ramp.ramp_moves[0][0] + ramp.ramp_moves[0][2]


def test_full_grid_is_four_by_five_by_five_by_three():
    camp = C.load_campaign(TRANSALL / "campaign.toml", full=True)
    explicit = {"sysid_h08_v110_f30", "sysid_h02_v130_f20"}           # [[tests]] entries, not the grid's
    grid = [t for t in camp.tests
            if t.kind == "sysid" and not t.name.startswith("rampclosed") and t.name not in explicit]
    assert len(grid) == 4 * 5 * 5 * 3
    assert {t.altitude_ft for t in grid} == {2000, 8000, 16000, 26000}
    assert {t.flap_deg for t in grid} == {0, 20, 30, 40, 60}
    assert {t.cg_mac for t in grid} == {0.23, 0.28, 0.33}


def test_select_patterns_and_unknown(tmp_path):
    camp = C.load_campaign(TRANSALL / "campaign.toml")
    chosen = C.select(camp.tests, ["sb*_f60", "drop4600*"], camp.path)
    assert [t.name for t in chosen] == ["sb040_h08_v100_f60", "sb100_h08_v100_f60", "drop4600_h02_v130_f20"]
    with pytest.raises(TsidError, match="matches no test"):
        C.select(camp.tests, ["nothing*"], camp.path)


TRUTH_LINE = f"truth = '{(TRANSALL / 'truth.toml').as_posix()}'"


@pytest.mark.parametrize("text, message", [
    ("[campaign]\ntruth = 't.toml'\nchannels = 'c.toml'\nbogus = 1\n", "unknown key 'bogus' in \\[campaign\\]"),
    ("[campaign]\ntruth = 'missing.toml'\nchannels = 'c.toml'\n", "truth: .*missing.toml not found"),
    ("[campaign]\nchannels = 'c.toml'\n", "needs truth"),
    (f"[campaign]\n{TRUTH_LINE}\nchannels = 'c'\n[defaults]\nmass_kg = 'heavy'\n", "'mass_kg' must be a number"),
    (f"[campaign]\n{TRUTH_LINE}\nchannels = 'c'\n[sequences.s]\nduration_s = 10\n"
     "manoeuvres = [{ kind = 'loop', at_s = 1 }]\n", "kind 'loop' is not one of"),
    (f"[campaign]\n{TRUTH_LINE}\nchannels = 'c'\n[[tests]]\nname = 'a'\naltitude_ft = 8000\nspeed_kcas = 150\n"
     "sequence = 'none'\n", "sequence 'none' is not defined"),
    (f"[campaign]\n{TRUTH_LINE}\nchannels = 'c'\n[[tests]]\nname = 'a'\naltitude_ft = 8000\nspeed_kcas = 150\n"
     "[[tests]]\nname = 'a'\naltitude_ft = 8000\nspeed_kcas = 150\n", "appears twice"),
    ("[campaign\n", "not valid TOML"),
])
def test_bad_campaign_names_file_and_key(tmp_path, text, message):
    path = tmp_path / "campaign.toml"
    path.write_text(text)
    with pytest.raises(TsidError, match=message) as err:
        C.load_campaign(path)
    assert str(path) in str(err.value)


def test_spoiler_schedule():
    up = np.array([0.0, 2.9, 3.0, 6.5, 10.0, 12.0, 25.0])
    assert C.spoiler(up) == pytest.approx([0.0, 0.0, 0.0, 22.5, 45.0, 45.0, 45.0])


def test_schedule_3211_shape_and_spoilers():
    test = C.Test(name="x", kind="sysid", altitude_ft=8000, speed_kcas=150, pilot_noise_deg=0.0,
                  pilot_noise_pla=0.0, duration_s=60.0, manoeuvres=(
                      C.Manoeuvre("elevator_3211", 5.0, amplitude=-2.0, width_s=1.0),
                      C.Manoeuvre("bank_to_bank", 30.0, amplitude=8.0, width_s=1.0)))
    t = np.arange(3001) * 0.02
    sig, events = C.schedule(test, {"de": -0.03, "pla": 0.5, "v_tas": 80.0, "qbar": 4000.0}, t,
                             np.random.default_rng(1))
    de = sig["de"] - (-0.03)
    # 3-2-1-1: nose up for ~3 units, down ~2, up ~1, down ~1, then back to trim
    assert de[(t > 6.5) & (t < 7.5)].mean() == pytest.approx(-2 * C.DEG, rel=0.15)
    assert de[(t > 9.2) & (t < 9.8)].mean() == pytest.approx(2 * C.DEG, rel=0.15)
    assert abs(de[(t > 15) & (t < 29)]).max() < 1e-6
    assert [e for _, e in events] == ["elevator_3211", "bank_to_bank"]
    # large aileron: right roll first (da < 0 raises the right aileron -> right spoiler out)
    assert sig["sp_r"].max() > 20 * C.DEG and sig["sp_l"].max() > 20 * C.DEG
    assert (sig["sp_r"][t < 29] == 0).all()
    assert sig["event"][(t > 5.2) & (t < 5.4)].all()


def test_lever_arm_vane_and_accelerometer():
    n = 3
    truth = {k: np.zeros((1, n)) for k in SN.TRUTH}
    truth.update(u_air=np.full((1, n), 80.0), q=np.full((1, n), 0.1), r=np.full((1, n), 0.05),
                 qdot=np.full((1, n), 0.2), az_cg=np.full((1, n), -9.81))
    x = 16.8
    a, b = SN.local_flow(truth, [x, 0.0, 0.0])
    assert a[0, 0] == pytest.approx(math.atan2(-0.1 * x, 80.0))      # w_local = -q x
    assert b[0, 0] == pytest.approx(math.asin(0.05 * x / math.hypot(80, 0.1 * x, 0.05 * x)))
    f = SN.specific_force(truth, [x, 0.0, 0.0])
    # az = az_cg - qdot x - q^2 * 0 ... ; ax gets the centripetal -(q^2 + r^2) x
    assert f[0, 0, 2] == pytest.approx(-9.81 - 0.2 * x)
    assert f[0, 0, 0] == pytest.approx(-(0.1**2 + 0.05**2) * x)


def test_air_data_formulas():
    h = np.array([0.0, 2438.4, 7924.8, 14000.0])      # the last in the isothermal layer
    T, p, rho, a = isa(h)
    assert SN.pressure_altitude(p) == pytest.approx(h, abs=1e-6)
    assert p[-1] == pytest.approx(14102.0, rel=1e-3)    # ISA table value at 14 km
    v_tas, mach = SN.cas_to_tas(np.array([100.0, 100.0]), np.array([0.0, 4876.8]))
    assert v_tas[0] == pytest.approx(100.0, rel=1e-9)
    assert v_tas[1] == pytest.approx(127.0, rel=0.005)  # 194 KCAS at 16000 ft ISA: 247 KTAS
    qc = SN.impact_pressure(p[1], mach[1])
    assert SN.mach_from(qc, p[1]) == pytest.approx(mach[1])


def test_skew_is_a_delay():
    t = np.arange(0, 20, 0.02)[None, :]
    x = np.sin(1.3 * t) + 0.2 * np.sin(4.0 * t)
    for skew in (0.02, 0.03, 0.05, 0.5, 1.0):
        y = SN.skewed(t, x, skew)
        ref = np.sin(1.3 * (t - skew)) + 0.2 * np.sin(4.0 * (t - skew))
        assert np.abs(y - ref)[:, 60:-2].max() < 2e-6


def test_channel_map_has_91_recorded_channels_with_sensor_models():
    cmap = load_map(TRANSALL / "channels.toml")
    recorded = [c for c in cmap.channels if c.source is not None and c.name != "t"]
    assert len(recorded) == 91
    sensors = SN.load_sensors(TRANSALL / "channels.toml")
    assert len(sensors) == 91
    assert {s.measurand for s in sensors} <= set(SN.MEASURANDS)
    assert set(SN.MEASURANDS) - {s.measurand for s in sensors} == set()
    names = {s.channel for s in sensors}
    core = {"alpha_vane", "beta_vane", "p", "q", "r", "phi", "theta", "psi", "ax", "ay", "az", "h", "v_tas",
            "qbar", "mach", "rho", "de_l", "de_r", "da_l", "da_r", "dr", "sp_l", "sp_r", "dsb", "flap", "gear",
            "ramp", "load_release", "thrust_1", "thrust_2", "mass", "xcg_mac"}
    assert core <= names
    derived = {c.name for c in cmap.channels if c.expr}
    assert {"de", "da", "thrust", "xcg"} <= derived
    boom = next(s for s in sensors if s.channel == "alpha_vane")
    assert boom.location is not None and boom.scale != 1.0 and boom.bias != 0.0 and boom.skew_s > 0


def test_sensor_table_errors(tmp_path):
    text = (TRANSALL / "channels.toml").read_text()
    bad = tmp_path / "channels.toml"
    bad.write_text(text.replace('measurand = "alpha_boom"', 'measurand = "alpha_bom"', 1))
    with pytest.raises(TsidError, match="alpha_vane.sensor.*unknown measurand 'alpha_bom'"):
        SN.load_sensors(bad)
    bad.write_text(text.replace("noise = 0.05\nbias = 0.40", "noise = -1\nbias = 0.40", 1))
    with pytest.raises(TsidError, match="'noise' must be >= 0"):
        SN.load_sensors(bad)
    bad.write_text(text.replace("skew_s = 0.03\nlsb = 0.01\nlocation_m = [16.8, 0.0, 0.6]",
                                "skew_s = 0.03\nlsb = 0.01\nlag = 2", 1))
    with pytest.raises(TsidError, match="unknown key 'lag'"):
        SN.load_sensors(bad)
    bad.write_text(text.replace("location_m = [16.8, 0.0, 0.6]", "location_m = [1e400, 0.0, 0.6]", 1))
    with pytest.raises(TsidError, match=r"alpha_vane.sensor\]: 'location_m' must be a list of 3 finite numbers"):
        SN.load_sensors(bad)
    bad.write_text(text.replace("noise = 0.05\nbias = 0.40", "noise = 0.05\nbias = 1e999", 1))
    with pytest.raises(TsidError, match="'bias' must be a number, got inf"):
        SN.load_sensors(bad)


def test_dryden_intensity_and_spectrum():
    from scipy.signal import welch

    dt, V, L = 0.02, 80.0, 533.4
    g = dryden(np.array([V]), np.array([1.5]), 400_000, dt, np.random.default_rng(3))[0]
    assert g.std(axis=1) == pytest.approx([1.5, 1.5, 1.5], rel=0.06)
    f, P = welch(g, fs=1 / dt, nperseg=16384, axis=-1)
    w = 2 * np.pi * f
    band = (f > 0.05) & (f < 2.0)
    phi_u = 1.5**2 * 2 * L / (np.pi * V) / (1 + (L * w / V) ** 2)
    phi_w = 1.5**2 * L / (np.pi * V) * (1 + 3 * (L * w / V) ** 2) / (1 + (L * w / V) ** 2) ** 2
    ratio_u = P[0, band] / (2 * np.pi) / phi_u[band]
    ratio_w = P[2, band] / (2 * np.pi) / phi_w[band]
    assert np.median(ratio_u) == pytest.approx(1.0, abs=0.1)
    assert np.median(ratio_w) == pytest.approx(1.0, abs=0.1)
    assert not np.any(dryden(np.array([V]), np.array([0.0]), 100, dt, np.random.default_rng(0)))


def test_steady_wind_direction():
    w = steady_wind_ned(10.0, 270.0)          # from the west: blows towards the east
    assert w[1] == pytest.approx(10.0 * C.KT) and abs(w[0]) < 1e-9
