"""Benchmark: output-error fits on the real flight data (ATTAS TC3, TC11, HFB-320), tsid against a
plain scipy implementation of the same fits run in the same process (benchmarks/scipy_baseline.py:
solve_ivp inside least_squares).

Both start from the same values (HFB-320: the README's; ATTAS: tsid's equation-error values).
Prints per case: tsid wall time (best of 3 fits) on the default (compiled) backend and on the
numpy backend, with the largest difference of their estimates, iterations, largest relative
deviation from the published values; the baseline's wall time, model evaluations, deviation (relative, and in
Cramer-Rao sigmas from tsid's estimate); the speed ratio.
Usage: python benchmarks/oem_real.py [--cases tc3,tc11,hfb320] [--skip-baseline]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import scipy_baseline as baseline  # noqa: E402

from tsid_cli.estimation.problem import FitOptions, run_fit  # noqa: E402
from tsid_cli.model import load_model  # noqa: E402
from tsid_cli.pipeline import load_pipeline, run_pipeline  # noqa: E402
from tsid_cli.stages.point_identify import read_reference  # noqa: E402
from tsid_cli.workspace import Workspace  # noqa: E402


def _published(pipeline: str, fit: str) -> list[float]:
    """The published estimates of a pipeline's fit (its reference.toml), in model parameter order."""
    values = read_reference(ROOT / "pipelines" / pipeline / "reference.toml")[fit]["values"]
    return [values[n] for n in load_model(ROOT / "pipelines" / pipeline / "model.toml").param_names]


PUBLISHED = {"tc3": _published("attas-tc3", "fit"), "tc11": _published("attas-tc11", "published"),
             "hfb320": _published("hfb320", "oem")}
HFB_TIGHT = _published("hfb320", "tight")
CASES = {
    "tc3": ("attas-tc3", ["fAttasAilRud1", "fAttasAilRud2"], 0.04, FitOptions()),
    "tc11": ("attas-tc11", ["fAttasElv1", "fAttasElv2"], 0.04, FitOptions(initial_state="first-segment")),
    "hfb320": ("hfb320", ["hfb320_1_10"], 0.1, FitOptions()),
}


def tsid_case(key: str, work: Path):
    """Start values (README's for HFB-320, equation error for the ATTAS cases, whose model-file
    guesses are too poor for the baseline) and the best of 3 timed tsid fits from them."""
    import dataclasses

    import pandas as pd

    pipe, flights, dt, options = CASES[key]
    run_pipeline(load_pipeline(ROOT / "pipelines" / pipe), Workspace(work / pipe), only="ingest")
    model = load_model(ROOT / "pipelines" / pipe / "model.toml")
    segs = [{c: v.to_numpy() for c, v in pd.read_parquet(work / pipe / "ingest" / f"{f}.parquet").items()}
            for f in flights]
    data = model.prepare(segs, names=flights, dt=dt)
    start = model.theta0.copy()
    if key != "hfb320":
        ee = run_fit(model, data, dataclasses.replace(options, start="equation-error"), flights, segments=segs)
        start = ee.equation_error
    options = dataclasses.replace(options, values=dict(zip(model.param_names, start.tolist(), strict=True)))
    best, fits = {}, {}
    for backend in (model.backend, "numpy"):
        model.use_backend(backend)
        run_fit(model, data, options, flights)                  # kernel compiled or loaded, untimed
        best[backend] = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            fits[backend] = run_fit(model, data, options, flights)
            best[backend] = min(best[backend], time.perf_counter() - t0)
    first = next(iter(fits))
    diff = float(np.max(np.abs(fits[first].result.value - fits["numpy"].result.value) / fits["numpy"].result.std))
    return model, fits[first], best, start, diff


def baseline_case(key: str, start: np.ndarray):
    if key == "tc3":
        return baseline.fit(baseline.tc3(start))
    if key == "tc11":
        return baseline.fit(baseline.tc11(start))
    return baseline.fit(baseline.hfb320(start))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", default="tc3,tc11,hfb320")
    ap.add_argument("--skip-baseline", action="store_true")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for key in args.cases.split(","):
            model, fit, times, start, diff = tsid_case(key, Path(tmp))
            secs = next(iter(times.values()))
            ref = np.array(PUBLISHED[key])
            r = fit.result
            dev = float(np.max(np.abs(r.value[: len(ref)] / ref - 1)))
            row = {"case": key, "tsid_s": secs, "numpy_s": times["numpy"], "iterations": r.iterations, "dev": dev,
                   "det_r": r.det_r}
            print(f"{key}: tsid {secs:.3f} s on {next(iter(times))}, {times['numpy']:.3f} s on numpy "
                  f"({times['numpy'] / secs:.1f}x; estimates {diff:.1e} sigma apart), {r.iterations} iterations, "
                  f"det R {r.det_r:.6g}, max rel. deviation from published {dev:.1e}", flush=True)
            if not args.skip_baseline:
                b = baseline_case(key, start)
                bref = np.array(HFB_TIGHT) if key == "hfb320" else ref
                sig = float(np.max(np.abs(b["theta"] - r.value[: len(ref)]) / r.std[: len(ref)]))
                row.update(base_s=b["seconds"], base_evals=b["evaluations"], base_outer=b["outer"],
                           base_dev=float(np.max(np.abs(b["theta"] / bref - 1))), base_det_r=b["det_r"],
                           base_sigma=sig)
                print(f"{key}: scipy {b['seconds']:.1f} s, {b['evaluations']} model evaluations in "
                      f"{b['outer']} R updates, det R {b['det_r']:.6g}, max rel. deviation "
                      f"{row['base_dev']:.1e}{' (vs the tight row)' if key == 'hfb320' else ''}, "
                      f"{sig:.2f} sigma from tsid's estimate, ratio {b['seconds'] / secs:.0f}x", flush=True)
            rows.append(row)
    print()
    head = f"{'case':8s} {'tsid s':>8s} {'numpy s':>8s} {'iter':>5s} {'dev':>8s}"
    if not args.skip_baseline:
        head += f" {'scipy s':>9s} {'evals':>6s} {'dev':>8s} {'sigma':>6s} {'speed-up':>9s}"
    print(head)
    for r in rows:
        line = f"{r['case']:8s} {r['tsid_s']:8.3f} {r['numpy_s']:8.3f} {r['iterations']:5d} {r['dev']:8.1e}"
        if "base_s" in r:
            line += (f" {r['base_s']:9.1f} {r['base_evals']:6d} {r['base_dev']:8.1e} {r['base_sigma']:6.2f}"
                     f" {r['base_s'] / r['tsid_s']:8.0f}x")
        print(line)


if __name__ == "__main__":
    main()
