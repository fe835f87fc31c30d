"""Kill -9 loop: runs killed at random moments, then rerun, must equal a clean run.

A pipeline (default pipelines/hfb320: ingest and two point-identify fits in two worker
processes) is run once into a clean workspace. Then, `--kills` times, `tsid run --force` on a
second workspace is killed with SIGKILL at a random moment of its run (uniform over the
shortest run time seen so far, the clean run's or a killed run's that ended first, plus 10 %),
alternately the main process alone and its whole process group;
the workers it had must be gone within 5 s; then `tsid run` (no --force) reruns it to the end.
After each rerun every artefact is compared with the clean run's by sha256 (JSON files without
their timing keys, `seconds`, `wall_seconds`, ...), and each manifest's outputs (path, rows;
sha256 for the files compared by hash) with the clean manifest's. Prints one line per kill and
the counts; exits 1 if any rerun differs, any rerun fails, or any worker outlived its parent.

    .venv/bin/python benchmarks/kill_loop.py [--kills 20] [--seed 1] [--pipeline pipelines/hfb320]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TSID = Path(sys.executable).with_name("tsid")
RECORDS = {"manifest.json", "pipeline.json"}  # compared through their outputs, not their bytes
TIMING = ("seconds", "wall_s", "started", "finished")


def untimed(obj):
    """A JSON document without its timing entries (keys ending in one of TIMING)."""
    if isinstance(obj, dict):
        return {k: untimed(v) for k, v in obj.items() if not k.endswith(TIMING)}
    if isinstance(obj, list):
        return [untimed(v) for v in obj]
    return obj


def digest(path: Path) -> str:
    data = path.read_bytes()
    if path.suffix == ".json":
        data = json.dumps(untimed(json.loads(data)), sort_keys=True).encode()
    return hashlib.sha256(data).hexdigest()


def artefacts(work: Path) -> dict[str, str]:
    """Every file of the workspace but its records, by path -> sha256 (JSON untimed)."""
    return {p.relative_to(work).as_posix(): digest(p) for p in sorted(work.rglob("*"))
            if p.is_file() and p.name not in RECORDS and p.name != ".lock"}


def outputs(work: Path) -> dict[str, list]:
    """Per stage, the manifest's outputs: (path, rows, sha256 unless a JSON file)."""
    out = {}
    for m in sorted(work.glob("*/manifest.json")):
        doc = json.loads(m.read_text())
        out[m.parent.name] = [(o["path"], o.get("rows"), None if o["path"].endswith(".json") else o["sha256"])
                              for o in doc["outputs"]]
    return out


def children(pid: int) -> list[int]:
    found = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(d))
    return found


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def run(pipeline: Path, work: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(TSID), "run", str(pipeline), "--work", str(work), *extra], capture_output=True,
                          text=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--pipeline", type=Path, default=ROOT / "pipelines" / "hfb320")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="tsid-kill-loop-") as tmp:
        clean, work = Path(tmp) / "clean", Path(tmp) / "work"
        t0 = time.perf_counter()
        rc = run(args.pipeline, clean)
        wall = time.perf_counter() - t0
        if rc.returncode != 0:
            print(f"clean run failed ({rc.returncode}): {rc.stderr.strip()}")
            return 1
        want, want_out = artefacts(clean), outputs(clean)
        print(f"clean run of {args.pipeline}: {wall:.1f} s, {len(want)} artefacts; killing at random moments")
        counts = {"kills": 0, "mid-run": 0, "reruns equal": 0, "reruns differ": 0, "reruns failed": 0,
                  "workers seen": 0, "workers left": 0}
        for i in range(args.kills):
            group = i % 2 == 1
            at = rng.uniform(0.0, 1.1 * wall)
            proc = subprocess.Popen([str(TSID), "run", str(args.pipeline), "--work", str(work), "--force"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
            started = time.perf_counter()
            end = started + at
            workers: set[int] = set()
            while time.perf_counter() < end and proc.poll() is None:
                workers.update(children(proc.pid))
                time.sleep(0.01)
            running = proc.poll() is None
            workers.update(children(proc.pid) if running else [])
            if not running:  # it ended first: the machine is faster now than in the clean run
                wall = min(wall, time.perf_counter() - started)
            try:
                (os.killpg if group else os.kill)(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
            deadline = time.perf_counter() + 5.0
            while time.perf_counter() < deadline and any(alive(w) for w in workers):
                time.sleep(0.05)
            left = [w for w in workers if alive(w)]
            for w in left:
                os.kill(w, signal.SIGKILL)
            again = run(args.pipeline, work)
            same = again.returncode == 0 and artefacts(work) == want and outputs(work) == want_out
            counts["kills"] += 1
            counts["mid-run"] += running
            counts["workers seen"] += len(workers)
            counts["workers left"] += len(left)
            counts["reruns failed"] += again.returncode != 0
            counts["reruns equal" if same else "reruns differ"] += again.returncode == 0
            status = "equal" if same else (f"FAILED ({again.returncode}: {again.stderr.strip()[-200:]})"
                                          if again.returncode else "DIFFERS")
            print(f"kill {i + 1:3d}: {'group' if group else 'process'} at {at:5.2f} s "
                  f"({'mid-run' if running else 'after it ended'}), {len(workers)} workers, {len(left)} left; "
                  f"rerun {status}", flush=True)
        print("; ".join(f"{k}: {v}" for k, v in counts.items()))
        ok = counts["reruns equal"] == counts["kills"] and counts["workers left"] == 0
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
