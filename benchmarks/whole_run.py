"""Whole-command wall time: `tsid run pipelines/attas-tc3` as a user types it, cold and warm.

Through the console script, each run into a fresh workspace: with an empty kernel cache
(TSID_CACHE: cold) and with the filled one (warm; ATTAS TC3 is affine, so neither loads a
kernel), with the pipeline's figures and with `figures = false` (a copy of the pipeline); as
floors, `tsid --help` (interpreter, the CLI's imports, the command tree) and `tsid status` on
the finished workspace (that and the stage modules' imports, every manifest read). Prints the
best of `--repeat` runs of each in s, against the aims of at most 3 s cold and 1.5 s warm.

    .venv/bin/python benchmarks/whole_run.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TSID = Path(sys.executable).with_name("tsid")


def timed(args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run([str(TSID), *args], check=True, capture_output=True, env=env)
    return time.perf_counter() - t0


def no_figures_copy(tmp: Path) -> Path:
    """pipelines/attas-tc3 copied with `figures = false`, beside the files it names."""
    pipes = tmp / "pipelines"
    shutil.copytree(ROOT / "pipelines" / "attas-tc3", pipes / "attas-tc3")
    (pipes / "attas").mkdir()
    shutil.copy(ROOT / "pipelines" / "attas" / "channels.toml", pipes / "attas" / "channels.toml")
    (tmp / "sample_logs" / "flight").mkdir(parents=True)
    for f in ("fAttasAilRud1.mat", "fAttasAilRud2.mat"):
        shutil.copy(ROOT / "sample_logs" / "flight" / f, tmp / "sample_logs" / "flight" / f)
    toml = pipes / "attas-tc3" / "pipeline.toml"
    toml.write_text(toml.read_text().replace("[point-identify]\n", "[point-identify]\nfigures = false\n", 1))
    return pipes / "attas-tc3"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        plain = no_figures_copy(tmp)
        base = {**os.environ, "TSID_PROGRESS": "none"}
        rows = {}
        n = 0
        for label, pipe in (("with figures", ROOT / "pipelines" / "attas-tc3"), ("figures = false", plain)):
            for state in ("cold", "warm"):
                best = float("inf")
                for _ in range(args.repeat):
                    n += 1
                    cache = tmp / f"cache{n}" if state == "cold" else tmp / "cache-warm"
                    env = {**base, "TSID_CACHE": str(cache)}
                    best = min(best, timed(["run", str(pipe), "--work", str(tmp / f"w{n}")], env))
                rows[f"{label}, {state} cache"] = best
        rows["tsid --help"] = min(timed(["--help"], base) for _ in range(args.repeat))
        rows["tsid status (the workspace)"] = min(timed(["status", "--work", str(tmp / "w1")], base)
                                                  for _ in range(args.repeat))
    print(f"tsid run pipelines/attas-tc3, best of {args.repeat}, fresh workspace each")
    for label, s in rows.items():
        print(f"  {label:30s} {s:6.2f} s")
    cold, warm = rows["with figures, cold cache"], rows["with figures, warm cache"]
    print(f"aims: cold at most 3 s ({cold:.2f}), warm at most 1.5 s ({warm:.2f})")


if __name__ == "__main__":
    main()
