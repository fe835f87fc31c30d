"""Residual figure of a flight-path reconstruction (matplotlib Agg, PNG).

One row per reconstructed output: measured (solid) and reconstructed (dashed) on the left, the
residual on the right, with the residual RMS and the pass threshold in the title. Angles are
drawn in deg, speeds in m/s, altitude in m. Input: time t [S, N] s, measured z and model y
[S, N, ny], mask [S, N], output names, RMS and threshold per output (SI).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ANGLES = {"alpha", "beta", "phi", "theta", "psi"}


def residual_figure(path: Path, title: str, t: np.ndarray, z: np.ndarray, y: np.ndarray, mask: np.ndarray,
                    outputs: tuple[str, ...], rms: dict[str, float], limit: dict[str, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ny = len(outputs)
    fig, ax = plt.subplots(ny, 2, figsize=(13, 1.7 * ny + 0.8), sharex=True, squeeze=False)
    for j, name in enumerate(outputs):
        f, unit = (np.rad2deg(1.0), "deg") if name in ANGLES else (1.0, "m" if name == "h" else "m/s")
        for s in range(t.shape[0]):
            m = mask[s]
            ax[j, 0].plot(t[s, m], f * z[s, m, j], "k-", lw=0.6)
            ax[j, 0].plot(t[s, m], f * y[s, m, j], "r--", lw=0.8)
            ax[j, 1].plot(t[s, m], f * (z[s, m, j] - y[s, m, j]), "b-", lw=0.5)
        ax[j, 0].set_ylabel(f"{name} [{unit}]")
        lim = limit.get(name)
        ax[j, 1].set_title(f"residual RMS {f * rms[name]:.3g} {unit}" + (f" (limit {f * lim:.3g})" if lim else ""),
                           fontsize=8)
        if lim:
            for sign in (-1, 1):
                ax[j, 1].axhline(sign * f * lim, color="grey", lw=0.5, ls=":")
    ax[-1, 0].set_xlabel("t [s]")
    ax[-1, 1].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90, format="png")
    plt.close(fig)
