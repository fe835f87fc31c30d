"""Manoeuvres cut from a flight by input activity.

Controls (surfaces in rad, power lever or thrust): the deviation from a running-median baseline
(the trim value) is split into **pulses** by hysteresis thresholds: a run of one sign above the
low threshold that is beyond the high threshold for at least the shortest pulse width in all.
Pulses of one control are **grouped** into a manoeuvre when the gap between them is short
compared with the previous pulse (gap <= max(join_abs_s, join_rel * width)), their amplitudes
are alike (ratio <= amp_ratio) and no pilot event mark falls between them.
Configuration channels (speed brake, gear, ramp door; fractions 0..1) give **moves**: runs where
the smoothed position changes faster than a rate threshold, kept when the total change is large
enough, and widened to where the position (averaged over 0.6 s) leaves its mean level of the
`level_s` before and reaches that of the `level_s` after, within four noise sigmas.
Discretes (load release) give rising **edges**.
Times in s; thresholds in the channel's SI unit. All functions are pure numpy on 1-D arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Pulse:
    """One same-sign excursion of a control from its baseline: samples [i0, i1), times (s),
    sign (+1/-1) and peak deviation (SI, signed)."""

    i0: int
    i1: int
    t0: float
    t1: float
    sign: int
    peak: float

    @property
    def width(self) -> float:
        return self.t1 - self.t0


@dataclass
class Activity:
    """A manoeuvre's input activity on one channel: its pulses (controls) or move (configuration),
    t0..t1 (s) of the input itself, and what the classifier decided."""

    channel: str
    t0: float
    t1: float
    pulses: list[Pulse] = field(default_factory=list)
    change: float = 0.0          # configuration moves: position after minus before (fraction)
    before: float = 0.0
    after: float = 0.0
    kind: str = "other"


def baseline(x: np.ndarray, dt: float, window_s: float = 60.0) -> np.ndarray:
    """Running median over about `window_s` (trim value of a control), computed on a decimated
    copy and interpolated back."""
    from scipy.ndimage import median_filter

    n = x.size
    step = max(1, int(round(0.2 / dt)))
    xs = x[::step]
    size = max(3, int(round(window_s / (dt * step))) | 1)
    med = median_filter(xs, size=min(size, xs.size | 1), mode="nearest")
    return np.interp(np.arange(n), np.arange(0, n, step)[: med.size], med)


def noise_level(dev: np.ndarray, cut: float) -> float:
    """Robust standard deviation of a deviation signal away from its large excursions."""
    d = dev[np.abs(dev) < cut]
    if d.size < 10:
        d = dev
    return float(1.4826 * np.median(np.abs(d - np.median(d))))


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[i0, i1) index ranges where mask is True."""
    m = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def pulses(t: np.ndarray, dev: np.ndarray, high: float, low: float, min_s: float = 0.2,
           bridge_s: float = 0.3, amp_ratio: float = 2.0, events: np.ndarray | None = None) -> list[Pulse]:
    """Pulses of a deviation signal by hysteresis: runs of one sign beyond `low` reaching `high`.

    Same-sign runs closer than `bridge_s` are joined (noise dips inside one step) unless their
    peaks differ by more than `amp_ratio` or a pilot event mark (times in s) lies between them;
    pulses shorter than `min_s`, or beyond `high` for less than `min_s` in all, are dropped (an
    input is held beyond the threshold: a noise peak on a slow drift of the trim is not one)."""
    events = np.array([]) if events is None else events
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    out: list[Pulse] = []
    for sign in (1, -1):
        s = sign * dev
        for i0, i1 in runs(s > low):
            if s[i0:i1].max() >= high:
                out.append(Pulse(i0, i1, float(t[i0]), float(t[i1 - 1] + dt), sign, float(sign * s[i0:i1].max())))
    out.sort(key=lambda p: p.i0)
    joined: list[Pulse] = []
    for p in out:
        q = joined[-1] if joined else None
        if q is not None and q.sign == p.sign and p.t0 - q.t1 <= bridge_s \
                and max(abs(p.peak), abs(q.peak)) <= amp_ratio * min(abs(p.peak), abs(q.peak)) \
                and not np.any((events > q.t1 - 0.1) & (events <= p.t0 + 0.3)):
            peak = q.peak if abs(q.peak) >= abs(p.peak) else p.peak
            joined[-1] = Pulse(q.i0, p.i1, q.t0, p.t1, q.sign, peak)
        else:
            joined.append(p)
    return [p for p in joined if p.width >= min_s
            and np.count_nonzero(p.sign * dev[p.i0:p.i1] >= high) * dt >= min_s - 1e-9]


def group(channel: str, found: list[Pulse], events: np.ndarray, join_rel: float = 2.2,
          join_abs_s: float = 0.6, amp_ratio: float = 2.0) -> list[Activity]:
    """Pulses of one control grouped into manoeuvres (see module doc); events: pilot event-mark
    times (s), each starting a new manoeuvre."""
    groups: list[list[Pulse]] = []
    for p in found:
        if groups:
            q = groups[-1][-1]
            gap = p.t0 - q.t1
            ratio = max(abs(p.peak), abs(q.peak)) / max(min(abs(p.peak), abs(q.peak)), 1e-12)
            marked = bool(np.any((events > q.t1 - 0.05) & (events <= p.t0 + 0.3)))
            if gap <= max(join_abs_s, join_rel * q.width) and ratio <= amp_ratio and not marked:
                groups[-1].append(p)
                continue
        groups.append([p])
    return [Activity(channel, g[0].t0, g[-1].t1, pulses=g) for g in groups]


def moves(t: np.ndarray, x: np.ndarray, channel: str, rate: float = 0.02, min_change: float = 0.05,
          smooth_s: float = 0.5, bridge_s: float = 1.0, settle: float = 0.0, level_s: float = 2.0) -> list[Activity]:
    """Moves of a configuration channel (fraction 0..1): smoothed |dx/dt| > rate (1/s) for a
    run whose total change is at least min_change; the move starts and ends where the smoothed
    position is within max(4 noise sigmas, settle * |change|) of its levels before and after."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    k = max(1, int(round(smooth_s / dt)))
    xs = _smooth(x, k)
    moving = np.abs(np.gradient(xs, dt)) > rate
    spans = runs(moving)
    merged: list[list[int]] = []
    for i0, i1 in spans:
        if merged and (i0 - merged[-1][1]) * dt <= bridge_s:
            merged[-1][1] = i1
        else:
            merged.append([i0, i1])
    k2 = max(1, int(round(0.6 / dt)))
    x2 = _smooth(x, k2)
    out = []
    for i0, i1 in merged:
        a, b = max(i0 - k, 0), min(i1 + k, x.size - 1)
        pre = x2[max(a - int(level_s / dt), 0): a + 1]
        post = x2[b: b + int(level_s / dt) + 1]
        before, after = float(np.mean(pre)), float(np.mean(post))
        if abs(after - before) < min_change:
            continue
        tol0 = max(4.0 * _spread(pre), settle * abs(after - before), 1e-4)
        tol1 = max(4.0 * _spread(post), settle * abs(after - before), 1e-4)
        near0 = np.flatnonzero(np.abs(x2[: i0 + 1] - before) <= tol0)
        near1 = np.flatnonzero(np.abs(x2[i1 - 1:] - after) <= tol1)
        j0 = int(near0[-1]) if near0.size else i0
        j1 = i1 - 1 + int(near1[0]) if near1.size else i1 - 1
        out.append(Activity(channel, float(t[j0]), float(t[j1]), change=after - before, before=before, after=after))
    return out


def _spread(x: np.ndarray) -> float:
    """Robust standard deviation (0 for fewer than 3 values)."""
    if x.size < 3:
        return 0.0
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def steps(t: np.ndarray, x: np.ndarray, channel: str, high: float, hold_s: float = 10.0,
          rate: float = 0.02) -> list[Activity]:
    """Step inputs of a control: an isolated fast level change (smoothed |dx/dt| > rate, SI/s) of
    at least `high`, with no other change of the control within `hold_s` before or after it."""
    found = moves(t, x, channel, rate=rate, min_change=high, settle=0.1, level_s=0.5)
    out = []
    for i, m in enumerate(found):
        prev = found[i - 1].t1 if i > 0 else -np.inf
        nxt = found[i + 1].t0 if i + 1 < len(found) else np.inf
        if m.t0 - prev >= hold_s and nxt - m.t1 >= hold_s:
            out.append(m)
    return out


def piecewise_baseline(x: np.ndarray, t: np.ndarray, cuts: list[Activity], window_s: float) -> np.ndarray:
    """`baseline` computed separately between step inputs (so a step does not leak into it)."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    out = np.empty_like(x, dtype=float)
    bounds = [0] + [int(np.searchsorted(t, c.t1)) for c in cuts] + [x.size]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if b > a:
            out[a:b] = baseline(x[a:b], dt, window_s) if b - a > 2 else x[a:b]
    return out


def edges(t: np.ndarray, x: np.ndarray, level: float = 0.5) -> np.ndarray:
    """Times (s) where a discrete rises through `level`."""
    on = x > level
    return t[1:][on[1:] & ~on[:-1]]


def _smooth(x: np.ndarray, k: int) -> np.ndarray:
    """Centred moving average over k samples (edges shortened)."""
    if k <= 1:
        return x.astype(float)
    c = np.concatenate([[0.0], np.cumsum(x, dtype=float)])
    n = x.size
    i = np.arange(n)
    lo = np.clip(i - k // 2, 0, n)
    hi = np.clip(i + k - k // 2, 0, n)
    return (c[hi] - c[lo]) / (hi - lo)


def smooth(x: np.ndarray, dt: float, window_s: float) -> np.ndarray:
    """Centred moving average over about window_s (s)."""
    return _smooth(x, max(1, int(round(window_s / dt))))
