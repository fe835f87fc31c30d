"""Ingest throughput: a 91-channel, one-hour, 50 Hz CSV (180,000 rows, names + units rows).

Generates the log and a 91-channel map in a temporary folder, then times, in the same process,
(1) tsid's library path, the same calls the `ingest` stage makes (read with the map, calibrate and
convert to SI, check the time base and every channel, hash the source, write Parquet with
metadata, per-channel statistics),
and (2) the baseline `pandas.read_csv(...).to_parquet(...)`. Prints rows/s for both and the
ratio (target: tsid >= 3x pandas). Each path is run `--repeat` times; the best time counts.

    .venv/bin/python benchmarks/ingest.py [--rows 180000] [--channels 91] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

UNITS = ["deg", "deg/s", "m/s^2", "kt", "ft", "N", "hPa", "%", "K", "1"]


def make_log(folder: Path, rows: int, channels: int) -> tuple[Path, Path]:
    """Write the CSV log and its channel map; values rounded to 6 decimals like a recorder's."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    rng = np.random.default_rng(0)
    t = np.arange(rows) / 50.0
    names = ["time"] + [f"ch{i:02d}" for i in range(1, channels)]
    units = ["s"] + [UNITS[i % len(UNITS)] for i in range(1, channels)]
    cols = [t] + [np.round(np.cumsum(rng.normal(0, 0.01, rows)) + 10 * rng.random(), 6) for _ in names[1:]]
    log = folder / "long_flight.csv"
    with open(log, "wb") as f:
        f.write((",".join(names) + "\n" + ",".join(units) + "\n").encode())
        pcsv.write_csv(pa.table(dict(zip(names, cols, strict=True))), f,
                       write_options=pcsv.WriteOptions(include_header=False))
    lines = ["[map]", 'aircraft = "BENCH"', "sample_rate_hz = 50.0", "stuck_min_s = 5.0"]
    for i, (n, u) in enumerate(zip(names, units, strict=True)):
        canonical = "t" if i == 0 else f"x{i:02d}"
        lines += [f"[channels.{canonical}]", f'source = "{n}"', f'unit = "{u}"']
        if i % 10 == 3:
            lines.append("calibration = [0.01, 1.001]")
    cmap = folder / "channels.toml"
    cmap.write_text("\n".join(lines) + "\n")
    return log, cmap


def run_tsid(log: Path, cmap: Path, out: Path) -> int:
    from tsid_cli.io import load, load_map, write_parquet

    flight = load(log, load_map(cmap))
    write_parquet(flight, out)
    flight.quality()  # the per-channel statistics the stage writes to quality.json
    return flight.rows


def run_pandas(log: Path, out: Path) -> int:
    import pandas as pd

    frame = pd.read_csv(log, skiprows=[1])
    frame.to_parquet(out)
    return len(frame)


def best(fn, repeat: int) -> tuple[float, float, int]:
    """Best wall time (s), the CPU time (s, all threads) of that run, and the row count."""
    runs, rows = [], 0
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        rows = fn()
        runs.append((time.perf_counter() - t0, time.process_time() - c0))
    wall, cpu = min(runs)
    return wall, cpu, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=180_000)
    ap.add_argument("--channels", type=int, default=91)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        t0 = time.perf_counter()
        log, cmap = make_log(folder, args.rows, args.channels)
        size = log.stat().st_size / 1e6
        print(f"log: {args.rows} rows x {args.channels} channels, {size:.0f} MB CSV "
              f"(generated in {time.perf_counter() - t0:.1f} s)")
        run_tsid(log, cmap, folder / "warm.parquet")  # import and page-cache warm-up for both paths
        run_pandas(log, folder / "warm_pd.parquet")
        t_tsid, c_tsid, n_tsid = best(lambda: run_tsid(log, cmap, folder / "tsid.parquet"), args.repeat)
        t_pd, c_pd, n_pd = best(lambda: run_pandas(log, folder / "pandas.parquet"), args.repeat)
        assert n_tsid == n_pd == args.rows
        load = os.getloadavg()[0]
        print(f"machine: {os.cpu_count()} cores, 1-minute load average {load:.1f} (other work shares the cores)")
        print(f"tsid ingest (read, convert, check, hash, parquet): {t_tsid:6.2f} s wall {c_tsid:6.2f} s cpu "
              f"{n_tsid / t_tsid:11,.0f} rows/s")
        print(f"pandas.read_csv().to_parquet():                    {t_pd:6.2f} s wall {c_pd:6.2f} s cpu "
              f"{n_pd / t_pd:11,.0f} rows/s")
        print(f"ratio tsid / pandas: {t_pd / t_tsid:.2f}x wall, {c_pd / c_tsid:.2f}x cpu (target >= 3x wall)")

if __name__ == "__main__":
    main()
