"""The CLI's consoles and progress reporter: rich bars on a terminal, plain lines elsewhere.

`reporter(console)` picks the progress reporter for a command (common/progress.py): `Bars` (a
rich progress display on stderr) when stderr is a terminal and CI is not set, else `Lines`
(timestamped lines on stderr, at least every 3 s while a stage runs). The environment
variable TSID_PROGRESS overrides the choice: `bars`, `lines` or `none`.

`console(stderr)` makes the CLI's consoles: a table never cuts a cell (its columns fold long
cells at spaces instead of ending them in an ellipsis; a table whose longest words do not fit
side by side is printed in a long format, one `column: value` line per cell), and a console
that is not a terminal (a pipe,
a CI log) is PIPE_WIDTH columns wide unless COLUMNS says otherwise.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from rich.console import Console, Group
from rich.measure import Measurement
from rich.table import Table
from rich.text import Text

from .common.progress import Lines, Progress, State, duration

CHOICES = ("auto", "bars", "lines", "none")
PIPE_WIDTH = 200  # columns of a console that is not a terminal (a pipe, a CI log)


def in_ci() -> bool:
    """CI=true (or 1) in the environment, as CI services set it."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


class Folding(Console):
    """A console whose tables never cut a cell (see the module doc)."""

    def print(self, *objects: Any, **kwargs: Any) -> None:
        super().print(*(self.fitted(o) for o in objects), **kwargs)

    def fitted(self, renderable: Any) -> Any:
        """A table whose words all fit the width (cells wrapped at spaces where needed), else its
        long format."""
        if isinstance(renderable, Group):
            return Group(*(self.fitted(r) for r in renderable.renderables))
        if not isinstance(renderable, Table):
            return renderable
        for c in renderable.columns:
            c.overflow, c.no_wrap = "fold", False
        if Measurement.get(self, self.options.update_width(10**6), renderable).minimum <= self.width:
            return renderable
        return long_form(renderable)


def long_form(table: Table) -> Text:
    """A table as text: its title, then per row one `column: value` line per non-empty cell."""
    out = Text()
    if table.title:
        out.append(Text.from_markup(table.title) if isinstance(table.title, str) else table.title)
        out.append("\n")
    heads = [c.header if isinstance(c.header, str) else str(c.header) for c in table.columns]
    cells = [list(c.cells) for c in table.columns]
    for r in range(table.row_count):
        for head, column in zip(heads, cells, strict=True):
            cell = column[r] if r < len(column) else ""
            text = Text.from_markup(cell) if isinstance(cell, str) else cell
            if isinstance(text, Text) and text.plain:
                out.append(f"  {Text.from_markup(head).plain}: ")
                out.append(text)
                out.append("\n")
        out.append("\n")
    if table.caption:
        out.append(Text.from_markup(table.caption) if isinstance(table.caption, str) else table.caption)
        out.append("\n")
    out.rstrip()
    return out


def console(stderr: bool = False) -> Folding:
    """A CLI console (see the module doc)."""
    made = Folding(stderr=stderr)
    if not made.is_terminal and not os.environ.get("COLUMNS"):
        made.width = PIPE_WIDTH
    return made


def reporter(console: Console) -> Progress:
    """The progress reporter for a command writing to `console` (stderr), see the module doc."""
    choice = os.environ.get("TSID_PROGRESS", "auto").strip().lower() or "auto"
    if choice not in CHOICES:
        choice = "auto"
    if choice == "none":
        return Progress()
    if choice == "bars" or (choice == "auto" and console.is_terminal and not in_ci()):
        return Bars(console)
    return Lines(sys.stderr)


class Bars(Progress):
    """A rich progress display: one line per running stage with its task, count, bar, the
    current fit's iteration and cost, elapsed and remaining time; a line per finished stage."""

    def __init__(self, console: Console):
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        from rich.progress import Progress as RichProgress

        self.console = console
        self.state = State()
        self.bar = RichProgress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[fit]}"),
            TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), console=console, transient=True)
        self.id = None

    def _described(self) -> str:
        s = self.state
        return f"{s.stage}: {s.label}" if s.label else f"{s.stage}"

    def start(self, stage: str) -> None:
        self.state.start(stage)
        if self.id is None:
            self.bar.start()
        else:
            self.bar.remove_task(self.id)
        self.id = self.bar.add_task(self._described(), total=None, fit="")

    def task(self, label: str, total: int | None = None) -> None:
        self.state.task(label, total)
        if self.id is not None:
            self.bar.reset(self.id, total=total, description=self._described(), fit="")

    def advance(self, step: int = 1, item: str = "") -> None:
        self.state.advance(step, item)
        if self.id is not None:
            self.bar.update(self.id, advance=step, fit="")

    def note(self, iteration: int, cost: float, item: str = "") -> None:
        self.state.note(iteration, cost, item)
        if self.id is not None:
            who = f"{item} " if item else ""
            self.bar.update(self.id, fit=f"{who}iteration {iteration} cost {cost:.4g}")

    def finish(self, stage: str, status: str) -> None:
        took = f" in {duration(self.state.elapsed())}" if self.state.stage == stage else ""
        self.console.print(f"{stage}: {status}{took}", highlight=False)
        if self.id is not None and self.state.stage == stage:
            self.bar.remove_task(self.id)
            self.id = None
            self.bar.stop()
        self.state.stage = ""

    def close(self) -> None:
        if self.id is not None:
            self.bar.remove_task(self.id)
            self.id = None
        self.bar.stop()
