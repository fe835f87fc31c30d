"""The one figure module (tsid_cli/report/figures.py): no figure has more than MAX_PANELS panels
and none leaves an output or input out; residual panels carry the fit statistics in the shown
unit; no axis writes its numbers as an offset (`+3.999e4`) without a unit.
"""

from __future__ import annotations

import math

import matplotlib.image as mpimg
import numpy as np
import pytest

from tsid_cli.report import figures as F


@pytest.mark.parametrize("n_out, n_in", [(2, 1), (5, 4), (7, 0), (1, 7), (9, 3), (0, 3), (3, 6), (17, 0), (1, 0)])
def test_pages_keep_every_panel_and_at_most_eight_per_figure(n_out, n_in):
    split = F.pages(n_out, n_in)
    assert all(2 * len(o) + len(i) <= F.MAX_PANELS for o, i in split)
    assert sorted(k for o, _ in split for k in o) == list(range(n_out))
    assert set(k for _, i in split for k in i) == set(range(n_in))
    assert len(split) == max(1, -(-(2 * n_out + n_in) // F.MAX_PANELS))     # no more figures than needed
    if n_out and len(split) == -(-n_out // ((F.MAX_PANELS - n_in) // 2 or 1)):   # room for the inputs beside each
        assert all(i == list(range(n_in)) for _, i in split)


def test_statistics_are_written_in_the_shown_unit():
    assert F.stats_text("q", "rad/s", math.radians(0.25), 0.0312) == "RMS 0.25 deg/s, Theil 0.0312"
    assert F.stats_text("alpha", "rad", math.radians(0.05), None, math.radians(0.3)) == "RMS 0.05 deg, limit 0.3 deg"
    assert F.stats_text("v_tas", "m/s", 0.08) == "RMS 0.08 m/s"
    assert F.stats_text("mach", "", 0.001) == "RMS 0.001 1"


def test_a_large_value_is_written_whole_not_as_an_offset():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [39990.0, 39999.5])
    F.style(ax)
    fig.canvas.draw()
    assert ax.yaxis.get_major_formatter().get_offset() == ""
    assert all(t.get_text().replace(",", "").replace("\u2212", "-").lstrip("-").split(".")[0].isdigit()
               for t in ax.get_yticklabels() if t.get_text())
    plt.close(fig)


def test_a_figure_of_outputs_and_inputs_is_drawn_with_its_residuals(tmp_path):
    t = np.linspace(0.0, 10.0, 501)
    z = np.sin(t)
    outs = [("q", "rad/s", z, 0.9 * z), ("alpha", "rad", 0.1 + 0.01 * z, 0.1 + 0.01 * z)]
    ins = [("de", "rad", 0.02 * np.sign(np.sin(2 * t))), ("mass", "kg", 39990.0 + t)]
    path = tmp_path / "f.png"
    F.time_histories(path, t, outs, ins, "test", stats=[{"rms": 0.1, "theil": 0.05}, {"rms": 0.0}])
    img = mpimg.imread(path)
    inches = F.PANEL_IN * (2 * (1 + F.RESIDUAL) + 2 * F.INPUT) + 1.35
    assert img.shape[:2] == (round(inches * F.DPI), round(F.WIDTH_IN * F.DPI))
