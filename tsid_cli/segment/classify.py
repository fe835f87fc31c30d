"""Manoeuvre kinds from the shape of the input activity (and, for turns and stall approaches,
from the response).

- elevator: 4 alternating pulses with widths near 3:2:1:1 -> elevator_3211; one pulse no longer
  than `pulse_max_s` -> elevator_pulse;
- aileron: 3 alternating pulses (bank one way, the other way, back) -> bank_to_bank;
- rudder: 2 alternating adjacent pulses of similar width -> rudder_doublet;
- power lever or thrust activity -> thrust_input; speed-brake, gear, ramp-door moves ->
  speed_brake, gear, ramp_door; load release -> load_drop;
- `turns`: |phi| above `phi_min` (rad) for at least `min_s` with the aileron near trim -> turn;
- `stall_approaches`: alpha rising by at least `rise` (rad) at a steady rate over at least
  `min_s` while the speed falls, or the stall-warning discrete -> stall_approach;
- anything else is `other`. Widths and times in s.
"""

from __future__ import annotations

import numpy as np

from .cut import Activity, runs, smooth

KINDS = (
    "trim", "elevator_3211", "elevator_pulse", "bank_to_bank", "rudder_doublet", "thrust_input",
    "speed_brake", "gear", "ramp_door", "load_drop", "turn", "stall_approach", "other",
)
ROLE_KIND = {"thrust": "thrust_input", "speed_brake": "speed_brake", "gear": "gear", "ramp": "ramp_door",
             "load": "load_drop"}
RATIO_3211 = np.array([3.0, 2.0, 1.0, 1.0])


def classify(act: Activity, role: str, pulse_max_s: float = 5.0, tolerance: float = 0.4) -> str:
    """Kind of one manoeuvre whose input activity is on a control of the given role
    (elevator, aileron, rudder, thrust, speed_brake, gear, ramp, load)."""
    if role in ROLE_KIND:
        return ROLE_KIND[role]
    p = act.pulses
    alternating = all(a.sign != b.sign for a, b in zip(p, p[1:], strict=False))
    widths = np.array([x.width for x in p])
    if role == "elevator":
        if len(p) == 4 and alternating:
            unit = widths.sum() / RATIO_3211.sum()
            if np.all(np.abs(widths / unit - RATIO_3211) <= tolerance * RATIO_3211):
                return "elevator_3211"
        if len(p) == 1 and widths[0] <= pulse_max_s:
            return "elevator_pulse"
        return "other"
    if role == "aileron":
        return "bank_to_bank" if len(p) == 3 and alternating else "other"
    if role == "rudder":
        if len(p) == 2 and alternating and p[1].t0 - p[0].t1 <= 0.5 * widths.max():
            if widths.max() / max(widths.min(), 1e-9) <= 1.0 + 2.0 * tolerance:
                return "rudder_doublet"
        return "other"
    return "other"


def turns(t: np.ndarray, phi: np.ndarray, aileron_active: np.ndarray, phi_min: float = 0.26,
          min_s: float = 10.0) -> list[Activity]:
    """Sustained banked flight: smoothed |phi| > phi_min for >= min_s with the aileron mostly
    quiet (aileron_active: bool per sample, True inside aileron pulses)."""
    dt = float(np.median(np.diff(t)))
    banked = np.abs(smooth(phi, dt, 1.0)) > phi_min
    out = []
    for i0, i1 in runs(banked):
        if (i1 - i0) * dt >= min_s and aileron_active[i0:i1].mean() < 0.3:
            out.append(Activity("phi", float(t[i0]), float(t[i1 - 1]), kind="turn"))
    return out


def stall_approaches(t: np.ndarray, alpha: np.ndarray, v_tas: np.ndarray, warning: np.ndarray | None = None,
                     rise: float = 0.07, min_s: float = 10.0) -> list[Activity]:
    """Slow decelerations to high alpha (see module doc)."""
    dt = float(np.median(np.diff(t)))
    a = smooth(alpha, dt, 2.0)
    v = smooth(v_tas, dt, 2.0)
    climbing = (np.gradient(a, dt) > 0.2 * rise / min_s) & (np.gradient(v, dt) < 0.0)
    found = []
    for i0, i1 in runs(climbing):
        if (i1 - i0) * dt >= min_s and a[i1 - 1] - a[i0] >= rise:
            found.append((i0, i1))
    if warning is not None:
        for i0, i1 in runs(warning > 0.5):
            j0 = max(0, i0 - int(min_s / dt))
            if not any(a0 <= i0 <= a1 for a0, a1 in found):
                found.append((j0, i1))
    return [Activity("alpha", float(t[i0]), float(t[i1 - 1]), kind="stall_approach") for i0, i1 in sorted(found)]
