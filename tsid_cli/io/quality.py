"""Data-quality checks and explicit repairs on canonical SI channels.

Inputs are float64 numpy arrays: time `t` in s and each channel in SI units, one value per
sample. Checks return `Finding`s (severity "warning" or "fatal", the check's name, the channel,
how many samples, the first sample's time in s and 0-based row); the caller turns the row into a
file line and decides what to print or raise. Repairs (`fill_gaps`, `fill_nonfinite`) fill short
holes by linear interpolation (held at the previous value for on/off channels) and return a
record of every hole they filled: channel, t0 and t1 in s, samples.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

HUGE = 1e12  # |value| above this (in SI) is corrupt data, not a measurement
GAP_FACTOR = 1.5  # a step longer than this many nominal steps is a gap
RATE_TOLERANCE = 0.01  # relative declared-vs-measured sample-rate mismatch that is reported


@dataclass
class Finding:
    severity: str  # "warning" | "fatal"
    check: str
    channel: str
    count: int
    t: float | None
    row: int | None
    message: str
    line: str = ""  # "line 57" / "row 57", filled by the caller

    def as_dict(self) -> dict:
        return asdict(self)


def runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of each run of True in a 1-D boolean array."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def time_base(t: np.ndarray) -> list[Finding]:
    """Fatal defects of the time base: non-numeric, duplicate or backward stamps, too short."""
    found = []
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        found.append(Finding("fatal", "time_value", "t", bad.size, None, int(bad[0]),
                             "time stamp is empty or not a number"))
        return found
    if t.size < 2:
        return [Finding("fatal", "time_short", "t", int(t.size), float(t[0]) if t.size else None, 0,
                        f"only {t.size} sample(s); at least 2 are needed")]
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if back.size:
        i = int(back[0])
        found.append(Finding("fatal", "time_backward", "t", back.size, float(t[i + 1]), i + 1,
                             f"time goes backward from {t[i]:.6g} s to {t[i + 1]:.6g} s "
                             f"({back.size} backward step(s))"))
    dup = np.flatnonzero(dt == 0)
    if dup.size:
        i = int(dup[0])
        found.append(Finding("fatal", "time_duplicate", "t", dup.size, float(t[i + 1]), i + 1,
                             f"time stamp {t[i]:.6g} s repeats the previous one ({dup.size} duplicate stamp(s))"))
    return sorted(found, key=lambda f: f.row)


def nominal_step(t: np.ndarray) -> float:
    """Nominal sample interval in s: the median time step."""
    return float(np.median(np.diff(t)))


def gaps(t: np.ndarray, step: float) -> list[Finding]:
    dt = np.diff(t)
    big = np.flatnonzero(dt > GAP_FACTOR * step)
    if not big.size:
        return []
    i = int(big[0])
    missing = int(np.sum(np.round(dt[big] / step) - 1))
    return [Finding("warning", "time_gap", "t", int(big.size), float(t[i]), i + 1,
                    f"{big.size} gap(s) in the time base, {missing} sample(s) missing, longest "
                    f"{dt[big].max():.6g} s, first after t = {t[i]:.6g} s")]


def rate(declared: float | None, measured: float) -> list[Finding]:
    if declared is None or abs(measured - declared) <= RATE_TOLERANCE * declared:
        return []
    return [Finding("warning", "sample_rate", "t", 1, None, None,
                    f"measured sample rate {measured:.6g} Hz differs from the declared {declared:.6g} Hz "
                    f"by {100 * abs(measured / declared - 1):.1f} %")]


def channel(name: str, x: np.ndarray, t: np.ndarray, required: bool, valid: tuple[float, float] | None,
            stuck_min_s: float | None, max_step: float | None = None) -> list[Finding]:
    """Findings for one channel: corrupt (huge) values, NaN/inf runs, stuck runs, out of range.
    `stuck_min_s` None skips the stuck check (configuration and on/off channels); `max_step`
    (s), the largest time step, lets the stuck check skip channels that cannot have a long run."""
    found = []
    lo, hi = x.min(), x.max()  # NaN propagates: finite bounds within +-HUGE mean a clean channel
    if -HUGE <= lo and hi <= HUGE:
        finite, huge = np.ones(x.size, bool), np.empty(0, int)
    else:
        finite = np.isfinite(x)
        huge = np.flatnonzero(finite & (np.abs(x) > HUGE))
    if huge.size:
        i = int(huge[0])
        found.append(Finding("fatal", "huge_value", name, huge.size, float(t[i]), i,
                             f"value {x[i]:.6g} (SI) is beyond +-{HUGE:.0e} (corrupt data)"))
    if not finite.all():
        starts, ends = runs(~finite)
        i = int(starts[0])
        if not finite.any():
            found.append(Finding("fatal" if required else "warning", "all_nonfinite", name, x.size, float(t[0]), 0,
                                 "every value is NaN or infinite" + ("" if required else " (optional channel)")))
        else:
            longest = float(np.max(t[np.minimum(ends, t.size - 1)] - t[starts]))
            found.append(Finding("warning", "nonfinite", name, int(np.count_nonzero(~finite)), float(t[i]), i,
                                 f"{np.count_nonzero(~finite)} NaN/inf value(s) in {starts.size} run(s), "
                                 f"longest {longest:.6g} s, first at t = {t[i]:.6g} s"))
    if stuck_min_s is not None and x.size > 1:
        same = x[1:] == x[:-1]
        # k equal steps span at most k * (largest step): no run search when that is short
        long_enough = max_step is None or np.count_nonzero(same) * max_step > stuck_min_s
        starts, ends = runs(same) if long_enough else (np.empty(0, int), None)
        if starts.size:
            span = t[ends] - t[starts]
            k = int(np.argmax(span))
            if span[k] > stuck_min_s:
                i = int(starts[k])
                found.append(Finding("warning", "stuck", name, int(ends[k] - starts[k] + 1), float(t[i]), i,
                                     f"constant at {x[i]:.6g} for {span[k]:.6g} s from t = {t[i]:.6g} s "
                                     "(stuck sensor?)"))
    if valid is not None:
        out = np.flatnonzero(finite & ((x < valid[0]) | (x > valid[1])))
        if out.size:
            i = int(out[0])
            found.append(Finding("warning", "range", name, out.size, float(t[i]), i,
                                 f"{out.size} value(s) outside the valid range [{valid[0]:.6g}, {valid[1]:.6g}], "
                                 f"seen {np.nanmin(x[out]):.6g} .. {np.nanmax(x[out]):.6g}, first at t = {t[i]:.6g} s"))
    return found


def stats(x: np.ndarray) -> dict[str, float | int | None]:
    """min, max, mean, std over the finite values of one channel, and its NaN/inf count."""
    lo, hi = x.min(), x.max()  # NaN or inf anywhere shows in these: the usual case needs no mask
    if np.isfinite(lo) and np.isfinite(hi):
        return {"min": float(lo), "max": float(hi), "mean": float(x.mean()), "std": float(x.std()),
                "nan_count": 0}
    finite = np.isfinite(x)
    bad = int(x.size - np.count_nonzero(finite))
    if bad == x.size:
        return {"min": None, "max": None, "mean": None, "std": None, "nan_count": bad}
    v = x if bad == 0 else x[finite]
    return {"min": float(v.min()), "max": float(v.max()), "mean": float(v.mean()), "std": float(v.std()),
            "nan_count": bad}


def fill_gaps(t: np.ndarray, columns: dict[str, np.ndarray], step: float, max_gap_s: float,
              hold: set[str]) -> tuple[np.ndarray, dict[str, np.ndarray], list[dict]]:
    """Insert samples into time gaps no longer than `max_gap_s` (s) at an even spacing close to
    the nominal `step`, interpolating every channel; returns new t, columns and repairs."""
    dt = np.diff(t)
    fill = np.flatnonzero((dt > GAP_FACTOR * step) & (dt <= max_gap_s))
    if not fill.size:
        return t, columns, []
    k = np.round(dt[fill] / step).astype(int) - 1
    new_t = np.concatenate([t[i] + dt[i] * np.arange(1, n + 1) / (n + 1) for i, n in zip(fill, k, strict=True)])
    t_out = np.sort(np.concatenate([t, new_t]), kind="stable")
    out = {}
    for name, x in columns.items():
        if name in hold:
            out[name] = x[np.searchsorted(t, t_out, side="right") - 1]
        else:
            out[name] = np.interp(t_out, t, x)
    repairs = [{"channel": "t", "t0": float(t[i]), "t1": float(t[i + 1]), "samples": int(n)}
               for i, n in zip(fill, k, strict=True)]
    return t_out, out, repairs


def fill_nonfinite(name: str, x: np.ndarray, t: np.ndarray, max_gap_s: float,
                   hold: bool) -> tuple[np.ndarray, list[dict]]:
    """Fill interior NaN/inf runs whose span between the good neighbours is at most `max_gap_s`."""
    bad = ~np.isfinite(x)
    if not bad.any() or bad.all():
        return x, []
    starts, ends = runs(bad)
    interior = (starts > 0) & (ends < x.size)
    starts, ends = starts[interior], ends[interior]
    ok = (t[np.minimum(ends, x.size - 1)] - t[np.maximum(starts - 1, 0)]) <= max_gap_s
    starts, ends = starts[ok], ends[ok]
    if not starts.size:
        return x, []
    idx = np.concatenate([np.arange(a, b) for a, b in zip(starts, ends, strict=True)])
    good = np.flatnonzero(~bad)
    y = x.copy()
    if hold:
        y[idx] = x[good[np.searchsorted(good, idx) - 1]]
    else:
        y[idx] = np.interp(t[idx], t[good], x[good])
    repairs = [{"channel": name, "t0": float(t[a]), "t1": float(t[b - 1]), "samples": int(b - a)}
               for a, b in zip(starts, ends, strict=True)]
    return y, repairs
