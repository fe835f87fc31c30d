"""Residual figure of a flight-path reconstruction (matplotlib Agg, PNG).

One row per reconstructed output: measured (solid) and reconstructed (dashed) on the left, the
residual on the right, with the residual RMS and the pass threshold in the title, each channel
in the unit `common.channels.display` shows it in (angles in deg). Input: time t [S, N] s, measured z and model y
[S, N, ny], mask [S, N], output names, RMS and threshold per output (SI). Each line is drawn
with at most about POINTS samples (every k-th valid sample), segments joined by gaps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..common import channels

POINTS = 2500


def residual_figure(path: Path, title: str, t: np.ndarray, z: np.ndarray, y: np.ndarray, mask: np.ndarray,
                    outputs: tuple[str, ...], rms: dict[str, float], limit: dict[str, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    ny = len(outputs)
    fig, ax = plt.subplots(ny, 2, figsize=(13, 1.7 * ny + 0.8), sharex=True, squeeze=False)
    step = max(1, -(-int(mask.sum()) // POINTS))
    keep = [np.flatnonzero(mask[s])[::step] for s in range(t.shape[0])]
    tt = _joined([t[s, k] for s, k in enumerate(keep)])
    for j, name in enumerate(outputs):
        f, unit = channels.display(name)
        zz = f * _joined([z[s, k, j] for s, k in enumerate(keep)])
        yy = f * _joined([y[s, k, j] for s, k in enumerate(keep)])
        ax[j, 0].plot(tt, zz, "k-", lw=0.6)
        ax[j, 0].plot(tt, yy, "r--", lw=0.8)
        ax[j, 1].plot(tt, zz - yy, "b-", lw=0.5)
        ax[j, 0].set_ylabel(f"{name} [{unit}]")
        for a in ax[j]:
            a.yaxis.set_major_locator(MaxNLocator(4))
        lim = limit.get(name)
        ax[j, 1].set_title(f"residual RMS {f * rms[name]:.3g} {unit}" + (f" (limit {f * lim:.3g})" if lim else ""),
                           fontsize=8, y=1.0, pad=3)
        if lim:
            for sign in (-1, 1):
                ax[j, 1].axhline(sign * f * lim, color="grey", lw=0.5, ls=":")
    ax[-1, 0].set_xlabel("t [s]")
    ax[-1, 1].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.07, right=0.99, bottom=0.9 / fig.get_figheight(), top=1.0 - 0.55 / fig.get_figheight(),
                        wspace=0.15, hspace=0.45)
    fig.savefig(path, dpi=90, format="png")
    plt.close(fig)


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    """Segments in one line, separated by NaN (a gap in the plot)."""
    return np.concatenate([np.append(p, np.nan) for p in parts]) if parts else np.empty(0)
