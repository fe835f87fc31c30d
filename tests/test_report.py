"""`tsid report`: the one HTML page of a workspace. Its numbers are the artefacts' (read, not
recomputed), every numeric column names its unit, figures are embedded; in a real headless
Chromium the page loads with no console message, its tables sort, and a screenshot shows the
figures. The browser tests skip, saying so, where no Chromium is installed (.ci/run installs it
where apt can).
"""

from __future__ import annotations

import html
import json
import math
import re
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest
from conftest import PIPELINES, TRANSALL, sample_log, tsid

from tsid_cli.report import page
from tsid_cli.workspace import Workspace

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
BROWSER = next((shutil.which(b) for b in BROWSERS if shutil.which(b)), None)
needs_browser = pytest.mark.skipif(BROWSER is None, reason="no headless Chromium installed (apt-get install "
                                                           "chromium); the HTML report is not checked in a browser")


@pytest.fixture(scope="module")
def tc3(tmp_path_factory):
    """The ATTAS test case 3 workspace (ingest, point-identify) as `tsid run` leaves it."""
    work = tmp_path_factory.mktemp("tc3") / "w"
    rc = tsid("run", PIPELINES / "attas-tc3", "--work", work)
    assert rc.returncode == 0, rc.stderr
    assert f"report: {work / 'report.html'}" in rc.stdout
    return work


@pytest.fixture(scope="module")
def trimmed(tmp_path_factory):
    """One Transall log ingested and trimmed (no calibration: fast)."""
    root = tmp_path_factory.mktemp("trimmed")
    shutil.copy(TRANSALL / "channels.toml", root / "channels.toml")
    (root / "pipeline.toml").write_text(
        f'name = "t"\nstages = ["ingest", "trim"]\nlogs = ["{sample_log("sysid_h08_v190_f00_cg28").as_posix()}"]\n'
        '[ingest]\nchannels = "channels.toml"\n', encoding="utf-8")
    rc = tsid("run", root, "--work", root / "w")
    assert rc.returncode == 0, rc.stderr
    return root / "w"


def tables(text: str) -> list[tuple[list[str], list[list[tuple[str, str | None]]]]]:
    """(headers, rows of (cell text, data-v)) of every table on the page."""
    out = []
    for t in re.findall(r"<table>(.*?)</table>", text, re.S):
        heads = [html.unescape(re.sub("<[^>]+>", "", h)) for h in re.findall(r"<th>(.*?)</th>", t, re.S)]
        rows = []
        for r in re.findall(r"<tr>(.*?)</tr>", t.split("<tbody>", 1)[-1], re.S):
            cells = re.findall(r"<td([^>]*)>(.*?)</td>", r, re.S)
            rows.append([(html.unescape(re.sub("<[^>]+>", "", c)),
                          (re.search(r"data-v='([^']*)'", a) or [None, None])[1]) for a, c in cells])
        out.append((heads, rows))
    return out


def test_every_numeric_column_names_its_unit(tc3, trimmed):
    for work in (tc3, trimmed):
        text = (work / "report.html").read_text(encoding="utf-8")
        found = tables(text)
        assert found
        for heads, rows in found:
            for k, h in enumerate(heads):
                numeric = [r[k][1] for r in rows if k < len(r) and r[k][1] is not None]
                if numeric and not h.startswith("parameter"):
                    assert re.search(r"\[[^\]]+\]$", h), f"{work.name}: column '{h}' has numbers and no unit"


def test_estimates_on_the_page_are_the_parquet_values(tc3):
    text = (tc3 / "report.html").read_text(encoding="utf-8")
    est = pd.read_parquet(tc3 / "point-identify" / "estimates.parquet")
    heads, rows = next(t for t in tables(text) if t[0][:2] == ["parameter", "kind"])
    col = {h.split(" [")[0]: k for k, h in enumerate(heads)}
    assert {"std", "std_corrected", "std_input", "std_total", "std_calibration", "std_total_cal"} <= set(col)
    assert [r[0][0] for r in rows] == list(est["parameter"])
    for r, (_, e) in zip(rows, est.iterrows(), strict=True):
        assert float(r[col["value"]][1]) == e["value"]
        assert float(r[col["std_total"]][1]) == e["std_total"]
        assert r[col["unit"]][0] == e["unit"]
    fig = json.loads((tc3 / "point-identify" / "manifest.json").read_text())
    pngs = [o for o in fig["outputs"] if o["path"].endswith(".png")]
    assert len(pngs) == 2 and text.count("<img ") == len(pngs)
    assert "correlations of the free parameters (12;" in text


def test_trim_table_shows_the_segments_with_their_units(trimmed):
    text = (trimmed / "report.html").read_text(encoding="utf-8")
    seg = pd.read_parquet(trimmed / "trim" / "segments.parquet")
    heads, rows = next(t for t in tables(text) if t[0][:2] == ["flight", "segment"])
    assert "alpha_trim [deg]" in heads and "h [m]" in heads and "t0 [s]" in heads and "mach [1]" in heads
    assert len(rows) == len(seg) > 0
    for col, k in (("h [m]", 1.0), ("alpha_trim [deg]", 180 / math.pi), ("mass [kg]", 1.0)):
        shown = [np.nan if r[heads.index(col)][1] is None else float(r[heads.index(col)][1]) for r in rows]
        assert np.allclose(shown, seg[col.split(" ")[0]] * k, rtol=1e-12, equal_nan=True), col
    counts = next(t for t in tables(text) if t[0] == ["kind", "segments [1]", "flights [1]"])
    assert sum(int(r[1][0]) for r in counts[1]) == len(seg)


def test_report_command_writes_where_told_and_refuses_an_empty_workspace(tc3, tmp_path):
    rc = tsid("report", "--work", tc3, "--out", tmp_path / "r.html")
    assert rc.returncode == 0 and (tmp_path / "r.html").stat().st_size > 10_000
    rc = tsid("report", "--work", tmp_path / "none")
    assert rc.returncode == 2 and "no stage has run" in rc.stderr and not (tmp_path / "none").exists()


def chromium(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([BROWSER, "--headless", "--disable-gpu", "--no-sandbox", "--no-first-run",
                           "--enable-logging=stderr", "--v=0", *args], capture_output=True, text=True, timeout=120)


def console_lines(stderr: str) -> list[str]:
    return [x for x in stderr.splitlines() if ":CONSOLE" in x]


def loads_with_figures(page_path, shot):
    """The page loads in Chromium with no console message, its script runs to the end, and a
    1200 x 3000 screenshot has coloured pixels (the figures' red and blue lines; text is grey)."""
    rc = chromium("--dump-dom", page_path.as_uri())
    assert rc.returncode == 0, rc.stderr[-2000:]
    assert console_lines(rc.stderr) == []
    assert 'data-sortable="ready"' in rc.stdout
    chromium(f"--screenshot={shot}", "--window-size=1200,3000", "--hide-scrollbars", page_path.as_uri())
    import matplotlib.image as mpimg

    rgb = mpimg.imread(shot)[..., :3]
    assert rgb.shape[:2] == (3000, 1200)
    colour = (rgb.max(axis=2) - rgb.min(axis=2)) > 0.3
    rows = np.flatnonzero(colour.sum(axis=1) > 0)
    assert colour.sum() > 2000 and rows.size > 200, "no figure drawn in the screenshot"  # the links: ~15 rows


@needs_browser
def test_page_loads_in_chromium_without_console_messages(tc3, tmp_path):
    loads_with_figures(tc3 / "report.html", tmp_path / "shot.png")


@pytest.mark.slow
@needs_browser
def test_the_demo_report_loads_in_chromium(tmp_path):
    """`make demo`'s run (the whole Transall pipeline, about 10 min on 2 cores) and its report."""
    rc = tsid("run", TRANSALL, "--work", tmp_path / "w")
    assert rc.returncode == 0, rc.stderr[-2000:]
    page_path = tmp_path / "w" / "report.html"
    assert f"report: {page_path}" in rc.stdout
    text = page_path.read_text(encoding="utf-8")
    for stage in ("ingest", "calibrate", "trim", "point-identify", "multipoint-identify", "increment-identify"):
        assert f"<section id='{stage}'" in text
    loads_with_figures(page_path, tmp_path / "shot.png")


@needs_browser
def test_a_header_click_sorts_numbers_as_numbers(tmp_path):
    t = page.table([("name", ""), ("x", "m")], [["a", 10.0], ["b", -2.0], ["c", 3.0], ["d", None]])
    doc = (f"<!DOCTYPE html><html><body>{t}<script>{page.SORT_JS}"
           "document.querySelectorAll('th')[1].click();</script></body></html>")
    (tmp_path / "t.html").write_text(doc, encoding="utf-8")
    rc = chromium("--dump-dom", (tmp_path / "t.html").as_uri())
    assert console_lines(rc.stderr) == []
    names = re.findall(r"<tr><td>(\w)</td>", rc.stdout)
    assert names[:3] == ["b", "c", "a"], rc.stdout


@needs_browser
def test_numbers_written_as_text_sort_as_numbers_too(tmp_path):
    """Tables of diagnose's report (embedded as it wrote them) carry no sort key: '10' after '9'."""
    doc = ("<!DOCTYPE html><html><body><table><thead><tr><th>n</th><th>x</th></tr></thead><tbody>"
           "<tr><td>a</td><td>10</td></tr><tr><td>b</td><td>9</td></tr><tr><td>c</td><td>-1e-3</td></tr>"
           f"</tbody></table><script>{page.SORT_JS}document.querySelectorAll('th')[1].click();</script></body></html>")
    (tmp_path / "t.html").write_text(doc, encoding="utf-8")
    rc = chromium("--dump-dom", (tmp_path / "t.html").as_uri())
    assert console_lines(rc.stderr) == []
    assert re.findall(r"<tr><td>(\w)</td>", rc.stdout) == ["c", "b", "a"], rc.stdout


def test_a_missing_number_is_blank_not_nan():
    text = page.table([("x", "m")], [[math.nan], [None], [1.5]])
    assert "nan" not in text.split("<tbody>")[1].lower() and len(re.findall(r"<td[^>]*></td>", text)) == 2


def test_compatibility_sigma_keys_of_an_older_file_are_read():
    from tsid_cli.calibrate.compat import current_keys

    old = {"errors": [{"name": "bias_q", "value": 1e-3, "sigma": 1e-5, "sigma_total": 2e-5, "estimated": True}],
           "flights": {"f": {"segment_errors": [{"name": "bias_q", "sigma_even": 3e-5,
                                                 "segments": [{"sigma_corrected": 4e-5}]}]}}}
    new = current_keys(old)
    assert new["errors"][0]["std_total"] == 2e-5 and new["errors"][0]["std"] == 1e-5
    seg = new["flights"]["f"]["segment_errors"][0]
    assert seg["std_even"] == 3e-5 and seg["segments"][0]["std_corrected"] == 4e-5


def test_the_page_needs_a_stage_that_ran(tmp_path):
    from tsid_cli.errors import TsidError

    with pytest.raises(TsidError, match="no stage has run"):
        page.page(Workspace(tmp_path))


def test_text_cells_are_escaped_whatever_they_start_with():
    t = page.table([("flight", "")], [["<script>alert(1)</script>"], [page.Markup("<span class=fail>fail</span>")]])
    assert "<script>" not in t and "&lt;script&gt;" in t
    assert "<span class=fail>fail</span>" in t
