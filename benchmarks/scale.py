"""Scale-out: a simulated campaign through ingest, calibrate, trim and point-identify, serial
against the local process pool against a dask.distributed LocalCluster, in one command.

The campaign is `tsid simulate pipelines/transall --full` (283 logs; the first `--flights` of
them, default 16, so the benchmark stays near ten minutes on 2 cores). The pipeline gives every
stage one work unit per flight: calibrate fits each flight alone (biases of the inertial and
air-data sensors), point-identify fits the short-period model to each flight's elevator 3-2-1-1
(`group = "flight"`). Each executor runs in a fresh workspace; the stages' wall times come from
`tsid run --json`. Printed: per stage and executor the wall time and the speed-up against serial,
the work units and the serial cost per unit, the bytes a unit reads and writes, and whether
every artefact equals the serial run's byte for byte (docs/scale.md turns the per-unit costs
into the cost model of a 10,000-flight programme). `--json FILE` keeps the figures.

    python benchmarks/scale.py [--flights 16] [--workers 2] [--out /tmp/tsid-scale] [--json scale.json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TSID = Path(sys.executable).with_name("tsid")
TRANSALL = ROOT / "pipelines" / "transall"
STAGES = ("ingest", "calibrate", "trim", "point-identify")
RECORDS = ("manifest.json", "pipeline.json", ".lock", "report.html")


def campaign(out: Path, flights: int) -> list[Path]:
    """The first `flights` logs of the full campaign (simulated once into OUT/logs)."""
    logs = out / "logs"
    if not (logs / "campaign.json").is_file():
        t0 = time.perf_counter()
        subprocess.run([str(TSID), "simulate", str(TRANSALL), "--full", "--out", str(logs), "--gzip"], check=True,
                       stdout=subprocess.DEVNULL)
        print(f"simulated the full campaign in {time.perf_counter() - t0:.0f} s", flush=True)
    tests = json.loads((logs / "campaign.json").read_text(encoding="utf-8"))["tests"]
    with_elevator = [t for t in tests if t["kind"] in ("sysid", "speedbrake", "gear", "ramp", "loaddrop")]
    chosen = (with_elevator + [t for t in tests if t not in with_elevator])[:flights]
    return [logs / t["log"] for t in chosen]


def pipeline(folder: Path, logs: list[Path], extra: str = "", figures: bool = False) -> Path:
    """folder/pipeline.toml over `logs`: ingest, calibrate (each flight alone, its figures drawn),
    trim and point-identify (one short-period fit per flight, figures when `figures`); `extra`
    goes before the stage tables."""
    folder.mkdir(parents=True, exist_ok=True)
    listed = ", ".join(f'"{p}"' for p in logs)
    (folder / "pipeline.toml").write_text(f"""name = "scale"
stages = {json.dumps(list(STAGES))}
logs = [{listed}]
{extra}
[ingest]
channels = "{TRANSALL / 'channels.toml'}"
[calibrate]
estimate = ["bias_ax", "bias_ay", "bias_az", "bias_p", "bias_q", "bias_r", "bias_alpha", "bias_beta"]
[trim]
detents_deg = [0.0, 20.0, 30.0, 40.0, 60.0]
geometry = {{ x_mac_le = 1.0375, c = 4.15 }}
[point-identify]
model = "{TRANSALL / 'point-short-period-lag.toml'}"
where = "kind == 'elevator_3211'"
group = "flight"
input_noise = false
figures = {str(figures).lower()}
""", encoding="utf-8")
    return folder


def run(pipe: Path, work: Path, *args: str) -> tuple[dict[str, float], float]:
    t0 = time.perf_counter()
    done = subprocess.run([str(TSID), "run", str(pipe), "--work", str(work), "--json", *args],
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"tsid run {' '.join(args)} failed ({done.returncode}): {done.stderr.strip()[-400:]}")
    rows = json.loads(done.stdout)["stages"]
    return {r["stage"]: r["seconds"] for r in rows}, wall


def artefacts(work: Path) -> dict[str, str]:
    return {str(p.relative_to(work)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(work.rglob("*")) if p.is_file() and p.name not in RECORDS}


def units(work: Path) -> dict[str, int]:
    """Work units per stage: flights for ingest, calibrate, trim; fits for point-identify."""
    flights = len(json.loads((work / "ingest" / "flights.json").read_text(encoding="utf-8")))
    fits = len(json.loads((work / "point-identify" / "summary.json").read_text(encoding="utf-8"))["fits"])
    return {"ingest": flights, "calibrate": flights, "trim": flights, "point-identify": fits}


def moved(work: Path, logs: list[Path]) -> dict[str, float]:
    """Mean bytes per unit a worker reads (its inputs) and sends back (its results), from file
    sizes: ingest reads a log and returns its table, calibrate and trim read a flight table,
    calibrate returns a corrected table, point-identify receives its segments."""
    log_b = sum(p.stat().st_size for p in logs) / len(logs)
    table_b = sum(p.stat().st_size for p in (work / "ingest").glob("*.parquet")) / len(logs)
    cal_b = sum(p.stat().st_size for p in (work / "calibrate").glob("*.parquet")) / len(logs)
    return {"log_bytes": log_b, "flight_table_bytes": table_b, "calibrated_table_bytes": cal_b}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--flights", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("/tmp/tsid-scale"))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    from distributed import LocalCluster

    logs = campaign(args.out, args.flights)
    pipe = pipeline(args.out / "pipe", logs)
    results, works = {}, {}
    for mode in ("serial", "pool", "cluster"):
        work = args.out / f"work-{mode}"
        shutil.rmtree(work, ignore_errors=True)
        if mode == "cluster":
            with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                              dashboard_address=":0") as cluster:
                results[mode] = run(pipe, work, "--scheduler", cluster.scheduler_address)
        else:
            results[mode] = run(pipe, work, "--workers", "1" if mode == "serial" else str(args.workers))
        works[mode] = work
        print(f"{mode}: {results[mode][1]:.1f} s", flush=True)
    n = units(works["serial"])
    same = {m: artefacts(works[m]) == artefacts(works["serial"]) for m in ("pool", "cluster")}
    print(f"\n{len(logs)} flights, {args.workers} workers (pool: local processes; cluster: LocalCluster on loopback, "
          f"{args.workers} worker processes of 1 thread)")
    print(f"{'stage':16s} {'units':>5s} {'serial s':>9s} {'s/unit':>7s} {'pool s':>8s} {'x':>5s} {'cluster s':>9s} "
          f"{'x':>5s}")
    rows = []
    for s in (*STAGES, "total"):
        get = (lambda m: sum(results[m][0].values())) if s == "total" else (lambda m, s=s: results[m][0][s])
        ser, poo, clu = get("serial"), get("pool"), get("cluster")
        u = sum(n.values()) if s == "total" else n[s]
        rows.append({"stage": s, "units": u, "serial_s": ser, "per_unit_s": ser / u, "pool_s": poo,
                     "pool_speedup": ser / poo, "cluster_s": clu, "cluster_speedup": ser / clu})
        print(f"{s:16s} {u:5d} {ser:9.2f} {ser / u:7.3f} {poo:8.2f} {ser / poo:5.2f} {clu:9.2f} {ser / clu:5.2f}")
    size = moved(works["serial"], logs)
    print("bytes per unit: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in size.items()))
    print("artefacts equal to the serial run's: " + ", ".join(f"{m} {'yes' if ok else 'NO'}" for m, ok in same.items()))
    if args.json:
        args.json.write_text(json.dumps({"flights": len(logs), "workers": args.workers, "stages": rows,
                                         "bytes": size, "same_artefacts": same}, indent=1) + "\n", encoding="utf-8")
    return 0 if all(same.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
