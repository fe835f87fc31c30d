"""Pipelines as data: `pipeline.toml` lists stages and their config; `run_pipeline` runs them.

pipeline.toml:
    name = "attas-tc3"
    logs = ["../../sample_logs/flight/fAttasAilRud1.mat"]   # relative to the file
    stages = ["ingest", "point-identify"]
    [ingest]
    channels = "../attas/channels.toml"
    [point-identify]
    model = "model.toml"
    [run]                        # where the work units run (common/executor.py); no stage's result
    scheduler = "tcp://head:8786"  # depends on it, so no manifest records it
    workers = 4

`load_pipeline` checks the whole file before anything runs: the stage list against the stages'
declared needs, every stage table against its schema, every named file; errors name the file.
`run_pipeline` records the pipeline in the workspace (WORK/pipeline.json) and runs its stages
in order; `run_alone` runs one stage with the settings of the pipeline that made the workspace
(refusing conflicting ones) or, in a workspace made by stage commands, with the command's;
`status` says per stage whether it is up to date, the same with or without the pipeline named.
The `[run]` table fills what the command line (`--scheduler`, `--workers`) leaves unset.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import stages as registry
from .common import executor
from .common.files import read_toml
from .errors import TsidError
from .schema import REQUIRED, Key, check, unknown
from .workspace import (
    RECORD,
    StageOutcome,
    StageRequest,
    Workspace,
    abspath,
    manifest_request,
    run_stage,
    staleness,
    stopped_status,
)

TOP = {
    "name": Key("string", doc="the pipeline's name (default: its folder's)"),
    "stages": Key("list", REQUIRED, "the stages to run, in an order their needs allow", nonempty=True,
                  items=Key("string")),
    "logs": Key("list", [], "raw logs to ingest, relative to the file", items=Key("file", what="log file")),
    "run": Key("table", {}, "where the stages' work units run (the command line's --scheduler and --workers win)",
               keys={"scheduler": Key("string", doc="a dask.distributed scheduler's address, e.g. tcp://head:8786",
                                      nonempty=True),
                     "workers": Key("int", doc="local worker processes (default: the usable cores)", ge=1,
                                    says="a positive integer"),
                     "connect_s": Key("number", doc="how long to try to reach the scheduler (default 10)", unit="s",
                                      gt=0)}),
}


@dataclass
class Pipeline:
    path: Path
    name: str
    stages: list[str]
    config: dict[str, dict[str, Any]]
    logs: list[Path] = field(default_factory=list)
    run: dict[str, Any] = field(default_factory=dict)

    @property
    def base(self) -> Path:
        return self.path.parent


def load_pipeline(path: Path | str) -> Pipeline:
    """Read and check a pipeline folder (holding pipeline.toml) or file; errors name the file,
    the [stage] table and the key."""
    path = Path(path)
    if path.is_dir():
        path = path / "pipeline.toml"
    doc = read_toml(path, "pipeline file")
    tables = {k: v for k, v in doc.items() if k not in TOP}
    top = check(TOP, {k: v for k, v in doc.items() if k in TOP}, f"{path}:", path.parent)
    known = registry.names()
    for k in tables:
        if k not in known and k not in registry.PLANNED:
            raise TsidError(f"{path}: " + unknown(k, [*TOP, *known]))
    stages = top["stages"]
    registry.check_order(stages, str(path))
    logs = [abspath(path.parent / p) for p in top["logs"]]
    config = {}
    for s in stages:
        table = tables.get(s, {})
        if not isinstance(table, dict):
            raise TsidError(f"{path}: [{s}] must be a table")
        extra = {"logs": [str(p) for p in logs]} if s == "ingest" and logs else {}
        registry.check(s, {**table, **extra}, f"{path}: [{s}]", path.parent)
        config[s] = table
    return Pipeline(path=abspath(path), name=str(top.get("name", path.parent.name)), stages=stages, config=config,
                    logs=logs, run=dict(top.get("run") or {}))


def plan(pipeline: Pipeline, work: Workspace, stage: str, logs: list[Path] | None = None):
    """The request of one stage of the pipeline (`logs` replace the pipeline's for ingest)."""
    cfg = dict(pipeline.config.get(stage, {}))
    if stage == "ingest":
        cfg["logs"] = [str(p) for p in (logs if logs is not None else pipeline.logs)]
        if not cfg["logs"]:
            raise TsidError(f"{pipeline.path}: no logs to ingest; list them in 'logs' or give --logs")
    return registry.get(stage).plan(work, cfg, pipeline.base, chain=pipeline.stages)


def record_of(pipeline: Pipeline, work: Workspace, logs: list[Path] | None = None) -> dict[str, Any]:
    """What WORK/pipeline.json says of a pipeline: its file (relative to the workspace), name,
    stages, stage tables and the logs `tsid run --logs` gave instead of its own (relative to its
    folder; a record only: status and stages run alone compare with the pipeline's own)."""
    return {
        "pipeline": Path(os.path.relpath(pipeline.path, work.abs)).as_posix(), "name": pipeline.name,
        "stages": pipeline.stages, "tables": pipeline.config,
        "logs": None if logs is None else [Path(os.path.relpath(abspath(p), pipeline.base)).as_posix() for p in logs],
    }


def run_pipeline(
    pipeline: Pipeline,
    work: Workspace,
    logs: list[Path] | None = None,
    only: str | None = None,
    force: bool = False,
    on_stage: Callable[[str], None] | None = None,
) -> list[StageOutcome]:
    """Record the pipeline in the workspace and run its stages in order (or just `only`),
    skipping those up to date.

    A stage that raises stops the run: the exception propagates after the outcomes so far are
    attached to it as `err.outcomes` (the stopped stage's status "failed" for an error,
    "interrupted" for Ctrl-C or a signal).
    """
    if only is not None and only not in pipeline.stages:
        raise TsidError(f"{pipeline.path}: stage '{only}' is not in this pipeline ({', '.join(pipeline.stages)})")
    todo = [only] if only else pipeline.stages
    outcomes: list[StageOutcome] = []
    with work.lock(), executor.defaults(pipeline.run):
        before = work.pipeline_file()
        if before is not None and before != pipeline.path:
            work.notes.append(f"the workspace was made by {before}; it now follows {pipeline.path}")
        for stage in todo:
            if on_stage:
                on_stage(stage)
            t0 = time.perf_counter()
            try:
                request = plan(pipeline, work, stage, logs)
                outcomes.append(run_stage(work, request, registry.get(stage).run, force=force))
                if len(outcomes) == 1:  # recorded once a stage is done: a failed first run leaves nothing
                    work.write_record(record_of(pipeline, work, logs))
            except BaseException as err:
                outcomes.append(StageOutcome(stage, stopped_status(err), time.perf_counter() - t0, [],
                                             message=str(err) if isinstance(err, Exception) else "interrupted"))
                err.outcomes = outcomes  # type: ignore[attr-defined]
                raise
    return outcomes


def run_alone(
    work: Workspace,
    stage: str,
    config: dict[str, Any] | None = None,
    config_base: Path | None = None,
    told: str = "the command line",
    overrides: dict[str, Any] | None = None,
    detach: bool = False,
    force: bool = False,
) -> StageOutcome:
    """Run one stage in `work`, under its lock.

    In a workspace a pipeline made (WORK/pipeline.json), the stage runs with that pipeline's
    settings; a `config` table (file names relative to `config_base`, `told` names where it
    comes from) or `overrides` (replacing keys of the table, and of each entry of its lists of
    tables) that differ from them are refused with one line naming the setting, unless
    `detach`, which turns the workspace into one made by stage commands. There, the stage runs
    with `config` and `overrides` and reads the artefacts of the stages run there before it.
    """
    module = registry.get(stage)
    with work.lock():
        pipe_file = work.pipeline_file()
        if pipe_file is not None and detach:
            record = work.read_record() or {}
            work.write_record({"pipeline": None, "stages": record.get("stages", [])})
            work.notes.append(f"the workspace no longer follows {pipe_file}: stage commands use their own settings "
                              "(tsid run PIPELINE attaches it again)")
            pipe_file = None
        if pipe_file is None:
            table = overridden(stage, dict(config or {}), overrides or {})
            request = module.plan(work, registry.absolute(stage, table, config_base or Path.cwd()), None)
            return run_stage(work, request, module.run, force=force)
        if not pipe_file.is_file():
            raise TsidError(f"{work.root / RECORD}: the workspace's pipeline {pipe_file} is not found; run it from "
                            "where it is now (tsid run PIPELINE), or pass --detach to use the command's settings")
        pipe = load_pipeline(pipe_file)
        if stage not in pipe.stages:
            raise TsidError(f"{pipe.path}: stage '{stage}' is not in the workspace's pipeline "
                            f"({', '.join(pipe.stages)}); add it there and run the pipeline, or pass --detach")
        own = dict(pipe.config.get(stage, {}))
        if stage == "ingest":
            own["logs"] = [str(p) for p in pipe.logs]
        if config is not None or overrides:
            given = overridden(stage, dict(config) if config is not None else dict(own), overrides or {})
            base = config_base if config is not None else pipe.base
            differ = differs(stage, own, pipe.base, given, base or Path.cwd())
            if differ:
                key, mine, theirs = differ
                raise TsidError(
                    f"{told} sets [{stage}] {key} = {_shown(theirs)}, but the workspace's pipeline {pipe.path} has "
                    f"{_shown(mine)}: a stage run alone uses the pipeline's settings (--force does not change that); "
                    "edit the pipeline and run it, or pass --detach to use the command's settings")
        work.write_record(record_of(pipe, work))
        request = plan(pipe, work, stage)
        with executor.defaults(pipe.run):
            return run_stage(work, request, module.run, force=force)


def overridden(stage: str, table: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """`table` with `overrides` replacing its keys, and the same keys in each entry of its lists
    of tables (point-identify's --model, --where, --dt override every fit's)."""
    if not overrides:
        return table
    keys = registry.declaration(stage).config
    out = dict(table)
    for k, key in keys.items():
        if key.kind == "list" and key.items is not None and key.items.kind == "table" and isinstance(out.get(k), list):
            shared = set(overrides) & set(key.items.keys or {})
            out[k] = [{n: v for n, v in e.items() if n not in shared} if isinstance(e, dict) else e for e in out[k]]
    out.update(overrides)
    return out


def differs(stage: str, mine: dict[str, Any], mine_base: Path, theirs: dict[str, Any],
            theirs_base: Path) -> tuple[str, Any, Any] | None:
    """The first setting (key path, value in `mine`, value in `theirs`) in which two tables of
    `stage` differ once checked, defaults filled in and file names made absolute; None when
    they agree."""
    a = registry.absolute(stage, registry.check(stage, mine, base=mine_base), mine_base)
    b = registry.absolute(stage, registry.check(stage, theirs, base=theirs_base), theirs_base)
    return _first_difference(a, b, "")


_ABSENT = object()


def _first_difference(a: Any, b: Any, path: str) -> tuple[str, Any, Any] | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in [*a, *(k for k in b if k not in a)]:
            found = _first_difference(a.get(k, _ABSENT), b.get(k, _ABSENT), f"{path}.{k}" if path else str(k))
            if found:
                return found
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            found = _first_difference(x, y, f"{path}[{i}]")
            if found:
                return found
        return None
    if type(a) is not type(b) and isinstance(a, int | float) and isinstance(b, int | float) and a == b:
        return None
    return None if a == b else (path, a, b)


def _shown(v: Any) -> str:
    return "(not set)" if v is _ABSENT else repr(v)


def pipeline_status(pipeline: Pipeline, work: Workspace, logs: list[Path] | None = None) -> list[tuple[str, list[str]]]:
    """Per stage, the reasons it would rerun (empty = up to date). A stale stage makes its
    downstream stages stale too, since their inputs will change."""
    result = []
    upstream_stale = None
    for stage in pipeline.stages:
        try:
            reasons = staleness(work, plan(pipeline, work, stage, logs))
        except TsidError as err:
            reasons = [str(err)]
        if upstream_stale and not reasons:
            reasons = [f"upstream stage '{upstream_stale}' is stale"]
        if reasons and upstream_stale is None:
            upstream_stale = stage
        result.append((stage, reasons))
    return result


def workspace_status(work: Workspace) -> list[tuple[str, list[str]]]:
    """Status without a pipeline: the pipeline that made the workspace when it has one (as
    `pipeline_status`), else each stage checked against its own manifest, in the order of
    their needs (a stale stage makes those after it stale too)."""
    pipe_file = work.pipeline_file()
    if pipe_file is not None and pipe_file.is_file():
        return pipeline_status(load_pipeline(pipe_file), work)
    record = work.read_record() or {}
    known = set(registry.names())
    result = []
    upstream_stale = None
    for stage in registry.order([s for s in [*record.get("stages", []), *work.stages()] if s in known]):
        reasons = staleness(work, manifest_request(work, stage) or StageRequest(stage))
        if upstream_stale and not reasons:
            reasons = [f"upstream stage '{upstream_stale}' is stale"]
        if reasons and upstream_stale is None:
            upstream_stale = stage
        result.append((stage, reasons))
    return result


def status(work: Workspace, pipeline: Path | str | None = None) -> dict[str, Any]:
    """Per stage up to date or not and why, against `pipeline`, else against the pipeline that
    made the workspace, else each stage's manifest; with who holds the lock."""
    notes, shown = [], None
    if pipeline is not None:
        pipe = load_pipeline(pipeline)
        rows, shown = pipeline_status(pipe, work), str(pipe.path)
    else:
        pipe_file = work.pipeline_file()
        if pipe_file is not None:
            if pipe_file.is_file():
                shown = str(pipe_file)
            else:
                notes.append(f"the workspace's pipeline {pipe_file} is not found: each stage is checked against "
                             "its manifest")
        rows = workspace_status(work)
    return {"pipeline": shown, "stages": rows, "lock": work.holder(), "notes": notes}
