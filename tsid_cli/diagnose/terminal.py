"""The diagnosis on the terminal: rich tables a flight-test engineer reads top to bottom.

`tables(doc) -> list` of rich renderables from a report.json document: the verdict; where the
model departs (gap per output against the noise floor, equation residuals, windows with their
configuration events); which effect (per step, every candidate tested and why it stands or
falls); how far it shrinks (estimates, gap before and after on fit and holdout segments); the
Part 60 tests. Angles and rates are shown in deg and deg/s.
"""

from __future__ import annotations

import math

from rich import box
from rich.table import Table
from rich.text import Text

DEG = 180.0 / math.pi
ANGLES = {"alpha", "beta", "theta", "phi", "psi"}
RATES = {"p", "q", "r"}
WINDOWS_SHOWN = 12


def _u(output: str, unit: str) -> tuple[str, float]:
    if output in ANGLES:
        return "deg", DEG
    if output in RATES:
        return "deg/s", DEG
    return unit, 1.0


def _g(v, fmt: str = "{:.3g}") -> str:
    return "" if v is None else fmt.format(v)


def _pct(v) -> str:
    return "" if v is None else f"{100 * v:.0f} %"


def _first(n: int) -> str:
    return f"first {WINDOWS_SHOWN} of {n}" if n > WINDOWS_SHOWN else str(n)


def _table(title: str, cols: list[tuple[str, str]], keep: int = 0) -> Table:
    """A table; its first `keep` columns are never wrapped or cut (names)."""
    t = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False)
    for i, (c, j) in enumerate(cols):
        t.add_column(c, justify=j, no_wrap=i < keep)
    return t


def _step(st: dict) -> list:
    """One search step: a table of the candidates re-estimated by output error (with why each
    stands or falls), then one line per other status naming its candidates."""
    t = _table(f"which: step {st['step']} -> {st['accepted'] or 'nothing significant'}",
               [("candidate", "left"), ("status", "left"), ("screen p", "right"), ("LR p", "right"),
                ("Wald p", "right"), ("effect", "right"), ("closed", "right"), ("why", "left")], keep=2)
    rest: dict[str, list[str]] = {}
    for c in st["tested"]:
        sc, ev = c["screen"] or {}, c["evidence"] or {}
        if not ev:
            shown = c["candidate"] + (f" (p {sc['p']:.2g})" if sc.get("p") is not None else "")
            rest.setdefault(c["status"], []).append(shown)
            continue
        style = {"accepted": "bold green", "significant": "green", "not significant": "yellow"}.get(c["status"], "")
        t.add_row(c["candidate"], Text(c["status"], style=style), _g(sc.get("p"), "{:.2g}"),
                  _g(ev.get("p_lr"), "{:.2g}"), _g(ev.get("p_wald"), "{:.2g}"),
                  _g(ev.get("effect"), "{:.1f}"), _pct(c["share"]), "" if c["status"] == "accepted" else c["reason"])
    out: list = [t] if t.row_count else [Text(t.title)]
    for status in ("screened out", "refit failed", "not testable", "not applicable"):
        if status in rest:
            out.append(Text.assemble((f"  {status}: ", "bold"), ", ".join(rest.pop(status))))
    for status, names in rest.items():
        out.append(Text.assemble((f"  {status}: ", "bold"), ", ".join(names)))
    return out


def tables(doc: dict) -> list:
    out = []
    v = doc["verdict"]
    eff = ", ".join(v["significant_effects"]) or "none significant"
    lines = [Text.assemble(("unmodelled effect: ", "bold"), (eff, "red" if v["significant_effects"] else "green"))]
    p60 = ("FAIL " + ", ".join(v["part60_failed"])) if v["part60_fail"] else "no test failed"
    lines.append(Text.assemble(("Part 60 after: ", "bold"), (p60, "red" if v["part60_fail"] else "green"),
                               f"   (before: {'FAIL' if v['part60_fail_before'] else 'pass'})"))
    lines.append(Text.assemble(("excess over the noise floor closed: ", "bold"),
                               f"fit {_pct(v['closed_fit'])}, holdout {_pct(v['closed_holdout'])}"))
    out += lines
    w = doc["where"]
    t = _table(f"where: gap per output, model as given ({len(doc['selection']['fit'])} fit segments)",
               [("output", "left"), ("unit", "left"), ("rms", "right"), ("noise floor", "right"),
                ("rms/floor", "right"), ("Theil", "right")])
    for o in w["outputs"]:
        unit, k = _u(o["output"], o["unit"])
        t.add_row(o["output"], unit, _g(o["rms"] and o["rms"] * k), _g(o["floor"] and o["floor"] * k),
                  _g(o["ratio"], "{:.1f}"), _g(o["theil"], "{:.3f}"))
    out.append(t)
    t = _table("where: equations, measured minus model along the measured trajectory",
               [("equation", "left"), ("mean", "right"), ("rms", "right"), ("white noise", "right")])
    for e in w["equations"]:
        t.add_row(e["equation"], _g(e["mean"]), _g(e["rms"]), _g(e["noise"]))
    out.append(t)
    if w["windows"]:
        t = _table(f"where: windows outside the band ({_first(len(w['windows']))})",
                   [("segment", "left"), ("equation", "left"), ("t s", "right"), ("peak", "right"),
                    ("manoeuvre", "left"), ("events", "left")], keep=1)
        for x in w["windows"][:WINDOWS_SHOWN]:
            t.add_row(x["segment"], x["series"], f"{x['t0']:.1f}-{x['t1']:.1f}", _g(x["peak"]),
                      f"{x['kind']} ({x['phase']})", "; ".join(x["events"]))
        out.append(t)
    for st in doc["which"]["steps"]:
        out += _step(st)
    hf = doc["how_far"]
    for e in hf["effects"]:
        t = _table(f"how far: {e['candidate']} (step {e['step']}): {e['description']}",
                   [("parameter", "left"), ("estimate", "right"), ("std_corrected", "right"), ("unit", "left")])
        for p in e["estimates"]:
            t.add_row(p["parameter"], _g(p["value"], "{:.5g}"), _g(p["std_corrected"], "{:.2g}"), p["unit"])
        out.append(t)
    for which in ("fit", "holdout"):
        sh = hf[which]
        if not sh:
            continue
        t = _table(f"how far: {which} segments ({len(sh['segments'])}), excess closed {_pct(sh['closed_total'])}",
                   [("output", "left"), ("unit", "left"), ("rms before", "right"), ("rms after", "right"),
                    ("floor", "right"), ("closed", "right")])
        for b, a in zip(sh["before"], sh["after"], strict=True):
            unit, k = _u(b["output"], b["unit"])
            t.add_row(b["output"], unit, _g(b["rms"] and b["rms"] * k), _g(a["rms"] and a["rms"] * k),
                      _g(b["floor"] and b["floor"] * k), _pct(sh["closed"][b["output"]]))
        out.append(t)
    if doc["part60"]:
        t = _table("Part 60 Table A2A", [("set", "left"), ("segment", "left"), ("test", "left"), ("before", "left"),
                                         ("after", "left"), ("after: error / allowed", "left")], keep=2)
        for r in doc["part60"]:
            mark = {True: Text("pass", style="green"), False: Text("FAIL", style="bold red"), None: Text("n/a")}
            errs = "; ".join(f"{c['quantity']}{'' if c['measure'] == 'trace' else ' ' + c['measure']} "
                             f"{_g(c['error'])}/{_g(c['allowed'])} {c['unit']}" for c in r["after"]["checks"]
                             if c["error"] is not None)
            t.add_row(r["set"], r["segment"], f"{r['number']} {r['name']}", mark[r["before"]["pass"]],
                      mark[r["after"]["pass"]], errs)
        out.append(t)
    return out
