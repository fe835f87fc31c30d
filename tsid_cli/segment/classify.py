"""Manoeuvre kinds from the shape of the input activity (and, for turns and stall approaches,
from the response).

- elevator: 4 alternating pulses with widths near 3:2:1:1 -> elevator_3211; one pulse no longer
  than `pulse_max_s` -> elevator_pulse;
- aileron: 3 alternating pulses (bank one way, the other way, back) -> bank_to_bank;
- rudder: 2 alternating adjacent pulses of similar width -> rudder_doublet;
- power lever or thrust activity -> thrust_input; speed-brake, gear, ramp-door moves ->
  speed_brake, gear, ramp_door; load release -> load_drop;
- `turns`: |phi| above `phi_min` (rad) for at least `min_s` with the aileron near trim -> turn,
  from the roll-in to the roll-out aileron activity;
- `stall_approaches`: alpha rising by at least `rise` (rad) at a steady rate over at least
  `min_s` while the speed falls (by 5 %), or the stall-warning discrete -> stall_approach, from the
  elevator's departure from trim (`onset`) to the end of the recovery push;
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


def onset(t: np.ndarray, y: np.ndarray, near: float) -> float:
    """Time (s) a signal leaves its steady level for good around `near` (s): its level and noise
    from the 6 s ending 2 s before `near`, the first crossing after near - 4 s of 6 noise sigmas
    (at least 0.05 % of the level's scale) that holds for 1 s, extrapolated back to the level
    along the local slope (by at most 2 s)."""
    dt = float(np.median(np.diff(t)))
    ys = smooth(y, dt, 0.2)
    pre = (t >= near - 8.0) & (t < near - 2.0)
    if pre.sum() < 10:
        pre = t < near
    level = float(np.median(ys[pre]))
    post = (t >= near + 3.0) & (t <= near + 6.0)
    sign = 1.0 if not post.any() or np.median(ys[post]) >= level else -1.0
    dev = sign * (ys - level)
    noise = 1.4826 * float(np.median(np.abs(y[pre] - np.median(y[pre])))) if pre.sum() >= 10 else 0.0
    over = dev > max(6.0 * noise, 5e-4 * max(abs(level), 1.0))
    hold = max(1, int(round(1.0 / dt)))
    for i0, i1 in runs(over & (t >= near - 4.0)):
        if i1 - i0 >= hold or i1 == t.size:
            slope = sign * np.gradient(smooth(y, dt, 0.3), dt)[i0]
            back = dev[i0] / slope if slope > 0 else 0.0
            return float(t[i0] - min(back, 2.0))
    return float(near)


def turns(t: np.ndarray, phi: np.ndarray, aileron_active: np.ndarray, phi_min: float = 0.26,
          min_s: float = 10.0, aileron: list[Activity] | None = None, level: float = 0.035) -> list[Activity]:
    """Sustained banked flight: smoothed |phi| > phi_min (rad) for >= min_s with the aileron
    mostly quiet (aileron_active: bool per sample, True inside aileron pulses). The turn runs
    from roll-in to roll-out: from the start of the aileron activity that rolls in to the end of
    the one that rolls out (without them: where phi leaves and regains level flight, `onset`
    around the last and first times |phi| < `level`). `change`: the median bank of the run (rad)."""
    dt = float(np.median(np.diff(t)))
    phs = np.abs(smooth(phi, dt, 1.0))
    banked = phs > phi_min
    flat = np.abs(smooth(phi, dt, 0.5)) < level
    out = []
    for i0, i1 in runs(banked):
        if (i1 - i0) * dt < min_s or aileron_active[i0:i1].mean() >= 0.3:
            continue
        before = np.flatnonzero(flat[:i0])
        after = np.flatnonzero(flat[i1:])
        ta = float(t[before[-1]]) if before.size else float(t[0])
        tb = float(t[i1 + after[0]]) if after.size else float(t[-1])
        rin = [a for a in aileron or [] if a.t1 >= ta - 1.0 and a.t0 <= t[i0]]
        rout = [a for a in aileron or [] if a.t0 <= tb + 1.0 and a.t1 >= t[i1 - 1]]
        t0 = min((a.t0 for a in rin), default=None)
        t1 = max((a.t1 for a in rout), default=None)
        if t0 is None:
            t0 = onset(t, phi, ta)
        if t1 is None:
            t1 = -onset(-t[::-1], phi[::-1], -tb)
        out.append(Activity("phi", t0, t1, change=float(np.median(phi[i0:i1])), kind="turn"))
    return out


def stall_approaches(t: np.ndarray, alpha: np.ndarray, v_tas: np.ndarray, de: np.ndarray | None = None,
                     warning: np.ndarray | None = None, rise: float = 0.07, min_s: float = 10.0) -> list[Activity]:
    """Slow decelerations to high alpha: alpha (averaged over 5 s) rising faster than
    0.1 rise / min_s (rad/s) for at least min_s (gaps below 3 s bridged, so that doublets on the
    way do not cut it), its peak (1 s average) at least `rise` (rad) above the level before, while
    the speed falls by 5 % or more and the pilot pulls (elevator, when given, trailing edge up by
    0.3 rise or more over the run: not a deceleration flown stick-fixed); or the stall-warning
    discrete. The approach starts where the pilot starts to pull (the elevator's departure from
    trim, else alpha's: `onset`) and ends when his recovery push is complete (the first maximum
    of the elevator after the alpha peak, where its first rise of 0.5 s or more ends; else the
    alpha peak). `change`: the alpha rise (rad)."""
    dt = float(np.median(np.diff(t)))
    a = smooth(alpha, dt, 5.0)
    v = smooth(v_tas, dt, 5.0)
    climbing = np.gradient(a, dt) > 0.1 * rise / min_s
    merged: list[list[int]] = []
    for i0, i1 in runs(climbing):
        if merged and (i0 - merged[-1][1]) * dt <= 3.0:
            merged[-1][1] = i1
        else:
            merged.append([i0, i1])
    a1s = smooth(alpha, dt, 1.0)
    k3 = int(round(3.0 / dt))
    found = [(i0, i1) for i0, i1 in merged if (i1 - i0) * dt >= min_s
             and a1s[i0:i1 + k3].max() - np.median(a1s[max(0, i0 - k3):i0 + 1]) >= rise
             and v[i1 - 1] - v[i0] <= -0.05 * abs(v[i0])
             and (de is None or _pulled(de, i0, i1, k3, 0.3 * rise))]
    if warning is not None:
        for i0, i1 in runs(warning > 0.5):
            j0 = max(0, i0 - int(min_s / dt))
            if not any(a0 <= i0 <= a1 for a0, a1 in found):
                found.append((j0, i1))
    out = []
    ref = de if de is not None else alpha
    for i0, i1 in sorted(found):
        t0 = onset(t, ref, float(t[i0]))
        near = (t >= t[i1 - 1] - 3.0) & (t <= t[i1 - 1] + 6.0)
        k = int(np.flatnonzero(near)[np.argmax(a1s[near])])
        t1 = float(t[k])
        if de is not None:                  # the push: the first rise of the elevator lasting 0.5 s
            j = max(0, k - int(round(1.0 / dt)))
            d = smooth(de, dt, 0.5)[j: k + int(round(10.0 / dt))]
            push = [r for r in runs(np.diff(d) > 0.0) if (r[1] - r[0]) * dt >= 0.5]
            if push:
                t1 = float(t[j + push[0][1]])
        peak = float(a1s[i0:i1 + k3].max() - np.median(a1s[max(0, i0 - k3):i0 + 1]))
        out.append(Activity("alpha", t0, t1, change=peak, kind="stall_approach"))
    return out


def _pulled(de: np.ndarray, i0: int, i1: int, k: int, by: float) -> bool:
    """Elevator (rad) over the last k samples of [i0, i1) at least `by` below its level in the
    k samples before i0 (trailing edge up: the pilot pulls)."""
    return bool(np.median(de[max(i0, i1 - k):i1]) - np.median(de[max(0, i0 - k):i0 + 1]) <= -by)
