"""Multipoint identification at the seed paper's scale: one output-error fit of a full 6-DoF
aircraft model over many manoeuvres at many conditions, each with its own initial state.

The seed: 75 manoeuvres, about 55,000 samples, 16 conditions, about 50 free parameters, in one
run. Here: the clean (flap 0) identification sequences of the Transall campaign's full grid
(`tsid simulate --full`), the 3-2-1-1, the small bank-to-bank and the rudder doublet of each
test, cut by trim, their samples taken from the truth histories with white noise on the
outputs (no calibrate: the benchmark times the estimator, not the sensor-error estimation);
the model is pipelines/transall/simulator.toml (the truth's aerodynamics on the recorded
thrust, mass and c.g.) with its basic aerodynamic parameters free and started 10 % off the
truth, eight initial states per manoeuvre. For each backend (numpy, the reference, and the
compiled kernel), in one process: three fits to convergence (the whole set; half the
manoeuvres, so half the samples; half the model parameters) with wall time, iterations and
s/iteration (the median time between accepted steps; wall and process CPU time: on a shared
machine the CPU time is the steadier figure), the two scalings as ratios against the whole
set; and "before/after": one iteration of the whole set with the reference simulation
(`run_fit(reference=True)`: every parameter vector simulated on every start in one call, as
before) against the same iteration today, as ratios. Target of issue [multipoint-increment]:
< 60 s to convergence on 2 cores.

    python benchmarks/multipoint.py [--manoeuvres 75] [--out DIR] [--max-iter 100]
        [--backends numpy,compiled] [--no-before]

The simulated logs and the workspace are cached in DIR (default /tmp/tsid-bench-multipoint).
The compiled kernel's threads: TSID_THREADS (default: the usable cores); BLAS's: OPENBLAS_NUM_THREADS
(on a machine shared with other jobs, threaded BLAS on these small products can cost more than
it saves: compare with OPENBLAS_NUM_THREADS=1).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PIPE = ROOT / "pipelines" / "transall"
KINDS = ("elevator_3211", "bank_to_bank", "rudder_doublet")
BASIC = ["CLa0", "x_ac_wb", "Cm_q_wb", "k_ind", "a_H", "i_H", "deps_a0", "deps_a1", "tau_e", "k_de_alpha",
         "CY_beta", "CY_p", "CY_r", "CY_dr", "k_clb_alpha", "Cl_p", "Cl_r", "Cl_da", "Cl_dr", "Cn_beta", "Cn_p",
         "Cn_r", "Cn_da", "Cn_dr", "Cl_sp", "Cn_sp", "CL_sp", "CD_sp", "deps_dCS", "k_slip", "eta_H0",
         "k_de_de"]


def workspace(out: Path, manoeuvres: int, say=print):
    """The workspace with enough clean identification sequences ingested and trimmed."""
    from tsid_cli.pipeline import load_pipeline
    from tsid_cli.simulate.programme import load_campaign
    from tsid_cli.simulate.run import simulate_campaign
    from tsid_cli.stages import ingest, trim
    from tsid_cli.workspace import Workspace, run_stage

    per_test = 4                      # the 3-2-1-1, two bank-to-banks (the small one counts), the doublet
    tests = [t.name for t in load_campaign(PIPE / "campaign.toml", full=True).tests
             if t.name.startswith("sysid_") and "_f00_" in t.name]
    rng = np.random.default_rng(1)
    chosen = sorted(rng.permutation(tests)[: int(np.ceil(manoeuvres / (per_test - 1)))])
    logs = out / "logs"
    missing = [t for t in chosen if not (logs / f"{t}.csv.gz").exists()]
    if missing:
        say(f"simulating {len(missing)} identification sequences")
        simulate_campaign(PIPE / "campaign.toml", logs, only=missing, compress=True, full=True)
    work = Workspace(out / "work")
    cfg = load_pipeline(PIPE).config
    with work.lock():
        run_stage(work, ingest.plan(work, {**cfg["ingest"], "logs": [str(logs / f"{t}.csv.gz") for t in chosen]},
                                    PIPE), ingest.run)
        run_stage(work, trim.plan(work, {**cfg["trim"], "source": "ingest"}, PIPE), trim.run)
    return work


NOISE = {"v_tas": 0.1, "alpha": 1e-3, "beta": 1e-3, "p": 1e-3, "q": 1e-3, "r": 1e-3, "phi": 1e-3, "theta": 1e-3,
         "ax_cg": 0.02, "ay_cg": 0.02, "az_cg": 0.02}     # SI, white noise on the measured outputs


def segments_of(out: Path, work, manoeuvres: int):
    """The first `manoeuvres` segments (by flight: the 3-2-1-1, the doublet, the first
    bank-to-bank) cut by trim, their samples from the truth histories of the simulated flights
    with white noise on the outputs (NOISE)."""
    import pandas as pd

    table = pd.read_parquet(work.stage_dir("trim") / "segments.parquet")
    table = table[table["kind"].isin(KINDS)]
    keep = []
    for _, rows in table.groupby("flight", sort=True):
        keep += list(rows[rows.kind != "bank_to_bank"].index) + list(rows[rows.kind == "bank_to_bank"].index[:1])
    table = table.loc[sorted(keep)].reset_index(drop=True).iloc[:manoeuvres]
    rng = np.random.default_rng(2)
    truth = {f: pd.read_parquet(out / "logs" / "truth" / f"{f}.parquet") for f in table["flight"].unique()}
    segs = []
    for row in table.itertuples():
        tr = truth[row.flight]
        cut = tr[(tr.t >= row.t0) & (tr.t <= row.t1)]
        seg = {c: cut[c].to_numpy(dtype=float) for c in cut.columns if c != "event"}
        for c, sd in NOISE.items():
            seg[c] = seg[c] + rng.normal(0.0, sd, len(seg[c]))
        segs.append(seg)
    return segs, list(table["segment"])


def fit(model, segments, names, free: list[str], max_iter: int, reference: bool = False) -> dict:
    from tsid_cli.common import progress
    from tsid_cli.estimation.problem import fit_options, run_fit

    class Steps(progress.Progress):
        def __init__(self):
            self.at = []

        def note(self, iteration, cost, item=""):
            self.at.append(time.perf_counter())

    truth = {p.name: p.value for p in model.spec.parameters}
    values = {n: truth[n] * 1.1 if truth[n] else 0.01 for n in free}
    opt = fit_options({"free": free, "values": values, "initial_state": "estimated", "input_noise": False,
                       "x0_states": ["u", "v", "w", "p", "q", "r", "phi", "theta"], "max_iter": max_iter,
                       "tol": 1e-4}, "bench")
    opt.fix = [n for n in model.param_names if n not in free]
    data = model.prepare(segments, names=names)
    steps = Steps()
    t0, c0 = time.perf_counter(), time.process_time()
    with progress.using(steps):
        res = run_fit(model, data, opt, names, reference=reference).result
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    # an iteration: the step's trial simulations, then the sensitivities and normal equations at
    # the new point (the time between accepted steps); the first also holds the start's
    step = float(np.median(np.diff(steps.at))) if len(steps.at) > 1 else wall / max(res.iterations, 1)
    samples = int(data.mask.sum())
    return {"manoeuvres": len(names), "samples": samples, "free": int(res.free.sum()), "model": len(free),
            "iterations": res.iterations, "converged": bool(res.converged), "wall": wall, "cpu": cpu,
            "per_iteration": step, "value": res.value}


def table(backend: str, runs: list[tuple[str, dict]]) -> None:
    base = runs[0][1]
    print(f"\n{backend} backend")
    print(f"{'fit':22s} {'manoeuvres':>10s} {'samples':>8s} {'free':>5s} {'model':>5s} {'iter':>4s} {'conv':>5s} "
          f"{'wall s':>8s} {'cpu s':>8s} {'s/iter':>7s} {'s/iter ratio':>12s}")
    for label, r in runs:
        print(f"{label:22s} {r['manoeuvres']:10d} {r['samples']:8d} {r['free']:5d} {r['model']:5d} "
              f"{r['iterations']:4d} {str(r['converged']):>5s} {r['wall']:8.1f} {r['cpu']:8.1f} "
              f"{r['per_iteration']:7.2f} "
              f"{r['per_iteration'] / base['per_iteration']:12.2f}")
    print(f"target: < 60 s to convergence on 2 cores; whole set {base['wall']:.0f} s "
          f"({'met' if base['wall'] < 60 and base['converged'] else 'not met'})")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--manoeuvres", type=int, default=75)
    ap.add_argument("--out", type=Path, default=Path("/tmp/tsid-bench-multipoint"))
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument("--backends", default="numpy,compiled")
    ap.add_argument("--no-before", action="store_true", help="skip the before/after iteration")
    a = ap.parse_args(argv)
    print(f"threads: kernel {os.environ.get('TSID_THREADS', 'all usable cores')}, "
          f"BLAS {os.environ.get('OPENBLAS_NUM_THREADS', 'default')}")
    from tsid_cli.model import load_model

    work = workspace(a.out, a.manoeuvres)
    segments, names = segments_of(a.out, work, a.manoeuvres)
    half = len(names) // 2
    for backend in a.backends.split(","):
        model = load_model(PIPE / "simulator.toml").use_backend(backend)
        free = [n for n in BASIC if n in model.param_names]
        if backend == "compiled":
            t0 = time.perf_counter()
            fit(model, segments[:1], names[:1], free[:1], 1)
            print(f"compiled kernel: loaded (compiled when not cached) and warmed in {time.perf_counter() - t0:.1f} s")
        runs = [("whole set", fit(model, segments, names, free, a.max_iter))]
        runs.append(("half the manoeuvres", fit(model, segments[:half], names[:half], free, a.max_iter)))
        runs.append(("half the parameters", fit(model, segments, names, free[: len(free) // 2], a.max_iter)))
        table(backend, runs)
        sys.stdout.flush()
        if not a.no_before:
            old = fit(model, segments, names, free, 1, reference=True)
            new = fit(model, segments, names, free, 1)
            rel = np.max(np.abs(new["value"] - old["value"]) / np.maximum(np.abs(old["value"]), 1e-300))
            print(f"before/after (one iteration of the whole set, {backend}): reference simulation "
                  f"{old['wall']:.1f} s wall ({old['cpu']:.1f} s cpu), today's {new['wall']:.1f} s "
                  f"({new['cpu']:.1f} s): "
                  f"{old['wall'] / new['wall']:.1f}x wall, {old['cpu'] / new['cpu']:.1f}x cpu; "
                  f"estimates agree to {rel:.1e} relative")


if __name__ == "__main__":
    main()
