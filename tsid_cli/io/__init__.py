"""Raw flight logs in, canonical SI channels out.

Modules: `units` (engineering units to SI), `channelmap` (the TOML channel map), `readers`
(CSV/gzip, whitespace .asc, MATLAB .mat, Parquet), `quality` (time-base and signal checks,
repairs), `flight` (one log to a checked `Flight` and its Parquet file). Downstream stages read
ingest output with `read_flight(path) -> (columns, metadata, fields)`: columns are float64 SI
arrays by canonical name, metadata the decoded schema metadata, fields each column's unit,
source and description. Attributes are imported lazily so `tsid --help` stays fast.
"""

from __future__ import annotations

from typing import Any

__all__ = ["load", "load_map", "read_flight", "write_parquet"]


def __getattr__(name: str) -> Any:
    if name in ("load", "read_flight", "write_parquet"):
        from . import flight

        return getattr(flight, name)
    if name == "load_map":
        from .channelmap import load_map

        return load_map
    raise AttributeError(name)
