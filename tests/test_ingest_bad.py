"""The malformed-input corpus (tests/bad_inputs/, written by make_bad_inputs.py): every case exits
with code 2 and exactly one stderr line naming the file and the line/column/channel/key and what
is wrong, without a traceback, and leaves the workspace byte-for-byte as an earlier good run left
it (no temp files, no manifest change, earlier Parquet intact)."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tsid_cli.cli import main

HERE = Path(__file__).resolve().parent
BAD = HERE / "bad_inputs"
TSID = Path(sys.executable).with_name("tsid")

# (log, map, what the one line must contain besides the path of the named file)
CASES = [
    ("truncated_last_line.csv", "map.toml", "log", ["line 62:", "expected 4 columns, got 2", "truncated last line"]),
    ("non_numeric.csv", "map.toml", "log", ["line 7, column 'Q'", "non-numeric value 'abc'"]),
    ("empty.csv", "map.toml", "log", ["empty file"]),
    ("header_only.csv", "map.toml", "log", ["header only"]),
    ("duplicate_time.csv", "map.toml", "log", ["line 23, channel 't'", "repeats the previous one"]),
    ("backward_time.csv", "map.toml", "log", ["line 33, channel 't'", "time goes backward from 0.58 s to 0.56 s"]),
    ("missing_column.csv", "map.toml", "log", ["channel 'alpha'", "'ALPHA' not found"]),
    ("wrong_column_count.csv", "map.toml", "log", ["line 13:", "expected 4 columns, got 5"]),
    ("all_nan_required.csv", "map.toml", "log", ["channel 'q'", "every value is NaN"]),
    ("nan_burst_time.csv", "map.toml", "log", ["line 15, channel 't'", "empty or not a number"]),
    ("binary_garbage.csv", "map.toml", "log", ["line 1:", "binary data"]),
    ("huge_values.csv", "map.toml", "log", ["line 28, channel 'q'", "corrupt data"]),
    ("units_mismatch.csv", "map.toml", "log", ["channel 'q'", "units row says 'rad/s'", "says 'deg/s'"]),
    ("single_row.csv", "map.toml", "log", ["channel 't'", "only 1 sample"]),
    ("header_numbers.csv", "map.toml", "log", ["line 1:", "header row is all numbers", 'header = "none"']),
    ("latin1.csv", "map.toml", "log", ["line 1:", "not UTF-8"]),
    ("truncated.csv.gz", "map.toml", "log", ["cannot read the file", "end-of-stream"]),
    ("bad_extension.xlsx", "map.toml", "log", ["extension '.xlsx'", "[map] format"]),
    ("ragged.asc", "map_index.toml", "log", ["line 8:", "expected 4 columns, got 3"]),
    ("non_numeric.asc", "map_index.toml", "log", ["line 10, column 2", "non-numeric value '1.2.3'"]),
    ("no_variable.mat", "missing_mat_variable.toml", "log", ["no variable 'data'", "variables: other"]),
    ("two_matrices.mat", "map_index.toml", "log", ["more than one numeric 2-D data matrix", "mat_variable"]),
    ("not_a_mat.mat", "map_index.toml", "log", ["not a MATLAB v4/v5 file"]),
    ("hdf5_v73.mat", "map_index.toml", "log", ["MATLAB v7.3 (HDF5)"]),
    ("not_parquet.parquet", "map.toml", "log", ["not a Parquet file"]),
    ("string_column.parquet", "map.toml", "log", ["column 'Q' is not numeric"]),
    ("good.asc", "absent_index.toml", "log", ["channel 'de'", "source column 9 does not exist", "4 columns"]),
    ("good.mat", "absent_index.toml", "log", ["channel 'de'", "source column 9 does not exist"]),
    ("good.csv", "absent_column.toml", "log", ["channel 'de'", "'ELEVATOR' not found"]),
    ("good.csv", "bad_toml.toml", "map", ["not valid TOML", "line 2"]),
    ("good.csv", "unknown_key.toml", "map", ["unknown key 'sample_rate' in [map]"]),
    ("good.csv", "unknown_unit.toml", "map", ["[channels.q]", "unknown unit 'furlong/fortnight'"]),
]


def _snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    work = tmp_path_factory.mktemp("bad") / "work"
    rc = subprocess.run([str(TSID), "ingest", str(BAD / "good.csv"), "-c", str(BAD / "map.toml"), "--work", str(work)],
                        capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr
    assert (work / "ingest" / "good.parquet").is_file()
    return work


def _run(argv: list[str], capsys, monkeypatch) -> tuple[int, str]:
    monkeypatch.setattr(sys, "argv", ["tsid", *argv])
    with pytest.raises(SystemExit) as done:
        main()
    return done.value.code, capsys.readouterr().err


def test_corpus_is_big_enough():
    assert len(CASES) >= 20
    assert all((BAD / log).is_file() and (BAD / cmap).is_file() for log, cmap, _, _ in CASES)


@pytest.mark.parametrize(("log", "cmap", "named", "parts"), CASES, ids=[f"{c[0]}+{c[1]}" for c in CASES])
def test_bad_input_fails_cleanly(workspace, capsys, monkeypatch, log, cmap, named, parts):
    before = _snapshot(workspace)
    code, err = _run(["ingest", str(BAD / log), "-c", str(BAD / cmap), "--work", str(workspace)], capsys, monkeypatch)
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    (line,) = lines
    assert line.startswith("tsid: error: ") and "Traceback" not in err
    assert str(BAD / (log if named == "log" else cmap)) in line
    for part in parts:
        assert part in line, line
    assert _snapshot(workspace) == before


def test_failure_after_a_good_log_keeps_nothing_of_it(workspace, tmp_path, capsys, monkeypatch):
    other = tmp_path / "other_flight.csv"
    shutil.copy(BAD / "good.csv", other)
    before = _snapshot(workspace)
    code, err = _run(["ingest", str(other), str(BAD / "non_numeric.csv"), "-c", str(BAD / "map.toml"),
                      "--work", str(workspace)], capsys, monkeypatch)
    assert code == 2 and "non_numeric.csv: line 7" in err
    assert _snapshot(workspace) == before
    assert not (workspace / "ingest" / "other_flight.parquet").exists()


def test_missing_log_and_fresh_workspace_leave_no_files(tmp_path, capsys, monkeypatch):
    work = tmp_path / "fresh"
    code, err = _run(["ingest", str(tmp_path / "nope.csv"), "-c", str(BAD / "map.toml"), "--work", str(work)],
                     capsys, monkeypatch)
    assert code == 2 and err.strip() == f"tsid: error: {tmp_path / 'nope.csv'}: log file not found"
    code, err = _run(["ingest", str(BAD / "ragged.asc"), "-c", str(BAD / "map_index.toml"), "--work", str(work)],
                     capsys, monkeypatch)
    assert code == 2
    assert [p for p in work.rglob("*") if p.is_file()] == []


def test_console_script_exit_code_and_debug_traceback(workspace):
    args = [str(TSID), "ingest", str(BAD / "non_numeric.csv"), "-c", str(BAD / "map.toml"), "--work", str(workspace)]
    rc = subprocess.run(args, capture_output=True, text=True)
    assert rc.returncode == 2 and rc.stdout == ""
    assert rc.stderr.count("\n") == 1 and "Traceback" not in rc.stderr
    rc = subprocess.run([args[0], "--debug", *args[1:]], capture_output=True, text=True)
    assert rc.returncode == 2 and "Traceback" in rc.stderr and "non-numeric value 'abc'" in rc.stderr
