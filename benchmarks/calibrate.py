"""Benchmark of `tsid calibrate`: the pooled flight-path reconstruction over the sample campaign.

Ingests sample_logs/ into temporary workspaces and runs the calibrate stage with the Transall
pipeline's settings (figures off) three times in this process: as it runs by default (compiled
backend, the reconstruction's outputs handed to the estimator as distinct rows, oem.Rows: a
perturbed initial state is integrated and differenced for its own segment only), on the numpy
backend (TSID_BACKEND=numpy: the reconstruction integrated by dynamics.integrate), and on numpy
with the rows expanded to the dense [members, segments, samples, outputs] batch every member used
to get. The compiled kernel is compiled (or loaded) before the clock starts. Prints wall and CPU
seconds of each (CPU of this process: the stage's worker processes are not in it; BLAS on one
thread, as under the tsid command), the ratios
against the default, and whether compatibility.json is byte-identical.

    .venv/bin/python benchmarks/calibrate.py
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import tsid_cli.cli  # noqa: E402, F401, I001  (before numpy: BLAS on one thread, as under tsid)
import numpy as np  # noqa: E402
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

    from tsid_cli.calibrate import kernel

    kernel.integrate(np.zeros((1, 2, 6)), np.zeros((1, 7)), 0.02)        # compiled or loaded, untimed
    times, out = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for case in ("compiled", "numpy", "numpy, dense"):
            w = Workspace(Path(tmp) / case.replace(", ", "-"))
            run(w, ingest, {**cfg["ingest"], "logs": logs})
            os.environ["TSID_BACKEND"] = case.split(",")[0]
            if "dense" in case:
                compat.Reconstruction.simulate = dense_simulate
            try:
                times[case] = run(w, calibrate, cal)
            finally:
                compat.Reconstruction.simulate = rows_simulate
                os.environ.pop("TSID_BACKEND")
            out[case] = (w.stage_dir("calibrate") / "compatibility.json").read_bytes()
    print(f"calibrate, {len(logs)} logs, pooled, figures off, {os.environ.get('TSID_WORKERS', 'default')} workers")
    wall0, cpu0 = times["compiled"]
    for case, (wall, cpu) in times.items():
        same = "byte-identical" if out[case] == out["compiled"] else "DIFFERS"
        print(f"  {case:14s} {wall:7.1f} s wall {cpu:7.1f} s CPU   {wall / wall0:5.2f}x wall "
              f"{cpu / cpu0:5.2f}x CPU of the default   compatibility.json {same}")

if __name__ == "__main__":
    main()
