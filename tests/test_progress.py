"""Progress: the reporter API (common/progress.py), its plain lines, the workers' relay, and what
a piped `tsid run` prints on stderr (timestamped lines while a stage runs, no control characters).
"""

from __future__ import annotations

import io
import os
import re
import time
from datetime import datetime

from conftest import PIPELINES, tsid

from tsid_cli.common import progress
from tsid_cli.common.workers import gather, pool

STAMP = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ) (\S+): (.*)$")
CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_state_line_counts_and_remaining_time():
    clock = Clock()
    s = progress.State(clock)
    s.start("calibrate")
    s.task("flights", 4)
    clock.t += 10.0
    s.advance(1, "sb040_a")
    s.note(7, 1.25e-5, "sb040_b")
    line = s.line()
    assert line.startswith("calibrate: flights 1/4, fit sb040_b iteration 7 cost 1.25e-05, elapsed 10 s")
    assert line.endswith("remaining ~30 s")  # 10 s per flight so far, 3 flights left
    s.advance(3, "")
    assert "remaining" not in s.line() and "flights 4/4" in s.line()


def test_duration_words():
    assert [progress.duration(x) for x in (4.4, 65, 3725)] == ["4 s", "1 min 05 s", "1 h 02 min"]


def test_lines_are_timestamped_with_a_heartbeat_and_no_control_characters():
    stream = io.StringIO()
    shown = progress.Lines(stream, every_s=0.2, min_s=0.05)
    try:
        with progress.using(shown):
            shown.start("trim")
            shown.task("flights", 2)
            with progress.naming("f1"):
                progress.note(3, 0.5)
            time.sleep(1.0)  # nothing changes: the heartbeat repeats the state
            shown.advance(item="f1")
            shown.finish("trim", "ran")
    finally:
        shown.close()
    lines = stream.getvalue().splitlines()
    assert all(STAMP.match(x) for x in lines) and not CONTROL.search(stream.getvalue()), lines
    assert lines[0].endswith("trim: started") and lines[-1].startswith(lines[-1][:21] + "trim: ran in")
    beats = [x for x in lines if "fit f1 iteration 3 cost 0.5" in x]
    assert len(beats) >= 2, lines
    assert any("flights 1/2" in x for x in lines)


def test_the_silent_reporter_is_the_default():
    assert type(progress.current()) is progress.Progress
    progress.note(1, 2.0)  # goes nowhere, raises nothing


class Heard(progress.Progress):
    def __init__(self):
        self.notes, self.done = [], 0

    def note(self, iteration, cost, item=""):
        self.notes.append((iteration, cost, item))

    def advance(self, step=1, item=""):
        self.done += step


def fit_like(label: str, n: int) -> str:
    """A worker's job: n fit steps noted under `label`."""
    with progress.naming(label):
        for i in range(1, n + 1):
            progress.note(i, 1.0 / i)
    return label


def test_worker_steps_reach_the_parent():
    heard = Heard()
    with pool(2, heard) as running:
        futures = [running.submit(fit_like, name, 3) for name in ("a", "b", "c")]
        got = gather(running, futures, heard)
    assert got == ["a", "b", "c"] and heard.done == 3
    assert sorted(heard.notes) == sorted((i, 1.0 / i, n) for n in "abc" for i in (1, 2, 3))


def test_piped_run_prints_timestamped_progress(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("TSID_PROGRESS", "CI")}
    rc = tsid("run", PIPELINES / "attas-tc3", "--work", tmp_path / "w", env={**env, "TSID_PROGRESS": "auto"})
    assert rc.returncode == 0, rc.stderr
    assert "\x1b" not in rc.stdout + rc.stderr and not CONTROL.search(rc.stderr)
    shown = [STAMP.match(x) for x in rc.stderr.splitlines()]
    shown = [m for m in shown if m]
    said = [(m.group(2), m.group(3)) for m in shown]
    assert ("ingest", "started") in said and ("point-identify", "started") in said
    assert any(s == "ingest" and t.startswith("logs 2/2") for s, t in said)
    assert any(s == "point-identify" and t.startswith("fits 1/1") for s, t in said)
    assert any(s == "point-identify" and t.startswith("ran in") for s, t in said)
    # while a stage runs, no gap of more than 5 s between lines
    times = [datetime.fromisoformat(m.group(1).replace("Z", "+00:00")) for m in shown]
    last = None
    for (_, text), t in zip(said, times, strict=True):
        if last is not None:
            assert (t - last).total_seconds() <= 5.0, rc.stderr
        last = None if text.startswith(("ran in", "failed in", "interrupted in", "up to date")) else t

def test_a_failed_run_ends_with_its_one_error_line(tmp_path):
    env = {**os.environ, "TSID_PROGRESS": "lines"}
    model = tmp_path / "pipe"
    model.mkdir()
    (model / "pipeline.toml").write_text(
        (PIPELINES / "attas-tc3" / "pipeline.toml").read_text(encoding="utf-8")
        .replace("../../sample_logs", str(PIPELINES.parent / "sample_logs"))
        .replace("../attas/channels.toml", str(PIPELINES / "attas" / "channels.toml"))
        .replace('model = "model.toml"', f'model = "{PIPELINES / "attas-tc3" / "model.toml"}"\nwhere = "t0 > 1e9"')
        .replace('reference = "reference.toml"', ""), encoding="utf-8")
    rc = tsid("run", model, "--work", tmp_path / "w", env=env)
    lines = rc.stderr.splitlines()
    assert rc.returncode == 2 and lines[-1].startswith("tsid: error: ") and "selects no segment" in lines[-1]
    assert all(STAMP.match(x) or x.startswith("warning ") for x in lines[:-1]), lines
    assert any("point-identify: failed" in x for x in lines), lines


def test_bars_show_the_task_and_the_fit_step_on_a_terminal():
    from rich.console import Console

    from tsid_cli.console import Bars

    stream = io.StringIO()
    term = Console(file=stream, force_terminal=True, width=120)
    bars = Bars(term)
    try:
        bars.start("point-identify")
        bars.task("fits", 3)
        bars.note(5, 2.5e-9, "lateral")
        bars.bar.refresh()
        bars.advance(item="lateral")
        bars.bar.refresh()
        bars.finish("point-identify", "ran")
        bars.finish("trim", "up to date")
    finally:
        bars.close()
    text = stream.getvalue()
    assert "point-identify: fits" in text and "lateral iteration 5 cost 2.5e-09" in text and "1/3" in text
    assert "point-identify: ran in 0 s" in text and "trim: up to date" in text
