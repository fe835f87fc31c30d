"""Stage `multipoint-identify`: one output-error fit of a global aircraft model over every selected
segment (each with its own initial state and output biases, sharing the model's parameters), the
basic aerodynamic database, and the guidance for its structure from the point estimates.

Needs `flights` (the last stage before it that makes them, or the one `source` names) and
`segments` (the trim stage's table); optionally `estimates` of point-identify (the guidance).
Config (pipeline.toml `[multipoint-identify]` or the CLI; schema in STAGE.config): `model` (the
global model file, aircraft kind: derivatives as polynomials or tables of alpha, Mach and flap
with free parameters), `where` (filter over the segment table), the output-error settings of a
point-identify fit (`initial_state` default "estimated", `biases`, `x0_states`, `tol`,
`max_iter`, `colored`, `input_noise` default false, ...), `guidance` (point parameter = the
global model's local derivative it estimates, e.g. `CN_alpha = "CL_alpha"`; default: every point
parameter named like a local derivative), `guidance_fits` (a shell pattern over the point fits'
labels; default every fit), `f_alpha` (significance level of the dependence F-tests, 0.05),
`figures`, `dt` (s), `source`.
Makes `database` in WORK/multipoint-identify/: `database.toml` (the global model file with the
estimates as values, their sigmas as `std` (std_total_cal: colored residuals and the
calibration's sensor errors, as point-identify's default) and an [identified] table: stage,
fit, which sigma `std` holds, segments, condition range of alpha rad, mach, flap rad, h m,
v_tas m/s), `estimates.parquet` (parameter, kind, value, std, std_corrected, std_calibration,
std_total_cal, rel_std, unit, free),
`fits.parquet` (per segment and output, plus 'all': n, rms, theil, noise_var), `summary.json`,
`conditions.parquet` (per point fit and guided parameter: its condition alpha rad, mach, h m,
v_tas m/s, mass kg, xcg_mac % MAC, the point estimate and sigma, the global model's local derivative there and its
sigma, and the deviation in the two sigmas combined), `guidance.parquet` (per guided parameter
and variable alpha or mach: n, F and p of the linear term over the constant and of the
quadratic over the linear, the supported degree) and `figures/<parameter>.png` (Fig. 2 style).
"""

from __future__ import annotations

import fnmatch
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FitFailed, TsidError
from ..estimation.problem import INITIAL_MODES
from ..estimation.stats import COLORED
from ..schema import REQUIRED, Key
from ..workspace import StageContext, StageRequest, Workspace, abspath, recorded
from . import Artefact, Need, Part, Stage
from . import point_identify as PI

NAME = "multipoint-identify"
FIT = "global"
VARIABLES = ("alpha", "mach")
CONDITION = ("alpha_trim", "mach", "h", "v_tas", "mass", "xcg_mac")
SET_BY_TRIM = {"v_tas", "mass", "xcg", "phi", "theta", "psi", "qbar", "rho", "mach", "h", "alpha", "beta", "p", "q",
               "r", "ax_cg", "ay_cg", "az_cg"}
NAMES = Key("list", items=Key("string"), says="a list of names")
FIT_SETTINGS = ("initial_state", "biases", "x0_states", "tol", "tol_sigma", "max_iter", "colored", "values",
                "fix", "free", "horizon", "input_noise", "rel_step")

DATABASE = Artefact("database", "the basic aerodynamic database: a global model identified over the envelope", {
    "database": Part("database.toml", "the global model file with the estimates, their sigmas (std) and an "
                     "[identified] table (docs/models.md)"),
    "estimates": Part("estimates.parquet", "one row per parameter (model, x0, bias)",
                      columns={"parameter": "", "kind": "", "value": "", "std": "", "std_corrected": "",
                               "std_calibration": "", "std_total_cal": "", "rel_std": "1", "unit": "",
                               "free": "", "flags": ""}),
    "fits": Part("fits.parquet", "per segment (and 'all') and output: n, rms (output unit), theil, "
                                         "noise_var (R's diagonal, output unit^2)",
                 columns={"segment": "", "output": "", "n": "1", "rms": "", "theil": "1", "noise_var": ""}),
    "conditions": Part("conditions.parquet", "per point fit and guided parameter: condition, point estimate, the "
                       "global model's local derivative there, both sigmas",
                       columns={"fit": "", "parameter": "", "derivative": "", "alpha": "rad", "mach": "1",
                                "h": "m", "v_tas": "m/s", "mass": "kg", "xcg_mac": "% MAC", "point": "",
                                "point_std": "", "global": "", "global_std": "", "deviation_sigma": "1"}),
    "guidance": Part("guidance.parquet", "per guided parameter and condition variable: F-tests of constant vs "
                     "linear vs quadratic",
                     columns={"parameter": "", "variable": "", "n": "1", "F_linear": "1", "p_linear": "1",
                              "F_quadratic": "1", "p_quadratic": "1", "degree": "1"}),
    "summary": Part("summary.json", "convergence, iterations, det R, seconds, warnings, segments"),
    "figures": Part("figures/*.png", "figures/<parameter>.png: point estimates and the global model over alpha "
                    "and Mach"),
})

STAGE = Stage(
    name=NAME,
    doc="one output-error fit of a global model over every selected segment: the basic aerodynamic database",
    needs=(Need("flights", key="source"), Need("segments"), Need("estimates", optional=True)),
    makes=(DATABASE,),
    config={
        "model": Key("file", REQUIRED, "the global model file (TOML, aircraft kind), docs/models.md",
                     what="model file"),
        "where": Key("string", doc="which segments, a filter over the segment table (default: all)"),
        "initial_state": Key("choice", "estimated", "where each segment's initial state comes from",
                             choices=INITIAL_MODES),
        "biases": Key("list", [], "outputs with an estimated bias per segment", items=Key("string"),
                      says="a list of names"),
        "x0_states": PI.FIT["x0_states"],
        "tol": PI.FIT["tol"],
        "tol_sigma": PI.FIT["tol_sigma"],
        "max_iter": PI.FIT["max_iter"],
        "colored": Key("choice", "bartlett", "colored-residual definition of std_corrected", choices=COLORED),
        "values": PI.FIT["values"],
        "fix": PI.FIT["fix"],
        "free": PI.FIT["free"],
        "horizon": PI.FIT["horizon"],
        "rel_step": PI.FIT["rel_step"],
        "input_noise": Key("any", False, "input-noise sigmas (std_input; off by default at this scale)",
                           any_of=PI.FIT["input_noise"].any_of, says=PI.FIT["input_noise"].says),
        "guidance": Key("map", {}, "point parameter = the global model's local derivative it estimates",
                        values=Key("string", nonempty=True), keys_are="parameter",
                        says="a table of point parameter = local derivative name"),
        "guidance_fits": Key("string", "*", "the point fits used for the guidance (a shell pattern over their labels)"),
        "f_alpha": Key("number", 0.05, "significance level of the dependence F-tests", gt=0, lt=1),
        "figures": Key("bool", True, "draw the guidance figures"),
        "accuracy": PI.ACCURACY,
        "dt": Key("number", None, "sample spacing to assume", unit="s", gt=0),
        "source": Key("string", doc="the stage whose flights are read (default: the last stage before "
                      "multipoint-identify that makes flights)"),
    },
)


def plan(work: Workspace, config: dict[str, Any], base: Path | None, chain: list[str] | None = None) -> StageRequest:
    from ..model import model_files
    from . import check, inputs

    base = Path(base or Path.cwd())
    cfg = check(NAME, config, base=base)
    model = abspath(base / cfg["model"])
    found = inputs(work, NAME, chain, cfg)
    flights = found["flights"]
    params = {k: v for k, v in cfg.items() if k != "model"}
    params.update(model=recorded(work, base, model)[1], source=flights.stage)
    used = [*flights["tables"], *flights["index"], *found["segments"]["table"]]
    if "estimates" in found:
        used += [*found["estimates"]["estimates"], *found["estimates"]["fits"], *found["estimates"]["segments"]]
    return StageRequest(NAME, params=params, configs=list(dict.fromkeys(model_files(model))), inputs=used,
                        base=base, artefacts=found, makes=STAGE.patterns())


def run(ctx: StageContext) -> None:
    import pandas as pd

    from ..common import progress
    from ..estimation.problem import fit_options
    from ..model import load_model

    p = ctx.params
    table = PI.segment_table(ctx.artefacts["flights"], ctx.artefacts["segments"], [])
    table = PI.select(table, p.get("where"))
    if table.empty:
        raise TsidError(f"[{NAME}] where = \"{p.get('where')}\" selects no segment")
    names = list(table["segment"])
    segments = PI.load_segments(table)
    opts = fit_options({k: p[k] for k in FIT_SETTINGS if p.get(k) is not None} | {"name": FIT},
                       f"[{NAME}]")
    model_path = str(ctx.path(p["model"]))
    ctx.progress.task(f"global fit over {len(segments)} segments")
    try:
        with progress.naming(FIT):
            # no structure check: its windows (the segments) are one condition each, where the
            # global model's dependence on the condition is not resolved
            fit = PI.fit_unit(model_path, segments, names, p["dt"], opts, FIT,
                              PI.calibration_moves(table, segments, p.get("accuracy"), f"[{NAME}] "), structure=False)
    except FitFailed as err:
        raise FitFailed(f"{Path(model_path).name}: {err}") from None
    r = fit.result
    for w in fit.warnings:
        ctx.warn(f"{FIT}: {w}")
    database = load_model(model_path)
    db = identified(database, fit, segments, database.shared_references(segments, names))
    ctx.out("database.toml").write_text(db.spec.source, encoding="utf-8")

    sig = PI.sigma_columns(fit)
    est = pd.DataFrame([{"parameter": n, "kind": fit.kinds[j], "value": r.value[j], "std": r.std[j],
                         "std_corrected": r.std_corrected[j], "std_calibration": sig["std_calibration"][j],
                         "std_total_cal": sig["std_total_cal"][j], "rel_std": r.rel_std[j], "unit": fit.units[j],
                         "free": bool(r.free[j]), "flags": ",".join(r.flags[j])} for j, n in enumerate(r.names)])
    rows = []
    n_seg = fit.mask.sum(axis=1)
    for s, seg in enumerate(fit.segment_names):
        for k, out in enumerate(fit.output_names):
            rows.append({"segment": seg, "output": out, "n": int(n_seg[s]), "rms": r.rms[s, k],
                         "theil": r.theil[s, k], "noise_var": r.r[k]})
    for k, out in enumerate(fit.output_names):
        rows.append({"segment": "all", "output": out, "n": int(n_seg.sum()), "rms": r.rms_total[k],
                     "theil": r.theil_total[k], "noise_var": r.r[k]})
    cond, guide = guidance(ctx, db, fit, table, p)
    tables = {"estimates.parquet": est, "fits.parquet": pd.DataFrame(rows), "conditions.parquet": cond,
              "guidance.parquet": guide}
    for name, df in tables.items():
        PI._parquet(df, ctx.out(name))
        ctx.rows(name, len(df))
    summary = {"fit": FIT, "model": p["model"], "converged": bool(r.converged), "iterations": r.iterations,
               "det_r": r.det_r, "segments": list(fit.segment_names),
               "samples": int(n_seg.sum()), "free_parameters": int(r.free.sum()),
               "model_parameters": int(sum(1 for j, k in enumerate(fit.kinds) if k == "model" and r.free[j])),
               "warnings": fit.warnings, "range": db.spec.identified.get("range", {})}
    ctx.out("summary.json").write_text(json.dumps(summary, indent=2, default=PI._json_default) + "\n",
                                       encoding="utf-8")
    ctx.record("fit", {**{k: summary[k] for k in ("converged", "iterations", "det_r", "samples", "free_parameters")},
                       "seconds": round(r.seconds, 3)})


RANGE = {"alpha": "alpha", "mach": "mach", "flap": "flap", "h": "h", "v_tas": "v_tas"}


def identified(model, fit, segments: list[dict], references: dict[str, float] | None = None):
    """The model with the fit's estimates and their sigmas (`std`: the default column, with the
    calibration term), an [identified] table (stage, fit, std, colored, converged, segments,
    range of alpha, mach, flap, h, v_tas, the correlation of the same covariance) and its shared
    references fixed at the values of the fit (`references`)."""
    r = fit.result
    est = [j for j, k in enumerate(fit.kinds) if k == "model" and r.free[j]]
    values = {r.names[j]: float(r.value[j]) for j in est}
    std = {r.names[j]: float(PI.sigma_columns(fit)[PI.DEFAULT_SIGMA][j]) for j in est}
    ranges = {}
    for key, ch in RANGE.items():
        cols = [np.asarray(s[ch], float) for s in segments if ch in s]
        if cols:
            v = np.concatenate(cols)
            ranges[key] = [float(np.min(v)), float(np.max(v))]
    ident = {"stage": NAME, "fit": FIT, "std": PI.DEFAULT_SIGMA, "colored": r.colored,
             "converged": bool(r.converged), "segments": list(fit.segment_names), "range": ranges,
             **PI.uncertainty_tables(fit, est)}
    return model.with_values(values, std, ident, references)


def theta_cov(db, fit) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The database's parameter vector, the covariance of its parameters (model order;
    point_identify.parameter_covariance: colored residuals plus calibrate's sensor errors and the
    stated channel accuracy) and which are free."""
    r = fit.result
    at = {n: j for j, n in enumerate(r.names)}
    idx = [at[n] for n in db.param_names]
    C = np.nan_to_num(PI.parameter_covariance(fit)[np.ix_(idx, idx)])
    return np.asarray(db.theta0, float), C, np.asarray([bool(r.free[j]) for j in idx])


def condition_of(db, row: dict, refs: dict[str, float]) -> dict[str, float]:
    """Trim condition of the database at a point fit's condition (segment-table columns)."""
    cond = {"h": float(row["h"]), "v_tas": float(row["v_tas"])}
    if "mass" in row and np.isfinite(row["mass"]):
        cond["mass"] = float(row["mass"])
    if "xcg_mac" in row and np.isfinite(row["xcg_mac"]):
        geo = db.spec.aircraft
        if "xcg" in db.exo:                     # the recorded c.g. channel (m from the datum)
            cond["xcg"] = float(geo.x_mac_le - row["xcg_mac"] / 100.0 * geo.c)
        else:
            cond["xcg_mac"] = float(row["xcg_mac"])
    for n in db.exo:                            # other signals at their trim-table values
        key = f"trim_{n}"
        if n not in SET_BY_TRIM and n not in db.spec.inputs and key in row and np.isfinite(row[key]):
            cond[n] = float(row[key])
    return cond | {k: v for k, v in refs.items() if k in db.spec.references}


def references_of(db, table) -> dict[str, float]:
    """Values of the database's shared [references] over the fitted segments (column means)."""
    out = {}
    for k, ref in db.spec.references.items():
        if ref.value is not None:
            out[k] = ref.value
        elif ref.column in table.columns:
            out[k] = float(np.nanmean(table[ref.column].to_numpy(dtype=float)))
    return out


def guidance(ctx: StageContext, db, fit, table, p: dict) -> tuple[Any, Any]:
    """conditions.parquet and guidance.parquet (module docstring) and the figures; empty tables
    without point-identify estimates."""
    import pandas as pd

    from ..estimation.multipoint import dependence, derivative_sigmas

    cond_cols = list(DATABASE.parts["conditions"].columns)
    guide_cols = list(DATABASE.parts["guidance"].columns)
    found = ctx.artefacts.get("estimates")
    if found is None or not found["estimates"]:
        return pd.DataFrame(columns=cond_cols), pd.DataFrame(columns=guide_cols)
    est = pd.read_parquet(found["estimates"][0])
    fits = pd.read_parquet(found["fits"][0])
    segs = pd.read_parquet(found["segments"][0])
    labels = [f for f in dict.fromkeys(est["fit"]) if fnmatch.fnmatchcase(f, p["guidance_fits"])]
    theta, cov, free = theta_cov(db, fit)
    refs = references_of(db, table)
    mapping = dict(p["guidance"])
    rows = []
    for label in labels:
        used = fits[(fits["fit"] == label) & (fits["segment"] != "all")]["segment"].unique()
        srows = segs[segs["segment"].isin(used)]
        if srows.empty or not set(CONDITION) <= set(srows.columns):
            continue
        cols = [*CONDITION, *(f"trim_{n}" for n in db.exo if f"trim_{n}" in srows.columns)]
        point = {c: float(np.nanmean(srows[c].to_numpy(dtype=float))) for c in cols}
        point["alpha"] = point.pop("alpha_trim")
        e = est[(est["fit"] == label) & (est["kind"] == "model") & est["free"]]
        try:
            trim = db.trim(condition_of(db, point, refs), theta)
        except TsidError as err:
            ctx.warn(f"guidance: no trim of the database at fit '{label}' ({err})")
            continue
        local = local_derivatives(db, trim, theta)
        want = {n: mapping.get(n, n) for n in e["parameter"] if mapping.get(n, n) in local}
        if not want:
            continue
        keys = list(dict.fromkeys(want.values()))
        sig = dict(zip(keys, derivative_sigmas(_derivatives(db, trim, keys), theta, cov, free), strict=True))
        for _, er in e[e["parameter"].isin(list(want))].iterrows():
            d = want[er["parameter"]]
            s_pt = float(er["std_corrected"])
            dev = (local[d] - float(er["value"])) / np.hypot(s_pt, sig[d])
            rows.append({"fit": label, "parameter": er["parameter"], "derivative": d, "alpha": point["alpha"],
                         "mach": point["mach"], "h": point["h"], "v_tas": point["v_tas"],
                         "mass": point["mass"], "xcg_mac": point["xcg_mac"],
                         "point": float(er["value"]), "point_std": s_pt, "global": float(local[d]),
                         "global_std": float(sig[d]), "deviation_sigma": float(dev)})
    cond = pd.DataFrame(rows, columns=cond_cols)
    guide = []
    for par, g in cond.groupby("parameter", sort=False):
        for var in VARIABLES:
            dep = dependence(g[var].to_numpy(), g["point"].to_numpy(), g["point_std"].to_numpy(), p["f_alpha"])
            guide.append({"parameter": par, "variable": var, "n": dep.n, "F_linear": dep.F[1],
                          "p_linear": dep.p[1], "F_quadratic": dep.F[2], "p_quadratic": dep.p[2],
                          "degree": dep.degree})
    if p["figures"] and not cond.empty:
        _figures(ctx, db, theta, cond, refs)
    return cond, pd.DataFrame(guide, columns=guide_cols)


def local_derivatives(db, trim, theta) -> dict[str, float]:
    """The database's local derivatives at a trim point (Model.local_derivatives, or for the
    reduced-order form estimation.multipoint.reduced_derivatives)."""
    from ..estimation.multipoint import reduced_derivatives

    if db.spec.aircraft.integrate:
        return reduced_derivatives(db, theta, trim)
    return db.local_derivatives(trim, theta)


def _derivatives(db, trim, keys: list[str]):
    """theta -> the database's local derivatives `keys` at a fixed trim state."""
    return lambda th: np.array([local_derivatives(db, trim, th)[k] for k in keys])


def _figures(ctx: StageContext, db, theta, cond, refs) -> None:
    """Fig. 2 style: per guided parameter, the point estimates and the global model's local
    derivative along a level-flight speed sweep at the points' mean altitude, mass and c.g."""
    from ..report.conditions import derivative_figure

    mean = {k: float(cond[k].mean()) for k in ("h", "mass", "xcg_mac") if k in cond}
    speeds = np.linspace(cond["v_tas"].min(), cond["v_tas"].max(), 9)
    sweep = []
    for V in speeds:
        try:
            trim = db.trim(condition_of(db, {**mean, "v_tas": V}, refs), theta)
        except TsidError:
            continue
        sweep.append((float(trim.alpha), _mach(db, trim, theta), local_derivatives(db, trim, theta)))
    for par, g in cond.groupby("parameter", sort=False):
        d = g["derivative"].iloc[0]
        line = np.array([s[2][d] for s in sweep]) if sweep else None
        derivative_figure(ctx.out(f"figures/{PI._file_name(par)}.png"), f"{par} ({d} of the global model)",
                          g["alpha"].to_numpy(), g["mach"].to_numpy(), g["point"].to_numpy(),
                          g["point_std"].to_numpy(), g["global"].to_numpy(),
                          np.array([s[0] for s in sweep]) if sweep else None,
                          np.array([s[1] for s in sweep]) if sweep else None, line,
                          title=f"{par}: point estimates and the global model (level flight at "
                                f"{mean['h']:.0f} m over the points' speeds)")


def _mach(db, trim, theta) -> float:
    p = db.evaluate(np.asarray(theta, float)[None, :], np.asarray(trim.x0, float)[None, :],
                    np.array([[trim.signals[n] for n in db.exo]], float), 0.0)
    return float(p["mach"][0])
