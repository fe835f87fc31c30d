"""Stages as declared data. Each module of this package is one stage: a `STAGE` declaration
(the named artefacts it needs and makes, its config schema) and two functions,
`plan(work, config, base, chain=None) -> StageRequest` and `run(ctx: StageContext) -> None`.

`config` is the stage's table from pipeline.toml (or the CLI's options) with file names relative
to `base`; `chain` is the ordered stage list the stage runs in (a pipeline's `stages`; None: the
one recorded in the workspace). Which stage feeds each needed artefact follows from the chain:
the last stage before this one that makes it, or the stage a `Need.key` setting names (trim's and
point-identify's `source`). Nothing here looks at which stage folders happen to exist.

`order` sorts stages by their needs, `check_order` checks a pipeline's list against them,
`check` validates a stage table (schema plus the stage's own `rules`), `inputs` finds the
needed artefacts' files in the workspace from the providers' manifests. docs/architecture.md
describes how a stage is added. Modules are imported when first asked for, so the CLI starts fast.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from .. import schema
from ..errors import TsidError

PLANNED: tuple[str, ...] = ()  # named in the docs, not built yet
# the process's order where the needs leave it open (diagnose reads any model, so no need puts
# it after the identification stages); stages not named here follow by name
PROCESS = ("ingest", "calibrate", "trim", "point-identify", "multipoint-identify", "increment-identify",
           "diagnose")


@dataclass(frozen=True)
class Part:
    """Files of an artefact: `pattern` (a name or glob inside the stage folder), what they hold,
    and for tables their columns with units ('' for text or a unit stated elsewhere)."""

    pattern: str
    doc: str
    columns: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Artefact:
    """A named product of a stage (several stages may make the same kind, e.g. 'flights')."""

    name: str
    doc: str
    parts: dict[str, Part]


@dataclass(frozen=True)
class Need:
    """An artefact a stage reads. `optional`: read when a stage before it in the chain makes it;
    `key`: the config setting that names the providing stage instead of the nearest one."""

    artefact: str
    optional: bool = False
    key: str = ""


@dataclass(frozen=True)
class Stage:
    """A stage's declaration. `rules(cfg, where, base)` checks what the schema cannot (relations
    between keys, the content of named files) and returns the table to use."""

    name: str
    doc: str
    needs: tuple[Need, ...]
    makes: tuple[Artefact, ...]
    config: dict[str, schema.Key]
    rules: Callable[[dict[str, Any], str, Path | None], dict[str, Any]] | None = None

    def artefact(self, name: str) -> Artefact:
        return next(a for a in self.makes if a.name == name)

    def patterns(self) -> dict[str, dict[str, str]]:
        """artefact -> part -> file pattern, for the workspace to tag the outputs it records."""
        return {a.name: {k: p.pattern for k, p in a.parts.items()} for a in self.makes}


@dataclass
class Found:
    """A needed artefact in the workspace: the stage that made it and its files per part
    (sorted by name)."""

    stage: str
    parts: dict[str, list[Path]]

    def __getitem__(self, part: str) -> list[Path]:
        return self.parts.get(part, [])

    def paths(self) -> list[Path]:
        return [p for files in self.parts.values() for p in files]


def names() -> list[str]:
    """Stages built in this version (module names with '-' for '_'), sorted by their needs."""
    return order(built())


def get(name: str) -> ModuleType:
    """A stage's module; an unknown or not yet built stage is an error naming the built ones."""
    module = name.replace("-", "_") if isinstance(name, str) else ""
    if not module or module.startswith("_") or not _exists(module):
        built = ", ".join(names())
        if name in PLANNED:
            raise TsidError(f"stage '{name}' is not built yet; available: {built}")
        raise TsidError(f"unknown stage '{name}'; stages are: {built}")
    return importlib.import_module(f"{__name__}.{module}")


def declaration(name: str) -> Stage:
    return get(name).STAGE


def _exists(module: str) -> bool:
    return any(m.name == module for m in pkgutil.iter_modules(__path__))


def makes(stage: str, artefact: str) -> bool:
    return any(a.name == artefact for a in declaration(stage).makes)


def makers(artefact: str) -> list[str]:
    """The built stages that make `artefact`."""
    return [s for s in built() if makes(s, artefact)]


def built() -> list[str]:
    """The stages built in this version in PROCESS order (no stage module imported: for help
    texts; `names()` orders them by their declared needs)."""
    found = (m.name.replace("_", "-") for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))
    return sorted(found, key=lambda s: (PROCESS.index(s) if s in PROCESS else len(PROCESS), s))


def _before(a: str, b: str) -> bool:
    """a must run before b: b needs something a makes (two stages that both need and make an
    artefact, like a second refinement of 'flights', are not ordered by it)."""
    da, db = declaration(a), declaration(b)
    for need in db.needs:
        if makes(a, need.artefact) and not (any(n.artefact == need.artefact for n in da.needs)
                                            and makes(b, need.artefact)):
            return True
    return False


def order(stages: list[str]) -> list[str]:
    """`stages` sorted so that each runs after the stages making what it needs; otherwise in the
    given order."""
    todo = list(dict.fromkeys(stages))
    out: list[str] = []
    while todo:
        ready = [s for s in todo if not any(_before(o, s) for o in todo if o != s)]
        pick = ready[0] if ready else todo[0]
        out.append(pick)
        todo.remove(pick)
    return out


def check_order(stages: list[str], where: str) -> None:
    """A pipeline's `stages` list: known stages, each once, each after the stages that make
    what it needs (an optional need too, when the list has a stage making it)."""
    for s in stages:
        try:
            declaration(s)
        except TsidError as err:
            raise TsidError(f"{where}: 'stages': {err}") from None
    for i, s in enumerate(stages):
        decl = declaration(s)
        if s in stages[:i]:
            raise TsidError(f"{where}: 'stages' lists '{s}' twice")
        for need in decl.needs:
            before = [m for m in stages[:i] if makes(m, need.artefact)]
            later = [m for m in stages[i + 1:] if makes(m, need.artefact)]
            if not before and later:
                raise TsidError(f"{where}: 'stages': {s} reads '{need.artefact}', which {later[0]} makes: "
                                f"list {later[0]} before {s}")
            if not before and not need.optional:
                raise TsidError(f"{where}: 'stages': {s} needs '{need.artefact}', made by "
                                f"{' or '.join(makers(need.artefact))}: list one of them before {s}")


def check(name: str, table: dict[str, Any], where: str = "", base: Path | str | None = None) -> dict[str, Any]:
    """A stage table checked against the stage's schema and rules, defaults filled in; `where`
    starts every message (e.g. 'pipelines/x/pipeline.toml: [trim]'); with `base`, the files it
    names must exist there."""
    decl = declaration(name)
    where = where or f"[{name}]"
    cfg = schema.check(decl.config, table, where, base)
    return decl.rules(cfg, where, None if base is None else Path(base)) if decl.rules else cfg


def absolute(name: str, table: dict[str, Any], base: Path | str) -> dict[str, Any]:
    """A checked table with the file names it holds made absolute against `base`."""
    return schema.files(declaration(name).config, table, base)


def feeds(name: str, chain: list[str], cfg: dict[str, Any] | None = None, where: str = "") -> dict[str, str]:
    """Needed artefact -> the stage of `chain` that provides it to stage `name`."""
    decl = declaration(name)
    pos = chain.index(name) if name in chain else len(chain)
    before = chain[:pos]
    where = where or "this workspace"
    out = {}
    for need in decl.needs:
        have = [s for s in before if makes(s, need.artefact)]
        chosen = (cfg or {}).get(need.key) if need.key else None
        if chosen:
            if chosen not in have:
                why = (f"it does not make '{need.artefact}'" if chosen not in makers(need.artefact)
                       else f"it does not run before {name} in {where} ({', '.join(chain) or 'no stage yet'})")
                raise TsidError(f"[{name}] {need.key} = '{chosen}': {why}")
            out[need.artefact] = chosen
        elif have:
            out[need.artefact] = have[-1]
        elif not need.optional:
            raise TsidError(f"{name} needs '{need.artefact}', made by {' or '.join(makers(need.artefact))}; "
                            f"{where} has none of them before {name}: run one of them first")
    return out


def chain_of(work, name: str) -> list[str]:
    """The stages `name` runs among in `work`: its recorded pipeline's (`tsid run`), or the
    stages the stage commands ran there, sorted by their needs, with `name` in its place."""
    record = work.read_record() or {}
    stages = [s for s in record.get("stages", []) if _exists(s.replace("-", "_"))]
    if name in stages and record.get("pipeline"):
        return stages
    return order([*stages, name]) if name not in stages else order(stages)


def inputs(work, name: str, chain: list[str] | None = None, cfg: dict[str, Any] | None = None) -> dict[str, Found]:
    """The artefacts stage `name` needs, found in `work` through their providers' manifests."""
    record = work.read_record() or {}
    where = "the pipeline" if chain is not None or record.get("pipeline") else "this workspace"
    chain = chain_of(work, name) if chain is None else chain
    out = {}
    for artefact, stage in feeds(name, chain, cfg, where).items():
        parts = work.artefact(stage, artefact)
        if parts is None:
            raise TsidError(f"{work.root}: {name} reads '{artefact}' from {stage}, which has not run in this "
                            f"workspace (or ran with an older tsid); run {stage} first")
        out[artefact] = Found(stage, parts)
    return out


def columns_of(decl: Stage) -> dict[str, dict[str, str]]:
    """'artefact/part' -> declared columns, for the docs and the tests of the declarations."""
    return {f"{a.name}/{k}": p.columns for a in decl.makes for k, p in a.parts.items() if p.columns}
