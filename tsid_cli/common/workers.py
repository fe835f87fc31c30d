"""Worker processes that die with the process that started them.

`with pool(workers) as ex:` gives a `concurrent.futures.ProcessPoolExecutor` whose workers are
killed when the block raises (Ctrl-C, SIGTERM, a failed fit: the other fits are not waited for)
and end when their parent ends, even by SIGKILL, which leaves it no time to shut the pool down:
each worker, as it starts (`die_with_parent`), asks Linux for SIGKILL on its parent's death
(`prctl(PR_SET_PDEATHSIG)` through ctypes) and runs a watchdog thread that exits the worker once
`os.getppid()` is no longer the parent (every POLL_S s; the portable fallback, and the moment
between the fork and the prctl). Stages that fan work out to processes use it.

`pool(workers, progress)` also relays the workers' fit steps (common/progress.note in a
worker) to `progress` in this process over a queue; `gather(running, futures, progress)` waits
for the results in order, replaying the relayed steps and advancing `progress` as each is done.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from . import progress as progress_

PR_SET_PDEATHSIG = 1  # linux/prctl.h
POLL_S = 0.5
ORPHANED = 70  # exit status of a worker whose parent is gone


@contextlib.contextmanager
def pool(workers: int, progress: progress_.Progress | None = None) -> Iterator[ProcessPoolExecutor]:
    """A process pool of `workers` processes that die with this process; shut down (waiting
    for the work) when the block ends, killed at once when it raises. With `progress`, the
    workers' fit steps are relayed to it (read by `gather`)."""
    mp = multiprocessing.get_context()
    # a SimpleQueue writes each step to its pipe before put() returns (a Queue hands it to a
    # feeder thread), so a finished future's steps are all readable when gather sees it done
    relay = mp.SimpleQueue() if progress is not None and type(progress) is not progress_.Progress else None
    ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp, initializer=_start_worker,
                             initargs=(os.getpid(), relay))
    ex.relay = relay  # type: ignore[attr-defined]
    try:
        yield ex
    except BaseException:
        for proc in list((getattr(ex, "_processes", None) or {}).values()):
            with contextlib.suppress(Exception):
                proc.kill()
        ex.shutdown(wait=True, cancel_futures=True)  # returns at once: the pool is broken now
        raise
    ex.shutdown(wait=True)


def gather(running: ProcessPoolExecutor, futures: list[Future], progress: progress_.Progress,
           poll_s: float = 0.25) -> list[Any]:
    """The futures' results in order, waiting for all; meanwhile the steps the workers relay
    are told to `progress`, which advances as each future is done. The first failure raises."""
    relay = getattr(running, "relay", None)
    pending = set(futures)
    while pending:
        done, pending = wait(pending, timeout=poll_s, return_when=FIRST_COMPLETED)
        _drain(relay, progress)
        for f in done:
            if f.exception() is not None:
                raise f.exception()
            progress.advance()
    _drain(relay, progress)
    return [f.result() for f in futures]


def _drain(relay, progress: progress_.Progress) -> None:
    while relay is not None:
        try:
            if relay.empty():
                return
            message = relay.get()
        except (OSError, ValueError, EOFError):
            return
        progress_.replay(message, progress)


def _start_worker(parent: int, relay) -> None:
    """A worker's initializer: die with the parent, relay fit steps to it (when asked)."""
    die_with_parent(parent)
    if relay is not None:
        progress_.install(progress_.Relay(relay))


def die_with_parent(parent: int) -> None:
    """In a worker: end this process when `parent` (the pid that started it) dies. Ctrl-C is
    left to the parent (which kills its workers), SIGTERM ends the worker at once."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    parent_death_signal(signal.SIGKILL)
    if os.getppid() != parent:  # died before the signal was set up
        os._exit(ORPHANED)
    threading.Thread(target=_watch, args=(parent,), name="tsid-parent-watch", daemon=True).start()


def parent_death_signal(sig: int) -> bool:
    """Ask the kernel to send `sig` to this process when its parent dies; False where there is
    no prctl (not Linux) or it refuses."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _watch(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(POLL_S)
    os._exit(ORPHANED)
