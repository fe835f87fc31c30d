"""Per-segment sensor errors of a compatibility fit, and whether each segment resolves them.

`segment_errors(res, data, even, weak_ratio)` lists, per error estimated once per reconstruction
segment, each segment's value and sigmas with its time span (s) and an `identifiable` flag: a
segment does not resolve an error when its std_total exceeds `weak_ratio` times `even_share`,
the sigma every segment would have if the fit's information were shared evenly.
"""

from __future__ import annotations

import numpy as np

from .fitting import Compatibility, number
from .reconstruction import FprData

WEAK_RATIO = 3.0


def segment_errors(res: Compatibility, data: FprData, even: dict[str, float] | None = None,
                   weak_ratio: float = WEAK_RATIO) -> dict[str, dict]:
    """Per-segment sensor errors of a fit over `data`: name -> {"std_even", "segments"}, one
    segment entry each with its time span t0, t1 and the mean time t_mid of its fitted samples
    (s), value, std, std_corrected, std_total and `identifiable`.

    std_even is the sigma every segment would have if the information (std_total^-2) were
    shared evenly among the segments of this fit, or the given one (a pooled fit's, for the
    flights checked against it). A segment does not resolve an error when the fit has no
    sensitivity to it there (no finite sigma) or when its std_total exceeds weak_ratio times
    std_even: it carries less than 1 / weak_ratio^2 of a typical segment's information (no
    excitation)."""
    seg = data.names or [str(s) for s in range(data.segments)]
    at = {p.name: i for i, p in enumerate(res.params)}
    out = {}
    for name in res.per_segment:
        idx = np.array([at[f"{name}_{n}"] for n in seg])
        total = res.std_total[idx]
        ref = even_share(total) if even is None else even[name]
        ok = np.isfinite(total) & (total > 0) & (total <= weak_ratio * ref)
        rows = []
        for s in range(data.segments):
            t = data.t[s][data.mask[s]]
            i = idx[s]
            rows.append({"segment": seg[s], "t0": float(t[0]), "t1": float(t[-1]), "t_mid": float(t.mean()),
                         "value": float(res.value[i]), "std": number(res.std[i]),
                         "std_corrected": number(res.std_corrected[i]), "std_total": number(total[s]),
                         "identifiable": bool(ok[s])})
        out[name] = {"std_even": number(ref), "segments": rows}
    return out


def even_share(sigma: np.ndarray) -> float:
    """sqrt(S / sum sigma^-2) over segments' sigmas [S] (a segment without a finite sigma adds no
    information): each segment's sigma if the information were shared evenly; inf without any."""
    ok = np.isfinite(sigma) & (sigma > 0)
    return float(np.sqrt(sigma.size / np.sum(1.0 / sigma[ok] ** 2))) if ok.any() else float("inf")
