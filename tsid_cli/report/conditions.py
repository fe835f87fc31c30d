"""Derivatives against the flight condition, in the style of the seed paper's Fig. 2: point
estimates with their sigma bars over alpha (deg) and Mach, the global model's line over them
(its local derivatives along a level-flight speed sweep) and its value at each point's own
condition (open markers). Input: arrays per point and per line sample; output: a PNG file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import DEG, save


def derivative_figure(path: Path, name: str, alpha: np.ndarray, mach: np.ndarray, value: np.ndarray,
                      sigma: np.ndarray, at_point: np.ndarray | None, line_alpha: np.ndarray | None,
                      line_mach: np.ndarray | None, line: np.ndarray | None, title: str = "") -> None:
    """Two panels (over alpha in deg, over Mach) of one derivative: point estimates +- sigma
    (alpha rad, mach, value, sigma [n]); the global model at the points (at_point [n]) and along
    a sweep (line_alpha rad, line_mach, line [m]); None leaves a part out."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, sharey=True, figsize=(8.0, 3.2))
    for ax, x, lx, k, label in ((axes[0], alpha, line_alpha, DEG, "alpha [deg]"),
                                (axes[1], mach, line_mach, 1.0, "Mach")):
        ax.errorbar(np.asarray(x) * k, value, yerr=sigma, fmt="o", color="black", ms=4, capsize=3,
                    lw=0.9, label="point estimates")
        if at_point is not None:
            ax.plot(np.asarray(x) * k, at_point, "s", mfc="none", color="tab:red", ms=6, label="global model")
        if line is not None and lx is not None:
            order = np.argsort(lx)
            ax.plot(np.asarray(lx)[order] * k, np.asarray(line)[order], color="tab:red", lw=1.1,
                    label="global model, level flight")
        ax.set_xlabel(label, fontsize=8)
        ax.grid(True, lw=0.3, alpha=0.6)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel(name, fontsize=8)
    axes[0].legend(fontsize=7, frameon=False)
    save(fig, path, title)
