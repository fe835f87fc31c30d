"""Where a stage's independent work units run: in this process, in a local process pool, or on
a dask.distributed cluster.

A work unit is a module-level function and picklable arguments: model files travel as their
text (`Model.__reduce__`), flight data as arrays, options as plain data; files it reads are
named by paths that every worker reaches (the workspace and the logs on shared storage). So a
worker on another machine rebuilds what it needs, and a unit gives the same result wherever
it runs: the artefacts do not depend on the executor, and neither do the manifests (nothing of
it is recorded in them).

`current()` is the run's executor, set with `using(Executor(...))` by the CLI from `--scheduler`
/ `TSID_SCHEDULER` / `[run] scheduler` and `--workers` / `[run] workers` / a stage's own
`workers` / `TSID_WORKERS` / the usable cores, in that order (one inside a worker process).
`ex.map(fn, jobs, progress)` runs `fn(*job)` for each job and returns the results in the jobs'
order: in this process when there is one job or one worker, else in `workers` local processes
(common/workers.py: they die with this process) or on the cluster at `scheduler` (a unit on a
worker that dies is run again elsewhere; a lost or unreachable scheduler is a `TsidError`
naming the address). `returned` exception types come back as results instead of stopping the
map. `timeout_s` bounds the connection to a scheduler.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..errors import TsidError
from . import progress as progress_

CONNECT_S = 10.0
LOCAL = "local"  # --scheduler local: this machine, whatever the pipeline's [run] table says
INSTALL = "pip install 'tsid-cli[cluster]'"


@dataclass
class Executor:
    """`scheduler`: a dask.distributed scheduler's address (None or "local": this machine);
    `workers`: local processes (None: the machine's usable cores)."""

    scheduler: str | None = None
    workers: int | None = None
    timeout_s: float = CONNECT_S
    _client: Any = field(default=None, repr=False, compare=False)

    @property
    def remote(self) -> bool:
        return self.scheduler not in (None, LOCAL)

    def local_workers(self, cap: int | None = None) -> int:
        """Local processes: this executor's `workers` when set, else the stage's `cap`, else
        TSID_WORKERS, else one inside a worker process (a unit does not fan out again: its
        siblings hold the cores), else the usable cores."""
        return max(1, self.workers or cap or env_workers() or (1 if in_worker() else usable_cores()))

    def map(self, fn: Callable, jobs: Sequence[tuple], progress: progress_.Progress | None = None,
            cap: int | None = None, items: Sequence[str] | None = None,
            returned: tuple[type[BaseException], ...] = ()) -> list[Any]:
        """`[fn(*job) for job in jobs]`, run where this executor runs work; `progress` advances
        per finished job, and the fit steps a job notes are named `items[i]`; `cap` is the
        stage's own `workers` setting, used when the executor has none (a cluster ignores it);
        exceptions of the `returned` types are results, others raise."""
        progress = progress or progress_.current()
        jobs = list(jobs)
        if not jobs:
            return []
        if self.remote:
            return self._dask(fn, jobs, progress, items, returned)
        n = min(self.local_workers(cap), len(jobs))
        names = list(items) if items else [""] * len(jobs)
        if n <= 1:
            out = []
            for job, item in zip(jobs, names, strict=True):
                out.append(_call(fn, job, returned, item))
                progress.advance(item=item)
            return out
        from .workers import gather, pool

        with pool(n, progress) as running:  # workers die with this process, even on kill -9
            futures = [running.submit(_call, fn, job, returned, item) for job, item in zip(jobs, names, strict=True)]
            return gather(running, futures, progress)

    # -- dask.distributed ---------------------------------------------------------------------
    def client(self):
        """The connected dask client (made on first use, checked: workers present, each running
        this tsid version)."""
        if self._client is None:
            self._client = connect(self.scheduler, self.timeout_s)
        return self._client

    def close(self) -> None:
        if self._client is not None:
            with contextlib.suppress(Exception):
                self._client.close(timeout=2)
            self._client = None

    def _dask(self, fn, jobs, progress, items, returned) -> list[Any]:
        from distributed import as_completed

        client = self.client()
        run = os.urandom(4).hex()
        futures: list[Any] = []
        results: list[Any] = [None] * len(jobs)
        try:
            futures = [client.submit(_call, fn, job, returned, items[i] if items else "", pure=False,
                                     key=f"tsid-{_name(fn)}-{run}-{i}") for i, job in enumerate(jobs)]
            index = {f.key: i for i, f in enumerate(futures)}
            for f in as_completed(futures, loop=client.loop):
                results[index[f.key]] = f.result()
                progress.advance(item=items[index[f.key]] if items else "")
        except BaseException as err:
            with contextlib.suppress(Exception):
                client.cancel(futures)
            lost = getattr(client, "status", "running") not in ("running", "connecting")
            raise _cluster_error(err, self.scheduler, fn, lost) from None
        return results


def _call(fn: Callable, job: tuple, returned: tuple[type[BaseException], ...], item: str = "") -> Any:
    """One work unit, its fit steps named `item`; an exception of the `returned` types is its
    result."""
    try:
        with progress_.naming(item) if item else contextlib.nullcontext():
            return fn(*job)
    except returned as err:
        return err


def _name(fn: Callable) -> str:
    return getattr(fn, "__name__", "unit").strip("_") or "unit"


def connect(address: str, timeout_s: float = CONNECT_S):
    """A dask client of the scheduler at `address`, with at least one worker, every worker
    running this tsid version; else a one-line `TsidError` naming the address."""
    try:
        from distributed import Client
    except ImportError:
        raise TsidError(f"--scheduler {address}: dask.distributed is not installed ({INSTALL})") from None
    if not os.environ.get("TSID_DEBUG"):
        quiet_dask()
    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError, TypeError) as err:
        raise TsidError(f"dask scheduler {address}: cannot connect ({_reason(err)})") from None
    try:
        versions = client.run(tsid_version)
    except Exception as err:
        client.close()
        raise TsidError(f"dask scheduler {address}: cannot ask its workers ({_reason(err)})") from None
    if not versions:
        client.close()
        raise TsidError(f"dask scheduler {address}: no workers are connected")
    from .. import __version__

    other = {w: v for w, v in versions.items() if v != __version__}
    if other:
        client.close()
        worker, version = sorted(other.items())[0]
        raise TsidError(f"dask scheduler {address}: worker {worker} runs tsid {version}, this is tsid {__version__}: "
                        "every worker needs the same version (the results depend on it)")
    return client


def quiet_dask() -> None:
    """Keep dask's own log lines (a lost connection's tracebacks among them) off this process's
    stderr: what failed reaches the user as one TsidError line (`tsid --debug` shows them)."""
    import logging

    for name in ["distributed", *(n for n in logging.root.manager.loggerDict if n.startswith("distributed."))]:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)


def tsid_version() -> str:
    """On a worker: the version of the tsid installed there (a worker without tsid cannot run
    it, which `connect` reports as a worker it cannot ask)."""
    from .. import __version__

    return __version__


def _cluster_error(err: BaseException, address: str, fn: Callable, lost: bool = False) -> BaseException:
    """What a failed map raises: the unit's own error as it is; a lost scheduler (`lost`: the
    client is no longer connected, whatever it raised) or a unit that kept killing its workers
    as a `TsidError` naming the address."""
    from asyncio import CancelledError

    name = type(err).__name__
    if isinstance(err, KeyboardInterrupt):
        return err
    if lost or isinstance(err, CancelledError) or name in ("FutureCancelledError", "CommClosedError"):
        return TsidError(f"dask scheduler {address}: the connection was lost while running {_name(fn)} work "
                         "units; nothing of this stage was written")
    if name == "KilledWorker":
        return TsidError(f"dask scheduler {address}: every worker that ran a {_name(fn)} work unit died with it "
                         "(dask's allowed-failures); nothing of this stage was written")
    return err


def _reason(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def env_workers() -> int | None:
    """TSID_WORKERS: the machine's default of local worker processes (a CI job sharing its cores
    with others sets 1); unset or empty: None."""
    raw = os.environ.get("TSID_WORKERS", "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise TsidError(f"TSID_WORKERS must be a positive integer (got {raw!r})")
    return n


def in_worker() -> bool:
    """This process was started by another as a worker (a local pool's or a dask nanny's)."""
    import multiprocessing

    return multiprocessing.parent_process() is not None


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):
        return os.cpu_count() or 1


_CURRENT = Executor()


def current() -> Executor:
    """The run's executor (default: local processes on every usable core)."""
    return _CURRENT


@contextlib.contextmanager
def using(ex: Executor) -> Iterator[Executor]:
    """Make `ex` the current executor inside the block; its cluster connection closes after."""
    global _CURRENT
    before, _CURRENT = _CURRENT, ex
    try:
        yield ex
    finally:
        _CURRENT = before
        if ex is not before:
            ex.close()


@contextlib.contextmanager
def defaults(table: dict[str, Any] | None) -> Iterator[Executor]:
    """Inside the block, the current executor with the settings it leaves unset taken from a
    pipeline's `[run]` table (`scheduler`, `workers`, `connect_s`); the command line's win."""
    ex = current()
    table = table or {}
    scheduler = ex.scheduler or table.get("scheduler")
    workers = ex.workers or table.get("workers")
    timeout = float(table.get("connect_s", ex.timeout_s))
    if (scheduler, workers, timeout) == (ex.scheduler, ex.workers, ex.timeout_s):
        yield ex
        return
    with using(Executor(scheduler, workers, timeout)) as merged:
        yield merged
