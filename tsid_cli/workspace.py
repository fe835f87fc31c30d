"""Staged workspace: per-stage folders, manifests, the lock, atomic outputs, up-to-date checks.

A workspace `WORK` holds `WORK/<stage>/` with the stage's outputs and a `manifest.json` written
last and atomically, `WORK/pipeline.json` (the record of which pipeline made the workspace and
its stage tables, or of the stages the stage commands ran there) and, while a run holds it,
`WORK/.lock` (pid, host, start time). A stage is described by a `StageRequest` (parameters,
config files, input files, the base folder of relative names); `run_stage` skips it when the
manifest matches the request and every recorded output is unchanged, otherwise runs it with
outputs (and then the manifest) written to temporary names and renamed into place. A
file-system fault (a `--work` that is a file or cannot be created, a read-only workspace, a
full disk, an unreadable input) is a one-line FileFault naming the path (exit code 2).

Manifests record paths relative to the workspace (files inside it) or to the request's base
folder, the pipeline folder (config files and logs), so a workspace copied or moved together
with its pipeline stays up to date, and `--work ws` and its absolute path are one workspace.
"""

from __future__ import annotations

import contextlib
import fnmatch
import hashlib
import json
import os
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from . import __version__
from .common import progress as progress_
from .common.files import atomic_write, create, final_name, sha256_file, temporary
from .errors import FileFault, TsidError, WorkspaceLocked, fault

MANIFEST = "manifest.json"
RECORD = "pipeline.json"
LOCK = ".lock"
TMP_PREFIX = ".tmp-"
MANIFEST_FORMAT = 2  # 2: relative paths and artefacts (tsid 0.2.0 wrote absolute paths, no format)


def sha256_json(obj: Any) -> str:
    """Hex sha256 of a JSON-serialisable object in canonical form."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` to `path` atomically (common.files.atomic_write)."""
    atomic_write(path, text)


def abspath(path: Path | str) -> Path:
    """The absolute, normalised form of a path (symbolic links kept as named)."""
    return Path(os.path.abspath(path))


@dataclass
class StageRequest:
    """What a stage run depends on: everything that, when changed, makes the stage rerun.

    params: JSON-serialisable options, free of paths (file names in it are relative to `base`).
    configs: config files (channel maps, models); their content hashes are recorded.
    inputs: input files (raw logs, upstream outputs); their content hashes are recorded.
    base: the folder relative names are taken from (the pipeline folder); manifests record the
    config and input paths outside the workspace relative to it (None: absolute).
    artefacts: the needed artefacts (name -> stages.Found), for the run function.
    makes: artefact -> part -> file pattern of the outputs, recorded with the manifest.
    execution: settings that change no result (a stage's own `workers`): neither hashed nor
    recorded, so they never make a stage stale.
    """

    stage: str
    params: dict[str, Any] = field(default_factory=dict)
    configs: list[Path] = field(default_factory=list)
    inputs: list[Path] = field(default_factory=list)
    base: Path | None = None
    artefacts: dict[str, Any] = field(default_factory=dict)
    makes: dict[str, dict[str, str]] = field(default_factory=dict)
    execution: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self.base = None if self.base is None else Path(self.base)


@dataclass
class StageOutcome:
    stage: str
    status: str  # "ran", "up to date", "failed"
    seconds: float
    outputs: list[str]
    message: str = ""
    manifest: dict[str, Any] | None = None
    warnings: list[str] = field(default_factory=list)


class StageContext:
    """Handed to a stage's run function: where to write, and what to record in the manifest.

    `out(name)` returns a temporary path inside the stage folder; after the run function returns,
    every such file is renamed to `name`. `rows(name, n)` records a table's row count; `record`
    adds entries to the manifest (e.g. repairs done); `warn` adds a warning shown to the user;
    `path(name)` is a file name of the params made absolute against the request's base;
    `progress` is the run's progress reporter (common/progress.py; silent unless the CLI set one).
    """

    def __init__(self, work: Workspace, request: StageRequest):
        self.work = work
        self.request = request
        self.dir = work.stage_dir(request.stage)
        self.params = request.params
        self.artefacts = request.artefacts
        self._tmp: dict[str, Path] = {}
        self._rows: dict[str, int] = {}
        self.extra: dict[str, Any] = {}
        self.warnings: list[str] = []
        self.progress = progress_.current()

    def out(self, name: str) -> Path:
        if name in self._tmp:
            return self._tmp[name]
        final = self.dir / name
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(f"{TMP_PREFIX}{final.name}")
        self._tmp[name] = tmp
        return tmp

    def path(self, name: str) -> Path:
        return abspath(Path(self.request.base or Path.cwd()) / name)

    def rows(self, name: str, n: int) -> None:
        self._rows[name] = int(n)

    def record(self, key: str, value: Any) -> None:
        self.extra[key] = value

    def warn(self, message: str) -> None:
        self.warnings.append(message)

    def _discard(self) -> None:
        for tmp in self._tmp.values():
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def _entries(self) -> tuple[list[dict[str, Any]], dict[str, dict[str, list[str]]]]:
        """The manifest's outputs (path, sha256, bytes, rows) and artefacts of the written files."""
        outputs = []
        tagged: dict[str, dict[str, list[str]]] = {}
        for name, tmp in self._tmp.items():
            if not tmp.exists():
                raise RuntimeError(f"stage {self.request.stage} declared output {name} but did not write it")
            entry: dict[str, Any] = {"path": name, "sha256": sha256_file(tmp), "bytes": tmp.stat().st_size}
            if name in self._rows:
                entry["rows"] = self._rows[name]
            outputs.append(entry)
            if self.request.makes:
                art, part = _part_of(self.request.makes, name, self.request.stage)
                tagged.setdefault(art, {}).setdefault(part, []).append(name)
        return outputs, tagged

    def _rename(self) -> None:
        for name, tmp in self._tmp.items():
            os.replace(tmp, self.dir / name)


def _part_of(makes: dict[str, dict[str, str]], name: str, stage: str) -> tuple[str, str]:
    for art, parts in makes.items():
        for part, pattern in parts.items():
            if fnmatch.fnmatchcase(name, pattern):
                return art, part
    raise RuntimeError(f"stage {stage} wrote {name}, which no artefact of its declaration holds")


class Workspace:
    """A workspace folder: `WORK/<stage>/manifest.json` plus outputs, the record of the pipeline
    that made it, and a lock file. `notes` collects what the lock and the clean-up report."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        self.abs = abspath(self.root)
        self.notes: list[str] = []

    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def manifest_path(self, stage: str) -> Path:
        return self.stage_dir(stage) / MANIFEST

    def read_manifest(self, stage: str) -> dict[str, Any] | None:
        path = self.manifest_path(stage)
        if not path.exists():
            return None
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise TsidError(f"{path}: unreadable manifest ({err}); delete it or rerun with --force") from err

    def stages(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if (p / MANIFEST).is_file())

    def artefact(self, stage: str, name: str) -> dict[str, list[Path]] | None:
        """Files of artefact `name` made by `stage`, per part and sorted by name; None when the
        stage has not run here (or its manifest is from a tsid that did not record artefacts)."""
        manifest = self.read_manifest(stage)
        if manifest is None or manifest.get("manifest_format") != MANIFEST_FORMAT:
            return None
        parts = manifest.get("artefacts", {}).get(name)
        if parts is None:
            return None
        return {part: [self.stage_dir(stage) / f for f in sorted(names)] for part, names in parts.items()}

    def read_record(self) -> dict[str, Any] | None:
        """WORK/pipeline.json: {tsid_version, pipeline (file, relative to the workspace; None when
        the stage commands made it), name, stages, tables, logs}; None when there is none."""
        path = self.root / RECORD
        if not path.is_file():
            return None
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise TsidError(f"{path}: unreadable workspace record ({err}); delete it, then run the pipeline "
                            "(tsid run PIPELINE) or the stages again") from None
        if not isinstance(record, dict) or not isinstance(record.get("stages", []), list):
            raise TsidError(f"{path}: not a tsid workspace record; delete it, then run the pipeline again")
        return record

    def write_record(self, record: dict[str, Any]) -> None:
        atomic_write_text(self.root / RECORD, json.dumps({"tsid_version": __version__, **record}, indent=2) + "\n")

    def note_stage(self, stage: str) -> None:
        """Add `stage` to the stages of a workspace made by stage commands (a workspace that a
        pipeline made keeps its pipeline's list)."""
        record = self.read_record() or {"pipeline": None, "stages": []}
        if record.get("pipeline") or stage in record["stages"]:
            return
        record["stages"] = [*record["stages"], stage]
        self.write_record({k: v for k, v in record.items() if k != "tsid_version"})

    def pipeline_file(self) -> Path | None:
        """The pipeline.toml the record names (None: no record, or made by stage commands)."""
        record = self.read_record() or {}
        return abspath(self.abs / record["pipeline"]) if record.get("pipeline") else None

    def holder(self) -> dict[str, Any] | None:
        """Who holds the lock: {pid, host, since, running} (running: None when on another host),
        {unreadable: why}, or None when the workspace is free."""
        path = self.root / LOCK
        if not path.exists():
            return None
        held = _read_lock(path)
        if isinstance(held, str):
            return {"unreadable": held}
        alive = _pid_alive(held["pid"]) if held["host"] == socket.gethostname() else None
        return {**held, "running": alive}

    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Exclusive lock on the workspace, written atomically (pid, host, start time). A lock of
        a dead process on this host is taken over (noted); a live or foreign one, or an
        unreadable one, raises WorkspaceLocked. Temporary files of interrupted runs are removed
        once the lock is held."""
        created = self._make()
        path = self.root / LOCK
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": _now()}
        try:
            self._take(path, me)
        except OSError as err:
            if created:
                _remove_empty_dirs(self.root)
            raise fault(err, self.root, "write in the workspace folder") from err
        except BaseException:
            if created:
                _remove_empty_dirs(self.root)
            raise
        try:
            self._clean()
            yield
        finally:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            if created:
                with contextlib.suppress(OSError):
                    self.root.rmdir()

    def refuse_file(self) -> None:
        """A FileFault when a file (not a folder) stands where the workspace should be."""
        if self.root.exists() and not self.root.is_dir():
            raise FileFault(f"{self.root}: --work names a file, not a workspace folder")

    def _make(self) -> bool:
        """Create the workspace folder if need be (True when it did); a file in its place or a
        folder that cannot be created is a FileFault naming it."""
        self.refuse_file()
        if self.root.is_dir():
            return False
        try:
            self.root.mkdir(parents=True)
        except FileExistsError:
            return False
        except OSError as err:
            raise fault(err, err.filename or self.root, "create the workspace folder") from err
        return True

    def _take(self, path: Path, me: dict[str, Any]) -> None:
        tmp = self.root / f"{TMP_PREFIX}lock.{me['pid']}"
        tmp.write_text(json.dumps(me) + "\n", encoding="utf-8")
        try:
            for _ in range(3):
                if _link(tmp, path):
                    return
                held = _read_lock(path)
                if held is None:  # released meanwhile
                    continue
                if isinstance(held, str):
                    raise WorkspaceLocked(
                        f"{path}: unreadable lock file ({held}); it names no run that could be checked: if no "
                        f"tsid run is using {self.root}, delete it")
                who = f"pid {held['pid']} on {held['host']} since {held['since']}"
                if held["host"] == me["host"] and not _pid_alive(held["pid"]):
                    if _remove_if(path, held, self.root / f"{TMP_PREFIX}lock-stale.{me['pid']}"):
                        self.notes.append(f"took over the lock of {who}, which is no longer running")
                    continue
                raise WorkspaceLocked(
                    f"{self.root}: workspace is in use by {who}; wait for it, or delete {path} if that run is gone")
            raise WorkspaceLocked(f"{self.root}: could not take the lock {path}; another run keeps taking it")
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def _clean(self) -> None:
        """Remove temporary files (TMP_PREFIX) left in the workspace by interrupted runs."""
        gone = []
        for p in sorted(self.root.rglob(f"{TMP_PREFIX}*")):
            if not p.is_file():
                continue
            if p.name.startswith(f"{TMP_PREFIX}lock"):  # another run taking the lock: only a dead one's
                pid = p.name.rsplit(".", 1)[-1]
                if not pid.isdigit() or _pid_alive(int(pid)):
                    continue
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                gone.append(p.relative_to(self.root).as_posix())
        if gone:
            shown = ", ".join(gone[:3]) + (f" (+{len(gone) - 3})" if len(gone) > 3 else "")
            self.notes.append(f"removed {len(gone)} temporary file(s) left by an interrupted run: {shown}")


def _link(tmp: Path, path: Path) -> bool:
    """Create `path` with the content of `tmp` atomically; False when it exists already."""
    try:
        os.link(tmp, path)
        return True
    except FileExistsError:
        return False
    except OSError:  # no hard links on this file system: exclusive create, then write
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            f.write(tmp.read_text(encoding="utf-8"))
        return True


def _remove_if(path: Path, held: dict[str, Any], grave: Path) -> bool:
    """Remove the lock file if it still holds `held` (moved aside first, so that a lock another
    run took meanwhile is put back, not deleted)."""
    try:
        os.replace(path, grave)
    except FileNotFoundError:
        return False
    if _read_lock(grave) == held:
        grave.unlink()
        return True
    _link(grave, path)
    grave.unlink()
    return False


def _read_lock(path: Path) -> dict[str, Any] | str | None:
    """The lock's {pid, host, since}; a string saying why it is unreadable; None when absent."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as err:
        return f"cannot read it: {err}"
    if not text.strip():
        return "empty: a run killed as it started, or not written by tsid"
    try:
        held = json.loads(text)
    except json.JSONDecodeError:
        return "not a tsid lock: " + repr(text[:40])
    if not (isinstance(held, dict) and isinstance(held.get("pid"), int) and isinstance(held.get("host"), str)):
        return "not a tsid lock: " + repr(text[:40])
    return {"pid": held["pid"], "host": held["host"], "since": held.get("since")}


def _pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_empty_dirs(root: Path) -> None:
    """Remove `root` and its sub-folders if they hold no files (a failed first run leaves nothing)."""
    for d in sorted((p for p in root.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True):
        with contextlib.suppress(OSError):
            d.rmdir()
    with contextlib.suppress(OSError):
        root.rmdir()


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def recorded(work: Workspace, base: Path | None, path: Path | str) -> tuple[str, str]:
    """How a manifest names a file: ("workspace", path inside WORK), ("pipeline", path
    relative to `base`) or ("absolute", path)."""
    p = abspath(path)
    try:
        return "workspace", p.relative_to(work.abs).as_posix()
    except ValueError:
        pass
    if base is not None:
        return "pipeline", Path(os.path.relpath(p, abspath(base))).as_posix()
    return "absolute", str(p)


def resolve(work: Workspace, base: Path | None, where: str, name: str) -> Path:
    """The file a manifest entry names (the inverse of `recorded`)."""
    if where == "workspace":
        return abspath(work.abs / name)
    if where == "pipeline" and base is not None:
        return abspath(Path(base) / name)
    return abspath(name)


def _file_entries(work: Workspace, base: Path | None, paths: list[Path]) -> list[dict[str, Any]]:
    entries = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise TsidError(f"{p}: file not found")
        where, name = recorded(work, base, p)
        entries.append({"path": name, "in": where, "sha256": sha256_file(p)})
    return entries


def manifest_request(work: Workspace, stage: str) -> StageRequest | None:
    """The request a stage's manifest records (for a status without the pipeline); None when
    the stage has not run or its manifest is of an older format."""
    m = work.read_manifest(stage)
    if m is None or m.get("manifest_format") != MANIFEST_FORMAT:
        return None
    base = abspath(work.abs / m["base"]) if m.get("base") is not None else None
    return StageRequest(
        stage, params=m.get("params", {}), base=base,
        configs=[resolve(work, base, e["in"], e["path"]) for e in m.get("configs", [])],
        inputs=[resolve(work, base, e["in"], e["path"]) for e in m.get("inputs", [])],
    )


def staleness(work: Workspace, request: StageRequest) -> list[str]:
    """Reasons the stage must rerun for `request`; empty when it is up to date."""
    manifest = work.read_manifest(request.stage)
    if manifest is None:
        return ["never ran"]
    if manifest.get("manifest_format") != MANIFEST_FORMAT:
        return ["recorded by an older tsid (absolute paths)"]
    reasons = []
    if manifest.get("tsid_version") != __version__:
        reasons.append(f"tsid version changed ({manifest.get('tsid_version')} -> {__version__})")
    if manifest.get("params_sha256") != sha256_json(request.params):
        old = manifest.get("params", {})
        changed = sorted(k for k in set(old) | set(request.params) if old.get(k) != request.params.get(k))
        reasons.append("parameters changed: " + (", ".join(changed) or "(order)"))
    for kind, paths in (("config", request.configs), ("input", request.inputs)):
        entries = manifest.get(kind + "s", [])
        recorded_sha = {(e["in"], e["path"]): e["sha256"] for e in entries}
        current = [(recorded(work, request.base, p), Path(p)) for p in paths]
        found = len(reasons)
        for key, p in current:
            if key not in recorded_sha:
                reasons.append(f"new {kind} {key[1]}")
            elif not p.is_file():
                reasons.append(f"{kind} {key[1]} is missing")
            elif sha256_file(p) != recorded_sha[key]:
                reasons.append(f"{kind} {key[1]} changed")
        keys = {k for k, _ in current}
        for key in recorded_sha:
            if key not in keys:
                reasons.append(f"{kind} {key[1]} no longer used")
        if len(reasons) == found and [k for k, _ in current] != [(e["in"], e["path"]) for e in entries]:
            reasons.append(f"{kind}s in another order")
    stage_dir = work.stage_dir(request.stage)
    for o in manifest.get("outputs", []):
        path = stage_dir / o["path"]
        if not path.is_file():
            reasons.append(f"output {o['path']} is missing")
        elif sha256_file(path) != o["sha256"]:
            reasons.append(f"output {o['path']} was modified")
    return reasons


def run_stage(
    work: Workspace,
    request: StageRequest,
    fn: Callable[[StageContext], None],
    force: bool = False,
) -> StageOutcome:
    """Run `fn` for `request` unless up to date. The caller holds the workspace lock.

    On success the manifest is written to a temporary name and flushed, the outputs are renamed
    into place, outputs of the previous run that this run did not write are removed, the
    manifest is renamed last, and a workspace made by stage commands records the stage among
    its stages. On any exception the temporary files are removed, the previous outputs and manifest
    stay as they were, and the exception propagates; an OSError (a full disk, a read-only
    folder, an unreadable input) becomes a FileFault naming the file or the stage folder.
    The current progress reporter hears the stage start and finish ("interrupted" for Ctrl-C
    or a signal, "failed" for an error).
    """
    t0 = time.perf_counter()
    reasons = ["forced"] if force else staleness(work, request)
    told = progress_.current()
    if not reasons:
        old = work.read_manifest(request.stage) or {}
        work.note_stage(request.stage)
        told.finish(request.stage, "up to date")
        return StageOutcome(
            request.stage, "up to date", time.perf_counter() - t0,
            [o["path"] for o in old.get("outputs", [])], manifest=old,
        )
    started = _now()
    base = abspath(request.base) if request.base is not None else None
    configs = _file_entries(work, base, request.configs)
    inputs = _file_entries(work, base, request.inputs)
    ctx = StageContext(work, request)
    created = not ctx.dir.exists()
    staged = temporary(work.manifest_path(request.stage))
    renaming = False
    told.start(request.stage)
    try:
        try:
            ctx.dir.mkdir(parents=True, exist_ok=True)
            fn(ctx)
            previous = work.read_manifest(request.stage)
            outputs, artefacts = ctx._entries()
            manifest = _manifest(request, base, work, reasons, configs, inputs, outputs, artefacts, ctx, started, t0)
            _stage_file(staged, json.dumps(manifest, indent=2, default=str) + "\n")
            renaming = True
            ctx._rename()
            kept = {o["path"] for o in outputs}
            for o in (previous or {}).get("outputs", []):  # outputs of the previous run this one did not write
                if o["path"] not in kept:
                    with contextlib.suppress(FileNotFoundError):
                        (ctx.dir / o["path"]).unlink()
            os.replace(staged, work.manifest_path(request.stage))
        except OSError as err:
            raise _write_fault(err, work, ctx.dir, request.stage, kept=not renaming) from err
    except BaseException as err:
        ctx._discard()
        with contextlib.suppress(OSError):
            staged.unlink()
        if created:
            _remove_empty_dirs(ctx.dir)
        told.finish(request.stage, stopped_status(err))
        raise
    work.note_stage(request.stage)
    told.finish(request.stage, "ran")
    return StageOutcome(
        request.stage, "ran", manifest["wall_seconds"], [o["path"] for o in outputs],
        message="; ".join(reasons), manifest=manifest, warnings=ctx.warnings,
    )


def stopped_status(err: BaseException) -> str:
    """A stage's status when `err` stopped it: "failed" for an error, "interrupted" for Ctrl-C,
    a signal or an exit (exceptions that are not `Exception`s)."""
    return "failed" if isinstance(err, Exception) else "interrupted"


def _stage_file(path: Path, text: str) -> None:
    """Write `text` to `path` (a temporary name) and flush it to disk."""
    with create(path) as f:
        f.write(text.encode("utf-8"))
        f.flush()
        os.fsync(f.fileno())


def _write_fault(err: OSError, work: Workspace, folder: Path, stage: str, kept: bool) -> FileFault:
    """An OSError of a stage run as a FileFault: a file outside the workspace was being read;
    inside it (or unnamed, as a full disk's write errors are) the stage's outputs were being
    written (`kept`: before any was renamed into place, so the previous ones are unchanged)."""
    named = err.filename
    if named is not None:
        try:
            abspath(named).relative_to(work.abs)
        except ValueError:
            return fault(err, named, "read")
    line = str(fault(err, final_name(named) if named is not None else folder, f"write the {stage} outputs"))
    return FileFault(line + (" (the previous outputs and manifest are unchanged)" if kept else
                             " (the stage reruns next time)"), err.errno)


def _manifest(request: StageRequest, base: Path | None, work: Workspace, reasons: list[str], configs: list,
              inputs: list, outputs: list, artefacts: dict, ctx: StageContext, started: str, t0: float
              ) -> dict[str, Any]:
    seconds = time.perf_counter() - t0
    return {
        "stage": request.stage,
        "tsid_version": __version__,
        "manifest_format": MANIFEST_FORMAT,
        "base": None if base is None else Path(os.path.relpath(base, work.abs)).as_posix(),
        "params": request.params,
        "params_sha256": sha256_json(request.params),
        "configs": configs,
        "inputs": inputs,
        "outputs": outputs,
        "artefacts": artefacts,
        "started": started,
        "finished": _now(),
        "wall_seconds": round(seconds, 4),
        "outcome": "ok with warnings" if ctx.warnings else "ok",
        "warnings": ctx.warnings,
        "reasons": reasons,
        **ctx.extra,
    }
