"""Trimmed level flight: intervals where the aircraft is steady within stated thresholds.

A sample is steady when, on signals smoothed over `smooth_s`, every body rate is below
`rate_max` (rad/s), the bank angle below `phi_max` (rad), the climb rate (from h) below
`hdot_max` (m/s), the airspeed rate below `vdot_max` (m/s^2), and no input is active. Steady
runs of at least `min_s` seconds are trim points. `steady` also says, per criterion, in which
share of the flight it failed (and failed alone), so that a flight without a trim point can name
the channel that kept it from being steady.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cut import runs, smooth


@dataclass
class Thresholds:
    rate_max: float = np.deg2rad(0.3)      # rad/s, |p|, |q|, |r|
    phi_max: float = np.deg2rad(3.0)       # rad, wings level
    hdot_max: float = 0.5                  # m/s, level (about 100 ft/min)
    vdot_max: float = 0.05                 # m/s^2, steady speed
    min_s: float = 3.0                     # s, minimum duration
    smooth_s: float = 1.0                  # s, smoothing window of the signals
    guard_s: float = 0.5                   # s, kept clear of an input


def steady(t: np.ndarray, cols: dict[str, np.ndarray], active: np.ndarray, th: Thresholds
           ) -> tuple[list[tuple[float, float]], dict[str, float]]:
    """Trim intervals [(t0, t1) s] and, per criterion (channel name, or 'inputs'), the share of
    samples that failed it and the share where it alone failed. cols needs p q r phi h v_tas
    (missing ones are not checked); active: bool per sample, True where any input is active."""
    dt = float(np.median(np.diff(t)))
    goods: dict[str, np.ndarray] = {}
    checks = [("p", th.rate_max, False), ("q", th.rate_max, False), ("r", th.rate_max, False),
              ("phi", th.phi_max, False), ("h", th.hdot_max, True), ("v_tas", th.vdot_max, True)]
    for name, limit, rate in checks:
        if name not in cols:
            continue
        x = smooth(cols[name], dt, th.smooth_s)
        if rate:
            x = np.gradient(smooth(x, dt, 2.0 * th.smooth_s), dt)
        goods[name] = np.abs(x) <= limit
    guard = max(1, int(round(th.guard_s / dt)))
    goods["inputs"] = ~(np.convolve(active.astype(float), np.ones(2 * guard + 1), mode="same") > 0)
    ok = np.logical_and.reduce(list(goods.values()))
    out = []
    for i0, i1 in runs(ok):
        if (i1 - i0) * dt >= th.min_s:
            out.append((float(t[i0]), float(t[i1 - 1])))
    failed = {}
    for name, good in goods.items():
        others = np.logical_and.reduce([g for k, g in goods.items() if k != name]) if len(goods) > 1 else True
        failed[name] = (float(np.mean(~good)), float(np.mean(~good & others)))
    return out, failed
