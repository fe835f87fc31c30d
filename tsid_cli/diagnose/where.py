"""Where the model departs: residual windows, configuration events, manoeuvre phases and the
gap per flight condition and configuration.

- `events(flights)`: configuration changes of each flight's record (speed brake, gear, ramp,
  flap, load release and exit): where a channel, smoothed over 0.5 s, crosses the middle between
  its levels before and after (channels that move by at least MOVE_MIN of their unit).
- `windows(series, t, mask, ...)`: for each residual series [S, N, k], the runs where its moving
  mean over `smooth_s` leaves the band median +- `band_sigma` robust sigmas (1.4826 MAD over all
  samples of the series) for at least `min_window_s`, runs closer than `merge_s` joined. Each
  window names its segment, span (s), series, peak, and the events and manoeuvre phases it meets.
- `effect_windows(contribution, t, mask)`: the spans where a candidate's contribution to any
  equation exceeds EFFECT_SHARE of its largest value (equations whose largest contribution is
  below their residual's noise are left out).
- `by_configuration(rows, values)`: mean of per-segment values over segments that share a
  configuration (flap, speed brake, gear, ramp, load state) and condition.
Times in s of the flight's record; residuals in the series' units.
"""

from __future__ import annotations

import numpy as np

CONFIG_CHANNELS = ("dsb", "gear", "ramp", "flap", "load_release", "load_exit")
MOVE_MIN = 0.05           # a configuration channel's change that counts as an event (its unit)
LEVEL_S = 2.0             # s, levels before and after a change
EFFECT_SHARE = 0.1
MAD_SIGMA = 1.4826
EVENT_MARGIN_S = 2.0      # s, an event this close to a window belongs to it


def moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1:
        return x.copy()
    k = np.ones(n) / n
    pad = np.pad(x, (n // 2, n - 1 - n // 2), mode="edge")
    return np.convolve(pad, k, mode="valid")


def events(flights: dict[str, dict], dt: float) -> list[dict]:
    """Configuration events per flight: {flight, t, channel, before, after}."""
    out = []
    for f, rec in flights.items():
        t = np.asarray(rec["t"], float)
        for ch in CONFIG_CHANNELS:
            if ch not in rec:
                continue
            x = moving_mean(np.asarray(rec[ch], float), max(int(round(0.5 / dt)), 1))
            if float(np.max(x) - np.min(x)) < MOVE_MIN:
                continue
            lo, hi = float(np.min(x)), float(np.max(x))
            mid = 0.5 * (lo + hi)
            up = x > mid
            for k in np.flatnonzero(up[1:] != up[:-1]) + 1:
                lvl = int(round(LEVEL_S / dt))
                before = float(np.median(x[max(k - lvl, 0):k]))
                after = float(np.median(x[k:k + lvl]))
                if abs(after - before) >= MOVE_MIN:
                    out.append({"flight": f, "t": float(t[k]), "channel": ch, "before": round(before, 3),
                                "after": round(after, 3)})
    return out


def runs(flag: np.ndarray, t: np.ndarray, min_s: float, merge_s: float) -> list[tuple[int, int]]:
    """Index spans [i, j] (inclusive) where flag holds, joined across gaps < merge_s, kept when
    at least min_s long."""
    idx = np.flatnonzero(flag)
    if not len(idx):
        return []
    spans = []
    start = prev = idx[0]
    for i in idx[1:]:
        if t[i] - t[prev] > merge_s:
            spans.append((start, prev))
            start = i
        prev = i
    spans.append((start, prev))
    return [(a, b) for a, b in spans if t[b] - t[a] >= min_s]


def windows(series: np.ndarray, names: list[str], units: list[str], t: np.ndarray, mask: np.ndarray,
            segments: list[str], flights: list[str], phases: list[dict], evts: list[dict],
            dt: float, band_sigma: float, smooth_s: float, min_s: float, merge_s: float) -> list[dict]:
    """Residual windows (module doc); phases per segment {kind, t_input0, t_input1}."""
    n_s = max(int(round(smooth_s / dt)), 1)
    out = []
    for j, name in enumerate(names):
        sm = np.zeros(mask.shape)
        for s in range(mask.shape[0]):
            m = mask[s]
            sm[s, m] = moving_mean(series[s, m, j], n_s)
        vals = sm[mask]
        if not len(vals):
            continue
        med = float(np.median(vals))
        sig = MAD_SIGMA * float(np.median(np.abs(vals - med)))
        if not sig > 0:
            continue
        for s in range(mask.shape[0]):
            m = mask[s]
            ts = t[s, m]
            dev = sm[s, m] - med
            for a, b in runs(np.abs(dev) > band_sigma * sig, ts, min_s, merge_s):
                k = a + int(np.argmax(np.abs(dev[a:b + 1])))
                t0, t1 = float(ts[a]), float(ts[b])
                near = [e for e in evts if e["flight"] == flights[s]
                        and t0 - EVENT_MARGIN_S <= e["t"] <= t1 + EVENT_MARGIN_S]
                ph = phases[s]
                i0, i1 = ph.get("t_input0"), ph.get("t_input1")
                if i0 is not None and i1 is not None and np.isfinite(i0) and np.isfinite(i1):
                    phase = "input" if (t0 <= i1 and t1 >= i0) else ("free response" if t0 > i1 else "before input")
                else:
                    phase = "steady"
                out.append({"series": name, "unit": units[j], "segment": segments[s], "flight": flights[s],
                            "t0": t0, "t1": t1, "peak": float(dev[k] + med), "band": band_sigma * sig,
                            "level": med, "kind": ph.get("kind", ""), "phase": phase,
                            "events": [f"{e['channel']} {e['before']:g} -> {e['after']:g} at {e['t']:.1f} s"
                                       for e in near]})
    return sorted(out, key=lambda w: (w["flight"], w["t0"], w["series"]))


def effect_windows(contribution: np.ndarray, noise: np.ndarray, t: np.ndarray, mask: np.ndarray,
                   segments: list[str], min_s: float = 0.0, merge_s: float = 1.0) -> tuple[list[dict], np.ndarray]:
    """Spans where a candidate acts (module doc): (windows, flag [S, N])."""
    flag = np.zeros(mask.shape, bool)
    for j in range(contribution.shape[-1]):
        c = np.abs(np.where(mask, contribution[..., j], 0.0))
        top = float(c.max()) if c.size else 0.0
        if top <= max(float(noise[j]), 0.0) or top == 0.0:
            continue
        flag |= c > EFFECT_SHARE * top
    out = []
    for s in range(mask.shape[0]):
        m = mask[s]
        for a, b in runs(flag[s, m], t[s, m], min_s, merge_s):
            out.append({"segment": segments[s], "t0": float(t[s, m][a]), "t1": float(t[s, m][b])})
    return out, flag


def configuration(row: dict) -> str:
    """A segment's configuration in words (flap, and what differs from clean)."""
    parts = [f"flap {row.get('flap_deg', 0):g}"] if row.get("flap_deg") is not None else []
    for key, label in (("dsb", "speed brake"), ("gear", "gear down"), ("ramp", "ramp open")):
        top = max(float(row.get(key) or 0.0), float(row.get(f"{key}_max") or 0.0))
        if top >= 0.02:
            parts.append(f"{label} {100 * top:.0f}%" if key == "dsb" else label)
    if row.get("load_state") not in (None, "", "none"):
        parts.append(f"load {row['load_state']}")
    return ", ".join(parts) or "clean"


def condition(row: dict) -> str:
    h = row.get("h")
    v = row.get("v_tas")
    if h is None or v is None or not (np.isfinite(h) and np.isfinite(v)):
        return ""
    return f"{h / 0.3048 / 1000:.0f} kft, {v / 0.514444:.0f} kt TAS"


def by_configuration(rows: list[dict], values: dict[str, np.ndarray]) -> list[dict]:
    """Mean of each per-segment value [S] over the segments of one configuration and condition."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, r in enumerate(rows):
        groups.setdefault((configuration(r), condition(r)), []).append(i)
    out = []
    for (conf, cond), idx in groups.items():
        out.append({"configuration": conf, "condition": cond, "segments": [rows[i]["segment"] for i in idx],
                    **{k: float(np.mean(v[idx])) for k, v in values.items()}})
    return out
