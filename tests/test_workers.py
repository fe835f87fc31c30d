"""Worker processes die with their parent (tsid_cli/common/workers.py): `kill -9` of a running
`tsid run` (the process alone, not its group) in the middle of point-identify's fits leaves no
worker alive, through prctl(PR_SET_PDEATHSIG) and, with that switched off, through the watchdog
thread alone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import PIPELINES, TSID

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc to find child processes")

WAIT_S = 15.0  # how long a worker may take to notice (the watchdog polls every 0.5 s)


def children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is `pid`."""
    out = []
    for d in os.listdir("/proc"):
        state = _stat(int(d)) if d.isdigit() else ()
        if state and state[1] == pid and state[0] != "Z":
            out.append(int(d))
    return out


def _stat(pid: int) -> tuple:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return ()
    return fields[0], int(fields[1])


def alive(pid: int) -> bool:
    state = _stat(pid)
    return bool(state) and state[0] != "Z"


def wait_for(condition, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.05)
    return condition()


def kill_and_watch(proc: subprocess.Popen, workers: list[int]) -> list[int]:
    """SIGKILL `proc` alone; the workers still alive WAIT_S s later (killed then, not left)."""
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    wait_for(lambda: not any(alive(w) for w in workers), WAIT_S)
    left = [w for w in workers if alive(w)]
    for w in left:
        os.kill(w, signal.SIGKILL)
    return left


def test_kill_9_of_a_run_mid_fit_leaves_no_worker(tmp_path):
    """hfb320 has two fits: point-identify runs them in two worker processes."""
    proc = subprocess.Popen([str(TSID), "run", str(PIPELINES / "hfb320"), "--work", str(tmp_path / "w"),
                             "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        assert wait_for(lambda: len(children(proc.pid)) >= 2, 120), "point-identify started no workers"
        workers = children(proc.pid)
        time.sleep(0.3)  # into the fits
        assert all(alive(w) for w in workers)
    except BaseException:
        proc.kill()
        raise
    assert kill_and_watch(proc, workers) == []
    assert not (tmp_path / "w" / "point-identify" / "manifest.json").exists()  # killed mid-fit indeed


WATCHDOG_ONLY = """
import os, sys, time
import tsid_cli.common.workers as w
w.parent_death_signal = lambda sig: False   # no prctl: the watchdog thread alone
with w.pool(2) as p:
    print(*(f.result() for f in [p.submit(os.getpid) for _ in range(8)]), flush=True)
    print("ready", flush=True)
    time.sleep(120)
"""


def test_the_watchdog_alone_ends_orphaned_workers():
    proc = subprocess.Popen([sys.executable, "-c", WATCHDOG_ONLY], stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        pids = {int(x) for x in proc.stdout.readline().split()}
        assert proc.stdout.readline().strip() == "ready"
        workers = children(proc.pid)
        assert pids and pids <= set(workers)
    except BaseException:
        proc.kill()
        raise
    assert kill_and_watch(proc, workers) == []


def test_parent_death_signal_is_set_on_linux():
    if not sys.platform.startswith("linux"):
        pytest.skip("prctl(PR_SET_PDEATHSIG) is Linux's")
    code = ("import ctypes, signal; from tsid_cli.common.workers import parent_death_signal as p;"
            "assert p(signal.SIGKILL); libc = ctypes.CDLL(None); v = ctypes.c_int();"
            "assert libc.prctl(2, ctypes.byref(v), 0, 0, 0) == 0; print(v.value)")  # 2: PR_GET_PDEATHSIG
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert int(out) == signal.SIGKILL
