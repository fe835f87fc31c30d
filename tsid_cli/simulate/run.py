"""`tsid simulate`: fly a campaign with the truth model and record it as the DAS would.

`simulate_campaign(campaign, out, ...)`:
1. read the campaign and the channel map, select tests (`only`: fnmatch patterns), load the truth
   model and switch off the withheld effects (their parameters set as campaign.toml [effects]
   says; `sensor_errors` records the measurands without any sensor error);
2. trim every test in level flight on its heading in its steady wind (engine trim: alpha,
   elevator, power lever, engine state), build its inputs (campaign.schedule) and optional
   Dryden gusts; the trim state is the initial state (with `full`, grid points without a
   level-flight trim, e.g. flaps at 26,000 ft, are skipped and listed in the summary);
3. integrate the tests in ONE batched engine call (RK4 at the log rate; campaigns of more than
   BATCH_MAX = 64 tests, i.e. --full, in calls of 64 to bound the memory);
4. per test: sensor measurands -> recorded channels (sensors.record), the raw CSV log
   (das.write_log) and its truth sidecar (truth.write_truth); finally `campaign.json`.
Deterministic for a seed: each test draws from its own generator seeded by (seed, test name).
Outputs in `out`: `<test>.csv[.gz]`, `truth/<test>.parquet`, `truth/<test>.json`, `campaign.json`.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..common.files import atomic_write, sha256_file, sha256_files
from ..common.progress import Progress
from ..errors import TsidError
from . import campaign as C
from . import sensors as SN
from .das import write_log
from .truth import write_truth
from .turbulence import dryden, intensity, steady_wind_ned

SENSOR_ERRORS = "sensor_errors"
NO_LOAD_T = 1.0e6  # s, release time of a test without a load (never reached)
BATCH_MAX = 64     # tests per engine call: the default campaign is one call; --full is chunked for memory
# truth sidecar: engine output -> sidecar column (canonical names where they exist)
SIDE_DEFINITIONS = ("alpha_H", "eps_H", "eta_H", "C_S", "CS_d", "alpha_d", "deps_dalpha", "CL_wb",
                    "CLa_wb", "elev", "x_load", "m_on", "T_avail", "power_frac")
INPUTS = ("de", "da", "dr", "sp_l", "sp_r", "pla", "dsb", "flap", "gear", "ramp", "event")



def truth_sha256(path: Path) -> str:
    """sha256 of the truth model file and the files it includes (common.files.sha256_files)."""
    from ..model import model_files

    return sha256_files(model_files(path))


def apply_withheld(model, camp: C.Campaign, withhold: list[str]) -> np.ndarray:
    """Truth parameter vector with the withheld effects switched off."""
    theta = model.theta0.copy()
    for eff in withhold:
        if eff == SENSOR_ERRORS:
            continue
        if eff not in camp.effects:
            known = ", ".join([*camp.effects, SENSOR_ERRORS])
            raise TsidError(f"{camp.path}: --withhold '{eff}': unknown effect (known: {known})")
        for name, value in camp.effects[eff].items():
            if name not in model.param_names:
                raise TsidError(f"{camp.path}: [effects.{eff}] sets '{name}', which is not a parameter of {camp.truth}")
            theta[model.param_names.index(name)] = value
    return theta


def condition(test: C.Test, wind_ned: np.ndarray, mac: C.Mac) -> dict[str, float]:
    """Trim condition of a test: altitude, true airspeed, configuration and mass signals."""
    v_tas, _ = SN.cas_to_tas(test.speed_kcas * C.KT, test.h_m)
    loaded = test.load_kg > 0
    return {
        "h": test.h_m, "v_tas": float(v_tas), "v_trim": float(v_tas), "flap": test.flap_deg * C.DEG, "gear": test.gear,
        "ramp": test.ramp, "dsb": 0.0, "da": 0.0, "dr": 0.0, "sp_l": 0.0, "sp_r": 0.0,
        "m_plane0": test.mass_kg - test.load_kg,
        "x_plane": test.aircraft_x_m if loaded else mac.x(test.cg_mac),
        "m_load": test.load_kg, "x_load0": test.load_x0_m if loaded else 0.0,
        "t_load0": test.load_release_s if loaded else NO_LOAD_T,
        "t_load_out": test.t_load_out if loaded else NO_LOAD_T + test.load_travel_s,
        "fuel_rate": 0.0, "wind_n": float(wind_ned[0]), "wind_e": float(wind_ned[1]),
        "u_gust": 0.0, "v_gust": 0.0, "w_gust": 0.0,
    }


def fuel_rate(v_tas: float, h: float, thrust_n: float) -> float:
    """Total fuel flow (kg/s) of both engines at a thrust per engine (the engine instruments' model)."""
    from ..common.physics import isa

    rho = float(isa(h)[2])
    return 2.0 * float(SN.fuel_flow(SN.shaft_power(thrust_n, v_tas, rho)))


def simulate_campaign(campaign: Path | str, out: Path | str, seed: int | None = None,
                      only: list[str] | None = None, withhold: list[str] | None = None,
                      compress: bool = False, full: bool = False,
                      progress: Progress | None = None) -> dict:
    """Simulate and record a campaign; returns the summary written to `out`/campaign.json.
    `progress` hears the tests trimmed, then the tests flown and recorded (common/progress.py)."""
    from ..model import load_model

    t_wall = time.perf_counter()
    report = progress or Progress()
    camp = C.load_campaign(campaign, full=full)
    withhold = list(dict.fromkeys(withhold or []))
    tests = C.select(camp.tests, only, camp.path)
    seed = camp.seed if seed is None else int(seed)
    sensors = SN.load_sensors(camp.channels)
    model = load_model(camp.truth)
    theta = apply_withheld(model, camp, withhold)
    dt = 1.0 / camp.rate_hz
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    phases = {}
    t_phase = time.perf_counter()
    prepared, kept, skipped = [], [], []
    report.task("trim and inputs of tests", len(tests))
    for test in tests:
        try:
            prepared.append(_prepare_test(model, theta, camp, test, seed, dt))
            kept.append(test)
        except TsidError as err:
            if not (full and test.kind == "sysid"):
                raise
            skipped.append({"name": test.name, "reason": str(err).split("no trim (", 1)[-1].rstrip(")")})
        report.advance(item=test.name)
    tests = kept
    if not tests:
        raise TsidError(f"{camp.path}: no test could be trimmed")
    phases["trim_and_inputs_s"] = time.perf_counter() - t_phase

    phases["integrate_s"] = phases["record_and_write_s"] = 0.0
    entries: dict[int, dict] = {}
    # open-loop tests in calls of BATCH_MAX; piloted tests (pilot.fly: a few calls each) after them
    flown = [i for i, p in enumerate(prepared) if p["plan"] is None]
    piloted = [i for i, p in enumerate(prepared) if p["plan"] is not None]
    groups = [(False, flown[c:c + BATCH_MAX]) for c in range(0, len(flown), BATCH_MAX)]
    groups += [(True, piloted[c:c + BATCH_MAX]) for c in range(0, len(piloted), BATCH_MAX)]
    report.task("tests flown and recorded", len(tests))
    for closed, part in groups:
        t_phase = time.perf_counter()
        if closed:
            res, data = _fly(model, theta, [tests[i] for i in part], [prepared[i] for i in part], dt)
        else:
            data = model.prepare([prepared[i]["segment"] for i in part])
            x0 = np.stack([prepared[i]["x0"] for i in part])[None]
            res = model.simulate(theta[None, :], data, x0)
        phases["integrate_s"] += time.perf_counter() - t_phase
        t_phase = time.perf_counter()
        bad = [tests[part[s]].name for s in np.flatnonzero(res.diverged[0])]
        if bad:
            raise TsidError(f"{camp.truth}: the truth diverged in test(s) {', '.join(bad)}; check the campaign inputs")
        for s, i in enumerate(part):
            entries[i] = _record_test(camp, model, theta, sensors, res, data, s, tests[i], prepared[i], out,
                                      withhold, seed, compress, dt)
            report.advance(item=tests[i].name)
        phases["record_and_write_s"] += time.perf_counter() - t_phase
        del res, data
    summary_tests = [entries[i] for i in range(len(tests))]
    wall = time.perf_counter() - t_wall
    simulated = sum(t["duration_s"] for t in summary_tests)
    rel = lambda p: os.path.relpath(p, out.resolve())  # noqa: E731 - paths as seen from `out`
    summary = {
        "campaign": rel(camp.path.resolve()), "campaign_sha256": sha256_file(camp.path),
        "truth_model": rel(camp.truth), "truth_sha256": truth_sha256(camp.truth),
        "channels": rel(camp.channels), "channels_sha256": sha256_file(camp.channels),
        "seed": seed, "withheld": withhold, "full_grid": full, "gzip": compress, "skipped": skipped,
        "tsid_version": __version__, "tests": summary_tests, "simulated_s": simulated,
        "wall_s": round(wall, 3), "sim_s_per_wall_s": round(simulated / wall, 2) if wall > 0 else None,
        "phases_s": {k: round(v, 3) for k, v in phases.items()},
    }
    atomic_write(out / "campaign.json", json.dumps(summary, indent=1) + "\n")
    return summary


def _record_test(camp, model, theta, sensors, res, data, s: int, test: C.Test, prep: dict, out: Path,
                 withhold: list[str], seed: int, compress: bool, dt: float) -> dict:
    """Sensors, raw log and truth sidecar of segment s of an integration; its campaign.json entry."""
    n = int(data.n[s])
    truth = _truth_arrays(model, res, prep["segment"], s, n)
    info = {k: np.array([v]) for k, v in prep["info"].items()}
    cols, noise = SN.record(sensors, truth, info, [prep["noise_rng"]], errors=SENSOR_ERRORS not in withhold)
    log = write_log(out / test.name, truth["t"][0], {k: v[0] for k, v in cols.items()}, sensors, compress)
    side_cols, describe = _sidecar_columns(model, res, truth, prep, s, n)
    meta = _sidecar_meta(camp, model, theta, test, prep, withhold, seed, sensors, noise, log)
    pq_path, js_path = write_truth(out / "truth" / test.name, side_cols, describe, meta)
    return {
        "name": test.name, "kind": test.kind, "log": log.name, "rows": n,
        "duration_s": round((n - 1) * dt, 6), "log_sha256": sha256_file(log),
        "truth": [str(pq_path.relative_to(out)), str(js_path.relative_to(out))],
    }


def _fly(model, theta, tests: list[C.Test], preps: list[dict], dt: float):
    """Piloted tests: the pilot's fixed point (pilot.fly); their segments become the ones flown."""
    from . import pilot as PL

    geo = model.spec.aircraft
    loops = []
    for test, prep in zip(tests, preps, strict=True):
        cond = prep["cond"]
        g = PL.gains(prep["derivatives"], cond["v_tas"], prep["qbar"], test.mass_kg, geo)
        loops.append(PL.Piloted(test.name, prep["segment"], prep["plan"], g, prep["x0"],
                                float(prep["trim"].alpha), float(cond["h"])))
    res, data, segs, rep = PL.fly(model, theta, loops, dt)
    for prep, seg, loop in zip(preps, segs, loops, strict=True):
        prep["segment"] = seg
        prep["pilot"] = {**rep, "gains": PL.report_gains(loop.gains)}
    return res, data


def _prepare_test(model, theta, camp: C.Campaign, test: C.Test, seed: int, dt: float) -> dict:
    """Trim, inputs, gusts, initial state and per-test scalars of one test."""
    ss_sched, ss_gust, ss_noise = C.test_seed(seed, test.name).spawn(3)
    wind = steady_wind_ned(test.wind_kt, test.wind_from_deg)
    cond = condition(test, wind, camp.mac)
    cond["psi"] = math.radians(test.heading_deg)
    try:
        trim = model.trim(cond, theta)
    except TsidError as err:
        raise TsidError(f"{camp.path}: test '{test.name}': no trim ({err})") from None
    cond["fuel_rate"] = fuel_rate(cond["v_tas"], cond["h"], trim_thrust(model, theta, trim))
    n = int(round(test.duration_s / dt)) + 1
    t = np.arange(n) * dt
    from ..common.physics import isa

    rho = float(isa(cond["h"])[2])
    qbar = 0.5 * rho * cond["v_tas"] ** 2
    known = {"de": float(trim.elevator), "pla": float(trim.thrust), "v_tas": cond["v_tas"], "qbar": qbar}
    deriv = None
    if any(m.kind in C.PILOTED for m in test.manoeuvres):
        deriv = truth_derivatives(model, theta, trim)
        known.update(alpha=float(trim.alpha), cl=trim_lift(model, theta, trim), cl_alpha=deriv["CL_alpha"])
    sig, events = C.schedule(test, known, t, np.random.default_rng(ss_sched))
    plan = sig.pop("pilot", None)
    gust = dryden(np.array([cond["v_tas"]]), np.array([intensity(test.turbulence)]), n, dt,
                  np.random.default_rng(ss_gust))[0]
    seg = {"t": t, **sig}
    for k in ("v_trim", "m_plane0", "x_plane", "m_load", "x_load0", "t_load0", "t_load_out", "fuel_rate",
              "wind_n", "wind_e"):
        seg[k] = np.full(n, cond[k])
    seg["u_gust"], seg["v_gust"], seg["w_gust"] = gust
    x0 = np.asarray(trim.x0, float)
    info = {
        "de_trim": float(trim.elevator), "t_load0": cond["t_load0"], "t_load_out": cond["t_load_out"],
        "m_sheet": test.mass_kg, "m_load": test.load_kg, "xcg_mac_sheet": test.cg_mac,
        "xcg_mac_after": camp.mac.frac(cond["x_plane"]) if test.load_kg > 0 else test.cg_mac,
        "fuel0": test.fuel_kg, "test_point": float(test.test_point),
        "clock0": camp.clock_start_s + (test.test_point - 1) * camp.gap_s,
        "lat0": math.radians(camp.site["lat_deg"]), "lon0": math.radians(camp.site["lon_deg"]),
        "terrain_m": camp.site["terrain_ft"] * C.FT, "mag_var": math.radians(camp.site["mag_var_deg"]),
        "alpha_warn": 0.21 - 0.033 * test.flap_deg * C.DEG,
    }
    return {"segment": seg, "x0": x0, "trim": trim, "cond": cond, "events": events, "info": info,
            "noise_rng": np.random.default_rng(ss_noise), "plan": plan, "derivatives": deriv, "qbar": qbar}


def trim_thrust(model, theta, trim) -> float:
    """Thrust per engine (N) at a trim point, evaluated by the truth model itself."""
    p = model.evaluate(theta, trim.x0, trim.signals, 0.0)
    return float(p["thrust_total"][0]) / max(1, len(model.spec.aircraft.engines))


def trim_lift(model, theta, trim) -> float:
    """Lift coefficient CL of the truth at a trim point."""
    return float(model.evaluate(theta, trim.x0, trim.signals, 0.0)["CL"][0])


def truth_derivatives(model, theta, trim) -> dict[str, float]:
    """The truth's local derivatives at a trim point as the sidecar records them (8 decimals);
    the pilot's gains are scaled from the same numbers."""
    return {k: round(v, 8) for k, v in model.local_derivatives(trim, theta).items()}


# sensors.TRUTH name -> truth-model output / sidecar column (inputs keep their names)
SIDECAR_NAMES = {"u": "u_gnd", "v": "v_gnd", "w": "w_gnd", "u_air": "u_rel", "v_air": "v_rel",
                 "w_air": "w_rel", "V": "v_tas", "x_n": "x_north", "y_e": "y_east", "x_cg": "xcg",
                 "y_cg": "ycg", "z_cg": "zcg", "T_air": "t_air"}


def sensor_truth(columns: dict[str, np.ndarray], where: str = "truth") -> dict[str, np.ndarray]:
    """The flight as `sensors` wants it ([1, N] SI arrays named as sensors.TRUTH) from truth
    columns named like the sidecar (model outputs, inputs, wind and gusts)."""
    out = {}
    for key in SN.TRUTH:
        src = SIDECAR_NAMES.get(key, key)
        if src in columns:
            out[key] = columns[src]
        elif key == "wind_d":
            out[key] = np.zeros_like(columns["t"])
        else:
            raise TsidError(f"{where}: no '{src}' (needed by the sensor models)")
    return {k: np.asarray(v, float)[None, :] for k, v in out.items()}


def _truth_arrays(model, res, seg: dict, s: int, n: int) -> dict[str, np.ndarray]:
    """Segment s: engine outputs and the test's own input histories, for the sensors."""
    cols = {k: v[:n] for k, v in seg.items()}
    cols.update({name: res.y[0, s, :n, j] for j, name in enumerate(model.outputs)})
    return sensor_truth(cols, str(model.spec.path))


def _sidecar_columns(model, res, truth: dict, prep: dict, s: int, n: int) -> tuple[dict, dict]:
    cols = {"t": truth["t"][0]}
    for j, name in enumerate(model.outputs):
        cols[name] = res.y[0, s, :n, j]
    for k in INPUTS:
        if k in truth:
            cols[k] = truth[k][0]
    cols["de_l"] = cols["de_r"] = truth["de"][0]
    cols["da_r"], cols["da_l"] = truth["da"][0], -truth["da"][0]
    info = prep["info"]
    cols["load_release"] = (truth["t"][0] >= info["t_load0"]).astype(float)
    cols["load_exit"] = (truth["t"][0] >= info["t_load_out"]).astype(float)
    for k in ("wind_n", "wind_e", "u_gust", "v_gust", "w_gust"):
        cols[k] = truth[k][0]
    plan = prep.get("plan")
    if plan is not None:
        cols["phi_ref"], cols["p_ref"] = plan.phi_ref[:n], plan.p_ref[:n]
        if plan.alpha_ref is not None:
            cols["alpha_ref"] = plan.alpha_ref[:n]
    idx = model.states.index("eng") if "eng" in model.states else None
    if idx is not None:
        cols["eng"] = res.x[0, s, :n, idx]
    describe = {}
    for name in SIDE_DEFINITIONS:
        if name in res.definitions:
            cols[name] = res.definitions[name][0, s, :n]
    for name, arr in res.coefficients.items():
        cols[name] = arr[0, s, :n]
        if "." in name:
            describe[name] = f"term '{name.split('.', 1)[1]}' of {name.split('.', 1)[0]}"
    return cols, describe


def _sidecar_meta(camp, model, theta, test: C.Test, prep: dict, withhold, seed, sensors, noise, log: Path) -> dict:
    from dataclasses import asdict

    trim = prep["trim"]
    spec = asdict(test)
    spec["manoeuvres"] = [C.manoeuvre_record(m) for m in test.manoeuvres]
    extra = {"pilot": prep["pilot"]} if prep.get("pilot") else {}
    return {
        "test": spec,
        "condition": prep["cond"],
        "trim": {"alpha": float(trim.alpha), "theta": float(trim.theta), "de": float(trim.elevator),
                 "pla": float(trim.thrust), "residual": float(np.max(np.abs(trim.residual)))},
        "events": [{"t": round(float(t), 4), "event": e} for t, e in prep["events"]],
        "info": prep["info"],
        "parameters": dict(zip(model.param_names, map(float, theta), strict=True)),
        "local_derivatives": truth_derivatives(model, theta, trim),
        "withheld": list(withhold), "seed": seed,
        "sensors": [{**s.declared(), "noise_mean": float(np.mean(noise[s.source][0])),
                     "noise_std": float(np.std(noise[s.source][0]))} for s in sensors],
        "log": log.name, "log_sha256": sha256_file(log),
        "truth_model": camp.truth.name, "truth_sha256": truth_sha256(camp.truth),
        "campaign_sha256": sha256_file(camp.path), "tsid_version": __version__, **extra,
    }
