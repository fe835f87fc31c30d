"""`tsid trim` on level turns and stall approaches.

On the calibrated sample logs turn_h08_v190_f00 and stall_h08_f00 (pooled calibration with
sysid_h08_v190_f00_cg28): each turn is one `turn` segment from the roll-in to the roll-out and
the stall approach one `stall_approach` segment from the pull to the end of the recovery, start
and end within 0.5 s of the truth sidecar's events, with the elevator doublets, roll-in and
roll-out aileron and the pilot's corrections inside them (no other segment), margins as for the
other manoeuvres, and condition tags from the trimmed flight before them. The building blocks
on synthetic histories: a signal's departure from trim (`onset`), turns and stall approaches
with doublets inside.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import LOGS
from conftest import TRANSALL as PIPE
from conftest import run_stage_in as run

from tsid_cli.pipeline import load_pipeline
from tsid_cli.segment import classify as C
from tsid_cli.segment.cut import Activity
from tsid_cli.segment.find import POST_S, Config, find_segments
from tsid_cli.stages import calibrate as cal
from tsid_cli.stages import ingest
from tsid_cli.stages import trim as stage
from tsid_cli.workspace import Workspace

FLIGHTS = ["sysid_h08_v190_f00_cg28", "turn_h08_v190_f00", "stall_h08_f00"]
SPANS = {"turn": ("level_turn", "level_turn_end"), "stall_approach": ("stall_approach", "stall_approach_end")}

pytestmark = pytest.mark.skipif(not (LOGS / "truth" / "turn_h08_v190_f00.json").is_file(),
                                reason="sample_logs/ not present")


def truth_spans(flight: str) -> list[tuple[str, float, float]]:
    """(kind, start, end) of the piloted manoeuvres in a sidecar's events."""
    ev = json.loads((LOGS / "truth" / f"{flight}.json").read_text())["events"]
    out = []
    for kind, (start, end) in SPANS.items():
        for e in ev:
            if e["event"] == start:
                out.append((kind, e["t"], next(x["t"] for x in ev if x["event"] == end and x["t"] > e["t"])))
    return sorted(out, key=lambda s: s[1])


@pytest.fixture(scope="module")
def cut(tmp_path_factory):
    work = Workspace(tmp_path_factory.mktemp("trim-turn"))
    run(work, ingest, {"channels": str(PIPE / "channels.toml"), "logs": [str(LOGS / f"{n}.csv.gz") for n in FLIGHTS]})
    run(work, cal, load_pipeline(PIPE).config["calibrate"])
    outcome = run(work, stage, load_pipeline(PIPE).config["trim"])
    report = json.loads((work.stage_dir("calibrate") / "compatibility.json").read_text())
    return outcome, report, pq.read_table(work.stage_dir("trim") / "segments.parquet").to_pandas()


def test_calibration_passes_the_piloted_flights(cut):
    _, report, _ = cut
    assert all(report["flights"][f]["pass"] for f in FLIGHTS)


@pytest.mark.parametrize("flight", FLIGHTS[1:])
def test_turns_and_stall_approach_found_whole_within_half_a_second(cut, flight):
    outcome, _, seg = cut
    assert not outcome.warnings
    rows = seg[(seg.flight == flight) & (seg.kind != "trim")].sort_values("t_input0")
    spans = truth_spans(flight)
    assert len(spans) == (2 if flight.startswith("turn") else 1)
    assert list(rows.kind) == [k for k, _, _ in spans]             # nothing else: doublets are inside
    for (kind, t0, t1), (_, r) in zip(spans, rows.iterrows(), strict=True):
        assert abs(r.t_input0 - t0) < 0.5 and abs(r.t_input1 - t1) < 0.5, (kind, t0, t1, r.t_input0, r.t_input1)
        assert r.t0 == pytest.approx(r.t_input0 - 1.0)
        assert r.amplitude == pytest.approx(np.deg2rad(30.0 if kind == "turn" else 4.3), abs=np.deg2rad(1.0))
        assert r.t1 <= r.t_input1 + POST_S[kind] + 1e-9
    assert seg[seg.flight == flight].kind.iloc[0] == "trim"


def test_piloted_segments_carry_the_condition_before_them(cut):
    _, _, seg = cut
    for flight in FLIGHTS[1:]:
        meta = json.loads((LOGS / "truth" / f"{flight}.json").read_text())
        tr = pq.read_table(LOGS / "truth" / f"{flight}.parquet").to_pandas()
        for _, r in seg[(seg.flight == flight) & (seg.kind != "trim")].iterrows():
            before = tr[(tr.t >= r.t0) & (tr.t < r.t_input0)]
            assert r.h == pytest.approx(before.h.mean(), abs=5.0)
            assert r.v_tas == pytest.approx(before.v_tas.mean(), abs=0.5)
            assert r.flap_deg == meta["test"]["flap_deg"]
            assert r.alpha_trim == pytest.approx(before.alpha.mean(), abs=np.deg2rad(0.15))


def test_onset_of_a_ramp_with_noise():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 30.0, 0.02)
    for start, slope in ((12.3, -0.004), (15.0, 0.02)):
        y = -0.08 + slope * np.maximum(t - start, 0.0) + rng.normal(0.0, 3e-4, t.size)
        assert C.onset(t, y, start + 2.0) == pytest.approx(start, abs=0.2)
        assert C.onset(t, y, start - 1.5) == pytest.approx(start, abs=0.2)


def _turn_history(t, t0, bank, rate, hold, rng):
    """phi (rad) and aileron activities of a roll-in, hold and roll-out starting at t0."""
    roll = bank / rate
    phi = np.interp(t, [t0, t0 + roll, t0 + roll + hold, t0 + 2 * roll + hold], [0.0, bank, bank, 0.0],
                    left=0.0, right=0.0) + rng.normal(0.0, 2e-4, t.size)
    acts = [Activity("da", t0, t0 + roll), Activity("da", t0 + roll + hold, t0 + 2 * roll + hold)]
    return phi, acts


def test_turn_runs_from_roll_in_to_roll_out():
    rng = np.random.default_rng(2)
    t = np.arange(0.0, 120.0, 0.02)
    phi1, a1 = _turn_history(t, 10.0, np.deg2rad(30.0), np.deg2rad(3.5), 30.0, rng)
    phi2, a2 = _turn_history(t, 70.0, np.deg2rad(-25.0), np.deg2rad(-4.0), 20.0, rng)
    short, a3 = _turn_history(t, 105.0, np.deg2rad(20.0), np.deg2rad(5.0), 3.0, rng)   # too short a hold
    found = C.turns(t, phi1 + phi2 + short, np.zeros(t.size, bool), np.deg2rad(15.0), 10.0, a1 + a2 + a3)
    assert [(round(a.t0, 2), round(a.t1, 2)) for a in found] == [(10.0, round(40 + 60 / 3.5, 2)), (70.0, 102.5)]
    # without the aileron activities, the roll-in and roll-out edges come from phi itself
    bare = C.turns(t, phi1, np.zeros(t.size, bool))
    assert bare[0].t0 == pytest.approx(10.0, abs=0.5) and bare[0].t1 == pytest.approx(40 + 60 / 3.5, abs=0.5)


def test_stall_approach_with_doublets_on_the_way():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 45.0, 0.02)
    t0, t_rec, t_end = 8.0, 33.0, 36.0
    s = np.clip((t - t0) / (t_rec - t0), 0.0, 1.0)
    push = np.clip((t - t_rec) / (t_end - t_rec), 0.0, 1.0)
    alpha = np.deg2rad(5.7 + 4.3 * s - 3.0 * push)
    de = np.deg2rad(-4.9 - 3.6 * s + 6.0 * push - 2.0 * np.clip((t - t_end) / 3.0, 0.0, 1.0))
    doublet = np.where((t > 15.0) & (t < 16.0), 1.0, 0.0) - np.where((t >= 16.0) & (t < 17.0), 1.0, 0.0)
    de = de + np.deg2rad(1.0) * doublet + rng.normal(0.0, 3e-4, t.size)
    alpha = alpha - np.deg2rad(0.8) * np.convolve(doublet, np.ones(25) / 25, "same") + rng.normal(0.0, 5e-4, t.size)
    v = 81.0 - 0.6 * (t - t0).clip(0.0, t_rec - t0)
    (found,) = C.stall_approaches(t, alpha, v, de, None, np.deg2rad(4.0), 10.0)
    assert found.t0 == pytest.approx(t0, abs=0.3) and found.t1 == pytest.approx(t_end, abs=0.3)
    # a level trimmed flight has none; nor a climb with falling speed but alpha held
    flat = np.full(t.size, 0.1)
    assert C.stall_approaches(t, flat, v, de * 0.0, None, np.deg2rad(4.0), 10.0) == []


def test_find_segments_puts_inputs_inside_a_turn_into_it():
    """A synthetic flight: a turn with an elevator doublet and the roll-in and roll-out aileron
    inside, then a rudder doublet in level flight: two segments, the doublet inside the turn."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 100.0, 0.02)
    phi, _ = _turn_history(t, 10.0, np.deg2rad(30.0), np.deg2rad(3.5), 30.0, rng)
    roll = 30.0 / 3.5
    da = (np.deg2rad(-2.0) * ((t >= 10.0) & (t < 10.0 + roll))
          + np.deg2rad(2.0) * ((t >= 40.0 + roll) & (t < 40.0 + 2 * roll)))
    de = np.deg2rad(-1.0) * (((t >= 25) & (t < 26)).astype(float) - ((t >= 26) & (t < 27)))
    dr = np.deg2rad(3.0) * (((t >= 75) & (t < 77)).astype(float) - ((t >= 77) & (t < 79)))
    cols = {"t": t, "phi": phi, "de": de - 0.03 + rng.normal(0, 2e-4, t.size), "da": da + rng.normal(0, 2e-4, t.size),
            "dr": dr + rng.normal(0, 2e-4, t.size), "p": np.gradient(phi, t), "q": np.zeros(t.size),
            "r": np.zeros(t.size), "h": np.full(t.size, 2400.0), "v_tas": np.full(t.size, 110.0),
            "alpha": np.full(t.size, 0.03)}
    rows, _ = find_segments("f", cols, Config())
    kinds = [(r["kind"], round(r["t_input0"], 1)) for r in rows if r["kind"] != "trim"]
    assert kinds == [("turn", 10.0), ("rudder_doublet", 75.0)]
