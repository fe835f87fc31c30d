"""Workspace machinery with a toy stage: skip when up to date, rerun on change, atomic outputs."""

import json
import os

import pytest

from tsid_cli.errors import TsidError, WorkspaceLocked
from tsid_cli.workspace import StageRequest, Workspace, run_stage, sha256_file, staleness


def copy_stage(ctx):
    """Toy stage: upper-cases its single input into out.txt."""
    src = ctx.request.inputs[0]
    text = src.read_text()
    if "FAIL" in text:
        ctx.out("out.txt").write_text("half")
        raise TsidError(f"{src}: line 1: refused")
    ctx.out("out.txt").write_text(text.upper() * ctx.params.get("times", 1))
    ctx.rows("out.txt", len(text.splitlines()))


@pytest.fixture
def setup(tmp_path):
    log = tmp_path / "log.txt"
    log.write_text("a\nb\n")
    return Workspace(tmp_path / "work"), log


def test_runs_then_up_to_date(setup):
    work, log = setup
    req = StageRequest("ingest", {"times": 1}, inputs=[log])
    first = run_stage(work, req, copy_stage)
    assert first.status == "ran"
    assert (work.stage_dir("ingest") / "out.txt").read_text() == "A\nB\n"
    m = work.read_manifest("ingest")
    assert m["outputs"][0]["rows"] == 2
    assert m["inputs"][0]["sha256"] == sha256_file(log)
    assert run_stage(work, req, copy_stage).status == "up to date"
    assert run_stage(work, req, copy_stage, force=True).status == "ran"


def test_changes_make_stale_with_reason(setup):
    work, log = setup
    run_stage(work, StageRequest("ingest", {"times": 1}, inputs=[log]), copy_stage)
    assert staleness(work, StageRequest("ingest", {"times": 2}, inputs=[log])) == ["parameters changed: times"]
    log.write_text("a\nc\n")
    reasons = staleness(work, StageRequest("ingest", {"times": 1}, inputs=[log]))
    assert reasons == [f"input {log} changed"]
    out = run_stage(work, StageRequest("ingest", {"times": 1}, inputs=[log]), copy_stage)
    assert out.status == "ran" and (work.stage_dir("ingest") / "out.txt").read_text() == "A\nC\n"


def test_modified_output_is_detected(setup):
    work, log = setup
    req = StageRequest("ingest", {}, inputs=[log])
    run_stage(work, req, copy_stage)
    (work.stage_dir("ingest") / "out.txt").write_text("tampered")
    assert staleness(work, req) == ["output out.txt was modified"]


def test_failure_keeps_previous_state(setup):
    work, log = setup
    req = StageRequest("ingest", {}, inputs=[log])
    run_stage(work, req, copy_stage)
    before = {p.name: p.read_bytes() for p in work.stage_dir("ingest").iterdir()}
    log.write_text("FAIL\n")
    with pytest.raises(TsidError):
        run_stage(work, req, copy_stage)
    after = {p.name: p.read_bytes() for p in work.stage_dir("ingest").iterdir()}
    assert after == before


def test_lock_refuses_second_run_and_takes_over_stale(setup):
    work, _ = setup
    with work.lock():
        with pytest.raises(WorkspaceLocked, match="in use by pid"):
            with work.lock():
                pass
    lock = work.root / ".lock"
    assert not lock.exists()
    dead = 2**22 + 12345
    while True:
        try:
            os.kill(dead, 0)
            dead += 1
        except ProcessLookupError:
            break
        except PermissionError:
            dead += 1
    import socket

    work.root.mkdir(parents=True, exist_ok=True)
    lock.write_text(json.dumps({"pid": dead, "host": socket.gethostname(), "since": "x"}))
    with work.lock():
        assert json.loads(lock.read_text())["pid"] == os.getpid()


def test_failed_first_run_leaves_nothing(tmp_path):
    log = tmp_path / "log.txt"
    log.write_text("FAIL\n")
    work = Workspace(tmp_path / "work")
    with pytest.raises(TsidError):
        with work.lock():
            run_stage(work, StageRequest("ingest", {}, inputs=[log]), copy_stage)
    assert not work.root.exists()
