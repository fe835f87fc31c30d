"""Segmentation building blocks on input histories built by the campaign scheduler (pilot noise,
actuator lags, timing scatter) with known manoeuvre starts, and the safe --where filter.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tsid_cli.errors import TsidError
from tsid_cli.segment import cut
from tsid_cli.segment.classify import classify
from tsid_cli.segment.find import Config, find_segments
from tsid_cli.segment.select import where
from tsid_cli.simulate.campaign import load_campaign, schedule
from tsid_cli.stages.trim import config_from

ROOT = Path(__file__).resolve().parents[1]
KIND = {"elevator_3211": "elevator_3211", "elevator_pulse": "elevator_pulse", "bank_to_bank": "bank_to_bank",
        "rudder_doublet": "rudder_doublet", "throttle_step": "thrust_input", "speedbrake_apply": "speed_brake",
        "ramp_open": "ramp_door", "ramp_close": "ramp_door", "load_release": "load_drop",
        "elevator_step": "other"}


def scheduled(name: str, seed: int = 3):
    """A test's control histories from the campaign scheduler, on a quiet (steady) airframe."""
    camp = load_campaign(ROOT / "pipelines" / "transall" / "campaign.toml")
    test = next(t for t in camp.tests if t.name == name)
    t = np.arange(0.0, test.duration_s, 0.02)
    rng = np.random.default_rng(seed)
    sig, events = schedule(test, {"de": -0.03, "pla": 0.5, "v_tas": 70.0, "qbar": 3000.0}, t, rng)
    cols = {"t": t, **sig, "pla": np.deg2rad(20 + 60 * sig["pla"])}
    cols["de"] = cols["de"] + rng.normal(0, 3e-4, t.size)
    for k in ("p", "q", "r", "phi"):
        cols[k] = rng.normal(0, 1e-4, t.size)
    cols.update(h=np.full(t.size, 2400.0), v_tas=np.full(t.size, 70.0), alpha=np.full(t.size, 0.05),
                load_release=(t >= test.load_release_s).astype(float))
    return cols, [(e, k) for e, k in events if k in KIND]


@pytest.mark.parametrize("name", ["sysid_h08_v190_f00_cg28", "ramp_h08_v130_f00", "sb100_h08_v110_f30",
                                  "drop4600_h02_v130_f20"])
def test_every_scheduled_manoeuvre_is_found_and_classified(name):
    cols, events = scheduled(name)
    rows, warnings = find_segments(name, cols, Config())
    assert not warnings
    manoeuvres = [r for r in rows if r["kind"] != "trim"]
    for t0, label in events:
        hit = min(manoeuvres, key=lambda r: abs(r["t_input0"] - t0))
        assert abs(hit["t_input0"] - t0) < 0.3, (label, t0, hit)
        assert hit["kind"] == KIND[label], (label, hit["kind"])
    assert len(manoeuvres) == len(events)
    assert rows[0]["kind"] == "trim" and rows[0]["t0"] == 0.0
    assert all(r["t0"] <= r["t_input0"] <= r["t_input1"] <= r["t1"] for r in manoeuvres)
    assert len({r["segment"] for r in rows}) == len(rows)


def test_configuration_tags_of_the_ramp_test():
    cols, _ = scheduled("ramp_h08_v130_f00")
    rows, _ = find_segments("ramp", cols, Config(detents_deg=[0, 20, 30, 40, 60]))
    doors = [r for r in rows if r["kind"] == "ramp_door"]
    assert len(doors) == 2 and doors[0]["ramp_max"] == 1.0
    inside = [r for r in rows if r["kind"] in ("elevator_3211", "bank_to_bank")]
    assert inside and all(r["ramp"] == 1.0 and r["flap_deg"] == 0.0 and r["load_state"] == "none" for r in inside)


def test_pulse_grouping_and_classification():
    t = np.arange(0, 40, 0.02)
    dev = np.zeros_like(t)
    u = 0.7
    edges = np.cumsum([5.0, 3 * u, 2 * u, u, u])
    for (a, b), s in zip(zip(edges[:-1], edges[1:], strict=True), [1, -1, 1, -1], strict=True):
        dev[(t >= a) & (t < b)] = s * 0.02
    dev[(t >= 20) & (t < 22)] = -0.02                       # an isolated pulse
    found = cut.pulses(t, dev, 0.005, 0.002)
    acts = cut.group("de", found, np.array([]))
    assert [len(a.pulses) for a in acts] == [4, 1]
    assert [classify(a, "elevator") for a in acts] == ["elevator_3211", "elevator_pulse"]
    assert abs(acts[0].t0 - 5.0) < 0.03 and abs(acts[0].t1 - edges[-1]) < 0.03
    # the same four pulses with a 1:1:1:1 rhythm are not a 3-2-1-1
    dev2 = np.zeros_like(t)
    for k, s in enumerate([1, -1, 1, -1]):
        dev2[(t >= 5 + k) & (t < 6 + k)] = s * 0.02
    a2 = cut.group("de", cut.pulses(t, dev2, 0.005, 0.002), np.array([]))
    assert classify(a2[0], "elevator") == "other"
    # an event mark starts a new manoeuvre; one inside a pulse (a late button press) does not split
    assert len(cut.group("de", found, np.array([20.0]))) == 2
    assert len(cut.group("de", found, np.array([8.0]))) == 2
    close = [p for p in found if p.t0 < 12] + [cut.Pulse(500, 600, 10.0, 11.0, 1, 0.02)]
    assert len(cut.group("de", close, np.array([]))) == 1
    assert len(cut.group("de", close, np.array([10.0]))) == 2


def test_a_noise_peak_on_a_drift_of_the_trim_is_not_a_pulse():
    # a 6 s offset of 0.7 x high (the trim baseline lagging after a turn) with a few noise peaks
    # beyond high is no input; the same run held beyond high for 0.2 s is one
    t = np.arange(0, 20, 0.02)
    dev = np.where((t >= 5) & (t < 11), 0.7, 0.0) + 0.05 * np.sin(2 * np.pi * 0.3 * t)
    dev[[300, 380, 460]] = 1.02
    assert cut.pulses(t, dev, 1.0, 0.4) == []
    dev[(t >= 8.0) & (t < 8.2)] = 1.05
    (p,) = cut.pulses(t, dev, 1.0, 0.4)
    assert abs(p.t0 - 5.0) < 0.03 and abs(p.t1 - 11.0) < 0.03 and p.peak == pytest.approx(1.05)


def test_steps_are_not_pulses():
    t = np.arange(0, 60, 0.02)
    x = np.where(t > 12.0, 0.03, 0.0) + np.random.default_rng(0).normal(0, 2e-4, t.size)
    steps = cut.steps(t, x, "de", 0.005)
    assert len(steps) == 1 and abs(steps[0].t0 - 12.0) < 0.3 and steps[0].t1 - steps[0].t0 < 0.6


def test_where_filter_on_text_and_numbers():
    cols = {"kind": np.array(["elevator_3211", "trim", "bank_to_bank", "elevator_3211"]),
            "flap_deg": np.array([0.0, 0.0, 30.0, 30.0]), "flight": np.array(["a", "a", "b", "b"]),
            "h": np.array([600.0, 600.0, 2400.0, 2400.0])}
    assert where(cols, "kind == 'elevator_3211' and flap_deg == 0").tolist() == [True, False, False, False]
    assert where(cols, "kind != 'trim' and h > 1000").tolist() == [False, False, True, True]
    assert where(cols, 'flight == "b" or kind == "trim"').tolist() == [False, True, True, True]
    assert where(cols, "abs(flap_deg - 30) < 1").tolist() == [False, False, True, True]


def test_where_in_and_between():
    cols = {"kind": np.array(["elevator_3211", "trim", "bank_to_bank", "elevator_3211"]),
            "flap_deg": np.array([0.0, 0.0, 30.0, 30.0]), "h": np.array([600.0, 1500.0, 2400.0, 3000.0])}
    assert where(cols, "kind in ('trim', 'bank_to_bank')").tolist() == [False, True, True, False]
    assert where(cols, "kind not in ('trim',) and flap_deg in (0, 20)").tolist() == [True, False, False, False]
    assert where(cols, "h between 1500 and 2400").tolist() == [False, True, True, False]
    assert where(cols, "h between -1e3 and flap_deg or kind == 'trim'").tolist() == [False, True, False, False]
    with pytest.raises(TsidError, match="between a and b' takes a column and two numbers"):
        where(cols, "h between 0 and flap_deg * 100")  # not (h between 0 and flap_deg) * 100
    assert where(cols, "h between 1000 and 3000 and kind == 'elevator_3211'").tolist() == [False, False, False, True]


@pytest.mark.parametrize("text, column", [
    ("kind == 'turn' && h > 2000", 17),      # Python's own column: the second '&'
    ("kind == 'turn' and (h > 1))", 27),
    ("h between 1 and 2 and kind == 'trim' and h > > 2", 46),
])
def test_where_error_columns_count_in_the_filter_as_given(text, column):
    cols = {"kind": np.array(["trim", "turn"]), "h": np.array([1.0, 2.0])}
    with pytest.raises(TsidError) as err:
        where(cols, text)
    got = int(str(err.value).split("at column ", 1)[1].split()[0])
    assert got == column and column <= len(text), str(err.value)


def test_where_hints_and_names_strings_not_codes():
    cols = {"kind": np.array(["trim", "turn"]), "h": np.array([1.0, 2.0])}
    with pytest.raises(TsidError, match="write 'and' for '&&'"):
        where(cols, "kind == 'turn' && h > 2000")
    with pytest.raises(TsidError, match="not 'turn'"):
        where(cols, "kind in 'turn'")
    with pytest.raises(TsidError, match="syntax error at the end"):
        where(cols, "kind != 'turn' and h >")


@pytest.mark.parametrize("text, message", [
    ("kind == 'elevator3211'", "no text column holds 'elevator3211'"),
    ("kind < 'trim'", "text can only be compared with == or !="),
    ("kind + 1 > 0", "text column 'kind' must be compared"),
    ("flap_deg == 'trim'", "can only be compared"),
    ("speed > 3", "unknown column 'speed'"),
    ("__import__('os').system('true')", "not allowed"),
    ("flap_deg.real > 0", "attribute access"),
    ("kind == f'trim'", "plain quoted text only"),
    ("[x for x in h]", "not allowed"),
    ("table('x', h) > 0", "table"),
])
def test_where_refuses_bad_filters(text, message):
    cols = {"kind": np.array(["trim"]), "flap_deg": np.array([0.0]), "h": np.array([1.0])}
    with pytest.raises(TsidError, match=message):
        where(cols, text)


def test_trim_config_is_checked():
    cfg = config_from({"surface_high_deg": 0.5, "steady": {"min_s": 4.0, "phi_max_deg": 2.0},
                       "post_s": {"elevator_3211": 8.0}, "detents_deg": [0, 20]})
    assert np.isclose(cfg.surface_high, np.deg2rad(0.5)) and cfg.steady.min_s == 4.0
    assert np.isclose(cfg.steady.phi_max, np.deg2rad(2.0)) and cfg.post_s["elevator_3211"] == 8.0
    for bad, msg in (({"surface_hi": 1}, "unknown key 'surface_hi'"), ({"steady": {"rate": 1}}, "'steady' keys"),
                     ({"pre_s": -1}, "'pre_s' must be a non-negative number"),
                     ({"post_s": {"loop": 3}}, "'post_s' keys are manoeuvre kinds")):
        with pytest.raises(TsidError, match=msg):
            config_from(bad)


def test_configuration_words_for_the_summary_table():
    from tsid_cli.cli import configuration

    clean = {"dsb": 0.0, "dsb_max": 0.01, "gear": 0.0, "gear_max": 0.01, "ramp": 0.0, "ramp_max": 0.0,
             "load_state": "none"}
    assert configuration(clean) == "clean"
    assert configuration({**clean, "dsb": 0.4, "dsb_max": 0.41}) == "speed brake 40%"
    assert configuration({**clean, "ramp": 0.29, "ramp_max": 1.0, "load_state": "dropped"}) == \
        "ramp 29-100%, load dropped"
