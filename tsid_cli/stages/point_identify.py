"""Stage `point-identify`: estimates of a model's parameters from flight segments, by output error
or (a fit's `method`) by equation-error or stepwise regression of the model's equations
(estimation/regression.py).

Needs `flights` (the last stage before it that makes them, or the one `source` names) and, when
the pipeline has trim, `segments`. Config (pipeline.toml `[point-identify]` or CLI; the schema
in STAGE.config): `model` (model file, relative to the pipeline folder), optional `segments =
[{flight, t0, t1, name}]` (default: the trim stage's manoeuvre table when the pipeline has trim,
else every flight whole), `where` (filter over the segment table, a safe expression), `fits =
[{name, model, where, method, initial_state, biases, start, tol, max_iter, values, fix, free,
input_noise, equations, trim, f_in, f_out, ...}]` (default one fit named 'fit'; keys at the top
level, `model` and `where` included, are defaults for every fit), `source`, `group` ("all":
every selected segment in one fit, the default; "segment": one fit per segment, labelled
'<fit>/<segment>'; or a segment-table column: one fit per value), `workers` (local processes for
the independent fits when the run sets none, common/executor.py: a setting of where the work
runs, never hashed, so changing it makes nothing stale), `figures` (default true), `dt` (s:
treat samples as spaced by dt whatever `t` says, for records that join manoeuvres with time
gaps, as the published ATTAS files do),
`reference` (a TOML file of published values per fit, `read_reference`: the estimates are
compared with them).
Makes `estimates` in WORK/point-identify/: `estimates.parquet` (fit, parameter, kind, value,
std, std_corrected, colored (its definition), std_input, std_total, std_calibration, std_total_cal,
bias_input, std_bias_input, rel_std, start, unit, free, flags, description; std_input from white
noise on the recorded input channels, estimation/inputnoise.py; bias_input the pull of that
noise removed from `value` under `input_bias = "simex"` (estimation/simex.py; NaN otherwise);
reference and deviation_sigma = (value - reference) / std_total, NaN where the reference file
gives none; the flight condition the fit holds at,
CONDITION: h, v_tas, mach, alpha_trim, mass, xcg_mac, flap_deg, dsb, gear, ramp, load_state, units
in the field metadata), `fits.parquet` (fit, segment, output, n, rms, theil, noise_var: the
estimated noise variance, R's diagonal, output unit^2; per output and segment, plus segment
'all'), `residuals.parquet` (fit, segment, t s, output, measured, model, residual; output units),
`correlation.parquet` (fit, parameter, other, corr), `segments.parquet` (the segments used, with
the trim table's units), `summary.json` (per fit: model file as the manifest names it,
convergence, iterations, det R, colored, history, warnings, input-noise std per channel, the
structure check's windows, flagged parameters and per-window z, the reference's source and
largest deviations), `figures/<fit>_<segment>.png` (-2, -3, ... when split) and
`models/<fit>.toml` (the fit's model file with the estimates filled in as values, their
DEFAULT_SIGMA column as `std` and an [identified] table;
`tsid diagnose --model` takes it).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..common import channels
from ..common.files import write_parquet
from ..errors import TsidError
from ..estimation.problem import FIT_KEYS, INITIAL_MODES, INPUT_BIAS, METHODS, SENSITIVITIES, START_MODES, TRIM_MODES
from ..estimation.stats import COLORED
from ..schema import REQUIRED, Key
from ..workspace import StageContext, StageRequest, Workspace, abspath, recorded
from . import Artefact, Found, Need, Part, Stage

NAME = "point-identify"
PER_FIT = {"model", "where"}
TIME_TOL = 1e-9
NAMES = Key("list", items=Key("string"), says="a list of names")


def _increasing(v: list) -> str | None:
    ok = all(b > a for a, b in zip(v, v[1:], strict=False))
    return None if ok else "must be an increasing list of fractions between 0 and 1"


def _fit_name(v: str) -> str | None:
    ok = re.fullmatch(r"[A-Za-z0-9_.-]+", v)
    return None if ok else f"'{v}' may hold only letters, digits, '_', '.', '-'"


ACCURACY = Key("map", {}, "one-sigma accuracy of channels no stage calibrates (an engine deck's thrust): a bias in "
                "the channel's unit and a scale factor, carried into std_calibration with calibrate's errors",
               values=Key("table", keys={"bias": Key("number", 0.0, ge=0, doc="bias, the channel's unit"),
                                         "scale": Key("number", 0.0, ge=0, doc="scale factor error, fraction")}),
               keys_are="channel", says="a table of channel = { bias = number, scale = number }")

FIT = {  # one fit's settings (estimation/problem.py FitOptions); at the stage level, defaults of every fit
    "name": Key("string", nonempty=True, rule=_fit_name, doc="the fit's label (default 'fit')"),
    "model": Key("file", what="model file", doc="the model file (TOML), docs/models.md"),
    "where": Key("string", says="a string expression (a filter over the segment table)",
                 doc="which segments the fit uses, e.g. \"kind == 'elevator_3211'\""),
    "initial_state": Key("choice", choices=INITIAL_MODES, doc="where each segment's initial state comes from"),
    "biases": Key("list", items=Key("string"), says="a list of names", doc="outputs with an estimated bias"),
    "start": Key("choice", choices=START_MODES, doc="start values: the model's, or from equation error"),
    "tol": Key("number", gt=0, doc="convergence: relative change of det R"),
    "tol_sigma": Key("number", gt=0, doc="convergence also needs every free parameter's last step below this many "
                     "Cramer-Rao sigmas"),
    "colored": Key("choice", choices=COLORED, doc="colored-residual definition of std_corrected"),
    "max_iter": Key("int", ge=1, says="a positive integer", doc="iteration limit"),
    "rel_step": Key("number", gt=0, doc="relative step of the finite-difference sensitivities"),
    "sensitivities": Key("choice", choices=SENSITIVITIES, doc="forward differences, or exact (forward mode, on the "
                         "compiled backend; elsewhere differences)"),
    "values": Key("map", values=Key("number"), keys_are="parameter", says="a table of parameter = number",
                  doc="start values replacing the model's"),
    "fix": Key("list", items=Key("string"), says="a list of names", doc="parameters held at their values"),
    "free": Key("list", items=Key("string"), says="a list of names", doc="parameters estimated though fixed in "
                "the model"),
    "x0_states": Key("list", items=Key("string"), says="a list of names", doc="states whose initial values are "
                     "estimated"),
    "horizon": Key("list", items=Key("number", gt=0, lt=1), rule=_increasing,
                   says="an increasing list of fractions between 0 and 1", doc="fitted shares of each segment, "
                   "widened in turn"),
    "input_noise": Key("any", any_of=(Key("bool"), Key("map", values=Key("number", ge=0))),
                       says="true, false or a table of input channel = noise std (channel units, >= 0)",
                       doc="input-noise sigmas (std_input)"),
    "input_noise_members": Key("int", ge=2, says="an integer >= 2", doc="Monte Carlo members of the input-noise "
                               "sigmas"),
    "input_bias": Key("choice", choices=INPUT_BIAS, doc="simex: remove the bias that the input noise puts into the "
                      "estimates (refits with added noise, extrapolated to none; bias_input column)"),
    "method": Key("choice", choices=METHODS, doc="output-error, or a regression of the model's equations "
                  "(equation-error, stepwise)"),
    "equations": Key("any", any_of=(Key("list", items=Key("string", nonempty=True), nonempty=True),
                                    Key("map", values=Key("string", nonempty=True))),
                     says="a list of model quantities or a table of model quantity = measured quantity",
                     doc="what a regression fits (default: every state derivative, or the aircraft's coefficients)"),
    "trim": Key("choice", choices=TRIM_MODES, doc="regression: one constant per segment and equation (segment) or "
                "none"),
    "f_in": Key("number", gt=0, doc="stepwise: partial F to enter"),
    "f_out": Key("number", gt=0, doc="stepwise: partial F to stay"),
}
SEGMENT = {
    "flight": Key("string", REQUIRED, "the flight (its name in the workspace)"),
    "t0": Key("number", unit="s", doc="start (default: the flight's)"),
    "t1": Key("number", unit="s", doc="end (default: the flight's)"),
    "name": Key("string", doc="the segment's label (default flight@t0-t1)"),
}
CONDITION = {"h": "m", "v_tas": "m/s", "mach": "1", "alpha_trim": "rad", "mass": "kg", "xcg_mac": "%",
             "flap_deg": "deg", "dsb": "1", "gear": "1", "ramp": "1", "load_state": ""}  # where a fit's estimates hold
FALLBACK = {"h": "h", "v_tas": "v_tas", "mach": "mach", "alpha_trim": "alpha", "mass": "mass"}  # from the samples
ESTIMATES = Artefact("estimates", "local estimates of each fit's parameters, with the fits' residuals", {
    "estimates": Part("estimates.parquet", "one row per fit and parameter; value, std .. std_total in the "
                      "parameter's unit", columns={"fit": "", "parameter": "", "kind": "", "value": "", "std": "",
                                                   "std_corrected": "", "std_input": "", "std_total": "",
                                                   "std_calibration": "", "std_total_cal": "",
                                                   "bias_input": "", "std_bias_input": "",
                                                   "rel_std": "1", "start": "", "unit": "", "free": "",
                                                   "flags": "", "description": "", "reference": "",
                                                   "deviation_sigma": "1", **CONDITION}),
    "fits": Part("fits.parquet", "per fit, segment (and 'all') and output: n, rms (output unit), theil, "
                                         "noise_var (R's diagonal, output unit^2)",
                 columns={"fit": "", "segment": "", "output": "", "n": "1", "rms": "", "theil": "1", "noise_var": ""}),
    "residuals": Part("residuals.parquet", "measured, model and residual per sample (output units)",
                      columns={"fit": "", "segment": "", "t": "s", "output": "", "measured": "", "model": "",
                               "residual": ""}),
    "correlation": Part("correlation.parquet", "correlation of each pair of free parameters",
                        columns={"fit": "", "parameter": "", "other": "", "corr": "1"}),
    "segments": Part("segments.parquet", "the segments used (the segment table's rows)",
                     columns={"segment": "", "flight": "", "t0": "s", "t1": "s", "duration": "s"}),
    "summary": Part("summary.json", "per fit: model, convergence, iterations, det R, history, warnings, input "
                    "noise"),
    "figures": Part("figures/*.png", "figures/<fit>_<segment>.png: time histories"),
    "models": Part("models/*.toml", "models/<fit>.toml: the fit's model file with the estimates as values, their "
                   "default sigmas (std_total_cal) as std and an [identified] table (docs/models.md)"),
})


REFERENCE = {  # a reference file: published values per fit (read_reference)
    "source": Key("string", nonempty=True, doc="where the values come from (every fit's unless its own says)"),
    "fits": Key("map", REQUIRED, keys_are="fit name", doc="per fit name: its source and values",
                values=Key("table", keys={
                    "source": Key("string", nonempty=True, doc="where this fit's values come from"),
                    "values": Key("map", REQUIRED, values=Key("number"), keys_are="parameter",
                                  says="a table of parameter = number", doc="the published estimates"),
                })),
}


def read_reference(path: Path | str) -> dict[str, dict[str, Any]]:
    """Published values of a reference file: fit name -> {"source": text, "values": {parameter:
    value}} (parameter units as in the model file). Format: top-level `source` and one table
    `[fits.<name>]` per fit with `values = { Lp = -2.06748, ... }` and optionally its own
    `source`; every fit needs a source. Errors name the file and the key."""
    from ..common.files import read_toml
    from ..schema import check

    doc = check(REFERENCE, read_toml(path, "reference file"), f"{path}:")
    out = {}
    for name, fit in doc["fits"].items():
        source = fit.get("source", doc.get("source"))
        if not source:
            raise TsidError(f"{path}: [fits.{name}] needs a 'source' (or a top-level one): where the values come "
                            "from")
        out[str(name)] = {"source": source, "values": {str(k): float(v) for k, v in fit["values"].items()}}
    return out


def _rules(cfg: dict[str, Any], where: str, base: Path | None) -> dict[str, Any]:
    """Fit names (required with several fits, unique), a model for every fit, and the fit
    options as estimation/problem.py reads them."""
    from ..estimation.problem import fit_options

    fits = cfg["fits"]
    defaults = {k: v for k, v in cfg.items() if k in FIT_KEYS}
    names = []
    for i, f in enumerate(fits):
        if len(fits) > 1 and "name" not in f:
            raise TsidError(f"{where} fits[{i}]: 'name' is required when there are several fits")
        names.append(fit_options({k: v for k, v in f.items() if k not in PER_FIT}, f"{where} fits[{i}]",
                                 defaults).name)
        if "model" not in f and "model" not in cfg:
            raise TsidError(f"{where} 'model' (the model file) is required"
                            + (f" (fits[{i}] has none and there is no stage-level 'model')" if len(fits) > 1 else ""))
    if len(set(names)) != len(names):
        raise TsidError(f"{where} fit names must be unique (got {', '.join(names)})")
    if cfg.get("reference") and base is not None:
        for name in read_reference(base / cfg["reference"]):
            if name not in names:
                raise TsidError(f"{base / cfg['reference']}: [fits.{name}] names no fit of {where.strip()} "
                                f"(fits: {', '.join(names)})")
    return cfg


STAGE = Stage(
    name=NAME,
    doc="estimates of a model's parameters from flight segments (output error, equation error, stepwise)",
    needs=(Need("flights", key="source"), Need("segments", optional=True)),
    makes=(ESTIMATES,),
    config={
        **{k: v for k, v in FIT.items() if k != "name"},
        "fits": Key("list", [{}], nonempty=True, items=Key("table", keys=FIT), doc="the fits, each over its own "
                    "segments and model; the stage-level settings are their defaults"),
        "segments": Key("list", [], items=Key("table", keys=SEGMENT), doc="segments to use instead of the trim "
                        "stage's table (default: that table when the pipeline has trim, else every flight whole)"),
        "figures": Key("bool", True, "draw PNG time histories"),
        "dt": Key("number", None, "sample spacing to assume (records that join manoeuvres with time gaps)",
                  unit="s", gt=0),
        "group": Key("string", "all", "fits per group: 'all' selected segments together, one per 'segment', or one "
                     "per value of a segment-table column", nonempty=True,
                     says='"all", "segment" or a segment-table column name'),
        "workers": Key("int", None, "processes for independent fits (default: the machine's cores)", ge=1,
                       says="a positive integer"),
        "source": Key("string", doc="the stage whose flights are read (default: the last stage before "
                      "point-identify that makes flights)"),
        "reference": Key("file", what="reference file", doc="published values per fit (TOML; read_reference): "
                         "each estimate is shown against them, with its deviation in sigmas"),
        "accuracy": ACCURACY,
    },
    rules=_rules,
)


def plan(work: Workspace, config: dict[str, Any], base: Path | None, chain: list[str] | None = None) -> StageRequest:
    from ..model import model_files
    from . import check, inputs

    cfg = check(NAME, config, base=Path(base or Path.cwd()))
    defaults = {k: v for k, v in cfg.items() if k in FIT_KEYS}
    models, plans = [], []
    for f in cfg["fits"]:
        model = abspath(Path(base or Path.cwd()) / f.get("model", cfg.get("model")))
        models += model_files(model)
        plans.append({**{k: v for k, v in f.items() if k not in PER_FIT}, "model": recorded(work, base, model)[1],
                      "where": f.get("where", cfg.get("where"))})
    found = inputs(work, NAME, chain, cfg)
    flights = found["flights"]
    params = {
        "fits": plans, "defaults": defaults, "segments": cfg["segments"], "figures": cfg["figures"],
        "dt": cfg["dt"], "group": cfg["group"], "source": flights.stage,
    }
    if cfg["accuracy"]:
        params["accuracy"] = cfg["accuracy"]
    if cfg.get("reference"):
        ref = abspath(Path(base or Path.cwd()) / cfg["reference"])
        models.append(ref)
        params["reference"] = recorded(work, base, ref)[1]
    used = [*flights["tables"], *flights["index"], *(found["segments"]["table"] if "segments" in found else [])]
    return StageRequest(NAME, params=params, configs=list(dict.fromkeys(models)), inputs=used,
                        base=base, artefacts=found, makes=STAGE.patterns(), execution={"workers": cfg["workers"]})


def segment_table(flights: Found, trim: Found | None, segments: list[dict]) -> Any:
    """The candidate segments: flight, segment, t0, t1 (s), duration (s), parquet (the flight's
    table in the stage that made `flights`) (+ the trim table's columns when `trim` is given
    and `segments` is empty)."""
    import pandas as pd

    if not flights["index"]:
        raise TsidError(f"{flights.stage}: no flights.json; run the {flights.stage} stage again")
    index = json.loads(flights["index"][0].read_text(encoding="utf-8"))
    known = {f["flight"]: f for f in index}
    tables = {p.name: p for p in flights["tables"]}
    rows = []
    if segments:
        for i, s in enumerate(segments):
            if s["flight"] not in known:
                raise TsidError(f"[{NAME}] segments[{i}]: flight '{s['flight']}' is not in the workspace "
                                f"(ingested: {', '.join(known)})")
            f = known[s["flight"]]
            t0 = float(s.get("t0", f["t0"]))
            t1 = float(s.get("t1", f["t1"]))
            if not t1 > t0:
                raise TsidError(f"[{NAME}] segments[{i}]: t1 = {t1:g} s must be after t0 = {t0:g} s")
            name = s.get("name") or (s["flight"] if "t0" not in s and "t1" not in s else f"{s['flight']}@{t0:g}-{t1:g}")
            rows.append({"segment": str(name), "flight": s["flight"], "t0": t0, "t1": t1})
    elif trim is not None:
        path = trim["table"][0]
        table = pd.read_parquet(path)
        for col in ("flight", "t0", "t1"):
            if col not in table.columns:
                raise TsidError(f"{path}: column '{col}' missing")
        if "segment" not in table.columns:
            table["segment"] = [f"{f}@{a:g}-{b:g}" for f, a, b in zip(table.flight, table.t0, table.t1, strict=True)]
        rows = table.to_dict("records")
    else:
        rows = [{"segment": n, "flight": n, "t0": float(f["t0"]), "t1": float(f["t1"])} for n, f in known.items()]
    table = pd.DataFrame(rows)
    if table["segment"].duplicated().any():
        dup = table["segment"][table["segment"].duplicated()].iloc[0]
        raise TsidError(f"[{NAME}] segment name '{dup}' appears twice; give each segment a distinct 'name'")
    table["duration"] = table["t1"] - table["t0"]
    missing = [f for f in dict.fromkeys(table["flight"]) if f not in known or known[f]["parquet"] not in tables]
    if missing:
        raise TsidError(f"flight {missing[0]}: no table in the {flights.stage} stage; run it again")
    table["parquet"] = [str(tables[known[f]["parquet"]]) for f in table["flight"]]
    return table


def select(table, where: str | None) -> Any:
    """Rows of the segment table for which `where` is true (the segment stage's safe filter:
    the model engine's expression compiler over the table's columns, never eval)."""
    if not where:
        return table
    from ..segment.select import where as mask_of

    columns = {c: table[c].to_numpy() for c in table.columns if c != "parquet"}
    return table[mask_of(columns, where)].reset_index(drop=True)


def load_segments(table) -> list[dict[str, np.ndarray]]:
    """Each segment's samples t0 <= t <= t1 as a dict of channel -> array (SI units); a segment
    of the trim stage's table also carries its row (under `TRIM_ROW`, for the model's [references])."""
    import pandas as pd

    from ..model import TRIM_ROW

    trim_row = bool(set(table.columns) - {"segment", "flight", "t0", "t1", "duration", "parquet"})
    cache: dict[str, Any] = {}
    out = []
    for row in table.itertuples(index=False):
        if row.parquet not in cache:
            cache[row.parquet] = pd.read_parquet(row.parquet)
        df = cache[row.parquet]
        t = df["t"].to_numpy()
        keep = (t >= row.t0 - TIME_TOL) & (t <= row.t1 + TIME_TOL)
        if keep.sum() < 3:
            raise TsidError(f"segment {row.segment}: fewer than 3 samples between t0 = {row.t0:g} s and "
                            f"t1 = {row.t1:g} s in flight {row.flight}")
        out.append({c: df[c].to_numpy(dtype=float)[keep] for c in df.columns})
        if trim_row:
            out[-1][TRIM_ROW] = {k: v for k, v in row._asdict().items() if k != "parquet"}
    return out


def calibration_moves(table, segments: list[dict], accuracy: dict[str, dict] | None = None, where: str = ""
                      ) -> tuple[list[str], np.ndarray, list[list[dict]]] | None:
    """The sensor errors the segments' flights were calibrated with, their covariance and, per
    segment and error, how the corrected channels move (estimation/calibration.py); errors of
    flights calibrated one by one are kept apart ('<flight>:<error>', block-diagonal). Then the
    stated `accuracy` of uncalibrated channels (channel -> {bias, scale}, one sigma): errors
    'bias_<channel>' (moves the channel by 1) and 'scale_<channel>' (by its value), common to
    every segment (a channel in none of the segments is an error, `where` naming the setting).
    None when there is neither."""
    import pyarrow.parquet as pq

    from ..calibrate.moves import calibration_of, flight_moves
    from ..estimation.calibration import segment_moves

    per_flight: dict[str, Any] = {}
    blocks: dict[str, tuple[list[str], np.ndarray]] = {}
    for path in dict.fromkeys(table["parquet"]):
        md = {k.decode(): v.decode() for k, v in (pq.read_schema(path).metadata or {}).items()}
        cal = calibration_of(md)
        if not cal or not cal.get("covariance"):
            continue
        import pandas as pd

        df = pd.read_parquet(path)
        got = flight_moves({c: df[c].to_numpy(dtype=float) for c in df.columns}, cal)
        if got is None:
            continue
        names, cov, moves = got
        key = json.dumps([names, cov.tolist()])
        blocks.setdefault(key, (names, cov))
        per_flight[path] = (key, df["t"].to_numpy(dtype=float), moves)
    for c in accuracy or {}:
        if not any(c in s for s in segments):
            raise TsidError(f"{where}accuracy: channel '{c}' is in none of the flights (its name in the channel map?)")
    stated = [(c, kind, float(spec[kind])) for c, spec in (accuracy or {}).items() for kind in ("bias", "scale")
              if spec.get(kind)]
    if not per_flight and not stated:
        return None
    keys = list(blocks)
    shared = len(keys) == 1
    errors, offsets = [], {}
    for key in keys:
        offsets[key] = len(errors)
        flight = next(str(r.flight) for r in table.itertuples() if per_flight.get(r.parquet, ("",))[0] == key)
        errors += [n if shared else f"{flight}:{n}" for n in blocks[key][0]]
    n_cal = len(errors)
    errors += [f"{kind}_{c}" for c, kind, _ in stated]
    cov_e = np.zeros((len(errors), len(errors)))
    for key in keys:
        o, n = offsets[key], len(blocks[key][0])
        cov_e[o:o + n, o:o + n] = blocks[key][1]
    for i, (_, _, sigma) in enumerate(stated):
        cov_e[n_cal + i, n_cal + i] = sigma * sigma
    out = []
    for row, seg in zip(table.itertuples(index=False), segments, strict=True):
        per = [{} for _ in errors]
        if row.parquet in per_flight:
            key, t, moves = per_flight[row.parquet]
            keep = (t >= row.t0 - TIME_TOL) & (t <= row.t1 + TIME_TOL)
            for i, m in enumerate(segment_moves(moves, keep)):
                per[offsets[key] + i] = m
        for i, (c, kind, _) in enumerate(stated):
            if c in seg:
                x = np.asarray(seg[c], float)
                per[n_cal + i] = {c: np.ones_like(x) if kind == "bias" else x}
        out.append(per)
    return errors, cov_e, out


def _structure_summary(fit) -> dict:
    """summary.json's `structure`: the windows, the flagged parameters and each free model
    parameter's move z per window (null where a window does not resolve it)."""
    st, r = fit.structure, fit.result
    z = {r.names[j]: [float(v) if np.isfinite(v) else None for v in st.z[:, j]]
         for j in np.flatnonzero(r.free) if fit.kinds[j] == "model"}
    return {"windows": st.windows, "flagged": st.flagged, "z": z}


def fit_unit(model, segments: list[dict], names: list[str], dt: float | None, options, label: str,
             calibration: tuple | None = None, structure: bool = True):
    """One independent fit (a work unit for a worker process): load, prepare, estimate, the
    input-noise covariance unless the fit's `input_noise` is false, and the calibration
    covariance when the flights carry one (`calibration`: errors, their covariance, moves per
    segment; estimation/calibration.py), and the structure check unless `structure` is false.
    Its fit steps are noted to the progress reporter under `label`."""
    from ..common import progress

    with progress.naming(label):
        return _fit_unit(model, segments, names, dt, options, label, calibration, structure)


def _fit_unit(model, segments: list[dict], names: list[str], dt: float | None, options, label: str,
              calibration: tuple | None, structure: bool = True):
    from ..estimation.problem import run_fit
    from ..model import load_model

    model = load_model(model) if isinstance(model, str | Path) else model
    data = model.prepare(segments, names=names, dt=dt)
    if options.method != "output-error":
        from ..estimation import regression

        return regression.run(model, data, segments, options, names, where=f"fit '{label}'")
    fit = run_fit(model, data, options, names, where=f"fit '{label}'", segments=segments)
    if options.input_noise is not False:
        from ..estimation.inputnoise import propagate

        given = options.input_noise if isinstance(options.input_noise, dict) else None
        fit.input_noise = propagate(model, data, fit, segments, given=given, members=options.input_noise_members,
                                    where=f"fit '{label}'")
        fit.warnings += fit.input_noise.warnings
        if options.input_bias == "simex":
            from ..estimation.simex import simex

            fit.simex = simex(model, fit, segments, fit.input_noise, dt=dt, where=f"fit '{label}'")
            fit.warnings += fit.simex.warnings
    if structure:
        from ..estimation.structure import structure_check

        fit.structure = structure_check(model, data, fit)       # after the input noise: its members count
        for n in fit.structure.flagged:
            fit.result.flags[fit.result.names.index(n)].append("structure")
        fit.warnings += fit.structure.warnings
    if calibration is not None:
        from ..estimation.calibration import propagate_calibration

        errors, cov_e, moves = calibration
        fit.calibration = propagate_calibration(model, data, fit, segments, moves, cov_e, errors)
        fit.warnings += fit.calibration.warnings
    sx = fit.simex
    if sx is not None:          # last: every sigma and check is of the fit as estimated
        fit.result.value[: len(sx.bias)] -= np.nan_to_num(sx.bias)
    return fit


def groups_of(table, group: str) -> list[tuple[str, list[int]]]:
    """Row indices of the segment table fitted together: all, each segment, or equal values of a column."""
    if group == "all":
        return [("", list(range(len(table))))]
    if group == "segment":
        return [(str(s), [i]) for i, s in enumerate(table["segment"])]
    if group not in table.columns or group == "parquet":
        raise TsidError(f"[{NAME}] group = '{group}': no such segment-table column "
                        f"(columns: {', '.join(c for c in table.columns if c != 'parquet')})")
    out: dict[str, list[int]] = {}
    for i, v in enumerate(table[group]):
        out.setdefault(f"{v:g}" if isinstance(v, float) else str(v), []).append(i)
    return list(out.items())


def run(ctx: StageContext) -> None:
    import pandas as pd

    from ..common import executor
    from ..errors import FitFailed
    from ..estimation.problem import fit_options
    from ..model import load_model

    p = ctx.params
    table = segment_table(ctx.artefacts["flights"], ctx.artefacts.get("segments"), p["segments"])
    chosen = [select(table.assign(row=range(len(table))), f["where"]) for f in p["fits"]]
    for f, sel in zip(p["fits"], chosen, strict=True):
        if sel.empty:
            raise TsidError(f"--where \"{f['where']}\" selects no segment"
                            + (f" (fit '{f['name']}')" if len(p["fits"]) > 1 else ""))
    used = sorted({int(r) for sel in chosen for r in sel["row"]})
    table = table.iloc[used].reset_index(drop=True)
    at = {old: new for new, old in enumerate(used)}
    seg_names = list(table["segment"])
    segments = load_segments(table)
    units = []
    for i, (raw, sel) in enumerate(zip(p["fits"], chosen, strict=True)):
        opt = fit_options({k: v for k, v in raw.items() if k not in PER_FIT}, f"[{NAME}] fits[{i}]", p["defaults"])
        rows_of = [at[int(r)] for r in sel["row"]]
        groups = groups_of(sel.drop(columns=["row"]), p["group"])
        for label, rows in groups:
            name = opt.name if len(groups) == 1 else f"{opt.name}/{label}"
            units.append((name, opt, [rows_of[j] for j in rows], str(ctx.path(raw["model"])), raw["model"]))
    unit_of = {name: model for name, _, _, model, _ in units}
    rows_of_unit = {name: rows for name, _, rows, _, _ in units}
    cal = calibration_moves(table, segments, p.get("accuracy"), f"[{NAME}] ")

    def cal_of(opt, rows):
        if cal is None or opt.method != "output-error":
            return None
        return cal[0], cal[1], [cal[2][j] for j in rows]

    texts = {path: load_model(path) for path in dict.fromkeys(u[3] for u in units)}  # travel as file text
    jobs = [(texts[model], [segments[j] for j in rows], [seg_names[j] for j in rows], p["dt"], opt, name,
             cal_of(opt, rows)) for name, opt, rows, model, _ in units]
    ctx.progress.task("fits", len(units))
    try:
        fits = executor.current().map(fit_unit, jobs, ctx.progress, cap=ctx.request.execution.get("workers"),
                                      items=[u[0] for u in units])
    except FitFailed as err:
        models = {Path(u[3]).name for u in units}
        raise FitFailed(f"{', '.join(sorted(models))}: {err}") from None
    refs = read_reference(ctx.path(p["reference"])) if p.get("reference") else {}
    est_rows, fit_rows, res_rows, corr_rows, summary = [], [], [], [], []
    ctx.progress.task("results" + (" and figures" if p["figures"] else ""), len(units))
    for (label, _, _, _, model), fit in zip(units, fits, strict=True):
        r = fit.result
        names = fit.segment_names
        for w in fit.warnings:
            ctx.warn(f"fit '{label}': {w}")
        noise, calib = fit.input_noise, getattr(fit, "calibration", None)
        sig = sigma_columns(fit)
        std_input, std_total = sig["std_input"], sig["std_total"]
        std_cal, std_total_cal = sig["std_calibration"], sig["std_total_cal"]
        sx = fit.simex
        bias_in = sx.bias if sx is not None else np.full(len(r.names), np.nan)
        bias_in_std = sx.std if sx is not None else np.full(len(r.names), np.nan)
        ref, dev = reference_columns(refs.get(label), r.names, r.value, std_total, p.get("reference", ""), label)
        cond = condition(table, segments, rows_of_unit[label])
        for j, name in enumerate(r.names):
            est_rows.append({
                "fit": label, "parameter": name, "kind": fit.kinds[j], "value": r.value[j],
                "std": r.std[j], "std_corrected": r.std_corrected[j], "colored": r.colored,
                "std_input": std_input[j],
                "std_total": std_total[j], "std_calibration": std_cal[j], "std_total_cal": std_total_cal[j],
                "bias_input": bias_in[j], "std_bias_input": bias_in_std[j], "rel_std": r.rel_std[j],
                "start": fit.start[j], "unit": fit.units[j], "free": bool(r.free[j]),
                "flags": ",".join(r.flags[j]), "description": fit.descriptions[j],
                "reference": ref[j], "deviation_sigma": dev[j], **cond,
            })
        n_seg = fit.mask.sum(axis=1)
        for s, seg in enumerate(names):
            for k, out in enumerate(fit.output_names):
                fit_rows.append({"fit": label, "segment": seg, "output": out, "n": int(n_seg[s]),
                                 "rms": r.rms[s, k], "theil": r.theil[s, k], "noise_var": r.r[k]})
        for k, out in enumerate(fit.output_names):
            fit_rows.append({"fit": label, "segment": "all", "output": out, "n": int(n_seg.sum()),
                             "rms": r.rms_total[k], "theil": r.theil_total[k], "noise_var": r.r[k]})
        for s, seg in enumerate(names):
            m = fit.mask[s]
            for k, out in enumerate(fit.output_names):
                res_rows.append(pd.DataFrame({
                    "fit": label, "segment": seg, "t": fit.t[s, m], "output": out,
                    "measured": fit.z[s, m, k], "model": r.y[s, m, k], "residual": r.residuals[s, m, k],
                }))
        free = np.flatnonzero(r.free)
        for a in free:
            for b in free:
                corr_rows.append({"fit": label, "parameter": r.names[a], "other": r.names[b],
                                  "corr": r.corr[a, b]})
        summary.append({
            "fit": label, "model": model, "method": fit.options.method, "converged": r.converged,
            "iterations": r.iterations,
            "det_r": r.det_r, "initial_state": fit.initial_state,
            "colored": r.colored,
            "segments": names, "outputs": fit.output_names, "r": r.r.tolist(),
            "history": [h.__dict__ for h in r.history], "warnings": fit.warnings,
            **_noise_summary(noise), **_calibration_summary(calib, r.names),
            **({"input_bias": {"method": "simex", "pairs": fit.simex.pairs, "lambdas": list(fit.simex.lambdas)}}
               if fit.simex else {}),
            **({"structure": _structure_summary(fit)} if getattr(fit, "structure", None) is not None else {}),
            **_reference_summary(refs.get(label), ref, dev, r.value),
            **({"regression": fit.regression} if fit.regression is not None else {}),
        })
        if p["figures"]:
            _figures(ctx, fit, label)
        ctx.out(f"models/{_file_name(label)}.toml").write_text(
            identified_model(unit_of[label], fit, label, [segments[j] for j in rows_of_unit[label]]),
            encoding="utf-8")
        ctx.progress.advance(item=label)
    tables = {
        "estimates.parquet": pd.DataFrame(est_rows),
        "fits.parquet": pd.DataFrame(fit_rows),
        "residuals.parquet": pd.concat(res_rows, ignore_index=True),
        "correlation.parquet": pd.DataFrame(corr_rows, columns=["fit", "parameter", "other", "corr"]),
        "segments.parquet": table.drop(columns=["parquet"]),
    }
    units_of = {"estimates.parquet": CONDITION, "segments.parquet": table_units(ctx.artefacts.get("segments"), table)}
    for name, df in tables.items():
        _parquet(df, ctx.out(name), units_of.get(name, {}))
        ctx.rows(name, len(df))
    ctx.out("summary.json").write_text(json.dumps({"fits": summary}, indent=2, default=_json_default) + "\n",
                                       encoding="utf-8")
    ctx.record("fits", [{**{k: s[k] for k in ("fit", "converged", "iterations", "det_r")}, **seconds(fit)}
                        for s, fit in zip(summary, fits, strict=True)])


RANGE_CHANNELS = ("alpha", "mach", "flap", "h", "v_tas")
DEFAULT_SIGMA = "std_total_cal"   # the sigma a model file's `std` and the tables report (docs/estimation.md,
                                  # "Which sigma to read": the Monte Carlo study that chose it)


def sigma_columns(fit) -> dict[str, np.ndarray]:
    """Every sigma column of a fit [P] (parameter units): std (Cramer-Rao), std_corrected, std_input
    (NaN without the input-noise term), std_total, std_calibration (NaN without a calibration
    covariance) and std_total_cal."""
    r = fit.result
    noise, calib = fit.input_noise, getattr(fit, "calibration", None)
    nan = np.full(len(r.names), np.nan)
    total = noise.total(r.std_corrected) if noise is not None else r.std_corrected
    return {"std": r.std, "std_corrected": r.std_corrected, "std_input": noise.std if noise is not None else nan,
            "std_total": total, "std_calibration": calib.std if calib is not None else nan,
            "std_total_cal": calib.total(total) if calib is not None else total}


def identified_model(model_path: str, fit, label: str, segments: list[dict]) -> str:
    """The fit's model file with the estimated values and their default sigmas (`std`, the column
    DEFAULT_SIGMA names) filled in, an [identified] table: stage, fit, which sigma `std` holds, the segments and
    the condition range (alpha, mach, flap rad, h m, v_tas m/s: lowest and highest sample), and the
    shared references fixed at the values of the fit."""
    from ..model import load_model

    model = load_model(model_path)
    r = fit.result
    est = [j for j, k in enumerate(fit.kinds) if k == "model" and r.free[j]]
    values = {r.names[j]: float(r.value[j]) for j in est}
    std = {r.names[j]: float(sigma_columns(fit)[DEFAULT_SIGMA][j]) for j in est}
    ranges = {}
    for ch in RANGE_CHANNELS:
        cols = [np.asarray(s[ch], float) for s in segments if ch in s]
        if cols:
            v = np.concatenate(cols)
            ranges[ch] = [float(np.min(v)), float(np.max(v))]
    ident = {"stage": NAME, "fit": label, "std": DEFAULT_SIGMA, "colored": r.colored,
             "converged": bool(r.converged), "segments": list(fit.segment_names), "range": ranges,
             **uncertainty_tables(fit, est)}
    refs = model.shared_references(segments, list(fit.segment_names))
    return model.with_values(values, std, ident, refs).spec.source


def parameter_covariance(fit) -> np.ndarray | None:
    """The covariance of a fit's parameters [P, P] that identified files and the multipoint
    derivative sigmas carry: colored residuals (else Cramer-Rao) plus the calibration term where
    the fit has one (the input-noise term has no covariance of its own: it is in `std` only)."""
    r = fit.result
    cov = r.cov_corrected if r.cov_corrected is not None else r.cov
    if cov is None:
        return None
    cal = getattr(fit, "calibration", None)
    return np.asarray(cov, float) + (np.nan_to_num(cal.cov) if cal is not None else 0.0)


def uncertainty_tables(fit, est: list[int]) -> dict:
    """An identified model's [identified.correlation] of the estimated parameters `est` (indices
    into the fit's) from `parameter_covariance`, and with a calibration term its
    [identified.calibration] (d parameter / d error, the errors' sigmas)."""
    from ..model import calibration_table, correlation_table

    r = fit.result
    cov = parameter_covariance(fit)
    if cov is None or not est:
        return {}
    names = [r.names[j] for j in est]
    out = {"correlation": correlation_table(names, cov[np.ix_(est, est)])}
    cal = getattr(fit, "calibration", None)
    if cal is not None and cal.errors:
        out["calibration"] = calibration_table(names, cal.errors, np.asarray(cal.jacobian)[est], cal.sigma)
    return out


def _file_name(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label)
def reference_columns(ref: dict | None, names: list[str], value: np.ndarray, sigma: np.ndarray, file: str,
                      label: str) -> tuple[np.ndarray, np.ndarray]:
    """Each parameter's published value and (value - reference) / sigma (NaN where none); a
    reference naming a parameter the fit does not have is an error naming the file."""
    out = np.full(len(names), np.nan)
    if ref is None:
        return out, out.copy()
    for k, v in ref["values"].items():
        if k not in names:
            raise TsidError(f"{file}: [fits.{label}] values: '{k}' is not a parameter of fit '{label}' "
                            f"(parameters: {', '.join(names)})")
        out[names.index(k)] = v
    with np.errstate(invalid="ignore", divide="ignore"):
        return out, (np.asarray(value, float) - out) / np.asarray(sigma, float)


def _reference_summary(ref: dict | None, values: np.ndarray, dev: np.ndarray, est: np.ndarray) -> dict[str, Any]:
    """summary.json entry of a fit's reference: source, count, largest |deviation| in sigmas and
    largest relative deviation."""
    if ref is None:
        return {}
    have = np.isfinite(values)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.abs(est[have] / values[have] - 1.0)
    sig = np.abs(dev[have])
    return {"reference": {"source": ref["source"], "parameters": int(have.sum()),
                          "max_abs_deviation_sigma": float(np.nanmax(sig)) if sig.size else None,
                          "max_rel_deviation": float(np.nanmax(rel)) if rel.size else None}}


def _calibration_summary(calib, names: list[str]) -> dict[str, Any]:
    """summary.json entry of a fit's calibration term: the sensor errors and, per parameter whose
    calibration sigma is known, the error it follows most (name, correlation)."""
    if calib is None:
        return {}
    follows = {}
    if calib.errors:
        for j, n in enumerate(names):
            row = calib.correlation[j]
            if np.isfinite(row).any() and calib.std[j] > 0:
                i = int(np.nanargmax(np.abs(row)))
                follows[n] = [calib.errors[i], round(float(row[i]), 3)]
    return {"calibration": {"errors": calib.errors, "follows": follows}}


def seconds(fit) -> dict[str, float]:
    """A fit's wall-clock times (s), for the manifest: the artefacts hold only what does not
    depend on the machine, so they are the same bytes wherever the fit ran."""
    out = {"seconds": round(fit.result.seconds, 4)}
    if fit.input_noise is not None:
        out["input_noise_seconds"] = round(fit.input_noise.seconds, 4)
    if fit.simex is not None:
        out["simex_seconds"] = round(fit.simex.seconds, 4)
    return out


def _noise_summary(noise) -> dict[str, Any]:
    """summary.json entries of a fit's input-noise term (false when switched off)."""
    if noise is None:
        return {"input_noise": False}
    err = noise.mc_error[np.isfinite(noise.mc_error)]
    return {"input_noise": noise.sigma_of(), "input_noise_given": noise.given,
            "input_noise_members": noise.members, "input_noise_mc_error": float(err.max()) if len(err) else 0.0}


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _parquet(df, path: Path, units: dict[str, str] | None = None) -> None:
    write_parquet(path, df, {"t": channels.unit("t"), **(units or {})})


def condition(table, segments: list[dict[str, np.ndarray]], rows: list[int]) -> dict[str, Any]:
    """The flight condition a fit's estimates hold at (CONDITION, SI units as named there): the
    mean over its segments of the segment table's values (trim's: at each manoeuvre's start),
    else of the segments' samples (FALLBACK's channels); a text column's values joined by ','
    where they differ; NaN (or '') where neither has it."""
    from pandas.api.types import is_bool_dtype, is_numeric_dtype

    out: dict[str, Any] = {}
    for key in CONDITION:
        if key in table.columns:
            vals = table[key].iloc[rows]
            if not is_numeric_dtype(vals) or is_bool_dtype(vals):
                out[key] = ",".join(dict.fromkeys(str(v) for v in vals if v is not None and v == v))
            else:
                v = vals.to_numpy(dtype=float)
                out[key] = float(np.nanmean(v)) if np.isfinite(v).any() else np.nan
        elif key in FALLBACK and all(FALLBACK[key] in segments[j] for j in rows):
            out[key] = float(np.mean([np.nanmean(segments[j][FALLBACK[key]]) for j in rows]))
        else:
            out[key] = "" if CONDITION[key] == "" else np.nan
    return out


def table_units(trim: Found | None, table) -> dict[str, str]:
    """Column -> unit of the segment table used: the trim table's field metadata, and s for the
    times."""
    import pyarrow.parquet as pq

    units = {c: "s" for c in ("t0", "t1", "duration")}
    if trim is not None and trim["table"]:
        schema = pq.read_schema(trim["table"][0])
        units.update({f.name: (f.metadata or {}).get(b"unit", b"").decode() for f in schema if f.metadata})
    return {c: u for c, u in units.items() if c in table.columns and u}


def _figures(ctx: StageContext, fit, label: str) -> None:
    """Per segment the measured outputs against the model with residuals and fit statistics,
    then the inputs: figures/<fit>_<segment>.png, and -2, -3, ... when the panels need more
    than one figure (report.figures.pages)."""
    from ..estimation.problem import _unit_of
    from ..report.figures import pages, time_histories

    r = fit.result
    for s, seg in enumerate(fit.segment_names):
        m = fit.mask[s]
        outs = [(o, _unit_of(o), fit.z[s, m, k], r.y[s, m, k]) for k, o in enumerate(fit.output_names)]
        ins = [(n, _unit_of(n), fit.u[s, m, k]) for k, n in enumerate(fit.input_names)] if fit.u.size else []
        stats = [{"rms": float(r.rms[s, k]), "theil": float(r.theil[s, k])} for k in range(len(outs))]
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{label}_{seg}")
        split = pages(len(outs), len(ins))
        for i, (ko, ki) in enumerate(split):
            name = safe if i == 0 else f"{safe}-{i + 1}"
            time_histories(ctx.out(f"figures/{name}.png"), fit.t[s, m], [outs[k] for k in ko], [ins[k] for k in ki],
                           title=f"{label}: {seg}" + (f" ({i + 1}/{len(split)})" if len(split) > 1 else ""),
                           stats=[stats[k] for k in ko])


def summary(work: Workspace) -> dict[str, Any]:
    """The last run's fits with their estimates (for printing): summary.json plus estimates."""
    import pandas as pd

    folder = work.stage_dir(NAME)
    doc = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    est = pd.read_parquet(folder / "estimates.parquet")
    for fit in doc["fits"]:
        rows = est[est["fit"] == fit["fit"]]
        fit["estimates"] = [
            {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r.items() if k != "fit"}
            for r in rows.to_dict("records")
        ]
        fit.pop("history", None)
    return doc
