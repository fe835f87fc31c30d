"""The one HTML report of a workspace: every stage's results that exist there, read from the
stages' artefacts (never recomputed), on one self-contained page (figures embedded as base64
PNG, a few lines of inline JavaScript that sort the tables, no network).

Sections: the stage table, data quality (ingest), sensor errors with their sigmas and the
compatibility per flight (calibrate), the manoeuvre table (trim), per fit the estimates with
every sigma column, the fit per output and the correlations (point-identify), the global model
(multipoint-identify), the increments (increment-identify) and the diagnosis (the body of
diagnose's own report.html). Every column names its unit in brackets ([1]: dimensionless; a
`unit` column where it differs by row); angles and rates are shown in deg and deg/s, everything
else in SI as the artefacts hold it.

`page(ws) -> str`; `write(ws, path=None) -> Path` (default WORK/report.html).
"""

from __future__ import annotations

import base64
import html as H
import json
import math
import re
from pathlib import Path
from typing import Any

from ..calibrate.compat import current_keys
from ..common import channels
from ..errors import TsidError
from ..workspace import atomic_write_text

NAME = "report.html"
IN = "in unit"  # a column in the unit its row names
SIGMAS = ("std", "std_corrected", "std_input", "std_total", "std_calibration", "std_total_cal")
SORT_JS = """
document.querySelectorAll('table').forEach(function (t) {
  t.querySelectorAll('th').forEach(function (th, k) {
    th.title = 'sort'; th.style.cursor = 'pointer';
    th.addEventListener('click', function () {
      var body = t.tBodies[0], up = th.dataset.dir !== 'up';
      var key = function (r) { var c = r.cells[k]; if (!c) return null; var v = c.dataset.v;
        if (v !== undefined) return parseFloat(v); var s = c.textContent.trim();
        return s === '' ? null : (isNaN(Number(s)) ? s : Number(s)); };
      var rows = Array.prototype.slice.call(body.rows).sort(function (a, b) {
        var x = key(a), y = key(b);
        if (x === null || y === null) return (x === null) - (y === null);
        var c = (typeof x === 'number' && typeof y === 'number') ? x - y : String(x).localeCompare(String(y));
        return up ? c : -c; });
      rows.forEach(function (r) { body.appendChild(r); });
      th.dataset.dir = up ? 'up' : 'down';
    });
  });
});
document.body.dataset.sortable = 'ready';
"""
STYLE = ("body{font-family:sans-serif;max-width:72em;margin:1.5em auto;padding:0 1em;font-size:14px;color:#222}"
         "table{border-collapse:collapse;margin:0.4em 0 1em}td,th{border:1px solid #ccc;padding:2px 6px;"
         "font-size:12px}td.n{text-align:right;font-variant-numeric:tabular-nums}th{background:#eee}"
         "caption{text-align:left;font-weight:bold;padding:2px 0}img{max-width:100%}"
         "figure{margin:0.5em 0 1.2em}figcaption{font-size:12px;color:#555}nav a{margin-right:1em}"
         ".warn{color:#a60}.fail{color:#b00;font-weight:bold}details{margin:0.4em 0}"
         "section.diagnose h1{font-size:1.2em}")


def page(ws) -> str:
    """The whole report of workspace `ws` (a Workspace) as HTML text."""
    ran = _order(ws, ws.stages())
    if not ran:
        raise TsidError(f"{ws.root}: no stage has run in this workspace, nothing to report (tsid status shows it)")
    parts = [f"<h1>tsid report: {H.escape(str(ws.root))}</h1>", _overview(ws, ran),
             "<nav>" + "".join(f"<a href='#{s}'>{s}</a>" for s in ran if s in SECTIONS) + "</nav>"]
    for s in ran:
        if s in SECTIONS:
            parts.append(f"<section id='{s}' class='{s}'><h2>{s}</h2>{SECTIONS[s](ws)}</section>")
    return ("<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>tsid report</title>"
            f"<style>{STYLE}</style></head><body>" + "\n".join(parts) + f"<script>{SORT_JS}</script></body></html>\n")


def write(ws, path: Path | None = None) -> Path:
    """Write the report (default WORK/report.html) and return its path."""
    path = Path(path) if path is not None else ws.root / NAME
    text = page(ws)
    try:
        atomic_write_text(path, text)
    except OSError as err:
        raise TsidError(f"{path}: cannot write the report ({err.strerror or err})") from err
    return path


def _order(ws, names: list[str]) -> list[str]:
    """The stages in the order they ran (their manifests' start times)."""
    return sorted(names, key=lambda s: str((ws.read_manifest(s) or {}).get("started", "")))


# ---- building blocks -------------------------------------------------------------------------

def _num(v: Any, fmt: str = "{:.6g}", k: float = 1.0) -> tuple[str, str | None]:
    """(text, sort key) of a number; blanks for None and NaN."""
    if v is None or isinstance(v, str):
        return ("" if v is None else v), None
    try:
        x = float(v) * k
    except (TypeError, ValueError):
        return str(v), None
    if not math.isfinite(x):
        return "", None
    return fmt.format(x), repr(x)


class Markup(str):
    """A table cell that is HTML of ours (a highlighted word), inserted as it is; every other
    text is escaped, whatever it starts with (flight and parameter names come from users' files)."""


def table(columns: list[tuple[str, str]], rows: list[list[Any]], caption: str = "") -> str:
    """An HTML table: columns (header, unit: '' none shown, '1' dimensionless), rows of cells
    (numbers are formatted with 6 significant digits unless given as (value, fmt) or text;
    `Markup` cells are inserted unescaped)."""
    head = "".join(f"<th>{H.escape(c)}{f' [{H.escape(u)}]' if u else ''}</th>" for c, u in columns)
    body = []
    for row in rows:
        cells = []
        for c in row:
            fmt = "{:.6g}"
            if isinstance(c, tuple):
                c, fmt = c
            if isinstance(c, bool) or c is None or isinstance(c, str):
                text = "" if c is None else ("yes" if c is True else "no" if c is False else c)
                cells.append(f"<td>{text if isinstance(c, Markup) else H.escape(text)}</td>")
            else:
                text, key = _num(c, fmt)
                cells.append(f"<td class='n' data-v='{key}'>{text}</td>" if key else f"<td class='n'>{text}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    cap = f"<caption>{H.escape(caption)}</caption>" if caption else ""
    return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def figure(path: Path, caption: str) -> str:
    """An embedded PNG with its caption."""
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (f"<figure><img alt='{H.escape(caption)}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{H.escape(caption)}</figcaption></figure>")


def figures_of(ws, stage: str) -> list[Path]:
    """The PNG figures a stage's manifest lists, in its order."""
    manifest = ws.read_manifest(stage) or {}
    names = [o["path"] for o in manifest.get("outputs", []) if str(o.get("path", "")).endswith(".png")]
    return [ws.stage_dir(stage) / n for n in names
            if (ws.stage_dir(stage) / n).is_file()]


def _figures(paths: list[Path], what: str, folded: bool = False) -> str:
    """The figures under a summary line that folds them; folded: only the first shown at first,
    the others under a second fold."""
    if not paths:
        return ""
    first, rest = (paths[:1], paths[1:]) if folded else (paths, [])
    more = (f"<details><summary>the other {len(rest)}</summary>" + "".join(figure(p, p.stem) for p in rest)
            + "</details>") if rest else ""
    return (f"<details open><summary>{what} ({len(paths)})</summary>" + "".join(figure(p, p.stem) for p in first)
            + more + "</details>")


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise TsidError(f"{path}: unreadable ({err}); rerun the stage with --force") from err


def _parquet(path: Path):
    import pandas as pd

    try:
        return pd.read_parquet(path)
    except (OSError, ValueError) as err:
        raise TsidError(f"{path}: unreadable ({err}); rerun the stage with --force") from err


def _units(path: Path) -> dict[str, str]:
    """Column -> unit from a Parquet file's field metadata."""
    import pyarrow.parquet as pq

    return {f.name: (f.metadata or {}).get(b"unit", b"").decode() for f in pq.read_schema(path)}


def _shown(unit: str) -> tuple[float, str]:
    """Factor and unit a quantity in `unit` is shown in: angles deg, rates deg/s, the rest as is."""
    return channels.shown(unit)


def _rec(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


# ---- sections --------------------------------------------------------------------------------

def _overview(ws, ran: list[str]) -> str:
    rows = []
    for s in ran:
        m = ws.read_manifest(s) or {}
        warn = len(m.get("warnings", []))
        rows.append([s, m.get("outcome", ""), m.get("finished", ""), (m.get("wall_seconds"), "{:.1f}"), warn,
                     m.get("tsid_version", "")])
    pipe = ws.read_record() or {}
    said = f"<p>pipeline {H.escape(str(pipe.get('pipeline', '')))}</p>" if pipe.get("pipeline") else ""
    return said + table([("stage", ""), ("outcome", ""), ("finished", "UTC"), ("wall time", "s"),
                         ("warnings", "1"), ("tsid", "")], rows, "stages")


def section_ingest(ws) -> str:
    folder = ws.stage_dir("ingest")
    flights = _json(folder / "flights.json")
    quality = _json(folder / "quality.json").get("flights", {})
    rows, found = [], []
    for f in flights:
        q = quality.get(f["flight"], {})
        rate = q.get("sample_rate_hz", {})
        rows.append([f["flight"], f["rows"], (f["t1"] - f["t0"], "{:.2f}"), rate.get("declared"),
                     (f["sample_rate_hz"], "{:.6g}"), len(q.get("channels", {})), len(q.get("findings", [])),
                     len(q.get("skipped", [])), len(q.get("repairs", []))])
        found += [[f["flight"], x.get("severity", ""), x.get("check", ""), x.get("channel", ""), x.get("t"),
                   x.get("line", ""), x.get("message", "")] for x in q.get("findings", [])]
    out = table([("flight", ""), ("rows", "1"), ("duration", "s"), ("rate declared", "Hz"), ("rate measured", "Hz"),
                 ("channels", "1"), ("findings", "1"), ("skipped", "1"), ("repairs", "1")], rows,
                "data quality per flight")
    if found:
        out += table([("flight", ""), ("severity", ""), ("check", ""), ("channel", ""), ("t", "s"), ("where", ""),
                      ("finding", "")], found, "findings")
    return out


def _error_rows(errors: list[dict], who: str = "") -> list[list]:
    return [[*([who] if who else []), e["name"], e.get("channel", ""), e.get("kind", ""), (e["value"], "{:.6g}"),
             (e.get("std"), "{:.3g}"), (e.get("std_corrected"), "{:.3g}"), (e.get("std_total"), "{:.3g}"),
             e.get("unit", "")] for e in errors if e.get("estimated")]


ERROR_COLUMNS = [("error", ""), ("channel", ""), ("kind", ""), ("value", IN), ("std", IN),
                 ("std_corrected", IN), ("std_total", IN), ("unit", "")]


def section_calibrate(ws) -> str:
    rep = current_keys(_json(ws.stage_dir("calibrate") / "compatibility.json"))
    flights = rep.get("flights", {})
    state = "converged" if rep.get("converged", True) else "<span class=fail>NOT converged</span>"
    out = [f"<p>mode {H.escape(str(rep.get('mode', '')))}; {state}; std: Cramer-Rao, std_corrected: for colored "
           "residuals, "
           "std_total: with the input noise (docs/calibrate.md)</p>"]
    if rep.get("errors"):
        out.append(table(ERROR_COLUMNS, _error_rows(rep["errors"]), "sensor errors (pooled over the campaign)"))
    else:
        rows = [r for flight, f in flights.items() for r in _error_rows(f.get("errors", []), flight)]
        out.append(table([("flight", ""), *ERROR_COLUMNS], rows, "sensor errors per flight"))
    seg = [[flight, e["name"], r["segment"], (r["t0"], "{:.1f}"), (r["t1"], "{:.1f}"), (r["value"], "{:.6g}"),
            (r.get("std_total"), "{:.3g}"), e.get("unit", ""), r.get("identifiable")]
           for flight, f in flights.items() for e in f.get("segment_errors", []) for r in e["segments"]]
    if seg:
        out.append(table([("flight", ""), ("error", ""), ("segment", ""), ("t0", "s"), ("t1", "s"), ("value", IN),
                          ("std_total", IN), ("unit", ""), ("identifiable", "")], seg, "per-segment sensor errors"))
    names = list(next(iter(flights.values()), {}).get("residual_rms", {}))
    shown = {n: _shown(channels.unit(n)) for n in names}
    rows = [[flight, f.get("source", ""), "pass" if f.get("pass") else Markup("<span class=fail>fail</span>"),
             *[(_rec(f["residual_rms"].get(n)) * shown[n][0] if _rec(f["residual_rms"].get(n)) is not None else None,
                "{:.3g}") for n in names]] for flight, f in flights.items()]
    out.append(table([("flight", ""), ("errors", ""), ("result", ""), *[(f"rms {n}", shown[n][1]) for n in names]],
                     rows, "compatibility per flight: residual RMS of the reconstruction"))
    winds = [[flight, *((v, "{:.2f}") for v in f["wind"]["mean"]), *((v, "{:.2f}") for v in f["wind"]["variation_rms"])]
             for flight, f in flights.items() if f.get("wind")]
    if winds:
        out.append(table([("flight", ""), *((f"wind {c}", "m/s") for c in ("north", "east", "down")),
                          *((f"variation {c}", "m/s") for c in ("north", "east", "down"))], winds,
                         "fitted wind per flight: mean, and RMS of its variation within the segments (turbulence)"))
    shown = figures_of(ws, "calibrate")
    out.append(_figures(shown, "measured against reconstructed, per flight", folded=len(shown) > 6))
    return "".join(out)


TRIM_COLUMNS = ("flight", "segment", "kind", "t0", "t1", "duration", "channel", "h", "v_tas", "mach", "qbar",
                "alpha_trim", "mass", "xcg_mac", "flap_deg", "dsb", "gear", "ramp", "load_state")


def segment_table(path: Path, caption: str) -> str:
    """A segment table (trim's or the one point-identify used) with its units from the metadata."""
    df = _parquet(path)
    units = _units(path)
    cols = [c for c in TRIM_COLUMNS if c in df.columns]
    shown = {c: _shown(units.get(c, "")) for c in cols}
    fmt = {"t0": "{:.2f}", "t1": "{:.2f}", "duration": "{:.2f}", "h": "{:.0f}", "v_tas": "{:.1f}", "mach": "{:.3f}",
           "qbar": "{:.0f}", "alpha_trim": "{:.2f}", "mass": "{:.0f}", "xcg_mac": "{:.1f}", "flap_deg": "{:g}",
           "dsb": "{:.2f}", "gear": "{:.2f}", "ramp": "{:.2f}"}
    rows = [[(_rec(r[c]) * shown[c][0], fmt[c]) if c in fmt and _rec(r[c]) is not None else _rec(r[c]) for c in cols]
            for r in df.to_dict("records")]
    return table([(c, shown[c][1]) for c in cols], rows, caption)


def section_trim(ws) -> str:
    path = ws.stage_dir("trim") / "segments.parquet"
    df = _parquet(path)
    kinds = df.groupby("kind")["flight"].agg(["count", "nunique"]).reset_index()
    out = table([("kind", ""), ("segments", "1"), ("flights", "1")], kinds.values.tolist(), "manoeuvres found")
    return out + segment_table(path, f"manoeuvre table ({len(df)} segments)")


def section_point_identify(ws) -> str:
    folder = ws.stage_dir("point-identify")
    doc = _json(folder / "summary.json")
    est = _parquet(folder / "estimates.parquet")
    fits = _parquet(folder / "fits.parquet")
    corr = _parquet(folder / "correlation.parquet")
    out = ["<p>std: Cramer-Rao; std_corrected: for colored residuals; std_input: from the input noise; "
           "std_total: both; std_calibration, std_total_cal: with the sensor errors' uncertainty; "
           "bias_input: the input noise's bias removed from value (input_bias = \"simex\") "
           "(docs/estimation.md)</p>"]
    for fit in doc["fits"]:
        label = fit["fit"]
        state = ("converged" if fit.get("converged") else "<span class=fail>NOT converged</span>")
        out.append(f"<h3 id='fit-{H.escape(label)}'>{H.escape(label)}</h3><p>{state} in {fit.get('iterations')} "
                   f"iterations, det R {_num(fit.get('det_r'), '{:.5g}')[0]}; segments "
                   f"{H.escape(', '.join(map(str, fit.get('segments', []))))}</p>")
        for w in fit.get("warnings", []):
            out.append(f"<p class=warn>{H.escape(str(w))}</p>")
        params = [{k: _rec(v) for k, v in r.items()} for r in est[est["fit"] == label].to_dict("records")]
        if params:
            out.append(_condition(params[0]))
        ref = any(p.get("reference") is not None for p in params)
        pulled = any(p.get("bias_input") is not None for p in params)      # input_bias = "simex"
        rows = [[p["parameter"], p.get("kind", ""), (p["value"], "{:.6g}"), *[(p.get(s), "{:.3g}") for s in SIGMAS],
                 *([(p.get("bias_input"), "{:+.3g}")] if pulled else []),
                 (p.get("rel_std"), "{:.3g}"), p.get("unit") or "1", p.get("free"), p.get("flags") or "",
                 *([(p.get("reference"), "{:.6g}"), (p.get("deviation_sigma"), "{:+.2f}")] if ref else [])]
                for p in params]
        out.append(table([("parameter", ""), ("kind", ""), ("value", IN), *[(s, IN) for s in SIGMAS],
                          *([("bias_input (removed)", IN)] if pulled else []),
                          ("rel_std", "1"), ("unit", ""), ("free", ""), ("flags", ""),
                          *([("reference", IN), ("deviation", "std_total")] if ref else [])], rows, "estimates"))
        mine = fits[fits["fit"] == label]
        rows = []
        for r in mine.to_dict("records"):
            k, u = _shown(channels.unit(r["output"]))
            rows.append([r["segment"], r["output"], r["n"], (_rec(r["rms"]) * k if _rec(r["rms"]) is not None else None,
                                                            "{:.4g}"), u or "1", (r["theil"], "{:.3g}")])
        out.append(table([("segment", ""), ("output", ""), ("samples", "1"), ("rms", IN), ("unit", ""),
                          ("Theil", "1")], rows, "fit per output and segment"))
        out.append(_correlations(corr[corr["fit"] == label]))
        mine = re.compile("|".join(re.escape(_file_name(f"{label}_{seg}")) + r"(-\d+)?\.png"
                                   for seg in fit.get("segments", [])) or "$^")
        out.append(_figures([p for p in figures_of(ws, "point-identify") if mine.fullmatch(p.name)],
                            "measured against model, with the residuals"))
    return "".join(out)


CONDITION = (("h", "h", "m", 1.0, "{:.0f}"), ("v_tas", "V", "m/s", 1.0, "{:.1f}"), ("mach", "Mach", "1", 1.0, "{:.3f}"),
             ("alpha_trim", "alpha_trim", "deg", 180 / math.pi, "{:.2f}"), ("mass", "mass", "kg", 1.0, "{:.0f}"),
             ("xcg_mac", "c.g.", "% MAC", 1.0, "{:.1f}"), ("flap_deg", "flap", "deg", 1.0, "{:g}"))


def condition_text(row: dict) -> str:
    """A fit's flight condition in words from an estimates.parquet row (None or NaN left out):
    'h 2443 m, V 108.9 m/s, Mach 0.329, alpha_trim 2.12 deg, ...'."""
    row = {k: _rec(v) for k, v in row.items()}
    parts = [f"{label} {fmt.format(row[key] * k)}" + ("" if unit == "1" else f" {unit}")
             for key, label, unit, k, fmt in CONDITION if row.get(key) is not None]
    parts += [f"{key} {100 * row[key]:.0f} %" for key in ("dsb", "gear", "ramp") if row.get(key)]
    parts += [f"load {row['load_state']}"] if row.get("load_state") not in (None, "", "none") else []
    return ", ".join(parts)


def _condition(row: dict) -> str:
    text = condition_text(row)
    return f"<p>flight condition (mean over the fit's segments): {H.escape(text)}</p>" if text else ""


def _file_name(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label)


def _correlations(rows) -> str:
    """The correlation matrix of a fit's free parameters; |r| >= 0.9 in bold."""
    names = list(dict.fromkeys([*rows["parameter"], *rows["other"]]))
    if not names:
        return ""
    at = {(a, b): c for a, b, c in zip(rows["parameter"], rows["other"], rows["corr"], strict=True)}
    body = []
    for a in names:
        cells = []
        for b in names:
            c = 1.0 if a == b else at.get((a, b), at.get((b, a)))
            text, key = _num(c, "{:+.2f}")
            strong = c is not None and a != b and abs(c) >= 0.9
            cells.append(f"<td class='n' data-v='{key}'>{'<b>' + text + '</b>' if strong else text}</td>")
        body.append(f"<tr><td>{H.escape(a)}</td>{''.join(cells)}</tr>")
    head = "<th>parameter</th>" + "".join(f"<th>{H.escape(n)} [1]</th>" for n in names)
    return (f"<details><summary>correlations of the free parameters ({len(names)}; |r| &ge; 0.9 bold)</summary>"
            f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></details>")


def section_multipoint_identify(ws) -> str:
    folder = ws.stage_dir("multipoint-identify")
    doc = _json(folder / "summary.json")
    out = [f"<p>{'converged' if doc.get('converged') else '<span class=fail>NOT converged</span>'} in "
           f"{doc.get('iterations')} iterations, det R {_num(doc.get('det_r'), '{:.5g}')[0]}; "
           f"{len(doc.get('segments', []))} segments, {doc.get('samples')} samples, "
           f"{doc.get('model_parameters')} model parameters; database {H.escape(str(folder / 'database.toml'))}</p>"]
    est = _parquet(folder / "estimates.parquet")
    sig = [s for s in SIGMAS if s in est.columns]
    rows = [[r["parameter"], r.get("kind", ""), (r["value"], "{:.6g}"), *[(r.get(s), "{:.3g}") for s in sig],
             r.get("unit") or "1", r.get("free")] for r in est.to_dict("records")]
    out.append(table([("parameter", ""), ("kind", ""), ("value", IN), *[(s, IN) for s in sig], ("unit", ""),
                      ("free", "")], rows, "global model"))
    if (folder / "conditions.parquet").is_file():
        c = _parquet(folder / "conditions.parquet")
        deg = 180 / math.pi
        rows = [[r["fit"], r["derivative"], (r["alpha"] * deg, "{:.2f}"), (r["mach"], "{:.3f}"), (r["h"], "{:.0f}"),
                 (r["v_tas"], "{:.1f}"), (r["point"], "{:.4g}"), (r["point_std"], "{:.2g}"), (r["global"], "{:.4g}"),
                 (r["global_std"], "{:.2g}"), (r["deviation_sigma"], "{:+.2f}")] for r in c.to_dict("records")]
        out.append(table([("fit", ""), ("derivative", ""), ("alpha", "deg"), ("Mach", "1"), ("h", "m"), ("V", "m/s"),
                          ("point", IN), ("point std", IN), ("global", IN), ("global std", IN),
                          ("deviation", "std")], rows, "local derivatives against the global model"))
    out.append(_figures(figures_of(ws, "multipoint-identify"), "derivatives against the flight condition"))
    return "".join(out)


def section_increment_identify(ws) -> str:
    folder = ws.stage_dir("increment-identify")
    inc = _parquet(folder / "increments.parquet")
    ev = _parquet(folder / "evidence.parquet")
    sig = [s for s in ("std", "std_corrected", "std_base", "std_calibration", "std_total") if s in inc.columns]
    rows = [[r["group"], r["effect"], r["parameter"], (r["value"], "{:.5g}"), *[(r.get(s), "{:.2g}") for s in sig],
             r.get("unit") or "1", r.get("free"), r.get("description", "")] for r in inc.to_dict("records")]
    out = [table([("group", ""), ("effect", ""), ("parameter", ""), ("value", IN), *[(s, IN) for s in sig],
                  ("unit", ""), ("free", ""), ("description", "")], rows, "increments (basic model held fixed)")]
    rows = [[r["group"], r["effect"], r["df"], (r["lr_corrected"], "{:.3g}"), (r["p_lr"], "{:.2g}"),
             (r["wald"], "{:.3g}"), (r["p_wald"], "{:.2g}"), r["significant"], (100 * r["share_closed"], "{:.0f}")]
            for r in ev.to_dict("records")]
    out.append(table([("group", ""), ("effect", ""), ("df", "1"), ("LR (corrected)", "1"), ("p LR", "1"),
                      ("Wald", "1"), ("p Wald", "1"), ("significant", ""), ("excess closed", "%")], rows, "evidence"))
    out.append(f"<p>database with the increments: {H.escape(str(folder / 'database.toml'))}</p>")
    out.append(_figures(figures_of(ws, "increment-identify"), "neglecting and accounting for each increment"))
    return "".join(out)


def section_diagnose(ws) -> str:
    """The body of diagnose's own report.html (its figures are embedded there already)."""
    path = ws.stage_dir("diagnose") / "report.html"
    if not path.is_file():
        return "<p>diagnose wrote no report.html</p>"
    text = path.read_text(encoding="utf-8")
    body = re.search(r"<body>(.*)</body>", text, re.S)
    return f"<p>also on its own: {H.escape(str(path))}</p>" + (body.group(1) if body else "")


SECTIONS = {"ingest": section_ingest, "calibrate": section_calibrate, "trim": section_trim,
            "point-identify": section_point_identify, "multipoint-identify": section_multipoint_identify,
            "increment-identify": section_increment_identify, "diagnose": section_diagnose}
