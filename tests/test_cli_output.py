"""What a person (or a CI job) reads from the CLI: `tsid status --check` exit codes, the results
`tsid run` prints at the end and `tsid show` prints again, tables that never cut a cell on a
pipe or a narrow console, warnings on one line.
"""

from __future__ import annotations

import json

import pytest
from conftest import PIPELINES, tsid
from rich.table import Table
from test_workspace_cli import MAP, _log

from tsid_cli.console import console
from tsid_cli.errors import STALE


@pytest.fixture
def pipe(tmp_path):
    folder = tmp_path / "pipe"
    folder.mkdir()
    (folder / "channels.toml").write_text(MAP)
    _log(folder / "a.csv", 1)
    (folder / "pipeline.toml").write_text(
        'name = "t"\nstages = ["ingest"]\nlogs = ["a.csv"]\n[ingest]\nchannels = "channels.toml"\n')
    return folder


def test_status_check_exits_stale_until_the_run_and_after_a_change(pipe, tmp_path):
    work = tmp_path / "w"
    assert tsid("status", pipe, "--work", work, "--check").returncode == STALE
    assert tsid("run", pipe, "--work", work).returncode == 0
    rc = tsid("status", "--work", work, "--check")
    assert rc.returncode == 0 and "up to date" in rc.stdout, rc.stdout + rc.stderr
    assert tsid("status", "--work", work).returncode == 0
    _log(pipe / "a.csv", 9)
    rc = tsid("status", "--work", work, "--check", "--json")
    assert rc.returncode == STALE and not json.loads(rc.stdout)["stages"][0]["up_to_date"]
    assert tsid("status", "--work", work).returncode == 0  # without --check: only the report


def test_run_ends_with_results_and_show_prints_them_again(tmp_path):
    work = tmp_path / "w"
    rc = tsid("run", PIPELINES / "attas-tc3", "--work", work)
    assert rc.returncode == 0, rc.stderr
    tail = rc.stdout[rc.stdout.index("ingested flights"):]
    assert "fAttasAilRud1" in tail and "Lbeta" in tail and "-3.84438" in tail and "1/s^2" in tail
    assert "…" not in rc.stdout and "..." not in rc.stdout
    again = tsid("show", "point-identify", "--work", work)
    assert again.returncode == 0 and "-3.84438" in again.stdout and "0.044" in again.stdout
    doc = json.loads(tsid("show", "point-identify", "--work", work, "--json").stdout)
    lbeta = next(p for p in doc["fits"][0]["estimates"] if p["parameter"] == "Lbeta")
    assert abs(lbeta["value"] + 3.84438) < 1e-4 and lbeta["unit"] == "1/s^2"
    assert tsid("show", "calibrate", "--work", work).returncode == 2  # not run there: one line
    bad = tsid("show", "calibrat", "--work", work)
    assert bad.returncode == 2 and "unknown stage 'calibrat'" in bad.stderr


def test_warnings_are_single_lines(tmp_path):
    rc = tsid("run", PIPELINES / "attas-tc3", "--work", tmp_path / "w", "--only", "ingest")
    warned = [x for x in rc.stderr.splitlines() if x.startswith("warning ")]
    assert len(warned) == 4 and all(x.rstrip().endswith(("s", ")")) for x in warned), rc.stderr
    assert not [x for x in rc.stderr.splitlines() if x and not x.startswith("warning ")], rc.stderr


@pytest.mark.parametrize("columns", ["30", "60"])
def test_a_table_wider_than_the_console_is_not_cut(monkeypatch, capsys, columns):
    monkeypatch.setenv("COLUMNS", columns)
    shown = console()
    table = Table(title="sensor errors")
    for col in ("error", "value", "std", "std_total", "unit"):
        table.add_column(col, no_wrap=True)
    table.add_row("beta0_system_error_of_the_vane", "2.91365e-05", "1.2e-07", "3.4e-07", "rad")
    table.add_row("sb040_flight_with_a_long_name", "-0.000123456", "2e-06", "", "1")
    shown.print(table)
    text = capsys.readouterr().out
    assert "…" not in text
    for cell in ("beta0_system_error_of_the_vane", "2.91365e-05", "sb040_flight_with_a_long_name", "-0.000123456"):
        assert cell in text.replace("\n", "") or cell in text, text


def test_a_table_that_fits_keeps_its_form(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "120")
    table = Table()
    table.add_column("parameter")
    table.add_column("estimate")
    table.add_row("Lp", "-2.06748")
    console().print(table)
    text = capsys.readouterr().out
    assert "┃ parameter ┃ estimate ┃" in text and "│ Lp        │ -2.06748 │" in text


def _commands() -> list[str]:
    from tsid_cli.cli import app

    return [c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands]


@pytest.mark.parametrize("command", _commands())
def test_every_help_has_an_example_and_plain_flags(command):
    rc = tsid(command, "--help", env={"COLUMNS": "200"})
    assert rc.returncode == 0, rc.stderr
    assert f"Example: tsid {command}" in rc.stdout or f"Examples: tsid {command}" in rc.stdout, rc.stdout
    assert "<bool>" not in rc.stdout and "list[" not in rc.stdout, rc.stdout
    if "--config" in rc.stdout:
        others = {"calibrate", "trim", "point-identify", "multipoint-identify", "diagnose"} - {command}
        assert not any(f"[{o}]" in rc.stdout for o in others), rc.stdout


def test_run_only_lists_the_stages():
    from tsid_cli import stages

    text = " ".join(tsid("run", "--help", env={"COLUMNS": "200"}).stdout.split())
    assert ", ".join(stages.names()) in text.replace("│ ", "").replace(" │", ""), text
