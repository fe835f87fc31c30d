"""The workspace machinery through the real console script: incremental reruns, `status` reasons
(with and without the pipeline), `--force`, `--only`, `--logs`, `--json`, relative and absolute
`--work`, config errors before anything runs, and the lock (live, dead, empty, garbage holders)
with the clean-up of temporary files."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from conftest import tsid as console

MAP = """
[map]
aircraft = "TEST"
sample_rate_hz = 20.0
[channels.t]
source = "time"
unit = "s"
[channels.q]
source = "q"
unit = "deg/s"
description = "pitch rate"
[channels.v_tas]
source = "v"
unit = "kt"
"""


def _log(path: Path, seed: int) -> None:
    t = np.arange(200) / 20.0
    rng = np.random.default_rng(seed)
    rows = [f"{a:.2f},{b:.5f},{c:.3f}" for a, b, c in zip(t, rng.normal(0, 2, t.size), 180 + rng.normal(0, 1, t.size),
                                                           strict=True)]
    path.write_text("time,q,v\ns,deg/s,kt\n" + "\n".join(rows) + "\n")


@pytest.fixture
def pipe(tmp_path):
    folder = tmp_path / "pipe"
    folder.mkdir()
    (folder / "channels.toml").write_text(MAP)
    _log(folder / "a.csv", 1)
    _log(folder / "b.csv", 2)
    (folder / "pipeline.toml").write_text(
        'name = "t"\nstages = ["ingest"]\nlogs = ["a.csv", "b.csv"]\n[ingest]\nchannels = "channels.toml"\n')
    return folder


def tsid(*args: str, ok: bool = True, cwd: Path | None = None) -> subprocess.CompletedProcess:
    rc = console(*args, cwd=cwd or ROOT, env={"COLUMNS": "200"})
    if ok:
        assert rc.returncode == 0, rc.stderr
    return rc


def _stage(rc: subprocess.CompletedProcess) -> dict:
    (row,) = json.loads(rc.stdout)["stages"]
    return row


def _states(rc: subprocess.CompletedProcess) -> list:
    return json.loads(rc.stdout)["stages"]


def test_rerun_is_up_to_date_and_a_changed_byte_reruns(pipe, tmp_path):
    work = str(tmp_path / "w")
    first = _stage(tsid("run", pipe, "--work", work, "--json"))
    assert first["status"] == "ran"
    assert {"a.parquet", "b.parquet", "flights.json", "quality.json"} <= set(first["outputs"])
    assert _stage(tsid("run", pipe, "--work", work, "--json"))["status"] == "up to date"
    status = tsid("status", pipe, "--work", work, "--json")
    assert json.loads(status.stdout)["stages"] == [{"stage": "ingest", "up_to_date": True, "reasons": []}]

    log = pipe / "b.csv"
    data = bytearray(log.read_bytes())
    i = data.index(b"\n", data.index(b"\n") + 1) + 10  # a digit in the first data row
    data[i] = ord("7") if data[i] != ord("7") else ord("3")
    log.write_bytes(bytes(data))
    status = tsid("status", pipe, "--work", work)
    assert "stale" in status.stdout and "input b.csv changed" in status.stdout  # relative to the pipeline folder
    with_pipe = _states(tsid("status", pipe, "--work", work, "--json"))
    without = _states(tsid("status", "--work", work, "--json"))  # the pipeline that made the workspace
    assert with_pipe == without == [{"stage": "ingest", "up_to_date": False, "reasons": ["input b.csv changed"]}]
    rerun = _stage(tsid("run", pipe, "--work", work, "--json"))
    assert rerun["status"] == "ran" and rerun["message"] == "input b.csv changed"
    assert _stage(tsid("run", pipe, "--work", work, "--json"))["status"] == "up to date"


def test_map_change_force_only_and_logs(pipe, tmp_path):
    work = str(tmp_path / "w")
    tsid("run", pipe, "--work", work)
    (pipe / "channels.toml").write_text(MAP.replace('aircraft = "TEST"', 'aircraft = "TEST-2"'))
    row = _stage(tsid("run", pipe, "--work", work, "--only", "ingest", "--json"))
    assert row["status"] == "ran" and row["message"] == "config channels.toml changed"
    assert _stage(tsid("run", pipe, "--work", work, "--force", "--json"))["message"] == "forced"
    row = _stage(tsid("run", pipe, "--work", work, "--logs", pipe / "a.csv", "--json"))
    assert row["status"] == "ran" and row["outputs"] == ["a.parquet", "flights.json", "quality.json"]
    assert not (Path(work) / "ingest" / "b.parquet").exists()  # outputs of the previous run that are gone
    # status (with or without the pipeline) and a stage run alone compare with the pipeline's logs
    without = _states(tsid("status", "--work", work, "--json"))
    assert without == _states(tsid("status", pipe, "--work", work, "--json"))
    assert without[0]["reasons"] == ["new input b.csv"]
    assert _stage(tsid("ingest", "--work", work, "--json"))["status"] == "ran"
    bad = tsid("run", pipe, "--work", work, "--only", "trim", ok=False)
    assert bad.returncode == 2 and "stage 'trim' is not in this pipeline" in bad.stderr


def test_repair_flag_is_a_parameter(pipe, tmp_path):
    work = str(tmp_path / "w")
    args = ["ingest", pipe / "a.csv", "-c", pipe / "channels.toml", "--work", work, "--json"]
    assert _stage(tsid(*args))["status"] == "ran"
    assert _stage(tsid(*args))["status"] == "up to date"
    row = _stage(tsid(*args, "--repair"))
    assert row["status"] == "ran" and row["message"] == "parameters changed: repair"
    manifest = json.loads((Path(work) / "ingest" / "manifest.json").read_text())
    assert manifest["params"]["repair"] is True and manifest["repairs"] == []
    status = tsid("status", "--work", work)
    assert "made by stage commands" in status.stdout and "up to date" in status.stdout


def test_ingest_outputs_depend_only_on_the_data(pipe, tmp_path):
    """A map's edited description and comment, a log moved to another folder, a trailing space
    on a line: ingest reruns (its inputs changed) and writes the same bytes."""
    work = tmp_path / "w"
    tsid("run", pipe, "--work", work)
    folder = work / "ingest"
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.name != "manifest.json"}
    (pipe / "channels.toml").write_text("# edited\n" + MAP.replace("pitch rate", "pitch rate, body axes"))
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    (pipe / "a.csv").rename(moved / "a.csv")
    text = (pipe / "b.csv").read_text().splitlines()
    text[5] += " "
    (pipe / "b.csv").write_text("\n".join(text) + "\n")
    (pipe / "pipeline.toml").write_text((pipe / "pipeline.toml").read_text().replace('"a.csv"', '"../elsewhere/a.csv"'))
    row = _stage(tsid("run", pipe, "--work", work, "--json"))
    assert row["status"] == "ran"
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.name != "manifest.json"} == before
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["logs"] == {"a": "../elsewhere/a.csv", "b": "b.csv"}  # provenance in the manifest
    assert [c["path"] for c in manifest["configs"]] == ["channels.toml"]


def test_work_given_relative_or_absolute_is_one_workspace(pipe, tmp_path):
    tsid("run", pipe, "--work", "w", cwd=tmp_path)
    assert _stage(tsid("run", pipe, "--work", tmp_path / "w", "--json"))["status"] == "up to date"
    other = tmp_path / "other"
    other.mkdir()
    for args in (("status", "--work", tmp_path / "w", "--json"), ("status", "--work", "../w", "--json")):
        assert _states(tsid(*args, cwd=other)) == [{"stage": "ingest", "up_to_date": True, "reasons": []}]
    manifest = (tmp_path / "w" / "ingest" / "manifest.json").read_text()
    assert str(tmp_path) not in manifest  # every path relative to the workspace or the pipeline folder


def test_copied_workspace_with_its_pipeline_is_up_to_date(pipe, tmp_path):
    tsid("run", pipe, "--work", tmp_path / "w")
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("pipe", "w"):
        subprocess.run(["cp", "-a", str(tmp_path / name), str(copy / name)], check=True)
    assert _states(tsid("status", "--work", copy / "w", "--json"))[0]["up_to_date"]
    assert _stage(tsid("run", copy / "pipe", "--work", copy / "w", "--json"))["status"] == "up to date"
    doc = json.loads(tsid("status", "--work", copy / "w", "--json").stdout)
    assert doc["pipeline"] == str(copy / "pipe" / "pipeline.toml")


def test_old_manifest_reruns(pipe, tmp_path):
    work = tmp_path / "w"
    tsid("run", pipe, "--work", work)
    path = work / "ingest" / "manifest.json"
    manifest = json.loads(path.read_text())
    del manifest["manifest_format"]  # as tsid 0.2.0 wrote them (absolute paths)
    path.write_text(json.dumps(manifest))
    assert _states(tsid("status", "--work", work, "--json"))[0]["reasons"] == [
        "recorded by an older tsid (absolute paths)"]
    assert _stage(tsid("run", pipe, "--work", work, "--json"))["status"] == "ran"


@pytest.mark.parametrize("text, message", [
    ('[ingest]\nchannels = "channels.toml"\n[trim]\npre = 1.0\n', "[trim] unknown key 'pre' (did you mean 'pre_s'?)"),
    ('[ingest]\nchannels = "channels.toml"\n[point-identify]\nmodle = "m.toml"\n',
     "[point-identify] unknown key 'modle' (did you mean 'model'?)"),
    ('[ingest]\nchannels = "channels.toml"\n[point-identify]\nmodel = "nope.toml"\n',
     "nope.toml: model file not found"),
    ('[ingest]\nchannels = "channels.toml"\n[trim]\nsteady = { min_s = -1 }\n',
     "[trim] steady: 'min_s' must be a non-negative number (s)"),
    ('[ingest]\nchannels = "nope.toml"\n[trim]\n', "nope.toml: channel map not found"),
    ('[ingest]\nchannels = "channels.toml"\n[point-identfy]\nmodel = "m.toml"\n',
     "unknown key 'point-identfy' (did you mean 'point-identify'?)"),
])
def test_config_errors_of_any_stage_come_before_ingest_runs(pipe, tmp_path, text, message):
    stages = '["ingest", "trim"]' if "point-identify]" not in text else '["ingest", "point-identify"]'
    (pipe / "pipeline.toml").write_text(f'stages = {stages}\nlogs = ["a.csv"]\n{text}')
    rc = tsid("run", pipe, "--work", tmp_path / "w", ok=False)
    assert rc.returncode == 2 and rc.stderr.count("\n") == 1, rc.stderr
    assert str(pipe / "pipeline.toml") in rc.stderr and message in rc.stderr, rc.stderr
    assert not (tmp_path / "w").exists()


@pytest.mark.parametrize("stages, message", [
    ('["trim", "ingest"]', "'stages': trim reads 'flights', which ingest makes: list ingest before trim"),
    ('["ingest", "point-identify", "trim"]', "point-identify reads 'segments', which trim makes: list trim before"),
    ('["trim"]', "'stages': trim needs 'flights', made by ingest or calibrate: list one of them before trim"),
    ('["ingest", "ingest"]', "'stages' lists 'ingest' twice"),
    ('["ingest", "increment-identify"]', "increment-identify needs 'segments', made by trim: list one of them"),
])
def test_stage_order_is_checked_against_the_needs(pipe, tmp_path, stages, message):
    (pipe / "pipeline.toml").write_text(f'stages = {stages}\nlogs = ["a.csv"]\n[ingest]\nchannels = "channels.toml"\n'
                                        '[point-identify]\nmodel = "channels.toml"\n')
    rc = tsid("run", pipe, "--work", tmp_path / "w", ok=False)
    assert rc.returncode == 2 and message in rc.stderr, rc.stderr


def _dead_pid() -> int:
    pid = 2**22 + 12345
    while True:
        try:
            os.kill(pid, 0)
            pid += 1
        except ProcessLookupError:
            return pid
        except PermissionError:
            pid += 1


def test_lock_refuses_a_second_run_and_a_dead_holder_is_taken_over(pipe, tmp_path):
    work = tmp_path / "w"
    work.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        lock = {"pid": holder.pid, "host": socket.gethostname(), "since": "now"}
        (work / ".lock").write_text(json.dumps(lock))
        rc = tsid("run", pipe, "--work", work, ok=False)
        assert rc.returncode == 3
        assert rc.stderr.count("\n") == 1 and f"pid {holder.pid}" in rc.stderr and "in use" in rc.stderr
        rc = tsid("ingest", pipe / "a.csv", "-c", pipe / "channels.toml", "--work", work, ok=False)
        assert rc.returncode == 3 and not (work / "ingest").exists()
        status = tsid("status", "--work", work)
        assert f"locked by pid {holder.pid} on {socket.gethostname()} since now (running)" in status.stdout
        assert json.loads(tsid("status", "--work", work, "--json").stdout)["lock"]["pid"] == holder.pid
    finally:
        holder.kill()
        holder.wait()
    status = tsid("status", "--work", work)
    assert "no longer running" in status.stdout
    rc = tsid("run", pipe, "--work", work)  # the holder is dead now: its lock is stale
    assert "ran" in rc.stdout and not (work / ".lock").exists()
    assert f"took over the lock of pid {holder.pid} on {socket.gethostname()} since now" in rc.stderr
    dead = _dead_pid()
    (work / ".lock").write_text(json.dumps({"pid": dead, "host": socket.gethostname(), "since": "then"}))
    rc = tsid("ingest", "--work", work)
    assert f"took over the lock of pid {dead}" in rc.stderr and not (work / ".lock").exists()


@pytest.mark.parametrize("text, why", [("", "empty"), ("{garbage", "not a tsid lock"), ('{"pid": "x"}', "not a tsid")])
def test_unreadable_lock_is_explained(pipe, tmp_path, text, why):
    work = tmp_path / "w"
    work.mkdir()
    (work / ".lock").write_text(text)
    rc = tsid("run", pipe, "--work", work, ok=False)
    assert rc.returncode == 3 and rc.stderr.count("\n") == 1, rc.stderr
    assert "unreadable lock file" in rc.stderr and why in rc.stderr and "delete it" in rc.stderr
    assert "unreadable lock file" in tsid("status", "--work", work).stdout
    (work / ".lock").unlink()
    assert "ran" in tsid("run", pipe, "--work", work).stdout


def test_temporary_files_of_an_interrupted_run_are_removed(pipe, tmp_path):
    work = tmp_path / "w"
    tsid("run", pipe, "--work", work)
    left = [work / "ingest" / ".tmp-a.parquet", work / ".tmp-pipeline.json.999", work / "ingest" / ".tmp-x.json"]
    for p in left:
        p.write_text("half")
    rc = tsid("run", pipe, "--work", work, "--json")
    assert _stage(rc)["status"] == "up to date"
    assert not any(p.exists() for p in left)
    assert "removed 3 temporary file(s) left by an interrupted run" in rc.stderr


def test_a_failed_first_run_leaves_no_workspace(pipe, tmp_path):
    (pipe / "b.csv").write_text((pipe / "b.csv").read_text().replace("0.10,", "0.10x,", 1))
    rc = tsid("run", pipe, "--work", tmp_path / "w", ok=False)
    assert rc.returncode == 2 and "b.csv" in rc.stderr
    assert not (tmp_path / "w").exists()
