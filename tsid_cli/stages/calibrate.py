"""Stage `calibrate`: data compatibility and corrected channels for every ingested flight.

Config (pipeline.toml [calibrate] or `tsid calibrate --config FILE`, every key optional; the
schema in STAGE.config, defaults and units in docs/calibrate.md): channels, outputs, estimate,
per_segment, skews, position_error, pool, fit_flights, excitation_deg_s, segment_s, decimate,
sensors, cg, breaks, break_s, stuck_s, max_rms, figures, gravity, earth_rotation (a round,
rotating earth: calibrate/earth.py; an estimated input bias that matches a term the chosen
kinematics leave out is warned about), wind and wind_knot_s (a wind estimated per segment, steady
or varying, with the INS ground velocities among the outputs: flights in turbulence). Needs
`flights` (ingest's: the tables and their index, whose sensor locations place the vanes and the
IMU). Checks every flight has the reconstruction's channels and that no vane or gyro is stuck; fits the flight-path
reconstruction (pooled over the excited flights, or per flight; the biases and scale factors in
`per_segment` once per reconstruction segment); checks every flight's residuals against `max_rms`.
Makes `flights` in WORK/calibrate/: <flight>.parquet (the ingest columns with corrections
applied, plus new channels, and `<name>_meas` copies of the changed ones) and flights.json (the
index it read), and `compatibility`: compatibility.json and figures/<flight>.png. Errors name
the flight and the channel.
"""

from __future__ import annotations

import fnmatch
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..calibrate.earth import GRAVITY
from ..calibrate.names import GROUND, INPUTS
from ..calibrate.names import OUTPUTS as AIR_AND_ATTITUDE
from ..common import channels
from ..common.files import write_parquet
from ..errors import TsidError
from ..schema import Key
from ..workspace import StageContext, StageRequest, Workspace
from . import Artefact, Need, Part, Stage
from .ingest import FLIGHTS

STAGE_NAME = "calibrate"
OUTPUTS = (*AIR_AND_ATTITUDE, *GROUND)
WIND = ("none", "steady", "varying")
DEFAULTS: dict[str, Any] = {
    "channels": {},
    "outputs": list(AIR_AND_ATTITUDE),
    "estimate": ["bias_ax", "bias_ay", "bias_az", "bias_p", "bias_q", "bias_r",
                 "scale_alpha", "bias_alpha", "scale_beta", "bias_beta"],
    "per_segment": [],
    "skews": [],
    "position_error": False,
    "pool": False,
    "fit_flights": [],
    "excitation_deg_s": [1.0, 0.2, 0.3],
    "segment_s": 35.0,
    "decimate": 1,
    "sensors": {},
    "cg": [0.0, 0.0, 0.0],
    "breaks": ["load_release"],
    "break_s": [0.5, 5.0],
    "stuck_s": 3.0,
    "max_rms": {"v_tas": 1.0, "alpha": 0.3, "beta": 0.3, "phi": 0.3, "theta": 0.3, "psi": 0.3, "h": 5.0,
                "v_north": 1.0, "v_east": 1.0, "v_down": 1.0},
    "figures": True,
    "gravity": "standard",
    "earth_rotation": False,
    "wind": "none",
    "wind_knot_s": 2.0,
}
SENSOR_ROLES = ("alpha", "beta", "pitot", "accel", "ins")
TURBULENT_M_S = 0.5   # wind variation (RMS within segments) above half of light turbulence's 1 m/s: a warning


COMPATIBILITY = Artefact("compatibility", "sensor errors with sigmas, residuals per flight, figures", {
    "report": Part("compatibility.json", "mode, fit_flights, errors [{name, value, std, std_corrected, std_total, "
                   "unit, estimated}], covariance {names, units, corrected, total} of the estimated errors (per flight "
                   "when not pooled), flights {<flight>: {errors, residual_rms (rad, m/s, m), max_rms, pass, "
                   "channels_failed, segments [[t0, t1] s], iterations, converged, with a wind model wind {mean, "
                   "variation_rms} m/s north, east, down}}"),
    "figures": Part("figures/*.png", "figures/<flight>.png (-2, ... when split): measured and reconstructed "
                                     "outputs with residuals"),
})
NUMBERS3 = Key("number")


def _rules(cfg: dict[str, Any], where: str, base: Path | None) -> dict[str, Any]:
    """What the schema cannot say: sensor-error names against outputs, skews and position error,
    per-segment errors among the estimated ones, max_rms over the defaults."""
    cfg["outputs"] = [o for o in OUTPUTS if o in cfg["outputs"]]
    known = {f"{k}_{c}" for k in ("bias", "scale") for c in (*INPUTS, *cfg["outputs"])}
    known |= {f"skew_{c}" for c in cfg["skews"]} | ({"pe_k0", "pe_kalpha"} if cfg["position_error"] else set())
    bad = next((e for e in cfg["estimate"] if e not in known), None)
    if bad is not None:
        raise TsidError(f"{where} 'estimate': unknown sensor error {bad!r} (known: {', '.join(sorted(known))}; "
                        "skews need 'skews', pe_* needs position_error = true)")
    for e in cfg["per_segment"]:
        if e not in cfg["estimate"]:
            raise TsidError(f"{where} 'per_segment': {e!r} is not in 'estimate' (a per-segment error must be "
                            "estimated)")
        if not e.startswith(("bias_", "scale_")):
            raise TsidError(f"{where} 'per_segment': {e!r} cannot vary by segment (biases and scale factors can)")
    cfg["per_segment"] = list(dict.fromkeys(cfg["per_segment"]))
    ground = [o for o in GROUND if o in cfg["outputs"]]
    if cfg["wind"] == "none" and ground:
        raise TsidError(f"{where} 'outputs': the ground velocities ({', '.join(ground)}) need a wind model "
                        "(wind = \"steady\" or \"varying\"): without one the velocity states are air-relative")
    if cfg["wind"] != "none" and not {"v_north", "v_east"} <= set(ground):
        raise TsidError(f"{where} 'wind': a wind model needs the ground velocities v_north and v_east (and "
                        "v_down for the vertical wind) among 'outputs'")
    cfg["max_rms"] = {**DEFAULTS["max_rms"], **cfg["max_rms"]}
    return cfg


def _key(name: str, **kw) -> Key:
    return Key(default=DEFAULTS[name], **kw)


STAGE = Stage(
    name=STAGE_NAME,
    doc="data compatibility: sensor errors by flight-path reconstruction, and corrected flights",
    needs=(Need("flights"),),
    makes=(FLIGHTS, COMPATIBILITY),
    config={
        "channels": _key("channels", kind="map", choices=OUTPUTS, values=Key("string"), keys_are="reconstruction "
                         "output", doc="data channel of a reconstruction output (default: the output's name; alpha "
                         "and beta: <name>_vane, then <name>)"),
        "outputs": _key("outputs", kind="list", nonempty=True, items=Key("choice", choices=OUTPUTS),
                        doc="reconstructed outputs"),
        "estimate": _key("estimate", kind="list", items=Key("string"), doc="sensor errors estimated: bias_<channel>, "
                         "scale_<channel>, skew_<channel> (with skews), pe_k0 and pe_kalpha (with position_error)"),
        "per_segment": _key("per_segment", kind="list", items=Key("string"), says="a list of sensor-error names "
                            "from 'estimate'", doc="biases and scale factors estimated once per segment"),
        "skews": _key("skews", kind="list", items=Key("choice", choices=(*INPUTS, *OUTPUTS)),
                      doc="channels with an estimated time skew"),
        "position_error": _key("position_error", kind="bool", doc="static-source position error dp/qc = k0 + "
                               "k_alpha alpha"),
        "pool": _key("pool", kind="bool", doc="one set of sensor errors for all flights"),
        "fit_flights": _key("fit_flights", kind="list", items=Key("string"), says="a list of flight names or "
                            "patterns", doc="flights of the pooled fit (default: those excited enough)"),
        "excitation_deg_s": _key("excitation_deg_s", kind="list", length=3, items=NUMBERS3, unit="deg/s",
                                 doc="std of p, q, r a flight needs to join the pooled fit"),
        "segment_s": _key("segment_s", kind="number", gt=0, unit="s", doc="reconstruction segment length"),
        "decimate": _key("decimate", kind="int", ge=1, says="a whole number >= 1 (every n-th sample is fitted)"),
        "sensors": _key("sensors", kind="map", choices=SENSOR_ROLES, keys_are="sensor",
                        values=Key("list", length=3, items=NUMBERS3, unit="m"),
                        doc="sensor positions [x, y, z] m (default: the channel map's location_m)"),
        "cg": _key("cg", kind="list", length=3, items=NUMBERS3, unit="m", doc="c.g. position when there is no xcg"),
        "breaks": _key("breaks", kind="list", items=Key("string"), says="a list of discrete channel names",
                       doc="channels whose changes cut the reconstruction"),
        "break_s": _key("break_s", kind="list", length=2, items=NUMBERS3, unit="s",
                        doc="time left out before and after a break"),
        "stuck_s": _key("stuck_s", kind="number", gt=0, unit="s", doc="a channel holding one value this long is stuck"),
        "max_rms": _key("max_rms", kind="map", choices=OUTPUTS, values=Key("number", ge=0), keys_are="output",
                        doc="residual RMS limits (deg, m/s, m)"),
        "figures": _key("figures", kind="bool", doc="draw residual figures"),
        "gravity": _key("gravity", kind="choice", choices=GRAVITY, doc="standard (g0 = 9.80665 m/s^2) or wgs84 "
                        "(normal gravity of the flight's lat and h)"),
        "earth_rotation": _key("earth_rotation", kind="bool", doc="earth rate and transport rate in the kinematics "
                               "(needs lat)"),
        "wind": _key("wind", kind="choice", choices=WIND, doc="none (air-relative velocity states: a steady wind "
                     "drops out), steady (ground-velocity states, a constant wind per segment) or varying (a wind "
                     "linear between knots wind_knot_s apart: turbulence slower than that); steady and varying "
                     "need v_north, v_east (v_down) in outputs"),
        "wind_knot_s": _key("wind_knot_s", kind="number", gt=0, unit="s", doc="knot spacing of a varying wind"),
    },
    rules=_rules,
)


def plan(work: Workspace, config: dict[str, Any], base: Path | None, chain: list[str] | None = None
         ) -> StageRequest:
    from . import inputs

    cfg = options(config)
    found = inputs(work, STAGE_NAME, chain, cfg)
    flights = found["flights"]
    if not flights["tables"]:
        raise TsidError(f"{work.root}: the {flights.stage} stage wrote no flight; run it first")
    return StageRequest(STAGE_NAME, params=cfg, inputs=[*flights["tables"], *flights["index"]], base=base,
                        artefacts=found, makes=STAGE.patterns())


def options(config: dict[str, Any]) -> dict[str, Any]:
    """The stage config with defaults filled in, checked once (errors name the key)."""
    from . import check

    return check(STAGE_NAME, config)


def fit_flight(data, catalog, per_segment: tuple):
    """One flight's compatibility fit (a work unit: runs wherever the run's executor sends it)."""
    from ..calibrate import compat

    return compat.fit(data, catalog, per_segment=per_segment)


def run(ctx: StageContext) -> None:
    from ..calibrate import compat
    from ..common import executor
    from ..io import read_flight

    cfg = ctx.params
    given = ctx.artefacts["flights"]
    index = {f["parquet"]: f for f in json.loads(given["index"][0].read_text(encoding="utf-8"))}
    flights, located = [], {}
    for path in given["tables"]:
        cols, meta, fields = read_flight(path)
        name = meta.get("flight", Path(path).stem)
        flights.append((name, cols, meta, fields))
        located[name] = {c: tuple(xyz) for c, xyz in index.get(Path(path).name, {}).get("sensors", {}).items()}
    setups = {name: setup_for(name, cols, located[name], cfg, ctx) for name, cols, _, _ in flights}
    for name, cols, _, _ in flights:
        check_stuck(name, cols, setups[name], cfg["stuck_s"])
    datas = {name: fpr_data(name, cols, setups[name], cfg) for name, cols, _, _ in flights}
    skews = tuple(cfg["skews"])
    free = set(cfg["estimate"])
    per = tuple(cfg["per_segment"])
    report: dict[str, Any] = {"mode": "pooled" if cfg["pool"] else "per flight", "flights": {}}
    if per:
        report["per_segment"] = list(per)
    values: dict[str, dict[str, float]] = {}
    entries: dict[str, list[dict]] = {}
    segs: dict[str, dict[str, dict]] = {}
    even = None
    pooled_res = pooled_data = None
    if cfg["pool"]:
        chosen = fit_flights(flights, cfg)
        shared = compat.catalog(tuple(cfg["outputs"]), free, skews=skews, position_error=cfg["position_error"])
        parts = [datas[n] for n in chosen]
        pooled = pooled_data = compat.concat(parts, chosen)
        ctx.progress.task(f"pooled fit of {len(chosen)} flights", 1)
        res = pooled_res = executor.current().map(fit_flight, [(pooled, shared, per)], ctx.progress,
                                                  items=["pooled"])[0]
        report.update(fit_flights=chosen, iterations=res.iterations, converged=res.converged,
                      warnings=res.warnings, input_noise=res.input_noise, errors=res.errors(),
                      covariance=res.covariance())
        for w in own_warnings(res):
            ctx.warn(f"pooled fit: {w}")
        for name, *_ in flights:
            values[name] = res.sensor_values()
            entries[name] = res.errors()
        if per:
            table = compat.segment_errors(res, pooled)
            even = {e: v["std_even"] for e, v in table.items()}
            segs.update(split_segments(table, chosen, [p.segments for p in parts]))
    fits: dict[str, Any] = {}
    if cfg["pool"]:
        fits.update(split(res, [datas[n] for n in chosen], chosen))
    ctx.progress.task("flights" if not cfg["pool"] else "flights outside the pooled fit",
                      sum(name not in fits for name, *_ in flights))
    todo = [name for name, *_ in flights if name not in fits]
    catalogs = {name: compat.catalog(tuple(cfg["outputs"]), set() if cfg["pool"] else free,
                                     values=values[name] if cfg["pool"] else None, skews=skews,
                                     position_error=cfg["position_error"]) for name in todo}
    done = executor.current().map(fit_flight, [(datas[n], catalogs[n], per) for n in todo], ctx.progress,
                                  items=todo)
    for name, res in zip(todo, done, strict=True):
        if not cfg["pool"]:
            values[name], entries[name] = res.sensor_values(), res.errors()
        for w in own_warnings(res) if (per or not cfg["pool"]) else ():
            ctx.warn(f"{name}: {w}")
        if per:
            segs[name] = compat.segment_errors(res, datas[name], even)
        fits[name] = res
    for name in segs:
        for w in segment_warnings(segs[name]):
            ctx.warn(f"flight {name}: {w}")
    winds = flight_winds(fits, datas, pooled_res, pooled_data, report.get("fit_flights") or [])
    for name, w in winds.items():
        rough = max(w["variation_rms"])
        if rough > TURBULENT_M_S and (not cfg["pool"] or name in report.get("fit_flights", [])):
            ctx.warn(f"flight {name}: the fitted wind varies by {rough:.2g} m/s RMS within its segments "
                     "(turbulence): the air-data sensor errors estimated from it are biased by the gusts; estimate "
                     "them from a smooth-air flight (pool, fit_flights) and check this one against them")
    hints = model_error_hints(flights, fits, entries, cfg, report.get("fit_flights"), pooled_res)
    for w in hints:
        ctx.warn(w)
    if cfg["gravity"] != "standard" or cfg["earth_rotation"]:
        report["earth"] = {"gravity": cfg["gravity"], "earth_rotation": cfg["earth_rotation"]}
    if hints:
        report["model_error_hints"] = hints
    limits = {o: cfg["max_rms"][o] * (math.pi / 180.0 if channels.is_angle(o) else 1.0) for o in cfg["outputs"]}
    failures = []
    for name, *_ in flights:
        res, data = fits[name], datas[name]
        verdict = {o: res.rms[o] <= limits[o] for o in data.outputs}
        report["flights"][name] = {
            "source": "pooled" if cfg["pool"] else "this flight", "errors": entries[name],
            "residual_rms": res.rms, "max_rms": {o: limits[o] for o in data.outputs},
            "pass": all(verdict.values()), "channels_failed": [setups[name].channels[o] for o, ok in verdict.items()
                                                                if not ok],
            "segments": [[float(data.t[s][data.mask[s]][0]), float(data.t[s][data.mask[s]][-1])]
                         for s in range(data.segments)],
            "iterations": res.iterations, "converged": res.converged, "input_noise": res.input_noise,
        }
        if name in winds:
            report["flights"][name]["wind"] = winds[name]
        if not cfg["pool"]:
            report["flights"][name]["covariance"] = res.covariance()
        if per:
            kinds = {p.name: p for p in compat.catalog(tuple(cfg["outputs"]), set(), skews=skews)}
            report["flights"][name]["segment_errors"] = [
                {"name": e, "channel": kinds[e].channel, "kind": kinds[e].kind, "unit": kinds[e].unit,
                 **segs[name][e]} for e in per]
        worst = max(data.outputs, key=lambda o: res.rms[o] / limits[o])
        if res.rms[worst] > limits[worst]:
            f, unit = channels.display(worst)
            failures.append(f"flight {name}: channel '{setups[name].channels[worst]}' does not fit the flight-path "
                            f"reconstruction (residual RMS {f * res.rms[worst]:.3g} {unit} > {cfg['max_rms'][worst]:g} "
                            f"{unit}): a sensor fault, a wrong lever arm or an unmodelled sensor error")
    if failures:
        raise TsidError(failures[0] + (f" (and {len(failures) - 1} more flight(s))" if len(failures) > 1 else ""))
    if cfg["figures"]:
        names = [name for name, *_ in flights]
        ctx.progress.task("figures", len(names))
        drawn = executor.current().map(reconstruction_figures, [
            (n, f"{n}: flight-path reconstruction ({report['mode']} sensor errors)", datas[n], fits[n], limits)
            for n in names], ctx.progress, items=names)
        for pngs in drawn:
            for rel, png in pngs:
                ctx.out(rel).write_bytes(png)
    ctx.progress.task("corrected flights", len(flights))
    for name, cols, meta, fields in flights:
        cov = report["covariance"] if cfg["pool"] else report["flights"][name].get("covariance")
        write_flight(ctx, name, cols, meta, fields, setups[name], values[name], segs.get(name, {}), cov)
        ctx.progress.advance(item=name)
    out = ctx.out("compatibility.json")
    out.write_text(json.dumps(report, indent=1, allow_nan=False, default=_jsonable) + "\n", encoding="utf-8")
    ctx.rows("compatibility.json", len(flights))
    written = [index[p.name] for p in given["tables"] if p.name in index]
    ctx.out("flights.json").write_text(json.dumps(written, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    ctx.rows("flights.json", len(written))


FIGURE_POINTS = 2500    # samples drawn per line at most (every k-th valid one)


def reconstruction_figures(name: str, title: str, data, res, limits: dict[str, float]) -> list[tuple[str, bytes]]:
    """Measured against reconstructed outputs with residuals, RMS and limit per output (the
    figure module's style, report/figures.py), as (figures/<flight>.png, -2, ... when split;
    the PNG's bytes): a work unit, drawn where the run's executor sends it, written by the stage."""
    import tempfile

    from ..report.figures import pages, time_histories

    step = max(1, -(-int(data.mask.sum()) // FIGURE_POINTS))
    keep = np.concatenate([np.flatnonzero(data.mask[s]) + s * data.mask.shape[1] for s in range(data.t.shape[0])])
    keep = keep[::step]
    t = data.t.reshape(-1)[keep]
    z = data.z.reshape(-1, data.z.shape[-1])[keep]
    y = res.y.reshape(-1, res.y.shape[-1])[keep]
    outs = [(o, channels.unit(o), z[:, j], y[:, j]) for j, o in enumerate(data.outputs)]
    stats = [{"rms": res.rms[o], "limit": limits.get(o)} for o in data.outputs]
    split = pages(len(outs), 0)
    drawn = []
    with tempfile.TemporaryDirectory(prefix="tsid-figure-") as tmp:
        for i, (ko, _) in enumerate(split):
            rel = f"figures/{name}.png" if i == 0 else f"figures/{name}-{i + 1}.png"
            path = Path(tmp) / f"{i}.png"
            time_histories(path, t, [outs[k] for k in ko], [], title + (f" ({i + 1}/{len(split)})" if len(split) > 1
                                                                        else ""),
                           stats=[stats[k] for k in ko], labels=("measured", "reconstructed"))
            drawn.append((rel, path.read_bytes()))
    return drawn


def model_error_hints(flights: list, fits: dict, entries: dict[str, list[dict]], cfg: dict,
                      pooled: list[str] | None, pooled_fit=None) -> list[str]:
    """Warnings for estimated input biases that match what the chosen kinematics make of the
    terms of a round, rotating earth they leave out (fitting.term_shifts, earth.hints): per
    flight, or once for a pooled fit."""
    from ..calibrate import earth

    cols_of = {name: cols for name, cols, _, _ in flights}

    def place(names):
        lats = [float(np.mean(cols_of[f]["lat"])) if "lat" in cols_of[f] else None for f in names]
        lat = None if any(x is None for x in lats) else float(np.mean(lats))
        return lat, float(np.mean([np.mean(cols_of[f]["h"]) for f in names]))

    if pooled:
        if not pooled_fit.term_shifts:
            return []
        return [f"pooled fit: {w}" for w in earth.hints(entries[pooled[0]], pooled_fit.term_shifts, *place(pooled),
                                                        cfg["gravity"], cfg["earth_rotation"])]
    out = []
    for name in cols_of:
        shifts = getattr(fits[name], "term_shifts", None)
        if shifts:
            out += [f"flight {name}: {w}" for w in earth.hints(entries[name], shifts, *place([name]), cfg["gravity"],
                                                              cfg["earth_rotation"])]
    return out


def flight_winds(fits: dict, datas: dict, pooled, pooled_data, chosen: list[str]) -> dict[str, dict]:
    """Per flight with a wind model, its fitted wind's mean and variation (fitting.wind_summary;
    m/s, north, east, down): from the pooled fit (over pooled_data, the chosen flights') for its
    flights, else from the flight's own."""
    from ..calibrate.compat import wind_history, wind_summary

    out, s0 = {}, 0
    if pooled is not None:
        hist = wind_history(pooled, pooled_data)
        for name in chosen:
            d = datas[name]
            if hist is not None:
                out[name] = wind_summary(hist[s0: s0 + d.segments, : d.t.shape[1]], d.mask)
            s0 += d.segments
    for name, res in fits.items():
        if name not in out and datas[name].wind is not None and hasattr(res, "params"):
            out[name] = wind_summary(wind_history(res, datas[name]), datas[name].mask)
    return out


def own_warnings(res) -> list[str]:
    """The fit's warnings a user acts on: not those about initial states or single per-segment
    errors (segment_warnings says which segments cannot resolve an error)."""
    local = [p.name for p in res.params if p.segment]
    pattern = re.compile(r"(?<![\w/])(" + "|".join(map(re.escape, local)) + r")(?![\w/])") if local else None
    return [w for w in res.warnings if "x0_" not in w and not (pattern and pattern.search(w))]


def split_segments(table: dict[str, dict], names: list[str], counts: list[int]) -> dict[str, dict[str, dict]]:
    """Per-flight views of the per-segment errors of a fit over concatenated flights (compat.concat
    order; segment names without the flight prefix)."""
    out, s0 = {}, 0
    for name, n in zip(names, counts, strict=True):
        out[name] = {e: {**v, "segments": [{**r, "segment": r["segment"].split("/", 1)[-1]}
                                           for r in v["segments"][s0: s0 + n]]} for e, v in table.items()}
        s0 += n
    return out


def segment_warnings(table: dict[str, dict]) -> list[str]:
    """One line per per-segment error that some segment of a flight cannot resolve."""
    from ..calibrate.compat import WEAK_RATIO

    out = []
    for e, v in table.items():
        rows = v["segments"]
        weak = [r for r in rows if not r["identifiable"]]
        if not weak:
            continue
        where = ", ".join(f"{r['segment']} ({r['t0']:.1f}-{r['t1']:.1f} s, std_total "
                          f"{'none' if r['std_total'] is None else format(r['std_total'], '.3g')})" for r in weak)
        then = ("the correction interpolates over it from the other segments" if len(weak) < len(rows)
                else "no segment resolves it: it stays at its nominal value (no correction)")
        even = "no segment has a finite one" if v["std_even"] is None else format(v["std_even"], ".3g")
        out.append(f"per-segment {e} is not identifiable in segment(s) {where}: sigma above {WEAK_RATIO:g} x the "
                   f"sigma of an even share of the fit's information ({even}; no excitation); {then}")
    return out


def varying(cols: dict, table: dict[str, dict]) -> dict[str, np.ndarray]:
    """Per-sample values [N] of the per-segment errors from the segments that resolve them
    (apply.schedule: linear between mid-times, held at the ends); an error no segment resolves
    is left out (nominal: no correction)."""
    from ..calibrate.apply import schedule

    out = {}
    for e, v in table.items():
        ok = [r for r in v["segments"] if r["identifiable"]]
        if ok:
            out[e] = schedule(cols["t"], np.array([r["t_mid"] for r in ok]), np.array([r["value"] for r in ok]))
    return out


@dataclass
class FlightFit:
    """One flight's share of a pooled fit: residual RMS per output, reconstructed outputs."""

    rms: dict[str, float]
    y: np.ndarray
    iterations: int
    converged: bool
    input_noise: dict[str, float]


def split(res, parts: list, names: list[str]) -> dict[str, FlightFit]:
    """Per-flight views of a fit over concatenated flights (compat.concat order)."""
    out, s0 = {}, 0
    for name, data in zip(names, parts, strict=True):
        n = data.t.shape[1]
        e = res.residuals[s0: s0 + data.segments, :n]
        m = data.mask[..., None]
        rms = np.sqrt((np.where(m, e, 0.0) ** 2).sum(axis=(0, 1)) / max(int(data.mask.sum()), 1))
        out[name] = FlightFit(rms=dict(zip(data.outputs, map(float, rms), strict=True)),
                              y=res.y[s0: s0 + data.segments, :n], iterations=res.iterations,
                              converged=res.converged, input_noise=res.input_noise)
        s0 += data.segments
    return out


def _jsonable(x):
    if isinstance(x, np.floating | np.integer):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x).__name__)


def setup_for(name: str, cols: dict, located: dict[str, tuple], cfg: dict, ctx: StageContext):
    """Reconstruction setup of one flight (located: channel -> sensor position m, from the
    flights' index); a missing channel is an error naming flight and channel."""
    from ..calibrate.apply import Setup

    chans = {}
    for o in cfg["outputs"]:
        looked = [cfg["channels"][o]] if o in cfg["channels"] else ([f"{o}_vane", o] if o in ("alpha", "beta") else [o])
        ch = next((c for c in looked if c in cols), None)
        if ch is None:
            what = ("air-data" if o in ("v_tas", "alpha", "beta", "h") else "ground-velocity" if o in GROUND
                    else "attitude")
            raise TsidError(f"flight {name}: {what} channel '{o}' is missing (looked for "
                            f"{' and '.join(repr(c) for c in looked)}); the flight-path reconstruction needs it "
                            f"(drop '{o}' from [calibrate] outputs to calibrate without it)")
        chans[o] = ch
    for ch in INPUTS:
        if ch not in cols:
            raise TsidError(f"flight {name}: inertial channel '{ch}' is missing; the flight-path reconstruction is "
                            "driven by ax ay az p q r")
    pos = {}
    for role, ch in (("alpha", chans.get("alpha")), ("beta", chans.get("beta")), ("pitot", chans.get("v_tas")),
                     ("accel", "ax"), ("ins", chans.get("v_north"))):
        if role in cfg["sensors"]:
            pos[role] = tuple(cfg["sensors"][role])
        elif ch in located:
            pos[role] = located[ch]
        else:
            pos[role] = None
    if cfg["position_error"]:
        pos["pitot"] = None
    for role in ("alpha", "beta"):
        if role in chans and pos[role] is None and chans[role].endswith("_vane"):
            ctx.warn(f"flight {name}: no position for '{chans[role]}' (channel map location_m or [calibrate] "
                     "sensors); the vane is taken to be at the c.g.")
    return Setup(channels=chans, positions=pos, cg=tuple(cfg["cg"]))


def check_stuck(name: str, cols: dict, setup, stuck_s: float) -> None:
    """A reconstruction channel holding one value for stuck_s or longer is an error."""
    from ..segment.cut import runs

    t = cols["t"]
    dt = float(np.median(np.diff(t)))
    for ch in (*setup.channels.values(), *INPUTS):
        x = cols[ch]
        same = np.concatenate([[False], np.diff(x) == 0.0])
        for i0, i1 in runs(same):
            if (i1 - i0 + 1) * dt >= stuck_s:
                shown = np.rad2deg(x[i0]) if ch.startswith(("alpha", "beta")) else x[i0]
                unit = " deg" if ch.startswith(("alpha", "beta")) else ""
                raise TsidError(f"flight {name}: channel '{ch}' is stuck at {shown:.4g}{unit} from "
                                f"t = {t[i0 - 1]:.2f} s to {t[i1 - 1]:.2f} s ({(i1 - i0 + 1) * dt:.1f} s); "
                                "repair or drop the sensor before calibration")


def fpr_data(name: str, cols: dict, setup, cfg: dict):
    from ..calibrate.apply import fpr_data as make
    from ..segment.cut import edges

    a, b = cfg["break_s"]
    windows = [(float(e) - a, float(e) + b) for ch in cfg["breaks"] if ch in cols for e in edges(cols["t"], cols[ch])]
    from ..calibrate.earth import environment, variants

    k = cfg["decimate"]
    used = {c: x[::k] for c, x in cols.items()} if k > 1 else cols
    env = environment(used, cfg["gravity"], cfg["earth_rotation"], name)
    try:
        return make(used, setup, cfg["segment_s"], breaks=windows, earth=env,
                    terms=variants(used, cfg["gravity"], cfg["earth_rotation"]),
                    wind=cfg["wind"], knot_s=cfg["wind_knot_s"])
    except TsidError as err:
        raise TsidError(f"flight {name}: {err}") from None


def fit_flights(flights: list, cfg: dict) -> list[str]:
    """Flights the pooled sensor errors are estimated from: the patterns of fit_flights, else the
    flights whose p, q, r standard deviations all reach excitation_deg_s."""
    names = [f[0] for f in flights]
    if cfg["fit_flights"]:
        chosen = [n for n in names if any(fnmatch.fnmatchcase(n, p) for p in cfg["fit_flights"])]
        if not chosen:
            raise TsidError(f"[{STAGE_NAME}] fit_flights {cfg['fit_flights']} matches no flight ({', '.join(names)})")
        return chosen
    need = np.deg2rad(cfg["excitation_deg_s"])
    chosen = [n for n, cols, _, _ in flights if all(np.std(cols[c]) >= lim for c, lim in zip("pqr", need, strict=True))]
    if not chosen:
        raise TsidError(f"[{STAGE_NAME}] no flight is excited enough to estimate sensor errors (std of p, q, r >= "
                        f"{cfg['excitation_deg_s']} deg/s); name calibration flights in fit_flights")
    return chosen


def write_flight(ctx: StageContext, name: str, cols: dict, meta: dict, fields: dict, setup, values: dict,
                 table: dict[str, dict] | None = None, covariance: dict | None = None) -> None:
    """Corrected flight Parquet: ingest columns with corrections, new channels, *_meas copies;
    table: the flight's per-segment errors (compat.segment_errors); covariance: of the errors
    applied (`Compatibility.covariance`, for estimation/calibration.py)."""
    from ..calibrate.apply import correct

    table = table or {}
    values = {k: v for k, v in values.items() if k not in table}
    try:
        new, notes = correct(cols, setup, values, varying(cols, table))
    except TsidError as err:
        raise TsidError(f"flight {name}: {err}") from None
    out = dict(cols)
    out.update(new)
    out_fields = {}
    for c in out:
        base = c[:-5] if c.endswith("_meas") else c
        f = dict(fields.get(base, {}))
        f.setdefault("unit", channels.unit(base) or fields.get(setup.channels.get(base, ""), {}).get("unit", ""))
        if c.endswith("_meas"):
            f["calibration"] = "as measured (ingest)"
        elif c in notes:
            f["calibration"] = notes[c]
        out_fields[c] = f
    md = {k: json.dumps(v) for k, v in meta.items()}
    cal = {"sensor_errors": values, "channels": setup.channels,
           "positions": {k: list(v) if v else None for k, v in setup.positions.items()}, "cg": list(setup.cg)}
    if covariance:
        cal["covariance"] = covariance
    if table:
        cal["segment_errors"] = {e: [{k: r[k] for k in ("t0", "t1", "t_mid", "value", "identifiable")}
                                     for r in v["segments"]] for e, v in table.items()}
    md["calibration"] = json.dumps(cal)
    path = ctx.out(f"{name}.parquet")
    write_parquet(path, {c: np.asarray(x, float) for c, x in out.items()}, fields=out_fields, metadata=md,
                  encode=False)
    ctx.rows(f"{name}.parquet", len(cols["t"]))


def summary(work: Workspace) -> dict[str, Any]:
    """compatibility.json of the last run (for the CLI)."""
    from ..calibrate.compat import current_keys

    path = work.stage_dir(STAGE_NAME) / "compatibility.json"
    return current_keys(json.loads(path.read_text(encoding="utf-8"))) if path.is_file() else {}
