"""Level-flight trim: the trimmed aircraft stays trimmed; no trim below the stall speed or with
the elevator at its stop gives a clear error; the condition overrides mass and c.g."""

from __future__ import annotations

import numpy as np
import pytest
from test_aircraft import AIRCRAFT, aircraft, transall_example

from tsid_cli.errors import TsidError
from tsid_cli.model import model_from_text


def test_trimmed_aircraft_stays_trimmed():
    m = aircraft()
    tr = m.trim({"h": 2400.0, "v_tas": 80.0})
    assert np.max(np.abs(tr.residual)) < 1e-10
    assert 0.0 < tr.alpha < 0.22 and -0.35 < tr.elevator < 0.35 and tr.thrust > 0
    res = m.simulate(m.theta0, m.prepare([tr.segment(60.0, 0.02)]))
    x = res.x[0, 0]
    drift = np.abs(x - x[0]).max(axis=0)
    assert drift[:3].max() < 1e-6          # u v w, m/s
    assert drift[3:9].max() < 1e-8         # rates, angles
    assert drift[9] < 1e-5                 # h, m


def test_trim_balances_forces_by_hand():
    """Lift = weight - thrust's vertical share, drag balanced by thrust, zero pitching moment."""
    m = aircraft()
    tr = m.trim({"h": 2400.0, "v_tas": 80.0})
    res = m.simulate(m.theta0, m.prepare([tr.segment(0.04, 0.02)]))
    c = {k: v[0, 0, 0] for k, v in res.coefficients.items()}
    d = {k: v[0, 0, 0] for k, v in res.definitions.items()}
    qS = d["qbar"] * 160.0
    a, eps = tr.alpha, 0.03
    weight = 42000.0 * 9.80665
    assert qS * c["CL"] + tr.thrust * np.sin(a + eps) == pytest.approx(weight, rel=1e-9)
    assert qS * c["CD"] == pytest.approx(tr.thrust * np.cos(a + eps), rel=1e-9)
    assert c["CL"] == pytest.approx(0.3 + 5.5 * a + 0.4 * tr.elevator, rel=1e-12)


def test_heavier_and_aft_cg_trim_differently():
    m = aircraft()
    base = m.trim({"h": 2400.0, "v_tas": 80.0})
    heavy = m.trim({"h": 2400.0, "v_tas": 80.0, "mass": 48000.0})
    aft = m.trim({"h": 2400.0, "v_tas": 80.0, "xcg_mac": 35.0})
    assert heavy.alpha > base.alpha + 0.005
    assert aft.elevator > base.elevator        # less nose-down pitching to balance: less up elevator
    high = m.trim({"h": 7000.0, "v_tas": 80.0})
    assert high.alpha > base.alpha             # thinner air, same true airspeed


def test_no_trim_below_stall_speed():
    m = aircraft()
    with pytest.raises(TsidError, match="no level-flight trim at h = 2400 m, v_tas = 40 m/s: alpha at its upper "
                                        "limit 0.220 rad: not enough lift"):
        m.trim({"h": 2400.0, "v_tas": 40.0})


def test_no_trim_with_elevator_at_its_stop():
    text = AIRCRAFT.format(position="false").replace("elevator_range = [-0.35, 0.35]",
                                                     "elevator_range = [-0.02, 0.02]")
    m = model_from_text(text, "test-c160.toml")
    with pytest.raises(TsidError, match="elevator 'de' saturated"):
        m.trim({"h": 2400.0, "v_tas": 80.0, "xcg_mac": 10.0})


def test_trim_condition_errors():
    m = aircraft()
    with pytest.raises(TsidError, match="trim condition 'flap' is not a signal the model reads"):
        m.trim({"h": 2400.0, "v_tas": 80.0, "flap": 0.3})
    with pytest.raises(TsidError, match="needs 'h'"):
        m.trim({"v_tas": 80.0})


def test_trim_with_delays_and_mass_schedule():
    m = transall_example()
    tr = m.trim({"h": 2400.0, "v_tas": 80.0, "dsb": 0.0})
    res = m.simulate(m.theta0, m.prepare([tr.segment(15.0, 0.02)]))
    x = res.x[0, 0]
    assert np.abs(x - x[0]).max() < 1e-6


def test_condition_cg_and_mass_equal_a_file_with_those_values():
    m = aircraft()
    over = m.trim({"h": 2400.0, "v_tas": 80.0, "xcg_mac": 35.0, "mass": 45000.0})
    x = 1.2 - 0.35 * 4.2
    text = AIRCRAFT.format(position="false").replace("xcg = 0.05", f"xcg = {x!r}")
    text = text.replace("mass = 42000.0", "mass = 45000.0")
    ref = model_from_text(text, "test-c160.toml").trim({"h": 2400.0, "v_tas": 80.0})
    for k in ("alpha", "elevator", "thrust"):
        assert getattr(over, k) == pytest.approx(getattr(ref, k), rel=1e-9, abs=1e-12)
