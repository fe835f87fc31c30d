"""Benchmark of `tsid calibrate`: the pooled flight-path reconstruction over the sample campaign.

Ingests sample_logs/ (12 logs) into a temporary workspace and runs the calibrate stage with the
Transall pipeline's settings (figures off) twice in this process: with the reconstruction's
outputs handed to the estimator as distinct rows (oem.Rows: a perturbed initial state is
integrated and differenced for its own segment only), and as the baseline, expanded to the dense
[members, segments, samples, outputs] batch every member used to get. Prints wall and CPU
seconds of each, the ratio, and whether compatibility.json is byte-identical.

    .venv/bin/python benchmarks/calibrate.py
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tsid_cli.calibrate import compat  # noqa: E402
from tsid_cli.pipeline import load_pipeline  # noqa: E402
from tsid_cli.stages import calibrate, ingest  # noqa: E402
from tsid_cli.workspace import Workspace, run_stage  # noqa: E402

PIPE = ROOT / "pipelines" / "transall"


def run(work: Workspace, module, config: dict) -> tuple[float, float]:
    t, c = time.perf_counter(), time.process_time()
    with work.lock():
        run_stage(work, module.plan(work, config, PIPE), module.run, force=True)
    return time.perf_counter() - t, time.process_time() - c


def main() -> None:
    cfg = load_pipeline(PIPE).config
    logs = sorted(str(p) for p in (ROOT / "sample_logs").glob("*.csv.gz"))
    cal = {**cfg["calibrate"], "figures": False}
    rows_simulate = compat.Reconstruction.simulate

    def dense_simulate(self, theta):
        y, bad = rows_simulate(self, theta)
        return y.dense(), bad

    with tempfile.TemporaryDirectory() as tmp:
        a, b = Workspace(Path(tmp) / "rows"), Workspace(Path(tmp) / "dense")
        run(a, ingest, {**cfg["ingest"], "logs": logs})
        shutil.copytree(a.stage_dir("ingest"), b.stage_dir("ingest"))
        shutil.copy(a.manifest_path("ingest"), b.manifest_path("ingest"))
        wall_rows, cpu_rows = run(a, calibrate, cal)
        compat.Reconstruction.simulate = dense_simulate
        try:
            wall_dense, cpu_dense = run(b, calibrate, cal)
        finally:
            compat.Reconstruction.simulate = rows_simulate
        same = (a.stage_dir("calibrate") / "compatibility.json").read_bytes() == \
            (b.stage_dir("calibrate") / "compatibility.json").read_bytes()
    print(f"calibrate, {len(logs)} logs, pooled, figures off")
    print(f"  rows (default)    {wall_rows:7.1f} s wall {cpu_rows:7.1f} s CPU")
    print(f"  dense (baseline)  {wall_dense:7.1f} s wall {cpu_dense:7.1f} s CPU")
    print(f"  speed-up {wall_dense / wall_rows:.2f}x wall, {cpu_dense / cpu_rows:.2f}x CPU; "
          f"compatibility.json {'byte-identical' if same else 'DIFFERS'}")


if __name__ == "__main__":
    main()
