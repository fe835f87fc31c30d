"""Writes the malformed-input corpus in this folder (run: python tests/bad_inputs/make_bad_inputs.py).

Each file is one defect a flight-test log or channel map can have; `tests/test_ingest_bad.py`
lists, per file, the map it is read with and what the one-line error must say. `good.csv` is the
healthy log the test ingests first, so it can check that failed runs leave its results intact.
"""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import scipy.io

HERE = Path(__file__).resolve().parent
N = 60
T = np.round(np.arange(N) * 0.02, 6)
Q = np.round(2.0 * np.sin(T * 5.0), 6)  # deg/s
ALPHA = np.round(3.0 + 0.5 * np.cos(T * 4.0), 6)  # deg
DE = np.round(-1.0 + 0.2 * np.sin(T * 9.0), 6)  # deg
NAMES = ["time", "Q", "ALPHA", "DE"]
UNITS = ["s", "deg/s", "deg", "deg"]


def rows(t=T, q=Q, a=ALPHA, d=DE) -> list[str]:
    return [f"{x:g},{y:g},{z:g},{w:g}" for x, y, z, w in zip(t, q, a, d, strict=True)]


def csv(lines: list[str], units: bool = True) -> str:
    head = [",".join(NAMES)] + ([",".join(UNITS)] if units else [])
    return "\n".join(head + lines) + "\n"


def write(name: str, content: str | bytes) -> None:
    (HERE / name).write_bytes(content.encode() if isinstance(content, str) else content)


def main() -> None:
    good = rows()
    write("good.csv", csv(good))
    write("truncated_last_line.csv", csv(good)[: -len(good[-1]) + 6].rstrip("\n"))
    bad = list(good)
    bad[4] = bad[4].replace(bad[4].split(",")[1], "abc", 1)
    write("non_numeric.csv", csv(bad))
    write("empty.csv", "")
    write("header_only.csv", ",".join(NAMES) + "\n" + ",".join(UNITS) + "\n")
    t = T.copy()
    t[20] = t[19]
    write("duplicate_time.csv", csv(rows(t=t)))
    t = T.copy()
    t[30] = t[28]
    write("backward_time.csv", csv(rows(t=t)))
    write("missing_column.csv", "\n".join(["time,Q,DE", "s,deg/s,deg"] + [
        f"{x:g},{y:g},{w:g}" for x, y, w in zip(T, Q, DE, strict=True)]) + "\n")
    bad = list(good)
    bad[10] += ",7.5"
    write("wrong_column_count.csv", csv(bad))
    q = Q.copy()
    q[:] = np.nan
    write("all_nan_required.csv", csv([r.replace("nan", "NaN") for r in rows(q=q)]))
    t = T.copy()
    t[12:18] = np.nan
    write("nan_burst_time.csv", csv([r.replace("nan", "") for r in rows(t=t)]))
    rng = np.random.default_rng(7)
    write("binary_garbage.csv", rng.integers(0, 256, 2048, dtype=np.uint8).tobytes())
    q = Q.copy()
    q[25] = 1e300
    write("huge_values.csv", csv(rows(q=q)))
    write("units_mismatch.csv", csv(good).replace("deg/s", "rad/s", 1))
    write("single_row.csv", csv(good[:1]))
    write("header_numbers.csv", "\n".join(good) + "\n")
    write("latin1.csv", csv(good).encode("utf-8").replace(b"ALPHA", b"ALPHA\xb0"))
    write("truncated.csv.gz", gzip.compress(csv(good).encode(), mtime=0)[:150])
    write("bad_extension.xlsx", csv(good))
    matrix = np.column_stack([T, Q, ALPHA, DE])
    asc = ["  ".join(f"{v:12.6f}" for v in r) for r in matrix]
    write("good.asc", "\n".join(asc) + "\n")
    scipy.io.savemat(HERE / "good.mat", {"data": matrix})
    bad = list(asc)
    bad[7] = "  ".join(bad[7].split()[:3])
    write("ragged.asc", "\n".join(bad) + "\n")
    bad = list(asc)
    bad[9] = bad[9].replace(bad[9].split()[1], "1.2.3", 1)
    write("non_numeric.asc", "\n".join(bad) + "\n")
    scipy.io.savemat(HERE / "no_variable.mat", {"other": matrix})
    scipy.io.savemat(HERE / "two_matrices.mat", {"a": matrix, "b": matrix * 2})
    write("not_a_mat.mat", "this is a text file that claims to be MATLAB\n" * 10)
    v73 = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan 1 00:00:00 2024 HDF5 schema 1.00 ."
    write("hdf5_v73.mat", v73.ljust(512, b" ") + b"\x89HDF\r\n\x1a\n" + bytes(256))
    write("not_parquet.parquet", "PAR0 garbage garbage garbage\n")
    table = pa.table({"time": T, "Q": [str(v) for v in Q], "ALPHA": ALPHA, "DE": DE})
    pq.write_table(table, HERE / "string_column.parquet")
    write("bad_toml.toml", '[map]\naircraft = "X\n[channels.t]\nsource = "time"\n')
    base = (HERE / "map.toml").read_text()
    write("unknown_key.toml", base.replace("[map]\n", "[map]\nsample_rate = 50.0\n"))
    write("unknown_unit.toml", base.replace('unit = "deg/s"', 'unit = "furlong/fortnight"'))
    write("absent_column.toml", base.replace('source = "DE"', 'source = "ELEVATOR"'))
    write("absent_index.toml", (HERE / "map_index.toml").read_text().replace("source = 4", "source = 9"))
    write("missing_mat_variable.toml", (HERE / "map_index.toml").read_text().replace(
        "[map]\n", '[map]\nmat_variable = "data"\n'))


if __name__ == "__main__":
    main()
