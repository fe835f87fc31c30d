"""How the calibrated channels move with each calibrated sensor error (for estimation/calibration.py).

`calibration_of(meta)`: the `calibration` entry of a calibrated flight table's metadata (the
errors applied, the channel roles, sensor positions, c.g. and the errors' covariance).
`flight_moves(cols, cal, which)`: per estimated sensor error, d(channel)/d(error) [N] of every
corrected channel it moves (channel units per error unit), by finite differences of `correct`
on the flight's measured channels (kept as `<name>_meas`), with the errors' names and their
covariance (`which`: "total" or "corrected", compatibility.json `covariance`).
"""

from __future__ import annotations

import json

import numpy as np

from .apply import Setup, correct

STEP = 1e-4           # relative step of an error's finite difference (absolute floor STEP_FLOOR)
STEP_FLOOR = {"scale": 1e-4, "skew": 1e-4, "bias": 1e-6, "pe": 1e-5}
COVARIANCES = ("corrected", "total")


def _step(name: str, value: float) -> float:
    kind = "pe" if name.startswith("pe_") else name.split("_", 1)[0]
    return max(STEP * abs(value), STEP_FLOOR.get(kind, 1e-6))


def calibration_of(meta: dict) -> dict | None:
    """The `calibration` entry of a calibrated flight table's metadata (None: not calibrated)."""
    raw = meta.get("calibration")
    if raw is None:
        return None
    return json.loads(raw) if isinstance(raw, str | bytes) else raw


def flight_moves(cols: dict[str, np.ndarray], cal: dict, which: str = "total"
                 ) -> tuple[list[str], np.ndarray, list[dict[str, np.ndarray]]] | None:
    """Per estimated sensor error of a calibrated flight: d(channel)/d(error) [N] for every
    corrected channel it moves (channel units per error unit), with the errors' names and their
    covariance (`which`: "total" or "corrected", compatibility.json). cols: the calibrated
    flight's columns (the measured ones kept as `<name>_meas`); cal: its `calibration` metadata.
    None when the flight carries no covariance (calibrated before it was written, or nothing
    estimated)."""
    cov = cal.get("covariance")
    if not cov:
        return None
    names = list(cov["names"])
    matrix = np.asarray(cov[which], float)
    setup = Setup(channels=dict(cal["channels"]),
                  positions={k: tuple(v) if v else None for k, v in cal.get("positions", {}).items()},
                  cg=tuple(cal.get("cg", (0.0, 0.0, 0.0))))
    raw = {c: np.asarray(cols[c + "_meas"] if c + "_meas" in cols else cols[c], float)
           for c in cols if not c.endswith("_meas")}
    values = dict(cal["sensor_errors"])
    base, _ = correct(raw, setup, values)
    moves = []
    for n in names:
        h = _step(n, values.get(n, 0.0))
        moved, _ = correct(raw, setup, {**values, n: values.get(n, 0.0) + h})
        moves.append({c: (moved[c] - base[c]) / h for c in base if c in moved and np.any(moved[c] != base[c])})
    return names, matrix, moves
