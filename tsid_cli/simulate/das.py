"""The data-acquisition file: one CSV per test as the recording system writes it.

`write_log(path, time_s, columns, sensors, gzip)` writes a header row of raw channel names
(TIME first, then the 91 recorded channels in channel-map order), a units row, and one row per
sample, each value printed at its channel's resolution (`sensors.decimals`). The file is
written to a temporary name beside the target and renamed into place, optionally
gzip-compressed (`.csv.gz`). Uses pyarrow's CSV writer (no Python loop over rows).
"""

from __future__ import annotations

import gzip as gz
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from ..common.files import atomic_open
from .sensors import Sensor, decimals

TIME_COLUMN = "TIME"


def write_log(path: Path, time_s: np.ndarray, columns: dict[str, np.ndarray], sensors: list[Sensor],
              compress: bool) -> Path:
    """Write one log; returns the final path (".csv" or ".csv.gz" appended to `path`)."""
    final = Path(f"{path}.csv.gz" if compress else f"{path}.csv")
    names = [TIME_COLUMN] + [s.source for s in sensors]
    units = ["s"] + [s.unit.name for s in sensors]
    arrays = [pa.array(np.round(time_s, 3) + 0.0)]
    for s in sensors:
        arrays.append(pa.array(np.round(columns[s.source], decimals(s)) + 0.0))
    table = pa.Table.from_arrays(arrays, names=names)
    head = (",".join(names) + "\n" + ",".join(units) + "\n").encode()
    with atomic_open(final) as raw:
        if compress:
            with gz.GzipFile("", "wb", 6, raw, mtime=0) as f:
                f.write(head)
                pacsv.write_csv(table, f, pacsv.WriteOptions(include_header=False))
        else:
            raw.write(head)
            pacsv.write_csv(table, raw, pacsv.WriteOptions(include_header=False))
    return final
