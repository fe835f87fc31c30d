"""Stage `diagnose`: where a model departs from the flight data, which unmodelled effect causes
it, how far the gap shrinks once it is added, on segments the estimates never saw.

Needs `flights` (the last stage before it that makes them, or the one `source` names) and, when
the pipeline has trim, `segments`. Config (pipeline.toml `[diagnose]` or the CLI; schema in
STAGE.config): `model` (a model file: a database, a point model, the truth with an effect
withheld), `where` (filter over the segment table; default every segment), `holdout` (filter:
the selected segments it matches are withheld from every estimate; default every other segment
of each kind and configuration (`split`), "none" for no holdout), `candidates` (a candidate
file added to the shipped library), `only` (candidate names to test), the statistical
settings (`alpha`, `alpha_screen`, `min_effect`, `min_share`, `max_refits`, `max_steps`), the
nuisance parameters (`x0_states`, `biases`), `colored`, `workers`, `figures`, `dt` (s).
Method and thresholds: tsid_cli/diagnose/search.py and docs/diagnose.md.
Makes `diagnosis` in WORK/diagnose/: `report.json` (schema "tsid-diagnose/1", docs/diagnose.md),
`candidates.parquet` (one row per step and candidate: status, screening and refit statistics,
estimates), `report.html` (self-contained), `model.toml` (the model with the effects found,
their estimates and colored-residual sigmas as `std`, and an [identified] table), `segments.parquet`
(the segments used, with a `set` column: fit or holdout) and `figures/*.png`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import TsidError
from ..estimation.stats import COLORED
from ..schema import REQUIRED, Key
from ..workspace import StageContext, StageRequest, Workspace, abspath, recorded
from . import Artefact, Need, Part, Stage

NAME = "diagnose"
DIAGNOSIS = Artefact("diagnosis", "where the model departs from the flights, which effect explains it, how far "
                     "the gap shrinks (fit and holdout), Part 60 before and after", {
                         "report": Part("report.json", "the diagnosis (schema tsid-diagnose/1, docs/diagnose.md)"),
                         "candidates": Part("candidates.parquet", "one row per step and candidate: status, "
                                            "screening and refit statistics, estimates",
                                            columns={"step": "1", "candidate": "", "status": "", "reason": "",
                                                     "method": "", "screen_p": "1", "p_lr": "1", "p_wald": "1",
                                                     "aic_corrected": "1", "effect": "1", "share": "1",
                                                     "estimates": ""}),
                         "html": Part("report.html", "the report, figures embedded, no network"),
                         "model": Part("model.toml", "the model with the effects found and their estimates"),
                         "segments": Part("segments.parquet", "the segments used, `set` fit or holdout",
                                          columns={"segment": "", "flight": "", "t0": "s", "t1": "s", "set": ""}),
                         "figures": Part("figures/*.png", "flight against the model before and after each effect; "
                                         "equation residuals"),
                     })
NAMES = Key("list", items=Key("string"), says="a list of names")

STAGE = Stage(
    name=NAME,
    doc="where a model departs from the flights, which unmodelled effect explains it, how far the gap shrinks",
    needs=(Need("flights", key="source"), Need("segments", optional=True)),
    makes=(DIAGNOSIS,),
    config={
        "model": Key("file", REQUIRED, "the model file (TOML), docs/models.md", what="model file"),
        "where": Key("string", doc="which segments, a filter over the segment table (default: all)"),
        "holdout": Key("string", doc="the selected segments withheld from every estimate, a filter (default: every "
                       "other segment of each kind and configuration; \"none\": no holdout)"),
        "candidates": Key("file", doc="a candidate file added to the shipped library", what="candidate file"),
        "only": Key("list", items=Key("string"), says="a list of candidate names", doc="test only these candidates"),
        "alpha": Key("number", 1e-3, "significance level of an effect (corrected LR and Wald tests)", gt=0, lt=1),
        "alpha_screen": Key("number", 0.01, "significance level of the screening regression", gt=0, lt=1),
        "min_effect": Key("number", 2.0, "an effect moves some output by at least this many noise floors (RMS)",
                          ge=0),
        "min_share": Key("number", 0.05, "an effect closes at least this share of the excess over the noise "
                         "floor left at its step", ge=0, lt=1),
        "max_refits": Key("int", 3, "screening survivors re-estimated per step", ge=1),
        "max_steps": Key("int", 3, "effects added at most", ge=1),
        "x0_states": NAMES,
        "biases": NAMES,
        "colored": Key("choice", "bartlett", "colored-residual definition", choices=COLORED),
        "workers": Key("int", 1, "local processes for the candidates' refits when the run sets none (never "
                       "hashed: changing it makes nothing stale)", ge=1),
        "figures": Key("bool", True, "draw the figures"),
        "dt": Key("number", None, "sample spacing to assume", unit="s", gt=0),
        "source": Key("string", doc="the stage whose flights are read"),
    },
)


def plan(work: Workspace, config: dict[str, Any], base: Path | None, chain: list[str] | None = None) -> StageRequest:
    from . import check, inputs

    base = Path(base or Path.cwd())
    cfg = check(NAME, config, base=base)
    model = abspath(base / cfg["model"])
    configs = [model]
    params = {k: v for k, v in cfg.items() if k not in ("model", "candidates", "workers")}
    params["model"] = list(recorded(work, base, model))
    if cfg.get("candidates"):
        cand = abspath(base / cfg["candidates"])
        configs.append(cand)
        params["candidates"] = list(recorded(work, base, cand))
    found = inputs(work, NAME, chain, cfg)
    flights = found["flights"]
    params["source"] = flights.stage
    used = [*flights["tables"], *flights["index"], *(found["segments"]["table"] if "segments" in found else [])]
    return StageRequest(NAME, params=params, configs=configs, inputs=used, base=base, artefacts=found,
                        makes=STAGE.patterns(), execution={"workers": cfg["workers"]})


SWITCHES = ("dsb", "gear", "ramp", "load_release")   # fractions 0..1 or discretes (docs/conventions.md)


def configurations(segments: list[dict], dt: float) -> list[tuple]:
    """Per segment, the setting of each switch-like configuration channel it has: "varies" when
    it moves within the segment (search.varies), else its mean to a tenth. Flap is a flight
    condition here, like speed: the split alternates over it as over flights."""
    from ..diagnose.search import varies

    out = []
    for seg in segments:
        sig = []
        for c in SWITCHES:
            if c in seg:
                moving = varies([seg], c, dt)[0]
                sig.append((c, "varies" if moving else round(float(np.mean(seg[c])), 1)))
        out.append(tuple(sig))
    return out


def split(table, holdout: str | None, settings: list[tuple] | None = None) -> np.ndarray:
    """Holdout flags of the selected segments: the filter's rows, "none", or by default every
    other segment of each kind and configuration (`settings`, from `configurations`), sorted by
    flight and start, the first of a kind to the fit set for even-numbered kinds, the second for
    odd ones (so each set holds some of each flight). A kind flown once per configuration, at
    more than one configuration, goes whole to one set (the first such kind to the fit set, the
    next to the holdout, ...): split, its fit part would hold each configuration of a different
    kind, and an increment could not be told from the difference between kinds."""
    from .point_identify import select

    n = len(table)
    if holdout == "none":
        return np.zeros(n, bool)
    if holdout:
        chosen = set(select(table.assign(row=range(n)), holdout)["row"])
        return np.array([i in chosen for i in range(n)])
    flags = np.zeros(n, bool)
    kinds = list(table["kind"]) if "kind" in table.columns else ["segment"] * n
    settings = settings or [()] * n
    whole = 0
    for j, kind in enumerate(sorted(set(kinds))):
        idx = [i for i in range(n) if kinds[i] == kind]
        strata: dict[tuple, list[int]] = {}
        for i in sorted(idx, key=lambda i: (table["flight"][i], table["t0"][i])):
            strata.setdefault(settings[i], []).append(i)
        if len(strata) > 1 and min(len(v) for v in strata.values()) == 1:
            for i in idx:
                flags[i] = whole % 2 == 1
            whole += 1
            continue
        for group in strata.values():
            for m, i in enumerate(group):
                flags[i] = (m + j) % 2 == 1
    return flags


def run(ctx: StageContext) -> None:
    import pandas as pd

    from ..diagnose.build import Data
    from ..diagnose.fit import Settings
    from ..diagnose.library import load_library
    from ..diagnose.report import candidate_rows, document, figures, html
    from ..diagnose.search import Selection, diagnose
    from ..model import load_model
    from .point_identify import load_segments, segment_table, select

    p = ctx.params

    def file_of(entry):
        kind, name = entry
        return ctx.work.root / name if kind == "workspace" else ctx.path(name)

    model = load_model(file_of(p["model"]))
    library = load_library(file_of(p["candidates"]) if p.get("candidates") else None)
    if p.get("only"):
        unknown = [c for c in p["only"] if c not in library]
        if unknown:
            raise TsidError(f"[{NAME}] only: unknown candidate '{unknown[0]}' (candidates: {', '.join(library)})")
        library = {k: library[k] for k in p["only"]}
    table = segment_table(ctx.artefacts["flights"], ctx.artefacts.get("segments"), [])
    table = select(table, p.get("where"))
    if table.empty:
        raise TsidError(f"--where \"{p.get('where')}\" selects no segment")
    segments = load_segments(table)
    dt_data = float(np.median(np.diff(segments[0]["t"])))
    flags = split(table, p.get("holdout"), configurations(segments, dt_data))
    if flags.all():
        raise TsidError(f"--holdout \"{p.get('holdout')}\" leaves no segment to fit")
    flights = {}
    for f, path in dict(zip(table["flight"], table["parquet"], strict=True)).items():
        df = pd.read_parquet(path)
        flights[f] = {c: df[c].to_numpy(dtype=float) for c in df.columns}
    dt = p.get("dt") or dt_data
    rows = table.drop(columns=["parquet"]).to_dict("records")

    def selection(keep):
        idx = [i for i in range(len(table)) if keep[i]]
        return Selection(Data([segments[i] for i in idx], [rows[i]["flight"] for i in idx], flights, dt),
                         [rows[i]["segment"] for i in idx], [rows[i] for i in idx])

    settings = Settings(alpha=p["alpha"], alpha_screen=p["alpha_screen"], min_effect=p["min_effect"],
                        min_share=p["min_share"],
                        max_refits=p["max_refits"], max_steps=p["max_steps"], x0_states=p.get("x0_states"),
                        biases=p.get("biases"), colored=p["colored"],
                        workers=ctx.request.execution.get("workers"))
    diag = diagnose(model, selection(~flags), selection(flags), library, settings, progress=ctx.progress.task)
    meta = {"model": {"file": p["model"][1], "name": model.name, "kind": model.kind},
            "filters": {"where": p.get("where"), "holdout": p.get("holdout")}}
    doc = document(diag, meta, library)
    figs = figures(diag, lambda name: ctx.out(f"figures/{name}"), library) if p["figures"] else []
    doc["figures"] = [f"figures/{n}" for n, _, _ in figs]
    ctx.out("report.json").write_text(json.dumps(doc, indent=1, default=_json) + "\n", encoding="utf-8")
    ctx.out("report.html").write_text(html(doc, figs), encoding="utf-8")
    cands = pd.DataFrame(candidate_rows(diag))
    cands.to_parquet(ctx.out("candidates.parquet"), index=False)
    ctx.rows("candidates.parquet", len(cands))
    used = table.drop(columns=["parquet"]).assign(set=np.where(flags, "holdout", "fit"))
    used.to_parquet(ctx.out("segments.parquet"), index=False)
    ctx.rows("segments.parquet", len(used))
    ctx.out("model.toml").write_text(final_model_text(diag, p), encoding="utf-8")
    ctx.record("verdict", doc["verdict"])


def final_model_text(diag, p: dict) -> str:
    """The model with the effects found, their estimates and sigmas, and an [identified] table."""
    r = diag.final.fit.result
    free = [n for n in diag.final.free]
    values = {n: float(r.value[r.names.index(n)]) for n in free}
    std = {n: float(r.std_corrected[r.names.index(n)]) for n in free}
    ident = {"stage": NAME, "fit": "diagnose", "std": "std_corrected", "colored": r.colored,
             "effects": [a.candidate for a in diag.accepted], "segments": list(diag.fit.names),
             "range": condition_range(diag.final)}
    model = diag.final.model.with_values(values, std, ident)
    return model.spec.source


def condition_range(run) -> dict:
    """[lowest, highest] over a run's samples of alpha, mach, flap (rad), h (m), v_tas (m/s)."""
    out = {}
    for name in ("alpha", "mach", "flap", "h", "v_tas"):
        vals = [np.asarray(s[name], float) for s in run.segments if name in s]
        if vals:
            v = np.concatenate(vals)
            out[name] = [float(np.min(v)), float(np.max(v))]
    return out


def _json(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def summary(work: Workspace) -> dict[str, Any]:
    """The last run's report.json."""
    path = work.stage_dir(NAME) / "report.json"
    if not path.is_file():
        return {}
    return json.loads(path.read_text(encoding="utf-8"))
