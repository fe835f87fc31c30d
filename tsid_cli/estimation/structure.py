"""Structure bias made visible: do the fit's windows agree on the estimates?

A model that carries everything in the data gives the same parameters on every part of it, up to
noise. Structure it cannot carry (an effect of alpha or speed over the manoeuvres' range, a
missing term) pulls each part its own way, and no sigma computed from the residuals says so. The
check: each window w (every segment of a fit with several, else the two halves of its one
segment) takes one Gauss-Newton step from the whole fit's estimate on its own samples,

    theta_w - theta = M_w^+ sum_w S^T R^-1 e,

and a free parameter is flagged `structure` when some window moves it by more than Z_LIMIT sigmas
of that difference (Var(theta_w - theta) = C_w - C, C the colored-residual covariances of the
window's and the whole fit's estimates) and the move changes some output by more than REL_FLOOR
of its variation over the window (rms of S_j move_j against the rms of the output about its
mean): a parameter near zero, e.g. a skew, is not flagged for a move that changes nothing.

Input: the model, its prepared data and the `problem.Fit`. Output: `Structure` with the windows,
the moves [W, P] (parameter units), their z values and the flagged parameter names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import stats

Z_LIMIT = 4.0        # sigmas of the window-minus-whole difference (a white-noise fit: 6e-5 per test)
REL_FLOOR = 1e-3     # and a move that changes an output by 0.1 % of its variation: below it nothing matters


@dataclass
class Structure:
    windows: list[str]
    move: np.ndarray             # [W, P] theta_w - theta
    z: np.ndarray                # [W, P] move / its sigma (NaN: not resolved in the window)
    flagged: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def windows_of(data) -> list[tuple[str, np.ndarray]]:
    """(label, mask [S, N]) of each window: the segments, or the two halves of a lone segment."""
    mask = np.asarray(data.mask, bool)
    S = mask.shape[0]
    if S >= 2:
        out = []
        for s in range(S):
            m = np.zeros_like(mask)
            m[s] = mask[s]
            out.append((str(data.names[s]), m))
        return out
    idx = np.flatnonzero(mask[0])
    half = idx[: len(idx) // 2], idx[len(idx) // 2:]
    out = []
    for label, part in zip(("first half", "second half"), half, strict=True):
        m = np.zeros_like(mask)
        m[0, part] = True
        out.append((f"{data.names[0]} {label}", m))
    return out


def structure_check(model, data, fit) -> Structure:
    """Window-by-window moves of the estimate and the parameters they flag (module doc)."""
    from .inputnoise import fit_sensitivities

    r = fit.result
    idx = np.flatnonzero(r.free)
    n_par = len(r.names)
    wins = windows_of(data)
    move = np.full((len(wins), n_par), np.nan)
    z = np.full((len(wins), n_par), np.nan)
    effect = np.full((len(wins), n_par), np.nan)
    if not len(idx):
        return Structure([w for w, _ in wins], move, z)
    sens = fit_sensitivities(model, data, fit, fit.options.rel_step)
    if sens is None:
        return Structure([w for w, _ in wins], move, z, warnings=["structure check: a parameter perturbation "
                                                                  "diverges at the estimate; not done"])
    e = np.where(np.asarray(data.mask)[..., None], r.residuals, 0.0)
    c_all = r.cov_corrected[np.ix_(idx, idx)] if r.cov_corrected is not None else r.cov[np.ix_(idx, idx)]
    var_all = np.diag(np.nan_to_num(c_all))
    for k, (_, m) in enumerate(wins):
        wk = sens * (m[..., None] / r.r)[..., None]
        info = np.einsum("snyi,snyj->ij", wk, sens)
        seen = np.abs(info).sum(axis=1) > 0
        if not seen.any():
            continue
        sub = info[np.ix_(seen, seen)]
        inv = np.linalg.pinv(sub, rcond=1e-12, hermitian=True)
        g = np.einsum("snyi,sny->i", wk, e)[seen]
        d = inv @ g
        q = stats.colored_info(wk[..., seen], np.where(m[..., None], e, 0.0), m, colored=r.colored)
        c_w = inv @ q @ inv
        var_d = np.diag(c_w) - var_all[seen]
        cols = idx[seen]
        move[k, cols] = d
        zk = np.where(m[..., None], np.nan_to_num(data.z), np.nan)
        spread = np.sqrt(np.nanmean((zk - np.nanmean(zk, axis=(0, 1)))**2, axis=(0, 1)))       # [ny]
        shift = np.sqrt((np.where(m[..., None, None], sens[..., seen], 0.0) ** 2).sum(axis=(0, 1))
                        / max(int(m.sum()), 1)) * np.abs(d)[None]                            # [ny, n]
        with np.errstate(invalid="ignore", divide="ignore"):
            effect[k, cols] = np.nanmax(shift / spread[:, None], axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            z[k, cols] = np.where(var_d > 0, np.abs(d) / np.sqrt(np.where(var_d > 0, var_d, 1.0)), np.nan)
    with np.errstate(invalid="ignore"):
        big = (z > Z_LIMIT) & (effect > REL_FLOOR)
    kinds = np.array(fit.kinds)
    flagged = [r.names[j] for j in idx if big[:, j].any() and kinds[j] == "model"]
    warnings = []
    for j in idx:
        if r.names[j] in flagged:
            k = int(np.nanargmax(np.where(big[:, j], z[:, j], -np.inf)))
            warnings.append(f"parameter {r.names[j]}: window {wins[k][0]} moves it by {move[k, j]:+.4g} "
                            f"({z[k, j]:.1f} sigma): structure the model does not carry biases it (flag "
                            "'structure'; its sigmas do not cover that)")
    return Structure([w for w, _ in wins], move, z, flagged, warnings)
