"""Progress of a run: what a stage is doing, how far it is, the current fit's iteration and cost.

A stage receives a `Progress` (`ctx.progress`) and says `task(label, total)` when it starts a
count of work (flights, segments, fits; total None when unknown), `advance(step=1, item="")`
as each is done, and `note(iteration, cost, item="")` for each accepted step of a fit. The
runner says `start(stage)` and `finish(stage, status)`. Numerical code deep in a fit reports
through `note()` of this module, which goes to the reporter `using(...)` made current (the
default reporter is silent, so library code and tests print nothing).

`Lines` writes plain timestamped lines (UTC, ISO 8601, no control characters) to a text
stream, for pipes and CI logs: one per change, at most every `min_s` s, and a heartbeat at
least every `every_s` s while a stage runs. The CLI passes a rich reporter on a terminal
(tsid_cli/console.py). `Relay` carries a worker process's notes to its parent over a queue
(common/workers.py). Times are wall-clock seconds.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any, TextIO


class Progress:
    """The silent reporter and the API every reporter implements."""

    def start(self, stage: str) -> None:
        """A stage begins."""

    def task(self, label: str, total: int | None = None) -> None:
        """A count of work begins in the current stage: `total` items (None: unknown)."""

    def advance(self, step: int = 1, item: str = "") -> None:
        """`step` more items of the current task are done (`item` names the last)."""

    def note(self, iteration: int, cost: float, item: str = "") -> None:
        """A fit (named `item`) accepted its step `iteration`, with cost `cost`."""

    def finish(self, stage: str, status: str) -> None:
        """A stage ended with `status` ("ran", "up to date", "failed", "interrupted")."""

    def close(self) -> None:
        """The run is over: stop any background work."""


class State:
    """What a reporter shows: the stage, its task, the last fit step, and the times."""

    def __init__(self, clock=time.monotonic):
        self.clock = clock
        self.stage = ""
        self.stage_t0 = clock()
        self.label = ""
        self.total: int | None = None
        self.done = 0
        self.item = ""
        self.task_t0 = self.stage_t0
        self.fit: tuple[int, float, str] | None = None

    def start(self, stage: str) -> None:
        self.stage, self.stage_t0 = stage, self.clock()
        self.label, self.total, self.done, self.item, self.fit = "", None, 0, "", None
        self.task_t0 = self.stage_t0

    def task(self, label: str, total: int | None) -> None:
        self.label, self.total, self.done, self.item, self.fit = label, total, 0, "", None
        self.task_t0 = self.clock()

    def advance(self, step: int, item: str) -> None:
        self.done += step
        self.item = item or self.item
        self.fit = None

    def note(self, iteration: int, cost: float, item: str) -> None:
        self.fit = (int(iteration), float(cost), item)

    def elapsed(self) -> float:
        return self.clock() - self.stage_t0

    def remaining(self) -> float | None:
        """Seconds left in the current task, from its pace so far (None before the first item)."""
        if not self.total or not self.done or self.done >= self.total:
            return None
        return (self.clock() - self.task_t0) / self.done * (self.total - self.done)

    def line(self) -> str:
        """The state in one line, e.g. `calibrate: flights 2/5, fit sb040_a iteration 7 cost
        1.23e-05, elapsed 12 s, remaining ~18 s`."""
        parts = []
        if self.label:
            count = f"{self.done}/{self.total}" if self.total is not None else (str(self.done) if self.done else "")
            parts.append(f"{self.label} {count}".rstrip())
        if self.fit is not None:
            iteration, cost, item = self.fit
            parts.append(f"{'fit ' + item + ' ' if item else ''}iteration {iteration} cost {cost:.6g}")
        parts.append(f"elapsed {duration(self.elapsed())}")
        left = self.remaining()
        if left is not None:
            parts.append(f"remaining ~{duration(left)}")
        return f"{self.stage or 'tsid'}: " + ", ".join(parts)


def duration(seconds: float) -> str:
    """Seconds as `42 s`, `3 min 05 s` or `1 h 02 min`."""
    s = int(round(max(seconds, 0.0)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def stamp(now: float | None = None) -> str:
    """UTC time as `2026-12-17T23:08:09Z`."""
    when = datetime.fromtimestamp(time.time() if now is None else now, UTC)
    return when.strftime("%Y-%m-%dT%H:%M:%SZ")


class Lines(Progress):
    """Plain timestamped progress lines on `stream`: a line when the state changes (at most
    every `min_s` s) and a heartbeat at least every `every_s` s while a stage runs."""

    def __init__(self, stream: TextIO, every_s: float = 3.0, min_s: float = 1.0):
        self.stream = stream
        self.every_s = every_s
        self.min_s = min_s
        self.state = State()
        self._lock = threading.Lock()
        self._last = -float("inf")
        self._dirty = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _write(self, text: str) -> None:
        self.stream.write(f"{stamp()} {text}\n")
        self.stream.flush()

    def _changed(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last >= self.min_s:
            self._write(self.state.line())
            self._last, self._dirty = now, False
        else:
            self._dirty = True

    def _beat(self) -> None:
        while not self._stop.wait(min(self.min_s, self.every_s) / 2):
            with self._lock:
                if not self.state.stage:
                    continue
                now = time.monotonic()
                if (self._dirty and now - self._last >= self.min_s) or now - self._last >= self.every_s:
                    self._changed(force=True)

    def start(self, stage: str) -> None:
        with self._lock:
            self.state.start(stage)
            self._write(f"{stage}: started")
            self._last, self._dirty = time.monotonic(), False
        if self._thread is None:
            self._thread = threading.Thread(target=self._beat, name="tsid-progress", daemon=True)
            self._thread.start()

    def task(self, label: str, total: int | None = None) -> None:
        with self._lock:
            self.state.task(label, total)
            self._changed(force=True)

    def advance(self, step: int = 1, item: str = "") -> None:
        with self._lock:
            self.state.advance(step, item)
            self._changed(force=self.state.total is not None and self.state.done >= self.state.total)

    def note(self, iteration: int, cost: float, item: str = "") -> None:
        with self._lock:
            self.state.note(iteration, cost, item)
            self._changed()

    def finish(self, stage: str, status: str) -> None:
        with self._lock:
            took = f" in {duration(self.state.elapsed())}" if self.state.stage == stage else ""
            self._write(f"{stage}: {status}{took}")
            self.state.stage = ""
            self._last, self._dirty = time.monotonic(), False

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None


class Relay(Progress):
    """In a worker process: tasks and fit steps sent to the parent over `queue` (a
    multiprocessing SimpleQueue: written before put returns; the parent drains it while it
    waits, common.workers.gather) as tuples, replayed there by `replay`."""

    def __init__(self, queue: Any):
        self.queue = queue
        self.item = ""

    def task(self, label: str, total: int | None = None) -> None:
        self.item = label

    def note(self, iteration: int, cost: float, item: str = "") -> None:
        with contextlib.suppress(Exception):  # a closed queue never fails a fit
            self.queue.put(("note", int(iteration), float(cost), item or self.item))


def replay(message: tuple, into: Progress) -> None:
    """A message of a worker's `Relay` told to the parent's reporter."""
    kind, *args = message
    if kind == "note":
        into.note(*args)


SILENT = Progress()
_current: list[Progress] = [SILENT]


def current() -> Progress:
    """The reporter `using` made current (the silent one by default)."""
    return _current[-1]


@contextlib.contextmanager
def using(progress: Progress | None) -> Iterator[Progress]:
    """Make `progress` the reporter of `note()` and `current()` inside the block."""
    _current.append(progress or SILENT)
    try:
        yield _current[-1]
    finally:
        _current.pop()


def install(progress: Progress) -> None:
    """Make `progress` current for the rest of this process (a worker's initializer)."""
    _current[:] = [progress]


_items: list[str] = [""]


@contextlib.contextmanager
def naming(item: str) -> Iterator[None]:
    """Fit steps noted inside the block (`note()` without an item) name `item`."""
    _items.append(item)
    try:
        yield
    finally:
        _items.pop()


def note(iteration: int, cost: float, item: str = "") -> None:
    """A fit's accepted step, told to the current reporter (named by the innermost `naming`)."""
    _current[-1].note(iteration, cost, item or _items[-1])
