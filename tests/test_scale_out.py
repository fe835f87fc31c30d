"""Work units on a dask.distributed cluster (tsid_cli/common/executor.py): a LocalCluster on
loopback (2 worker processes) gives the same artefacts, byte for byte, as the local process
pool; a worker killed in the middle of a work unit has it run again elsewhere with the same
result; a lost or unreachable scheduler fails the run with exit 2 and one line naming its
address, leaving the workspace as it was.

The pipeline: two sample flights through ingest, calibrate (one compatibility fit per flight),
trim and point-identify (one short-period fit per flight): every stage that fans out, with at
least as many work units as workers.
"""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import LOGS, PIPELINES, ROOT, TSID, tsid

from tsid_cli.common.executor import Executor, connect
from tsid_cli.errors import TsidError

sys.path.insert(0, str(ROOT / "benchmarks"))
import scale  # noqa: E402

FLIGHTS = ("sysid_h08_v240_f00_cg28", "gearup_h16_v140_f00")
NOT_ARTEFACTS = ("manifest.json", "pipeline.json", ".lock", "report.html")  # run records, not results


def pipeline(folder: Path, extra: str = "") -> Path:
    """benchmarks/scale.py's pipeline over FLIGHTS, figures drawn (their PNGs compared too)."""
    return scale.pipeline(folder, [LOGS / f"{f}.csv.gz" for f in FLIGHTS], extra, figures=True)


def artefacts(work: Path) -> dict[str, str]:
    """Every file the stages wrote (relative path -> sha256), run records left out."""
    return {str(p.relative_to(work)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(work.rglob("*")) if p.is_file() and p.name not in NOT_ARTEFACTS}


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=":0") as c:
        yield c


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """The pipeline run on the local process pool (2 workers): (pipeline folder, workspace)."""
    root = tmp_path_factory.mktemp("local")
    pipe = pipeline(root / "pipe")
    rc = tsid("run", pipe, "--work", root / "work", "--workers", "2")
    assert rc.returncode == 0, rc.stderr
    return pipe, root / "work"


def test_a_cluster_gives_the_local_artefacts_byte_for_byte(cluster, local, tmp_path):
    pipe, work = local
    rc = tsid("run", pipe, "--work", tmp_path / "work", "--scheduler", cluster.scheduler_address)
    assert rc.returncode == 0, rc.stderr
    mine, theirs = artefacts(tmp_path / "work"), artefacts(work)
    assert any(k.startswith("point-identify/") and k.endswith(".parquet") for k in mine)
    assert mine == theirs
    # where the work ran is no part of a stage's inputs: the local workspace stays up to date
    status = tsid("status", "--work", work, "--check")
    assert status.returncode == 0, status.stdout


def test_a_pipeline_run_table_sends_the_work_to_its_scheduler(tmp_path):
    """[run] scheduler in pipeline.toml, as --scheduler; a stage run alone in the workspace uses it
    too; the command line's --workers (a local run) does not undo it, --scheduler replaces it,
    --scheduler local runs here."""
    pipe = pipeline(tmp_path / "pipe", '[run]\nscheduler = "tcp://127.0.0.1:9"\nconnect_s = 1')
    work = tmp_path / "work"
    for args in ([], ["--workers", "1"]):
        rc = tsid("run", pipe, "--work", work, "--only", "ingest", *args)
        assert rc.returncode == 2 and "dask scheduler tcp://127.0.0.1:9: cannot connect" in rc.stderr, rc.stderr
        assert "after 1 s" in rc.stderr
    rc = tsid("run", pipe, "--work", work, "--only", "ingest", "--scheduler", "tcp://127.0.0.1:7")
    assert rc.returncode == 2 and "tcp://127.0.0.1:7" in rc.stderr, rc.stderr
    rc = tsid("run", pipe, "--work", work, "--only", "ingest", "--scheduler", "local")
    assert rc.returncode == 0, rc.stderr
    rc = tsid("ingest", "--work", work, "--force")
    assert rc.returncode == 2 and "tcp://127.0.0.1:9" in rc.stderr, rc.stderr


def test_a_killed_worker_has_its_unit_run_again_with_the_same_result(cluster, local, tmp_path):
    """SIGKILL of the worker running a calibrate fit: the scheduler runs it again on the other
    (or the restarted) worker, the stage succeeds, its artefacts are the clean run's."""
    from distributed import Client

    pipe, work = local
    mine = tmp_path / "work"
    assert tsid("run", pipe, "--work", mine, "--only", "ingest").returncode == 0
    with Client(cluster.scheduler_address, set_as_default=False) as client:
        proc = subprocess.Popen([str(TSID), "run", str(pipe), "--work", str(mine), "--only", "calibrate",
                                 "--scheduler", cluster.scheduler_address],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            victim = running_unit(client, "tsid-fit_flight", proc)
            assert victim is not None, "no calibrate work unit was seen running"
            pids = client.run(os.getpid)
            os.kill(pids[victim], signal.SIGKILL)
            out, err = proc.communicate(timeout=600)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, err
    calibrated = {k: v for k, v in artefacts(work).items() if k.split("/")[0] in ("ingest", "calibrate")}
    assert artefacts(mine) == calibrated


def running_unit(client, prefix: str, proc: subprocess.Popen, within_s: float = 300) -> str | None:
    """The address of a worker running a task whose key starts with `prefix`, once one is."""
    end = time.monotonic() + within_s
    while time.monotonic() < end and proc.poll() is None:
        for worker, keys in client.processing().items():
            if any(str(k).startswith(prefix) for k in keys):
                return worker
        time.sleep(0.05)
    return None


def test_a_lost_scheduler_fails_the_run_with_exit_2_and_leaves_the_workspace(local, tmp_path):
    """The scheduler (and its workers) killed during calibrate: exit 2, one line naming the
    address, every file of the workspace as before the run."""
    pipe, _ = local
    work = tmp_path / "work"
    assert tsid("run", pipe, "--work", work, "--only", "ingest").returncode == 0
    before = artefacts(work)
    script = tmp_path / "cluster.py"
    script.write_text(textwrap.dedent("""\
        import sys, time
        from distributed import LocalCluster
        if __name__ == "__main__":
            c = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                             dashboard_address=":0")
            print(c.scheduler_address, flush=True)
            time.sleep(3600)
        """))
    head = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    try:
        address = head.stdout.readline().strip()
        assert address.startswith("tcp://"), address
        from distributed import Client

        with Client(address, set_as_default=False) as client:
            proc = subprocess.Popen([str(TSID), "run", str(pipe), "--work", str(work), "--only", "calibrate",
                                     "--scheduler", address], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True)
            seen = running_unit(client, "tsid-fit_flight", proc)
        os.killpg(head.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=300)
    finally:
        with_suppressed_kill(head)
    assert seen is not None, "no calibrate work unit was seen running"
    assert proc.returncode == 2, err
    lines = err.strip().splitlines()
    assert address in lines[-1] and "Traceback" not in err, err
    assert artefacts(work) == before


def with_suppressed_kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=30)


def test_an_unreachable_scheduler_is_exit_2_naming_it(tmp_path):
    pipe = pipeline(tmp_path / "pipe", "[run]\nconnect_s = 1")
    rc = tsid("run", pipe, "--work", tmp_path / "work", "--scheduler", "tcp://127.0.0.1:9")
    assert rc.returncode == 2
    assert "tcp://127.0.0.1:9" in rc.stderr and "cannot connect" in rc.stderr and "Traceback" not in rc.stderr
    assert not (tmp_path / "work" / "ingest").exists()


def test_results_come_back_in_order_and_errors_as_they_are(cluster):
    ex = Executor(cluster.scheduler_address)
    try:
        assert ex.map(divmod, [(7, 2), (9, 4), (20, 6)]) == [(3, 1), (2, 1), (3, 2)]
        from tsid_cli.common.files import read_toml

        with pytest.raises(TsidError, match="nowhere.toml"):
            ex.map(read_toml, [(Path("/nowhere.toml"), "pipeline file")])
        got = ex.map(divmod, [(1, 0), (4, 2)], returned=(ZeroDivisionError,))
        assert isinstance(got[0], ZeroDivisionError) and got[1] == (2, 0)
    finally:
        ex.close()


def test_workers_of_another_tsid_version_are_refused(cluster, monkeypatch):
    import tsid_cli

    monkeypatch.setattr(tsid_cli, "__version__", "0.0.0")
    with pytest.raises(TsidError, match=r"runs tsid .*this is tsid 0\.0\.0"):
        connect(cluster.scheduler_address)


@pytest.mark.parametrize("table, complaint", [("[run]\nworkers = 0", "'workers'"),
                                              ("[run]\nscheduler = 3", "'scheduler'"),
                                              ("[run]\nplace = 'x'", "'place'")])
def test_a_bad_run_table_is_refused_naming_the_key(tmp_path, table, complaint):
    pipe = pipeline(tmp_path / "pipe", table)
    rc = tsid("run", pipe, "--work", tmp_path / "work")
    assert rc.returncode == 2 and complaint in rc.stderr and "pipeline.toml" in rc.stderr, rc.stderr


@pytest.mark.slow
def test_the_transall_pipeline_on_a_cluster_gives_the_local_artefacts(cluster, tmp_path):
    """The issue's check: `tsid run pipelines/transall --scheduler ...` against a LocalCluster
    makes every artefact of the six stages as the local run does (about 12 min on 2 cores)."""
    local_work, cluster_work = tmp_path / "local", tmp_path / "cluster"
    rc = tsid("run", PIPELINES / "transall", "--work", local_work)
    assert rc.returncode == 0, rc.stderr
    rc = tsid("run", PIPELINES / "transall", "--work", cluster_work, "--scheduler", cluster.scheduler_address)
    assert rc.returncode == 0, rc.stderr
    mine = artefacts(cluster_work)
    assert len(mine) > 100 and {k.split("/")[0] for k in mine} >= {"ingest", "calibrate", "trim", "point-identify",
                                                                   "multipoint-identify", "increment-identify"}
    assert mine == artefacts(local_work)
