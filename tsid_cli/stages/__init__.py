"""Stage registry: each stage is a module with `plan(work, config, base) -> StageRequest` and
`run(ctx: StageContext) -> None`.

`config` is the stage's table from pipeline.toml (or the CLI's options) with paths relative to
`base`; `plan` resolves them, names its config files and input artefacts (upstream outputs are
read from upstream manifests via `work.outputs(stage)`), and returns the request that decides
whether the stage is up to date. Modules are imported lazily so the CLI starts fast.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from ..errors import TsidError

# Pipeline order; a stage's module is tsid_cli.stages.<name with - as _>.
ORDER = [
    "ingest",
    "calibrate",
    "trim",
    "point-identify",
    "multipoint-identify",
    "increment-identify",
    "diagnose",
]


def available() -> list[str]:
    """Stages whose module exists in this build, in pipeline order."""
    found = []
    for name in ORDER:
        if importlib.util.find_spec(f"{__name__}.{name.replace('-', '_')}") is not None:
            found.append(name)
    return found


def get(name: str) -> ModuleType:
    if name not in ORDER:
        raise TsidError(f"unknown stage '{name}'; stages are: {', '.join(ORDER)}")
    try:
        return importlib.import_module(f"{__name__}.{name.replace('-', '_')}")
    except ModuleNotFoundError as err:
        if err.name and err.name.endswith(name.replace("-", "_")):
            raise TsidError(f"stage '{name}' is not built yet; available: {', '.join(available())}") from None
        raise
