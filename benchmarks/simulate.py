"""Benchmark of `tsid simulate`: simulated seconds per wall second for the default campaign.

Flies pipelines/transall/campaign.toml (default subset: every test type, ~4900 s of flight) into a
temporary folder, on the default (compiled) backend and on the numpy backend (the truth model's
kernel compiled or loaded before the clock starts), and prints the wall time per phase, simulated
seconds per wall second and the ratio of the two. Then the first `--baseline N` (default 6)
open-loop tests integrated one engine call per test against one call for all of them, as
simulated seconds per wall second of integration.

    .venv/bin/python benchmarks/simulate.py [--baseline N]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tsid_cli.model import load_model  # noqa: E402
from tsid_cli.simulate import campaign as C  # noqa: E402
from tsid_cli.simulate.run import _prepare_test, simulate_campaign  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=int, default=6, help="tests integrated one by one for the baseline")
    args = ap.parse_args()
    campaign = ROOT / "pipelines" / "transall" / "campaign.toml"
    camp = C.load_campaign(campaign)
    load_model(camp.truth).compile()                              # the kernel compiled or loaded, untimed
    runs = {}
    for backend in ("compiled", "numpy"):
        os.environ["TSID_BACKEND"] = backend
        with tempfile.TemporaryDirectory() as tmp:
            runs[backend] = simulate_campaign(campaign, Path(tmp) / "out")
        os.environ.pop("TSID_BACKEND")
    s = runs["compiled"]
    print(f"default campaign: {len(s['tests'])} tests, {s['simulated_s']:.0f} s simulated at 50 Hz")
    print(f"  {'phase':22s} {'compiled':>9s} {'numpy':>9s}")
    for k, v in s["phases_s"].items():
        print(f"  {k:22s} {v:8.2f}s {runs['numpy']['phases_s'][k]:8.2f}s")
    print(f"  {'total wall':22s} {s['wall_s']:8.2f}s {runs['numpy']['wall_s']:8.2f}s")
    for backend, r in runs.items():
        print(f"{backend}: simulated s per wall s (whole pipeline, incl. CSV and sidecars): "
              f"{r['sim_s_per_wall_s']:.1f}")
    print(f"compiled / numpy speed ratio: whole {runs['numpy']['wall_s'] / s['wall_s']:.2f}x, integration "
          f"{runs['numpy']['phases_s']['integrate_s'] / s['phases_s']['integrate_s']:.2f}x")
    batched = s["phases_s"]["integrate_s"] / s["simulated_s"]
    print(f"integration: {1 / batched:.1f} simulated s per wall s ({len(s['tests'])} tests: the open-loop ones in "
          "batched calls, the piloted ones in their own)")

    model = load_model(camp.truth)
    theta = model.theta0
    tests = [t for t in camp.tests if t.kind == "sysid"][: args.baseline]
    prep = [_prepare_test(model, theta, camp, t, camp.seed, 1.0 / camp.rate_hz) for t in tests]
    sim = sum(p["segment"]["t"][-1] for p in prep)
    t0 = time.perf_counter()
    for p in prep:
        data = model.prepare([p["segment"]])
        model.simulate(theta[None, :], data, p["x0"][None, None, :])
    one_by_one = (time.perf_counter() - t0) / sim
    t0 = time.perf_counter()
    data = model.prepare([p["segment"] for p in prep])
    model.simulate(theta[None, :], data, np.stack([p["x0"] for p in prep])[None])
    together = (time.perf_counter() - t0) / sim
    print(f"{len(tests)} open-loop tests, compiled: one engine call per test {1 / one_by_one:.0f}, all in one call "
          f"{1 / together:.0f} simulated s per wall s (ratio {one_by_one / together:.1f})")
    print(f"target: at least 1,000 simulated s per wall s -> whole campaign {s['sim_s_per_wall_s']:.0f}, "
          f"its integration {1 / batched:.0f}")


if __name__ == "__main__":
    main()
