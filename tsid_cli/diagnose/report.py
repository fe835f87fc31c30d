"""The diagnosis as documents: report.json (schema in docs/diagnose.md), the candidates table,
figures (flight against the model before and after each added effect, the seed paper's
"neglecting" / "accounting for" pairs; equation residuals with their windows) and a
self-contained report.html (figures embedded as base64 PNG, no network).

`document(diag, meta) -> dict` (report.json); `candidate_rows(diag) -> list[dict]`;
`figures(diag, folder) -> list[(name, path, caption)]`; `html(doc, figures) -> str`.
Units: angles in the JSON are SI (rad) like every artefact; the HTML shows degrees.
"""

from __future__ import annotations

import base64
import html as H
import math
from pathlib import Path

import numpy as np

from . import fit as F
from . import part60 as P60
from . import where as W
from .search import Diagnosis, varies

SCHEMA = "tsid-diagnose/1"
FIGURES_PER_SET = 3           # segments drawn per step, for the holdout and for the equations
PANELS = 6                    # outputs drawn: those the effect moves most (in noise floors)
DPI = 72
DEG = 180.0 / math.pi
ANGLES = {"alpha", "beta", "theta", "phi", "psi"}
RATES = {"p", "q", "r"}


def _f(x):
    if x is None:
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return x
    return v if math.isfinite(v) else None


def unit_of(name: str) -> str:
    from ..estimation.problem import _unit_of

    return _unit_of(name)


def gap_rows(g: F.Gap) -> list[dict]:
    return [{"output": o, "unit": unit_of(o), "rms": _f(g.rms[k]), "floor": _f(g.floor[k]), "ratio": _f(g.ratio[k]),
             "theil": _f(g.theil[k]), "excess": _f(g.excess[k])} for k, o in enumerate(g.outputs)]


def shrinkage(before: F.Run | None, after: F.Run | None) -> dict | None:
    if before is None or after is None:
        return None
    gb = F.gap(before)
    ga = F.gap(after, gb.floor)
    per, tot = F.closed(gb, ga)
    return {"segments": list(before.names), "before": gap_rows(gb), "after": gap_rows(ga),
            "closed": {o: _f(per[k]) for k, o in enumerate(gb.outputs)}, "closed_total": _f(tot),
            "excess_before": _f(gb.excess_total), "excess_after": _f(ga.excess_total)}


def part60_rows(diag: Diagnosis) -> list[dict]:
    tests = P60.load_tests()
    out = []
    for which, before, after, sel in (("fit", diag.base, diag.final, diag.fit),
                                      ("holdout", diag.hold_before, diag.hold_after, diag.hold)):
        if before is None or after is None:
            continue
        for s, row in enumerate(sel.rows):
            for key, test in P60.tests_for(str(row.get("kind", "")), tests):
                t1 = row.get("t_input1")
                b = P60.check(before, s, test, t1)
                a = P60.check(after, s, test, t1)
                out.append({"set": which, "segment": sel.names[s], "flight": row.get("flight"), "test": key,
                            "number": test["number"], "name": test["name"], "before": b, "after": a})
    return out


def where_of(diag: Diagnosis, eq, r: F.Run) -> dict:
    s = diag.settings
    sel = diag.fit
    phases = [{"kind": row.get("kind", ""), "t_input0": _f(row.get("t_input0")), "t_input1": _f(row.get("t_input1"))}
              for row in sel.rows]
    phases = [{k: (v if v is not None else math.nan) if k != "kind" else v for k, v in p.items()} for p in phases]
    evts = W.events(sel.data.flights, sel.data.dt)
    mask = r.data.mask
    win_eq = W.windows(eq.residual, eq.names, eq.units, r.data.t, mask, sel.names, sel.data.flight_of, phases, evts,
                       r.data.dt, s.band_sigma, s.smooth_s, s.min_window_s, s.merge_s)
    res = r.residual
    win_out = W.windows(res, list(r.model.outputs), [unit_of(o) for o in r.model.outputs], r.data.t, mask, sel.names,
                        sel.data.flight_of, phases, evts, r.data.dt, s.band_sigma, s.smooth_s, s.min_window_s,
                        s.merge_s)
    g = F.gap(r)
    n = np.maximum(mask.sum(axis=1), 1)
    coef_mean = np.where(mask[..., None], eq.residual, 0.0).sum(axis=1) / n[:, None]
    coef_rms = np.sqrt((eq.residual**2).sum(axis=1) / n[:, None])
    seg_rows = []
    for i, name in enumerate(sel.names):
        row = sel.rows[i]
        seg_rows.append({
            "segment": name, "flight": sel.data.flight_of[i], "kind": row.get("kind", ""),
            "t0": _f(row.get("t0")), "t1": _f(row.get("t1")),
            "configuration": W.configuration(row), "condition": W.condition(row),
            "outputs": {o: {"rms": _f(g.rms_segment[i, k]), "ratio": _f(g.rms_segment[i, k] / g.floor[k])
                            if g.floor[k] > 0 else None, "theil": _f(g.theil_segment[i, k])}
                        for k, o in enumerate(g.outputs)},
            "equations": {e: {"mean": _f(coef_mean[i, j]), "rms": _f(coef_rms[i, j])} for j, e in enumerate(eq.names)},
        })
    values = {f"mean {e}": coef_mean[:, j] for j, e in enumerate(eq.names)}
    with np.errstate(invalid="ignore", divide="ignore"):
        values["gap"] = np.sqrt(np.mean((g.rms_segment / np.where(g.floor > 0, g.floor, np.inf)) ** 2, axis=1))
    allm = mask.sum()
    from ..estimation.inputnoise import noise_std

    noise = noise_std(eq.residual, mask)
    eq_rows = [{"equation": e, "unit": eq.units[j], "mean": _f(np.where(mask, eq.residual[..., j], 0).sum() / allm),
                "rms": _f(np.sqrt((eq.residual[..., j] ** 2).sum() / allm)), "noise": _f(noise[j])}
               for j, e in enumerate(eq.names)]
    return {"outputs": gap_rows(g), "excess_total": _f(g.excess_total), "equations": eq_rows,
            "segments": seg_rows, "windows": win_eq, "output_windows": win_out, "events": evts,
            "by_configuration": [{k: _f(v) if not isinstance(v, str | list) else v for k, v in row.items()}
                                 for row in W.by_configuration(sel.rows, values)]}


def tested_row(t) -> dict:
    ev = None
    if t.evidence is not None:
        ev = {k: (_f(v) if not isinstance(v, str | dict | list | bool) else v) for k, v in t.evidence.items()}
        if isinstance(ev.get("effect_outputs"), dict):
            ev["effect_outputs"] = {k: _f(v) for k, v in ev["effect_outputs"].items()}
        ev["value"] = [_f(v) for v in ev.get("value", [])]
        ev["std_corrected"] = [_f(v) for v in ev.get("std_corrected", [])]
    sc = None
    if t.screen is not None:
        sc = {k: (_f(v) if not isinstance(v, dict) else {a: _f(b) for a, b in v.items()}) for k, v in t.screen.items()}
    return {"candidate": t.candidate, "step": t.step, "status": t.status, "reason": t.reason, "method": t.method,
            "screen": sc, "evidence": ev, "estimates": [{k: _f(v) if not isinstance(v, str | bool) else v
                                                          for k, v in e.items()} for e in t.estimates],
            "share": _f(t.share), "notes": t.notes}


def document(diag: Diagnosis, meta: dict, library: dict) -> dict:
    s = diag.settings
    effects = []
    for a in diag.accepted:
        contrib = diag.contributions[a.candidate]
        from ..estimation.inputnoise import noise_std

        noise = noise_std(diag.equations_after.residual, diag.final.data.mask)
        wins, _ = W.effect_windows(contrib, noise, diag.final.data.t, diag.final.data.mask, diag.fit.names)
        effects.append({"candidate": a.candidate, "description": library[a.candidate].description, "step": a.step,
                        "terms": a.built.terms, "estimates": tested_row(a)["estimates"],
                        "evidence": tested_row(a)["evidence"], "share": _f(a.share), "windows": wins})
    p60 = part60_rows(diag)
    failed = sorted({f"{r['number']} {r['segment']}" for r in p60 if r["after"]["pass"] is False})
    failed_before = sorted({f"{r['number']} {r['segment']}" for r in p60 if r["before"]["pass"] is False})
    fit_share = shrinkage(diag.base, diag.final)
    hold_share = shrinkage(diag.hold_before, diag.hold_after)
    return {
        "schema": SCHEMA,
        **meta,
        "settings": {k: v for k, v in s.__dict__.items()},
        "verdict": {
            "significant_effects": [a.candidate for a in diag.accepted],
            "unmodelled_effect": bool(diag.accepted),
            "part60_fail": bool(failed),
            "part60_failed": failed,
            "part60_fail_before": bool(failed_before),
            "part60_failed_before": failed_before,
            "closed_fit": fit_share["closed_total"] if fit_share else None,
            "closed_holdout": hold_share["closed_total"] if hold_share else None,
        },
        "selection": {"fit": list(diag.fit.names), "holdout": list(diag.hold.names)},
        "where": where_of(diag, diag.equations_before, diag.base),
        "where_after": where_of(diag, diag.equations_after, diag.final),
        "which": {"steps": [{"step": st.index, "accepted": st.accepted.candidate if st.accepted else None,
                             "excess_total": _f(st.gap.excess_total),
                             "tested": [tested_row(t) for t in st.tested]} for st in diag.steps]},
        "how_far": {"effects": effects, "fit": fit_share, "holdout": hold_share},
        "part60": p60,
        "notes": diag.notes,
    }


def candidate_rows(diag: Diagnosis) -> list[dict]:
    rows = []
    for st in diag.steps:
        for t in st.tested:
            r = tested_row(t)
            sc, ev = r["screen"] or {}, r["evidence"] or {}
            rows.append({
                "step": t.step, "candidate": t.candidate, "status": t.status, "reason": t.reason,
                "method": t.method, "screen_wald": sc.get("wald"), "screen_df": sc.get("df"), "screen_p": sc.get("p"),
                "screen_t_plain": sc.get("t_plain"), "lr": ev.get("lr"), "kappa": ev.get("kappa"),
                "lr_corrected": ev.get("lr_corrected"), "wald": ev.get("wald"), "p_lr": ev.get("p_lr"),
                "p_wald": ev.get("p_wald"), "aic": ev.get("aic"), "aic_corrected": ev.get("aic_corrected"),
                "aic_ranked": ev.get("aic_ranked"),
                "effect": ev.get("effect"), "effect_output": ev.get("effect_output"), "share": r["share"],
                "estimates": "; ".join(f"{e['parameter']} = {e['value']:.6g}"
                                       + (f" +- {e['std_corrected']:.2g}" if e.get("std_corrected") else "")
                                       for e in r["estimates"]),
            })
    return rows


# -- figures --------------------------------------------------------------------------------------
def _shown(name: str, values: np.ndarray) -> tuple[str, np.ndarray]:
    """The unit a figure draws a signal in (rad as deg, rad/s as deg/s) and the values in it."""
    from ..common.channels import shown

    unit = "rad" if name in ANGLES else "rad/s" if name in RATES else unit_of(name)
    k, drawn = shown(unit)
    return drawn, values * k


def compare_plot(path: Path, title: str, t: np.ndarray, names: list[str], flight: np.ndarray,
                 models: list[tuple[str, np.ndarray, str, str]], inputs: list[tuple[str, np.ndarray]]) -> None:
    """Stacked time histories: flight (solid black) and models (label, [N, k], colour, style), in
    the figure style of every stage (report/figures.py)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    from ..report.figures import FLIGHT, INPUTS, style

    rows = len(names) + len(inputs)
    fig, axes = plt.subplots(rows, 1, sharex=True, figsize=(7.5, 1.1 * rows + 1.2), squeeze=False)
    axes = axes[:, 0]
    for k, name in enumerate(names):
        unit, fz = _shown(name, flight[:, k])
        axes[k].plot(t, fz, label="flight", **FLIGHT)
        for label, y, colour, line in models:
            axes[k].plot(t, _shown(name, y[:, k])[1], color=colour, ls=line, lw=1.0, label=label)
        axes[k].set_ylabel(f"{name}\n[{unit or '1'}]", fontsize=7)
    for j, (name, u) in enumerate(inputs):
        ax = axes[len(names) + j]
        unit, v = _shown(name, u)
        ax.plot(t, v, **INPUTS)
        ax.set_ylabel(f"{name}\n[{unit or '1'}]", fontsize=7)
    for ax in axes:
        style(ax)
    fig.align_ylabels(axes)
    axes[-1].set_xlabel("time [s]", fontsize=8)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.3 / fig.get_figheight()))
    if names:
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper right", ncol=3, fontsize=6, frameon=False,
                   bbox_to_anchor=(0.98, 1 - 0.28 / fig.get_figheight()))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    plt.close(fig)


def _moved(before: np.ndarray, after: np.ndarray, mask: np.ndarray, floor: np.ndarray, names: list[str]) -> list[int]:
    """Indices of the outputs the change moves most, in noise floors (at most PANELS, file order)."""
    d = np.where(mask[..., None], np.nan_to_num(after - before), 0.0)
    rms = np.sqrt((d**2).sum(axis=(0, 1)) / max(int(mask.sum()), 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        units = np.nan_to_num(np.where(floor > 0, rms / floor, rms))
    keep = sorted(np.argsort(-units)[:PANELS])
    return [int(k) for k in keep]


def _signals_of(r: F.Run, s: int, n: int, extra: list[str], keep: tuple = ()) -> list[tuple[str, np.ndarray]]:
    """The segment's signals in `keep`, then at most 3 more among `extra` that vary in it
    (search.varies: a configuration channel's noise is not drawn)."""
    seg = r.segments[s]
    dt = float(np.median(np.diff(seg["t"]))) if len(seg["t"]) > 1 else 1.0
    more = [c for c in extra if c in seg and c not in keep and varies([seg], c, dt)[0]][:3]
    return [(c, np.asarray(seg[c], float)[:n]) for c in extra if c in seg and (c in keep or c in more)]


def figures(diag: Diagnosis, path_of, library: dict) -> list[tuple[str, Path, str]]:
    """Write the figures, each to `path_of(name)`; returns (name, path, caption) in reading order."""
    out = []
    outs = list(diag.model.outputs)
    config = ["dsb", "gear", "ramp", "load_release", "de", "da", "dr"]
    prev = diag.base
    for st in diag.steps:
        a = st.accepted
        if a is None:
            continue
        cand = library[a.candidate]
        acts = np.zeros(len(diag.fit.names), bool)
        contrib = diag.contributions.get(a.candidate)
        if contrib is not None:
            acts = np.abs(contrib).reshape(len(diag.fit.names), -1).max(axis=1) > 0
        order = list(np.flatnonzero(acts)) + list(np.flatnonzero(~acts))
        cols = [a.run.model.outputs.index(o) for o in outs]
        y_after = a.run.y[..., cols]
        shown = _moved(prev.y, y_after, prev.data.mask, F.floor_of(prev.data), outs)
        for s in order[:FIGURES_PER_SET]:
            n = int(diag.fit.data.segments[s]["t"].shape[0])
            m = prev.data.mask[s]
            t = prev.data.t[s, m]
            fz = np.nan_to_num(prev.data.z[s, m])[:, shown]
            y0 = prev.y[s, m][:, shown]
            y1 = y_after[s, m][:, shown]
            name = f"step{st.index}_{a.candidate}_{file_safe(diag.fit.names[s])}.png"
            path = path_of(name)
            sigs = [c for c in cand.signals if c not in outs] + [c for c in config if c not in cand.signals]
            compare_plot(path, f"step {st.index}: {a.candidate}, segment {diag.fit.names[s]} (fit)", t,
                         [outs[k] for k in shown], fz,
                         [("neglecting", y0, "tab:red", "--"), ("accounting for", y1, "tab:blue", "-")],
                         _signals_of(prev, s, n, sigs, tuple(cand.signals)))
            out.append((name, path, f"Step {st.index}, segment {diag.fit.names[s]} (fit): flight, the model "
                        f"neglecting and accounting for {a.candidate}"))
        prev = a.run
    if diag.hold_before is not None and diag.hold_after is not None:
        hb, ha = diag.hold_before, diag.hold_after
        y_after = ha.y[..., [ha.model.outputs.index(o) for o in outs]]
        shown = _moved(hb.y, y_after, hb.data.mask, F.floor_of(hb.data), outs)
        for s in range(min(len(diag.hold.names), FIGURES_PER_SET)):
            m = hb.data.mask[s]
            n = int(m.sum())
            name = f"holdout_{file_safe(diag.hold.names[s])}.png"
            path = path_of(name)
            compare_plot(path, f"holdout segment {diag.hold.names[s]}: model as given and with the added effects",
                         hb.data.t[s, m], [outs[k] for k in shown], np.nan_to_num(hb.data.z[s, m])[:, shown],
                         [("model as given", hb.y[s, m][:, shown], "tab:red", "--"),
                          ("with " + (", ".join(a.candidate for a in diag.accepted) or "no effect"),
                           y_after[s, m][:, shown], "tab:blue", "-")],
                         _signals_of(hb, s, n, ["dsb", "gear", "ramp", "load_release"]))
            out.append((name, path, f"Holdout segment {diag.hold.names[s]} (never fitted): flight, the model as "
                        "given and with the added effects at their fit-segment estimates"))
    for s in range(min(len(diag.fit.names), FIGURES_PER_SET)):
        name = f"equations_{file_safe(diag.fit.names[s])}.png"
        path = path_of(name)
        _equation_plot(path, diag, s)
        out.append((name, path, f"Equation residuals of the model as given (measured minus model along the "
                    f"measured trajectory), segment {diag.fit.names[s]}"))
    return out


def _equation_plot(path: Path, diag: Diagnosis, s: int) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    eq = diag.equations_before
    m = eq.mask[s]
    t = diag.base.data.t[s, m]
    k = len(eq.names)
    fig, axes = plt.subplots(k, 1, sharex=True, figsize=(7.5, 0.9 * k + 0.9), squeeze=False)
    for j, name in enumerate(eq.names):
        ax = axes[j, 0]
        ax.plot(t, eq.residual[s, m, j], color="0.4", lw=0.5)
        ax.plot(t, W.moving_mean(eq.residual[s, m, j], max(int(round(diag.settings.smooth_s / diag.base.data.dt)), 1)),
                color="tab:red", lw=1.0)
        ax.axhline(0.0, color="black", lw=0.4)
        ax.set_ylabel(f"d{name}" if diag.model.kind == "aircraft" else name, fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(True, lw=0.3, alpha=0.6)
    axes[-1, 0].set_xlabel("time [s]", fontsize=8)
    fig.suptitle(f"equation residuals, segment {diag.fit.names[s]}", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, format="png")
    plt.close(fig)


def file_safe(name: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


# -- html -----------------------------------------------------------------------------------------
def _num(v, fmt="{:.3g}") -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int | float):
        return fmt.format(v)
    return H.escape(str(v))


def _table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{H.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _show(output: str, v):
    if v is None:
        return None
    return v * DEG if output in ANGLES | RATES else v


def html(doc: dict, figs: list[tuple[str, Path, str]]) -> str:
    v = doc["verdict"]
    parts = [f"<h1>tsid diagnose: {H.escape(doc.get('model', {}).get('name', ''))}</h1>",
             f"<p>model {H.escape(str(doc.get('model', {}).get('file', '')))}; "
             f"{len(doc['selection']['fit'])} fit segments, {len(doc['selection']['holdout'])} holdout segments</p>"]
    verdict = (f"<b>Unmodelled effect{'s' if len(v['significant_effects']) > 1 else ''}:</b> "
               + (", ".join(v["significant_effects"]) if v["significant_effects"] else "none significant"))
    p60 = "<b>Part 60:</b> " + ("FAIL " + ", ".join(v["part60_failed"]) if v["part60_fail"] else "no test failed")
    parts.append(f"<p>{verdict}<br>{p60}<br><b>Excess closed:</b> fit {_pct(v['closed_fit'])}, holdout "
                 f"{_pct(v['closed_holdout'])}</p>")
    w = doc["where"]
    parts.append("<h2>Where: gap per output (model as given, fit segments)</h2>")
    parts.append(_table(["output", "unit", "rms", "noise floor", "rms / floor", "Theil"],
                        [[o["output"], _unit_shown(o["output"], o["unit"]),
                          _num(_show(o["output"], o["rms"])), _num(_show(o["output"], o["floor"])), _num(o["ratio"]),
                          _num(o["theil"])] for o in w["outputs"]]))
    parts.append("<h2>Where: equations (measured minus model along the measured trajectory)</h2>")
    parts.append(_table(["equation", "mean", "rms", "white noise"],
                        [[e["equation"], _num(e["mean"]), _num(e["rms"]), _num(e["noise"])] for e in w["equations"]]))
    if w["windows"]:
        parts.append("<h2>Where: windows outside the band</h2>")
        parts.append(_table(["segment", "series", "t0 s", "t1 s", "peak", "phase", "events"],
                            [[H.escape(x["segment"]), x["series"], _num(x["t0"], "{:.1f}"), _num(x["t1"], "{:.1f}"),
                              _num(x["peak"]), H.escape(f"{x['kind']}, {x['phase']}"), H.escape("; ".join(x["events"]))]
                             for x in w["windows"][:60]]))
    parts.append("<h2>Where: per configuration and condition</h2>")
    keys = [k for k in (w["by_configuration"][0] if w["by_configuration"] else {}) if k not in ("segments",)]
    parts.append(_table(keys + ["segments"], [[_num(r[k]) for k in keys] + [str(len(r["segments"]))]
                                              for r in w["by_configuration"]]))
    parts.append("<h2>Which effect</h2>")
    for st in doc["which"]["steps"]:
        parts.append(f"<h3>Step {st['step']}: {H.escape(st['accepted'] or 'nothing significant')}</h3>")
        rows = []
        for t in st["tested"]:
            sc, ev = t["screen"] or {}, t["evidence"] or {}
            rows.append([t["candidate"], t["status"], _num(sc.get("p")), _num(ev.get("p_lr")), _num(ev.get("p_wald")),
                         _num(ev.get("aic_corrected"), "{:.1f}"), _num(ev.get("effect")), _pct(t["share"]),
                         H.escape(t["reason"])])
        parts.append(_table(["candidate", "status", "screen p", "LR p (corr.)", "Wald p (corr.)", "AIC (corr.)",
                             "effect (noise floors)", "excess closed", "why"], rows))
    hf = doc["how_far"]
    parts.append("<h2>How far it shrinks</h2>")
    for e in hf["effects"]:
        parts.append(f"<h3>{H.escape(e['candidate'])}: {H.escape(e['description'])}</h3>")
        parts.append(_table(["parameter", "value", "std_corrected", "unit", "description"],
                            [[p["parameter"], _num(p["value"], "{:.5g}"), _num(p["std_corrected"], "{:.2g}"),
                              H.escape(p["unit"]), H.escape(p["description"])] for p in e["estimates"]]))
    for which in ("fit", "holdout"):
        sh = hf[which]
        if not sh:
            continue
        parts.append(f"<h3>{which} segments: gap before and after (excess closed {_pct(sh['closed_total'])})</h3>")
        parts.append(_table(["output", "rms before", "rms after", "floor", "excess closed"],
                            [[b["output"], _num(_show(b["output"], b["rms"])), _num(_show(b["output"], a["rms"])),
                              _num(_show(b["output"], b["floor"])), _pct(sh["closed"][b["output"]])]
                             for b, a in zip(sh["before"], sh["after"], strict=True)]))
    if doc["part60"]:
        parts.append("<h2>Part 60 (Table A2A)</h2>")
        parts.append(_table(["set", "segment", "test", "before", "after", "largest errors after"],
                            [[r["set"], H.escape(r["segment"]), H.escape(f"{r['number']} {r['name']}"),
                              _verdict(r["before"]["pass"]), _verdict(r["after"]["pass"]),
                              H.escape("; ".join(f"{c['quantity']} {c['measure']}: {_num(c['error'])} / "
                                                 f"{_num(c['allowed'])} {c['unit']}" for c in r["after"]["checks"]))]
                             for r in doc["part60"]]))
    parts.append("<h2>Figures</h2>")
    for _, path, caption in figs:
        data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
        parts.append(f"<figure><img alt='{H.escape(caption)}' src='data:image/png;base64,{data}'>"
                     f"<figcaption>{H.escape(caption)}</figcaption></figure>")
    style = ("body{font-family:sans-serif;max-width:60em;margin:2em auto;font-size:14px}"
             "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;"
             "font-size:12px;text-align:right}th{background:#eee}img{max-width:100%}figcaption{font-size:12px}")
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>tsid diagnose</title>"
            f"<style>{style}</style></head><body>" + "\n".join(parts) + "</body></html>\n")


def _unit_shown(output: str, unit: str) -> str:
    return "deg" if output in ANGLES else "deg/s" if output in RATES else unit


def _pct(v) -> str:
    return "" if v is None else f"{100 * v:.0f} %"


def _verdict(p) -> str:
    return {True: "pass", False: "<b>FAIL</b>", None: "n/a"}[p]
