"""Time-history figures in the seed paper's style, one style for every stage (matplotlib Agg, PNG).

A figure is a stack of panels sharing the time axis: per output the flight (solid black) against
the model (dashed red) with its residual (flight minus model) in a lower panel below it, the fit
statistics written there (RMS in the output's unit, Theil's inequality coefficient, the limit
when one applies); then the inputs (blue). At most MAX_PANELS panels per figure: `pages` splits
a longer stack. Angles (rad) and angular rates (rad/s) are drawn in deg and deg/s, everything
else in its SI unit, written on every axis ([1]: dimensionless) and never as an offset
(`+3.999e4`). Input: time t[N] s and lists of (name, unit, values[N]) tuples; output: PNG files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..common.channels import shown as display

DEG = 180.0 / np.pi
MAX_PANELS = 8
RESIDUAL = 0.5          # a residual panel's height, in signal panels
INPUT = 0.8             # an input panel's height, in signal panels
PANEL_IN = 1.15         # a signal panel's height in inches
WIDTH_IN = 7.5
DPI = 110
FLIGHT = {"color": "black", "lw": 0.9}
MODEL = {"color": "tab:red", "lw": 1.1, "ls": "--"}
RESID = {"color": "tab:gray", "lw": 0.7}
INPUTS = {"color": "tab:blue", "lw": 0.9}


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


def pages(n_outputs: int, n_inputs: int, most: int = MAX_PANELS) -> list[tuple[list[int], list[int]]]:
    """(output indices, input indices) per figure, each of at most `most` panels (an output takes
    two: signal and residual). The inputs go on every figure when that takes no more figures
    than filling them in order (outputs, then inputs), which is done otherwise."""
    per = (most - n_inputs) // 2
    if n_outputs and per >= 1 and -(-n_outputs // per) <= -(-(2 * n_outputs + n_inputs) // most):
        return [(list(range(i, min(i + per, n_outputs))), list(range(n_inputs))) for i in range(0, n_outputs, per)]
    out, page, used = [], ([], []), 0
    for kind, k, size in [*((0, k, 2) for k in range(n_outputs)), *((1, k, 1) for k in range(n_inputs))]:
        if used + size > most:
            out.append(page)
            page, used = ([], []), 0
        page[kind].append(k)
        used += size
    return out + [page] if page[0] or page[1] or not out else out


def stats_text(name: str, unit: str, rms: float | None, theil: float | None = None,
               limit: float | None = None) -> str:
    """'RMS 0.0312 deg/s, Theil 0.021, limit 0.1 deg/s' for a residual panel (values SI)."""
    shown, k = _unit(unit)
    parts = [] if rms is None else [f"RMS {k * rms:.3g} {shown}"]
    parts += [] if theil is None else [f"Theil {theil:.3g}"]
    parts += [] if limit is None else [f"limit {k * limit:.3g} {shown}"]
    return ", ".join(parts)


def _unit(unit: str) -> tuple[str, float]:
    k, shown = display(unit)
    return shown or "1", k


def time_histories(
    path: Path,
    t: np.ndarray,
    outputs: list[tuple[str, str, np.ndarray, np.ndarray]],
    inputs: list[tuple[str, str, np.ndarray]],
    title: str = "",
    stats: list[dict] | None = None,
    labels: tuple[str, str] = ("flight", "model"),
) -> None:
    """Write one figure: per output (name, unit, measured, model) its signal and residual panels
    with `stats` (per output: rms, theil, limit, SI; any may be left out), then the inputs
    (name, unit, values). `pages` says how to split a stack longer than MAX_PANELS."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    heights = [h for _ in outputs for h in (1.0, RESIDUAL)] + [INPUT] * len(inputs)
    tall = PANEL_IN * sum(heights) + 1.35
    fig, axes = plt.subplots(len(heights), 1, sharex=True, figsize=(WIDTH_IN, tall), squeeze=False,
                             gridspec_kw={"height_ratios": heights, "hspace": 0.18})
    axes = axes[:, 0]
    for j, (name, unit, measured, model) in enumerate(outputs):
        shown, k = _unit(unit)
        ax, res = axes[2 * j], axes[2 * j + 1]
        tt, zm, ym = break_gaps(t, measured * k, model * k)
        ax.plot(tt, zm, label=labels[0], **FLIGHT)
        ax.plot(tt, ym, label=labels[1], **MODEL)
        ax.set_ylabel(f"{name}\n[{shown}]", fontsize=8)
        res.plot(tt, zm - ym, **RESID)
        res.axhline(0.0, color="black", lw=0.4)
        res.set_ylabel(f"residual\n[{shown}]", fontsize=7)
        s = (stats or [{}] * len(outputs))[j]
        if s.get("limit") is not None:
            for sign in (-1.0, 1.0):
                res.axhline(sign * k * s["limit"], color="tab:orange", lw=0.6, ls=":")
        text = stats_text(name, unit, s.get("rms"), s.get("theil"), s.get("limit"))
        if text:
            res.text(0.005, 0.96, text, transform=res.transAxes, va="top", ha="left", fontsize=7,
                     bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.75, "pad": 1.0})
    for ax, (name, unit, values) in zip(axes[2 * len(outputs):], inputs, strict=True):
        shown, k = _unit(unit)
        ax.plot(*break_gaps(t, values * k), **INPUTS)
        ax.set_ylabel(f"{name}\n[{shown}]", fontsize=8)
    for ax in axes:
        style(ax)
    fig.align_ylabels(axes)
    axes[-1].set_xlabel("time [s]", fontsize=8)
    if outputs:
        handles, names = axes[0].get_legend_handles_labels()
        fig.legend(handles, names, loc="upper right", ncol=2, fontsize=7, frameon=False,
                   bbox_to_anchor=(0.98, 1.0 - 0.42 / tall))
    fig.subplots_adjust(left=0.13, right=0.98, top=1.0 - 0.75 / tall, bottom=0.5 / tall)
    save(fig, path, title, layout=False)


def style(ax) -> None:
    """The one axis style: light grid, small ticks, plain numbers (no offset, no 1e4 factor)."""
    from matplotlib.ticker import MaxNLocator, ScalarFormatter

    ax.grid(True, lw=0.3, alpha=0.6)
    ax.tick_params(labelsize=7)
    plain = ScalarFormatter(useOffset=False)
    plain.set_scientific(False)
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_major_locator(MaxNLocator(4))


def save(fig, path: Path, title: str = "", layout: bool = True) -> None:
    """Title the figure, lay it out (unless the caller did), write it as PNG (DPI, its folder
    made) and close it."""
    import matplotlib.pyplot as plt

    if title:
        fig.suptitle(title, fontsize=9, y=1.0 - 0.12 / fig.get_figheight(), va="top")
    if layout:
        fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    plt.close(fig)
