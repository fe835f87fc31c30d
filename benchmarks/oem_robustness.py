"""Random-start study on the real flight data: 100 trials per case, every free parameter of the
optimum multiplied by 1 + U(-0.5, 0.5); a trial reaches "the same optimum" when every free
parameter ends within 0.1 Cramer-Rao sigma of it. Prints per case and method the share of
trials at the optimum, the outcomes of the others, mean iterations and mean seconds per fit.
Usage: python benchmarks/oem_robustness.py [--trials 100] [--seed 4]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from oem_real import CASES  # noqa: E402

from tsid_cli.estimation.problem import run_fit  # noqa: E402
from tsid_cli.estimation.study import random_starts  # noqa: E402
from tsid_cli.model import load_model  # noqa: E402
from tsid_cli.pipeline import load_pipeline, run_pipeline  # noqa: E402
from tsid_cli.workspace import Workspace  # noqa: E402


def main() -> None:
    import pandas as pd

    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=4)
    args = ap.parse_args()
    print(f"{'case':8s} {'method':22s} {'same':>6s} {'iter':>6s} {'s/fit':>7s}  others")
    with tempfile.TemporaryDirectory() as tmp:
        for key, (pipe, flights, dt, options) in CASES.items():
            work = Path(tmp) / pipe
            run_pipeline(load_pipeline(ROOT / "pipelines" / pipe), Workspace(work), only="ingest")
            model = load_model(ROOT / "pipelines" / pipe / "model.toml")
            segs = [{c: v.to_numpy() for c, v in pd.read_parquet(work / "ingest" / f"{f}.parquet").items()}
                    for f in flights]
            data = model.prepare(segs, names=flights, dt=dt)
            ref = run_fit(model, data, dataclasses.replace(options, tol=1e-8), flights).result
            p = len(model.param_names)
            methods = [("gauss-newton", dataclasses.replace(options, tol=1e-6))]
            if key == "hfb320":
                methods.append(("horizon [0.33, 0.67]", dataclasses.replace(options, tol=1e-6, horizon=[0.33, 0.67])))
            for label, opt in methods:
                trials = random_starts(model, data, opt, flights, ref.value[:p], ref.std[:p], trials=args.trials,
                                       seed=args.seed)
                same = sum(t.outcome == "same" for t in trials)
                others = collections.Counter(t.outcome.split(":")[0] for t in trials if t.outcome != "same")
                print(f"{key:8s} {label:22s} {100 * same / len(trials):5.0f}% "
                      f"{np.mean([t.iterations for t in trials]):6.1f} {np.mean([t.seconds for t in trials]):7.3f}  "
                      f"{dict(others) or ''}", flush=True)


if __name__ == "__main__":
    main()
