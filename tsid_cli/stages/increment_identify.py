"""Stage `increment-identify`: the configuration increments (speed brakes with the downwash lag,
ramp door, landing gear, load drop), each group estimated on its own segments with the basic
model held fixed; the database with the increments.

Needs `flights` (the last stage before it that makes them, or the one `source` names), `segments`
(the trim stage's table), optionally `database` (multipoint-identify: the basic model when `base`
is not given) and `estimates` (point-identify: the models a group's `base_fit` names).
Config (pipeline.toml `[increment-identify]` or the CLI; schema in STAGE.config): `model` (the
increments file: [[group]] tables and candidates, docs/increments.md), `base` (the basic model
file; default the database of multipoint-identify), `where` (a filter over the segment table
every group's own filter is combined with), the nuisance parameters `x0_states` and `biases`,
`colored`, `alpha` (significance level of the evidence), `tol`, `max_iter`, `figures`, `dt` (s).
Makes `increments` in WORK/increment-identify/: `database.toml` (the basic model with every
group's increments, their estimates as values and `std_total` as `std`, and an [identified]
table), `models/<group>.toml` (the group's basic model with its increments),
`increments.parquet` (group, effect, parameter, name in the model, value, std (Cramer-Rao),
std_corrected (colored residuals), std_base (the basic model's uncertainty carried over),
std_calibration (the calibration's), std_total (the three), unit, description), `fits.parquet`
(per group, model neglecting / accounting for the effects, segment and output: n, rms and noise
floor in output units, theil), `evidence.parquet` (per group and effect: LR and Wald statistics
corrected for colored residuals, p-values, the share of the excess over the noise floor
closed), `summary.json` and `figures/<group>_<segment>.png` ("neglecting" against "accounting
for" the effect, the seed's Figs. 3/5, 6, 7, 8).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import TsidError
from ..schema import REQUIRED, Key
from ..workspace import StageContext, StageRequest, Workspace, abspath, recorded
from . import Artefact, Need, Part, Stage
from . import diagnose as DG
from . import point_identify as PI

NAME = "increment-identify"
FIGURES_PER_GROUP = 3

INCREMENTS = Artefact("increments", "the configuration increments on the fixed basic model, and the database "
                      "with them", {
                          "database": Part("database.toml", "the basic model with every group's increments, "
                                           "values, std and an [identified] table"),
                          "models": Part("models/*.toml", "models/<group>.toml: the group's basic model with its "
                                         "increments"),
                          "increments": Part("increments.parquet", "one row per increment parameter",
                                             columns={"group": "", "effect": "", "parameter": "", "name": "",
                                                      "value": "", "std": "", "std_corrected": "", "std_base": "",
                                                      "std_calibration": "", "std_total": "", "unit": "",
                                                      "description": "", "free": ""}),
                          "fits": Part("fits.parquet", "per group, model (neglecting / accounting for), segment "
                                       "(and 'all') and output: n, rms, noise floor (output unit), theil",
                                       columns={"group": "", "model": "", "segment": "", "output": "", "n": "1",
                                                "rms": "", "floor": "", "theil": "1"}),
                          "evidence": Part("evidence.parquet", "per group and effect: corrected LR and Wald "
                                           "statistics, p-values, share of the excess closed",
                                           columns={"group": "", "effect": "", "df": "1", "lr_corrected": "1",
                                                    "p_lr": "1", "wald": "1", "p_wald": "1", "significant": "",
                                                    "share_closed": "1"}),
                          "summary": Part("summary.json", "per group: segments, base, steps, notes"),
                          "figures": Part("figures/*.png", "figures/<group>_<segment>.png: flight against the "
                                          "model neglecting and accounting for the effect"),
                      })

STAGE = Stage(
    name=NAME,
    doc="the configuration increments, each group on its segments with the basic model held fixed",
    needs=(Need("flights", key="source"), Need("segments"), Need("database", optional=True),
           Need("estimates", optional=True)),
    makes=(INCREMENTS,),
    config={
        "model": Key("file", REQUIRED, "the increments file (TOML): [[group]] tables, docs/increments.md",
                     what="increments file"),
        "base": Key("file", doc="the basic model file (default: the database of multipoint-identify)",
                    what="model file"),
        "where": Key("string", doc="a filter over the segment table combined with every group's own"),
        **{k: DG.STAGE.config[k] for k in ("x0_states", "biases", "colored", "alpha")},
        "tol": Key("number", 1e-4, "relative cost change of convergence", gt=0),
        "max_iter": Key("int", 30, "Gauss-Newton iterations at most", ge=1),
        **{k: DG.STAGE.config[k] for k in ("figures", "dt", "source")},
        "accuracy": PI.ACCURACY,
    },
)


def plan(work: Workspace, config: dict[str, Any], base: Path | None, chain: list[str] | None = None) -> StageRequest:
    from ..diagnose.increments import load_increments
    from ..model import model_files
    from . import check, inputs

    base = Path(base or Path.cwd())
    cfg = check(NAME, config, base=base)
    incr = abspath(base / cfg["model"])
    groups, _ = load_increments(incr)
    found = inputs(work, NAME, chain, cfg)
    params = {k: v for k, v in cfg.items() if k not in ("model", "base")}
    params["model"] = list(recorded(work, base, incr))
    configs = [incr]
    used = [*found["flights"]["tables"], *found["flights"]["index"], *found["segments"]["table"]]
    if cfg.get("base"):
        model = abspath(base / cfg["base"])
        params["base"] = list(recorded(work, base, model))
        configs += model_files(model)
    elif "database" in found:
        used += found["database"]["database"]
    else:
        raise TsidError(f"[{NAME}] base: no basic model (give base = \"MODEL.toml\", or run multipoint-identify "
                        f"before it)")
    fits = sorted({g.base_fit for g in groups if g.base_fit})
    if fits:
        have = {Path(m).stem: m for m in found["estimates"]["models"]} if "estimates" in found else {}
        missing = [f for f in fits if f not in have]
        if missing:
            raise TsidError(f"{incr}: base_fit '{missing[0]}': no such point-identify model "
                            f"(models: {', '.join(sorted(have)) or 'none; run point-identify first'})")
        used += [have[f] for f in fits]
    params["source"] = found["flights"].stage
    return StageRequest(NAME, params=params, configs=list(dict.fromkeys(configs)), inputs=used, base=base,
                        artefacts=found, makes=STAGE.patterns())


def run(ctx: StageContext) -> None:
    import pandas as pd

    from ..common import executor
    from ..diagnose.build import Data
    from ..diagnose.fit import Settings
    from ..diagnose.increments import identify, load_increments, with_group
    from ..model import load_model
    from .point_identify import calibration_moves, load_segments, segment_table, select

    p = ctx.params

    def file_of(entry):
        kind, name = entry
        return ctx.work.root / name if kind == "workspace" else ctx.path(name)

    groups, library = load_increments(file_of(p["model"]))
    if p.get("base"):
        base_path = file_of(p["base"])
    else:
        base_path = Path(ctx.artefacts["database"]["database"][0])
    database = load_model(base_path)
    point_models = {Path(m).stem: m for m in ctx.artefacts["estimates"]["models"]} \
        if "estimates" in ctx.artefacts else {}
    table = segment_table(ctx.artefacts["flights"], ctx.artefacts["segments"], [])
    if p.get("where"):
        table = select(table, p["where"])
    settings = Settings(alpha=p["alpha"], x0_states=p.get("x0_states"), biases=p.get("biases"),
                        colored=p["colored"], tol=p["tol"], max_iter=p["max_iter"])
    summary = {"base": str(p["base"][1]) if p.get("base") else "multipoint-identify", "groups": []}
    bases: dict[str, Any] = {}
    flights: dict[str, dict] = {}
    jobs, chosen = [], []
    for g in groups:
        sel = select(table, g.where)
        if sel.empty:
            raise TsidError(f"increment group '{g.name}': where = \"{g.where}\" selects no segment")
        segments = load_segments(sel)
        for f, path in dict(zip(sel["flight"], sel["parquet"], strict=True)).items():
            if f not in flights:
                df = pd.read_parquet(path)
                flights[f] = {c: df[c].to_numpy(dtype=float) for c in df.columns}
        dt = p.get("dt") or float(np.median(np.diff(segments[0]["t"])))
        base = load_model(point_models[g.base_fit]) if g.base_fit else database
        bases[g.name] = base
        names = list(sel["segment"])
        data = Data(segments, list(sel["flight"]), {f: flights[f] for f in dict.fromkeys(sel["flight"])}, dt)
        cal = calibration_moves(sel, segments, p.get("accuracy"), f"[{NAME}] ")
        jobs.append((g, base, data, names, library, settings, cal))
        chosen.append(names)
    ctx.progress.task("increment groups", len(groups))
    results = executor.current().map(identify, jobs, ctx.progress, items=[g.name for g in groups])
    for g, names, res in zip(groups, chosen, results, strict=True):
        for n in res.notes:
            ctx.warn(f"{g.name}: {n}")
        summary["groups"].append({
            "group": g.name, "description": g.description, "where": g.where,
            "base": f"point-identify:{g.base_fit}" if g.base_fit else "base", "segments": names,
            "effects": [st.effect for st in res.steps], "notes": res.notes,
            "converged": bool(res.accounting.fit.result.converged),
            "iterations": int(res.accounting.fit.result.iterations)})
    _write(ctx, results, summary, database, bases, with_group, p)


def _write(ctx: StageContext, results: list, summary: dict, database, bases: dict, with_group, p: dict) -> None:
    import pandas as pd

    from .point_identify import _json_default, _parquet

    inc, fits, ev = [], [], []
    db = database
    for res in results:
        g = res.group
        inc += res.estimates()
        fits += _fit_rows(g.name, "neglecting", res.neglecting) + _fit_rows(g.name, "accounting for", res.accounting)
        for st in res.steps:
            e = st.evidence
            ev.append({"group": g.name, "effect": st.effect, "df": int(e["df"]), "lr_corrected": e["lr_corrected"],
                       "p_lr": e["p_lr"], "wald": e["wald"], "p_wald": e["p_wald"],
                       "significant": bool(e["significant"]), "share_closed": st.share})
        own = with_group(bases[g.name], res)
        ident = {"stage": NAME, "fit": g.name, "std": "std_total", "colored": p["colored"],
                 "base": "point-identify:" + g.base_fit if g.base_fit else "base",
                 "segments": list(res.neglecting.names), "range": DG.condition_range(res.neglecting)}
        ctx.out(f"models/{g.name}.toml").write_text(own.with_values(identified=ident).spec.source, encoding="utf-8")
        if not g.base_fit:
            db = with_group(db, res)
    ranges = [DG.condition_range(r.neglecting) for r in results if not r.group.base_fit]
    db_ident = {"stage": NAME, "fit": "database", "std": "std_total", "colored": p["colored"],
                "groups": [r.group.name for r in results if not r.group.base_fit],
                "increments_range": {g: r for g, r in zip((r.group.name for r in results if not r.group.base_fit),
                                                          ranges, strict=True)}}
    ctx.out("database.toml").write_text(db.with_values(identified=db_ident).spec.source, encoding="utf-8")
    tables = {"increments.parquet": pd.DataFrame(inc, columns=list(INCREMENTS.parts["increments"].columns)),
              "fits.parquet": pd.DataFrame(fits, columns=list(INCREMENTS.parts["fits"].columns)),
              "evidence.parquet": pd.DataFrame(ev, columns=list(INCREMENTS.parts["evidence"].columns))}
    for name, df in tables.items():
        _parquet(df, ctx.out(name))
        ctx.rows(name, len(df))
    if p["figures"]:
        for res in results:
            _figures(ctx, res)
    ctx.out("summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n",
                                       encoding="utf-8")
    ctx.record("groups", {g["group"]: g["effects"] for g in summary["groups"]})


def _fit_rows(group: str, label: str, run) -> list[dict]:
    from ..diagnose.fit import floor_of, gap

    g = gap(run, floor_of(run.data))
    n = run.data.mask.sum(axis=1)
    rows = []
    for s, seg in enumerate(run.names):
        for k, out in enumerate(g.outputs):
            rows.append({"group": group, "model": label, "segment": seg, "output": out, "n": int(n[s]),
                         "rms": float(g.rms_segment[s, k]), "floor": float(g.floor[k]),
                         "theil": float(g.theil_segment[s, k])})
    for k, out in enumerate(g.outputs):
        rows.append({"group": group, "model": label, "segment": "all", "output": out, "n": int(n.sum()),
                     "rms": float(g.rms[k]), "floor": float(g.floor[k]), "theil": float(g.theil[k])})
    return rows


def _figures(ctx: StageContext, res) -> None:
    """Per group, up to FIGURES_PER_GROUP segments: flight, the model neglecting and accounting
    for the effects (fit metrics of both in the title), the configuration signals below."""
    from ..diagnose.fit import floor_of, gap
    from ..diagnose.report import compare_plot, file_safe

    before, after = res.neglecting, res.accounting
    g0, g1 = gap(before, floor_of(before.data)), gap(after, floor_of(before.data))
    outs = list(before.model.outputs)
    cols = [after.model.outputs.index(o) for o in outs]
    signals = list(dict.fromkeys(s for st in res.steps for s in st.built.candidate.signals))
    for s, seg in enumerate(before.names[:FIGURES_PER_GROUP]):
        m = before.data.mask[s]
        t = before.data.t[s, m]
        theil0 = ", ".join(f"{o} {g0.theil_segment[s, k]:.3f}" for k, o in enumerate(outs))
        theil1 = ", ".join(f"{o} {g1.theil_segment[s, cols[k]]:.3f}" for k, o in enumerate(outs))
        inputs = [(c, np.asarray(before.segments[s][c], float)[: int(m.sum())]) for c in signals
                  if c in before.segments[s]]
        compare_plot(ctx.out(f"figures/{res.group.name}_{file_safe(seg)}.png"),
                     f"{res.group.name}, segment {seg}: Theil neglecting {theil0}; accounting for {theil1}",
                     t, outs, np.nan_to_num(before.data.z[s, m]),
                     [("neglecting", before.y[s, m], "tab:red", "--"),
                      ("accounting for", after.y[s, m][:, cols], "tab:green", "-")], inputs)


def summary(work: Workspace) -> dict[str, Any]:
    """The last run's summary.json."""
    path = work.stage_dir(NAME) / "summary.json"
    if not path.is_file():
        return {}
    return json.loads(path.read_text(encoding="utf-8"))
