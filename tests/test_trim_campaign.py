"""`tsid trim` against the simulator's truth sidecars (sample_logs/).

Every truth manoeuvre of the sample logs (level turns and the stall approach included) is found
with its input start and end within 0.5 s and classified correctly (>= 95 %); every log starts
with a trim point; on calibrated flights
the flight-condition tags and trim values agree with the truth within the sensors' accuracy;
a flight without a trim point gives a warning naming the flight and the channel; the segment
table answers `--where` filters.

Truth manoeuvre ends are not in the sidecar's event list (it holds starts); they are read off
the true control histories in the sidecar: the last time the control is farther than 20 % of the
manoeuvre's peak from the log's trim value (configuration moves: when the true position is within
1e-4 of its new level; load drop: the 'load_out' event; level turn and stall approach: their
'level_turn_end' and 'stall_approach_end' events, the end of the roll-out and of the recovery).
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import LOGS, run_stage_in
from conftest import TRANSALL as PIPE

from tsid_cli.errors import TsidError
from tsid_cli.pipeline import load_pipeline
from tsid_cli.stages import calibrate as cal
from tsid_cli.stages import ingest
from tsid_cli.stages import trim as stage
from tsid_cli.workspace import Workspace, run_stage

KIND = {"elevator_3211": ("elevator_3211", "de"), "elevator_pulse": ("elevator_pulse", "de"),
        "elevator_step": ("other", "de"), "bank_to_bank": ("bank_to_bank", "da"),
        "rudder_doublet": ("rudder_doublet", "dr"), "throttle_step": ("thrust_input", "pla"),
        "speedbrake_apply": ("speed_brake", "dsb"), "ramp_open": ("ramp_door", "ramp"),
        "ramp_close": ("ramp_door", "ramp"), "gear_down": ("gear", "gear"), "gear_up": ("gear", "gear"),
        "load_release": ("load_drop", None), "level_turn": ("turn", None), "stall_approach": ("stall_approach", None)}
END = {"load_release": "load_out", "level_turn": "level_turn_end", "stall_approach": "stall_approach_end"}

pytestmark = pytest.mark.skipif(not (LOGS / "truth").is_dir(), reason="sample_logs/ campaign not present")


def logs() -> list[str]:
    return sorted(p.name[: -len(".csv.gz")] for p in LOGS.glob("*.csv.gz"))


def truth_manoeuvres(flight: str) -> list[dict]:
    """[{kind, t0, t1}] of one sample log from its sidecar (see module doc)."""
    meta = json.loads((LOGS / "truth" / f"{flight}.json").read_text())
    tab = pq.read_table(LOGS / "truth" / f"{flight}.parquet")
    tr = {n: tab.column(n).to_numpy().astype(float) for n in tab.column_names}
    t = tr["t"]
    events = [e for e in meta["events"] if e["event"] in KIND]
    starts = sorted(e["t"] for e in events)
    out = []
    for e in events:
        kind, ch = KIND[e["event"]]
        t0 = e["t"]
        nxt = min([s for s in starts if s > t0 + 1e-6] + [t[-1]])
        if ch is None:             # piloted manoeuvres and load drops: the sidecar's end event
            t1 = next(x["t"] for x in meta["events"] if x["event"] == END[e["event"]] and x["t"] > t0)
        elif kind in ("speed_brake", "ramp_door", "gear"):
            x = tr[ch]
            target = x[min(np.searchsorted(t, nxt if kind != "speed_brake" else t[-1]), t.size - 1)]
            if kind == "speed_brake":
                on = np.flatnonzero((t > t0) & (x > 1e-4 * x.max()))
                t1 = float(t[on[-1]])
            else:
                done = np.flatnonzero((t > t0) & (np.abs(x - target) < 1e-4))
                t1 = float(t[done[0]])
        else:
            x = tr[ch]
            trim = np.median(x[t < starts[0]])              # open loop: the trim of the whole log
            win = (t >= t0) & (t < nxt)
            dev = np.abs(x[win] - trim)
            if kind == "other":            # a step: it ends when the new level is reached
                final = np.median(x[(t > t0 + 2.0) & (t < min(nxt, t0 + 6.0))]) - trim
                t1 = float(t[win][np.flatnonzero(np.abs(x[win] - trim - final) < 0.1 * abs(final))[0]])
            else:
                t1 = float(t[win][np.flatnonzero(dev > 0.2 * dev.max())[-1]])
        out.append({"kind": kind, "t0": float(t0), "t1": t1, "event": e["event"]})
    return out


def run(work: Workspace, name: str, module, config: dict):
    return run_stage_in(work, module, config)


@pytest.fixture(scope="module")
def all_logs(tmp_path_factory):
    """The sample logs, ingested and cut (from the ingest channels: timing and kinds)."""
    work = Workspace(tmp_path_factory.mktemp("trim-all"))
    cfg = {"channels": str(PIPE / "channels.toml"), "logs": [str(LOGS / f"{n}.csv.gz") for n in logs()]}
    run(work, "ingest", ingest, cfg)
    outcome = run(work, "trim", stage, {**load_pipeline(PIPE).config["trim"], "source": "ingest"})
    return work, outcome, pq.read_table(work.stage_dir("trim") / "segments.parquet").to_pandas()


def test_every_truth_manoeuvre_found_within_half_a_second_and_classified(all_logs):
    _, outcome, seg = all_logs
    assert not outcome.warnings
    total, right, misses = 0, 0, []
    for flight in logs():
        rows = seg[(seg.flight == flight) & (seg.kind != "trim")]
        for m in truth_manoeuvres(flight):
            total += 1
            hit = rows.iloc[int(np.argmin(np.abs(rows.t_input0 - m["t0"])))]
            if abs(hit.t_input0 - m["t0"]) > 0.5 or abs(hit.t_input1 - m["t1"]) > 0.5:
                misses.append((flight, m, hit.kind, round(hit.t_input0, 2), round(hit.t_input1, 2)))
            right += hit.kind == m["kind"]
        assert len(rows) == len(truth_manoeuvres(flight)), flight        # nothing invented
    assert total >= 40
    assert not misses, misses
    assert right >= 0.95 * total, (right, total)


def test_segments_carry_margins_and_every_log_starts_trimmed(all_logs):
    _, _, seg = all_logs
    for flight in logs():
        rows = seg[seg.flight == flight].sort_values("t0")
        first = rows.iloc[0]
        start = min(m["t0"] for m in truth_manoeuvres(flight))
        assert first.kind == "trim" and first.t0 == 0.0 and first.t1 < start and first.duration >= 3.0
        man = rows[rows.kind != "trim"]
        assert (man.t0 <= man.t_input0 - 0.99).all() and (man.t1 >= man.t_input1).all()
    assert seg.segment.is_unique


def test_where_selects_from_the_segment_table(all_logs):
    work, _, seg = all_logs
    rows = stage.summary(work, "kind == 'elevator_3211' and flap_deg == 0")
    assert rows and all(r["kind"] == "elevator_3211" and r["flap_deg"] == 0.0 for r in rows)
    expected = seg[(seg.kind == "elevator_3211") & (seg.flap_deg == 0.0)]
    assert sorted(r["segment"] for r in rows) == sorted(expected.segment)
    assert {r["flight"] for r in stage.summary(work, "kind == 'speed_brake' and dsb_max > 0.9")} == {
        "sb100_h08_v110_f30"}
    assert {r["flight"] for r in stage.summary(work, "gear > 0.5")} == {"geardn_h16_v140_f00"}
    drops = stage.summary(work, "load_state == 'dropping'")
    assert [r["kind"] for r in drops] == ["load_drop"]


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """Four flights calibrated (pooled over the two excited ones) and cut: condition tags."""
    work = Workspace(tmp_path_factory.mktemp("trim-cal"))
    names = ["sysid_h08_v190_f00_cg28", "geardn_h16_v140_f00", "sb040_h16_v195_f00", "drop4600_h02_v130_f20"]
    run(work, "ingest", ingest, {"channels": str(PIPE / "channels.toml"),
                                 "logs": [str(LOGS / f"{n}.csv.gz") for n in names]})
    run(work, "calibrate", cal, load_pipeline(PIPE).config["calibrate"])
    run(work, "trim", stage, load_pipeline(PIPE).config["trim"])
    return work, names, pq.read_table(work.stage_dir("trim") / "segments.parquet").to_pandas()


def test_condition_tags_and_trim_values_match_the_truth(calibrated):
    _, names, seg = calibrated
    for flight in names:
        meta = json.loads((LOGS / "truth" / f"{flight}.json").read_text())
        tab = pq.read_table(LOGS / "truth" / f"{flight}.parquet")
        tr = {n: tab.column(n).to_numpy().astype(float) for n in tab.column_names}
        t = tr["t"]
        for r in seg[seg.flight == flight].itertuples():
            win = (t >= r.t0) & (t < r.t_input0) if r.kind != "trim" else (t >= r.t0) & (t <= r.t1)
            if r.kind != "trim" and win.sum() < 10:
                win = (t >= r.t0) & (t <= r.t0 + 0.5)
            assert abs(r.h - tr["h"][win].mean()) < 2.0, (flight, r.segment)
            assert abs(r.v_tas - tr["v_tas"][win].mean()) < 0.2
            assert abs(r.mach - tr["mach"][win].mean()) < 1e-3
            assert abs(r.qbar / tr["qbar"][win].mean() - 1) < 5e-3
            assert abs(r.alpha_trim - tr["alpha"][win].mean()) < np.deg2rad(0.06)
            assert r.flap_deg == meta["test"]["flap_deg"] and np.isclose(r.flap, np.deg2rad(r.flap_deg))
            if np.ptp(tr["mass"][win]) < 10.0:                    # not across the load leaving
                assert abs(r.mass - tr["mass"][win].mean()) < 3.0
            pct = tr["xcg_mac"] * (100.0 if tr["xcg_mac"].max() < 1.5 else 1.0)
            if r.kind == "trim" and r.t1 < meta["info"]["t_load0"] or r.t_input0 < meta["info"]["t_load0"]:
                assert abs(r.xcg_mac - pct[win].mean()) < 0.05, (flight, r.segment)
        first = seg[(seg.flight == flight) & (seg.kind == "trim")].sort_values("t0").iloc[0]
        assert abs(first.trim_alpha - meta["trim"]["alpha"]) < np.deg2rad(0.06)
        assert abs(first.trim_theta - meta["trim"]["theta"]) < np.deg2rad(0.12)     # bias_theta sigma ~0.05 deg
        assert abs(first.trim_de - meta["trim"]["de"]) < np.deg2rad(0.05)
        assert abs(first.trim_q) < np.deg2rad(0.02)


def test_a_flight_without_a_trim_point_warns_with_flight_and_channel(tmp_path):
    work = Workspace(tmp_path / "w")
    name = "sb040_h16_v195_f00"
    run(work, "ingest", ingest, {"channels": str(PIPE / "channels.toml"), "logs": [str(LOGS / f"{name}.csv.gz")]})
    path = work.stage_dir("ingest") / f"{name}.parquet"
    table = pq.read_table(path)
    phi = table.column("phi").to_numpy() + np.deg2rad(8.0) * np.sin(2 * np.pi * 0.05 * table.column("t").to_numpy())
    table = table.set_column(table.column_names.index("phi"), table.schema.field("phi"), [phi])
    pq.write_table(table, path)
    outcome = run(work, "trim", stage, {"source": "ingest"})
    assert any(w.startswith(f"{name}: no trim segment") and "channel 'phi'" in w for w in outcome.warnings), \
        outcome.warnings
    with pytest.raises(TsidError, match=rf"{name}: no trim segment .* channel 'phi'"):
        with work.lock():
            run_stage(work, stage.plan(work, {"source": "ingest", "require_trim": True}, PIPE), stage.run,
                      force=True)
