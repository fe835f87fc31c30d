"""Time-history figures in the seed paper's style (matplotlib Agg backend, PNG).

One figure per fit and segment: a stack of panels sharing the time axis, one per output
(measured solid, model dashed), then one per input below. Angles (rad) and angular rates (rad/s)
are drawn in degrees and deg/s; everything else in its SI unit. Input: time t[N] s and lists of
(name, unit, values[N]) tuples; output: the PNG file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DEG = 180.0 / np.pi
SHOWN = {"rad": ("deg", DEG), "rad/s": ("deg/s", DEG), "rad/s^2": ("deg/s^2", DEG)}


def display(unit: str) -> tuple[str, float]:
    """Unit shown on a figure and the factor from SI to it."""
    return SHOWN.get(unit, (unit, 1.0))


def break_gaps(t: np.ndarray, *ys: np.ndarray) -> tuple[np.ndarray, ...]:
    """Insert a NaN sample where the time step exceeds 1.5 times the median step, so a line
    plot does not bridge a gap in the record."""
    if len(t) < 3:
        return (t, *ys)
    step = np.diff(t)
    gaps = np.flatnonzero(step > 1.5 * np.median(step)) + 1
    if not len(gaps):
        return (t, *ys)
    mid = 0.5 * (t[gaps - 1] + t[gaps])
    return (np.insert(t, gaps, mid), *(np.insert(np.asarray(y, float), gaps, np.nan) for y in ys))


def time_histories(
    path: Path,
    t: np.ndarray,
    outputs: list[tuple[str, str, np.ndarray, np.ndarray]],
    inputs: list[tuple[str, str, np.ndarray]],
    title: str = "",
) -> None:
    """Write a stacked time-history PNG: outputs (name, unit, measured, model), then inputs."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    rows = len(outputs) + len(inputs)
    fig, axes = plt.subplots(rows, 1, sharex=True, figsize=(7.5, 1.25 * rows + 0.9), squeeze=False)
    axes = axes[:, 0]
    for ax, (name, unit, measured, model) in zip(axes, outputs, strict=False):
        shown, k = display(unit)
        tt, zm, ym = break_gaps(t, measured * k, model * k)
        ax.plot(tt, zm, color="black", lw=0.9, label="flight")
        ax.plot(tt, ym, color="tab:red", lw=1.1, ls="--", label="model")
        ax.set_ylabel(f"{name}\n[{shown}]" if shown else name, fontsize=8)
    for ax, (name, unit, values) in zip(axes[len(outputs):], inputs, strict=False):
        shown, k = display(unit)
        ax.plot(*break_gaps(t, values * k), color="tab:blue", lw=0.9)
        ax.set_ylabel(f"{name}\n[{shown}]" if shown else name, fontsize=8)
    for ax in axes:
        ax.grid(True, lw=0.3, alpha=0.6)
        ax.tick_params(labelsize=7)
    if outputs:
        axes[0].legend(loc="upper right", fontsize=7, frameon=False, ncol=2)
    axes[-1].set_xlabel("time [s]", fontsize=8)
    save(fig, path, title)


def save(fig, path: Path, title: str = "") -> None:
    """Title the figure, lay it out, write it as PNG (110 dpi, its folder made) and close it."""
    import matplotlib.pyplot as plt

    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
