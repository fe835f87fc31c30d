"""Helpers shared by the test files: repository paths, running a stage or the console script.

Test files import them (`from conftest import TRANSALL, run_stage_in`); pytest puts this folder
on the import path.
- Paths: ROOT (the repository), LOGS (sample_logs/, the synthetic Transall campaign), FLIGHT_DATA
  (sample_logs/flight/, the ATTAS and HFB-320 records), PIPELINES, TRANSALL
  (pipelines/transall/), DOCS; `sample_log(name)` the path of one campaign log.
- `run_stage_in(work, module, config, base, force)`: plan and run one stage module under the
  workspace lock (relative names in config from `base`), returning the outcome.
- `tsid(*args, cwd, env)`: the installed console script in a subprocess (text output captured).
- `reference(pipeline, fit)`: the published values of a pipeline's fit, from its reference.toml
  (the one home of the published numbers; a missing file fails the test).
- `tc3_pipeline(folder, name, point_identify)`: a pipeline.toml in `folder` that ingests the two
  ATTAS test case 3 records and runs point-identify with the TC3 model at dt 0.04 and the given
  further `[point-identify]` lines; returns its path. `tc3_run(folder, name, point_identify)`
  writes it, runs it into `folder/work` and returns (the workspace path, estimates.parquet).

Console scripts run here print no progress (TSID_PROGRESS=none, inherited by every subprocess),
so the tests of stderr's one error line read just that line; tests/test_progress.py runs them
with progress on. BLAS runs on one thread here as under the `tsid` command (tsid_cli.cli), and
compiled kernels on one thread in the parallel test processes of `make test` (pytest-xdist).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT / "sample_logs"
FLIGHT_DATA = LOGS / "flight"
PIPELINES = ROOT / "pipelines"
TRANSALL = PIPELINES / "transall"
DOCS = ROOT / "docs"
TSID = Path(sys.executable).with_name("tsid")
os.environ.setdefault("TSID_PROGRESS", "none")
if os.environ.get("PYTEST_XDIST_WORKER"):        # `make test` runs test files in parallel processes
    os.environ.setdefault("TSID_THREADS", "1")
    os.environ.setdefault("TSID_WORKERS", "1")     # the test processes hold the cores already
    for _size in ("COLUMNS", "LINES"):            # xdist's terminal size: console scripts print as in a serial run
        os.environ.pop(_size, None)
import tsid_cli.cli  # noqa: E402, F401  (before numpy: BLAS on one thread, as under the tsid command)


def sample_log(name: str) -> Path:
    """A log of the sample campaign by test name (sample_logs/<name>.csv.gz)."""
    return LOGS / f"{name}.csv.gz"


def run_stage_in(work, module, config: dict, base: Path = TRANSALL, force: bool = False):
    """Run stage `module` (tsid_cli.stages.<name>) on workspace `work` with `config`."""
    from tsid_cli.workspace import run_stage

    with work.lock():
        return run_stage(work, module.plan(work, config, base), module.run, force=force)


def tsid(*args, cwd: Path = ROOT, env: dict | None = None) -> subprocess.CompletedProcess:
    """The console script with `args` (str()-ed) in a subprocess; stdout and stderr as text."""
    return subprocess.run([str(TSID), *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          env={**os.environ, **(env or {})})


def reference(pipeline: str, fit: str) -> dict[str, float]:
    """Parameter -> published value of `fit` in pipelines/<pipeline>/reference.toml."""
    from tsid_cli.stages.point_identify import read_reference

    path = PIPELINES / pipeline / "reference.toml"
    assert path.is_file(), f"published values missing: {path}"
    return read_reference(path)[fit]["values"]


def tc3_pipeline(folder: Path, name: str, point_identify: str) -> Path:
    """pipeline.toml over the ATTAS TC3 records with these `[point-identify]` lines (module doc)."""
    logs = ", ".join(f'"{FLIGHT_DATA / f}.mat"' for f in ("fAttasAilRud1", "fAttasAilRud2"))
    path = folder / "pipeline.toml"
    path.write_text(f"""name = "{name}"
stages = ["ingest", "point-identify"]
logs = [{logs}]
[ingest]
channels = "{PIPELINES / 'attas' / 'channels.toml'}"
[point-identify]
model = "{PIPELINES / 'attas-tc3' / 'model.toml'}"
dt = 0.04
{point_identify.strip()}
""")
    return path


def tc3_run(folder: Path, name: str, point_identify: str):
    """Write (tc3_pipeline) and run the TC3 pipeline into folder/work: (work, estimates)."""
    import pandas as pd

    from tsid_cli.pipeline import load_pipeline, run_pipeline
    from tsid_cli.workspace import Workspace

    work = folder / "work"
    run_pipeline(load_pipeline(tc3_pipeline(folder, name, point_identify)), Workspace(work))
    return work, pd.read_parquet(work / "point-identify" / "estimates.parquet")
