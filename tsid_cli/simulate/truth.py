"""Truth sidecars: what really happened in each simulated test, for checking every later stage.

Per log `<test>.csv[.gz]` the simulator writes `truth/<test>.parquet` and `truth/<test>.json`:
- Parquet (one row per logged sample, float32 except `t`): true states and air data under their
  canonical names (SI: rad, rad/s, m/s, m, Pa, kg, kg m^2, N; specific force at the c.g. as
  `ax_cg ay_cg az_cg`, since canonical `ax` is at the accelerometer), the true inputs and
  configuration, wind and gusts, every aerodynamic coefficient and each of its terms as
  `<coef>.<term>` (e.g. `CL.tail`, `Cm.speedbrake_downwash`, `Cn.ramp`), and the model's
  intermediate variables (`alpha_H`, `eps_H`, `C_S`, `x_load`, ...). Field metadata: `unit` (SI) and `description`.
- JSON: the test as flown (condition, schedule, events with times), the trim, the truth
  parameters actually used (with withheld effects applied), the truth's local derivatives at the
  trim point (`local_derivatives`: `Model.local_derivatives`, rounded to 8 decimals), the sensor
  error models used with the realised noise mean/std per channel, seeds, file hashes and tsid
  version.
`read_truth(path_without_suffix)` reads both back.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from ..common import channels
from ..common.files import atomic_write, write_parquet

COEFS = ("CL", "CD", "CY", "Cl", "Cm", "Cn")

# units of the sidecar columns that are not canonical channels (those ask common.channels);
# `event` was written without a unit when the sample sidecars were pinned by hash
UNITS = {
    "t_air": "K", "p_air": "Pa", "pla": "1", "u_gnd": "m/s", "v_gnd": "m/s", "w_gnd": "m/s", "u_rel": "m/s",
    "v_rel": "m/s", "w_rel": "m/s", "x_north": "m", "y_east": "m", "wind_n": "m/s", "wind_e": "m/s",
    "u_gust": "m/s", "v_gust": "m/s", "w_gust": "m/s", "alpha_H": "rad", "eps_H": "rad", "C_S": "1", "x_load": "m",
    "eta_H": "1", "eng": "1", "phi_ref": "rad", "p_ref": "rad/s", "alpha_ref": "rad", "event": "",
}


def write_truth(base: Path, columns: dict[str, np.ndarray], describe: dict[str, str], meta: dict) -> tuple[Path, Path]:
    """Write `base`.parquet and `base`.json atomically; returns both paths."""
    base.parent.mkdir(parents=True, exist_ok=True)
    cols, fields = {}, {}
    for name, values in columns.items():
        cols[name] = np.asarray(values, dtype=np.float64 if name == "t" else np.float32)
        unit = UNITS[name] if name in UNITS else (channels.unit(name) or ("1" if name.split(".")[0] in COEFS else ""))
        fields[name] = {"unit": unit, **({"description": describe[name]} if name in describe else {})}
    pq_path, js_path = base.with_suffix(".parquet"), base.with_suffix(".json")
    write_parquet(pq_path, cols, fields=fields, metadata={"test": meta.get("test", {}).get("name", "")}, atomic=True,
                  compression="zstd", compression_level=9, use_dictionary=False, use_byte_stream_split=True)
    atomic_write(js_path, json.dumps(meta, indent=1, default=_jsonable) + "\n")
    return pq_path, js_path


def read_truth(base: Path | str) -> tuple[dict[str, np.ndarray], dict]:
    """(columns as float64 arrays, metadata dict) of a truth sidecar written by `write_truth`."""
    base = Path(base)
    if base.suffix in (".json", ".parquet"):
        base = base.with_suffix("")
    table = pq.read_table(base.with_suffix(".parquet"))
    cols = {n: table.column(n).to_numpy().astype(np.float64) for n in table.column_names}
    meta = json.loads(base.with_suffix(".json").read_text(encoding="utf-8"))
    return cols, meta


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
