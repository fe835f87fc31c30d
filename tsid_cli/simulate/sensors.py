"""Sensor models and the data-acquisition record: true flight -> 91 channels in engineering units.

`load_sensors(channels.toml)` reads the channel map (validated by the ingest loader) and the
`[channels.<name>.sensor]` tables into `Sensor`s. `measurand(sensor, truth, info)` computes the
true quantity a sensor sees (SI) from the simulated flight: local flow at a vane off the c.g.
(v_air + omega x d), specific force at an accelerometer (a_cg + omega' x d + omega x (omega x d)),
static pressure with position error dp/qc = k0 + k_alpha alpha and the air-data computer outputs
derived from the indicated pressures, INS/GPS navigation, surfaces, engines, mass and discretes.
`record` turns measurands into recorded values in the channel's unit:
    recorded(t) = wrap(clip(quantise(scale * m(t - skew_s) + bias + bias_rate * t + noise * n(t))))
with n white N(0, 1) from the test's own generator (in file order of the channels) and t the
time from the record's start (s; bias_rate, a linear bias drift, is zero unless declared).

truth: dict of [B, N] arrays in SI (names in TRUTH), info: dict of [B] per-test scalars (INFO);
positions in m from the datum, body axes (x forward, y right, z down).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common.files import read_toml
from ..common.physics import (  # noqa: F401 - cas_to_tas, mach_from: the simulator's names for them
    GAMMA,
    R_AIR,
    cas_from,
    cas_to_tas,
    impact_pressure,
    indicated,
    mach_from,
    pressure_altitude,
    speed_of_sound,
    total_temperature,
)
from ..common.signals import shift
from ..errors import TsidError
from ..io import units as U

EARTH_R = 6371000.0  # m
PROP_DISK_M2 = math.pi * (5.49 / 2.0) ** 2  # one four-bladed 5.49 m propeller
P_REF_W = 4.55e6  # W, 100 % torque at 100 % rpm (Tyne RTy.20 class)
ETA_PROP = 0.88
# column, wheel and pedal gearing and force gradients (per rad of surface, per Pa of qbar)
COLUMN_M_PER_RAD = 6e-3 / U.DEG
PEDAL_M_PER_RAD = 8e-3 / U.DEG
WHEEL_PER_RAD = 5.0
F_COLUMN = 10.0 * U.LBF / (4000.0 * U.DEG)
F_WHEEL = 5.0 * U.LBF / (4000.0 * U.DEG)
F_PEDAL = 25.0 * U.LBF / (4000.0 * U.DEG)

SENSOR_KEYS = {
    "measurand", "noise", "bias", "scale", "skew_s", "lsb", "location_m", "position_error", "wrap",
    "limits", "bias_rate",
}

# Simulated flight handed to the sensors, [B, N] SI each.
TRUTH = (
    "t", "u", "v", "w", "u_air", "v_air", "w_air", "V", "alpha", "beta", "p", "q", "r",
    "pdot", "qdot", "rdot", "phi", "theta", "psi", "h", "x_n", "y_e", "ax_cg", "ay_cg", "az_cg",
    "x_cg", "y_cg", "z_cg", "mass", "T_air", "p_air", "rho", "mach", "qbar",
    "de", "da", "dr", "sp_l", "sp_r", "flap", "dsb", "gear", "ramp", "pla",
    "thrust_1", "thrust_2", "wind_n", "wind_e", "wind_d", "u_gust", "v_gust", "w_gust", "event",
)
# Per-test scalars, [B] each.
INFO = (
    "de_trim", "t_load0", "t_load_out", "m_sheet", "m_load", "xcg_mac_sheet", "xcg_mac_after",
    "fuel0", "test_point", "clock0", "lat0", "lon0", "terrain_m", "mag_var", "alpha_warn",
)


@dataclass(frozen=True)
class Sensor:
    """One recorded channel: canonical name, raw column (`source`), engineering unit and its
    error model (noise, bias in the channel's unit; bias_rate, a linear drift of the bias, in the
    channel's unit per s from the record's start; skew in s; location in m)."""

    channel: str
    source: str
    unit: U.Unit
    measurand: str
    noise: float = 0.0
    bias: float = 0.0
    scale: float = 1.0
    skew_s: float = 0.0
    lsb: float = 0.0
    location: tuple[float, float, float] | None = None
    position_error: tuple[float, float] | None = None
    wrap: float | None = None
    limits: tuple[float, float] | None = None
    bias_rate: float = 0.0

    def declared(self) -> dict:
        """The error model as a JSON-ready dict (for the truth sidecar); `bias_rate` only when
        the sensor drifts (the sidecars of sensors without drift stay as they were)."""
        drift = {"bias_rate": self.bias_rate} if self.bias_rate else {}
        return {
            "channel": self.channel, "source": self.source, "unit": self.unit.name,
            "measurand": self.measurand, "noise": self.noise, "bias": self.bias,
            "scale": self.scale, "skew_s": self.skew_s, "lsb": self.lsb,
            "location_m": list(self.location) if self.location else None,
            "position_error": list(self.position_error) if self.position_error else None,
            "wrap": self.wrap, "limits": list(self.limits) if self.limits else None, **drift,
        }


def load_sensors(path: Path | str) -> list[Sensor]:
    """Sensors of a channel map, in file order; every source channel except `t` needs a sensor
    table with a known measurand. Errors name the file and the channel."""
    from ..io.channelmap import load_map

    path = Path(path)
    cmap = load_map(path)
    doc = read_toml(path, "channel map")
    sensors = []
    for ch in cmap.channels:
        if ch.source is None or ch.name == "t":
            continue
        where = f"{path}: [channels.{ch.name}.sensor]"
        spec = doc["channels"][ch.name].get("sensor")
        if spec is None:
            raise TsidError(f"{where}: missing; the simulator needs a sensor table for every recorded channel")
        unknown = sorted(set(spec) - SENSOR_KEYS)
        if unknown:
            raise TsidError(f"{where}: unknown key '{unknown[0]}' (allowed: {', '.join(sorted(SENSOR_KEYS))})")
        m = spec.get("measurand")
        if m not in MEASURANDS:
            raise TsidError(f"{where}: unknown measurand {m!r} (known: {', '.join(sorted(MEASURANDS))})")
        if ch.unit is None:
            raise TsidError(f"{path}: [channels.{ch.name}]: the simulator needs a 'unit'")
        if MEASURANDS[m][0] == "location" and "location_m" not in spec:
            raise TsidError(f"{where}: measurand '{m}' needs location_m = [x, y, z]")
        num = {}
        for key in ("noise", "bias", "scale", "skew_s", "lsb", "wrap", "bias_rate"):
            if key in spec:
                val = spec[key]
                if not isinstance(val, int | float) or isinstance(val, bool) or not math.isfinite(val):
                    raise TsidError(f"{where}: '{key}' must be a number, got {val!r}")
                if key in ("noise", "skew_s", "lsb") and val < 0:
                    raise TsidError(f"{where}: '{key}' must be >= 0, got {val}")
                num[key] = float(val)
        vecs = {}
        for key, n in (("location_m", 3), ("position_error", 2), ("limits", 2)):
            if key in spec:
                val = spec[key]
                if not (isinstance(val, list) and len(val) == n and all(
                        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in val)):
                    raise TsidError(f"{where}: '{key}' must be a list of {n} finite numbers")
                vecs[key] = tuple(float(v) for v in val)
        sensors.append(Sensor(
            channel=ch.name, source=str(ch.source), unit=ch.unit, measurand=m,
            location=vecs.get("location_m"), position_error=vecs.get("position_error"),
            limits=vecs.get("limits"), **num,
        ))
    if sum(s.position_error is not None for s in sensors) > 1:
        raise TsidError(f"{path}: position_error may be declared on one static-pressure channel only")
    return sensors


# ------------------------------------------------------------------------------ measurands

def _vec(truth: dict, a: str, b: str, c: str) -> np.ndarray:
    return np.stack([truth[a], truth[b], truth[c]], axis=-1)


def lever_arm(truth: dict, location) -> np.ndarray:
    """d = r_sensor - r_cg(t), [B, N, 3] m (the c.g. moves during a load drop)."""
    return np.asarray(location, float) - _vec(truth, "x_cg", "y_cg", "z_cg")


def local_flow(truth: dict, location) -> tuple[np.ndarray, np.ndarray]:
    """(alpha, beta) in rad of the flow at `location`: v_air + omega x d."""
    vel = _vec(truth, "u_air", "v_air", "w_air") + np.cross(_vec(truth, "p", "q", "r"), lever_arm(truth, location))
    speed = np.linalg.norm(vel, axis=-1)
    return np.arctan2(vel[..., 2], vel[..., 0]), np.arcsin(vel[..., 1] / speed)


def specific_force(truth: dict, location) -> np.ndarray:
    """Specific force [B, N, 3] m/s^2 at `location`: a_cg + omega' x d + omega x (omega x d)."""
    d = lever_arm(truth, location)
    w = _vec(truth, "p", "q", "r")
    return (_vec(truth, "ax_cg", "ay_cg", "az_cg") + np.cross(_vec(truth, "pdot", "qdot", "rdot"), d)
            + np.cross(w, np.cross(w, d)))


def body_to_ned(truth: dict, vec: np.ndarray) -> np.ndarray:
    """Rotate body-axis vectors [B, N, 3] into north-east-down axes (3-2-1 Euler angles)."""
    ph, th, ps = truth["phi"], truth["theta"], truth["psi"]
    cf, sf, ct, st, cp, sp = np.cos(ph), np.sin(ph), np.cos(th), np.sin(th), np.cos(ps), np.sin(ps)
    x, y, z = vec[..., 0], vec[..., 1], vec[..., 2]
    n = ct * cp * x + (sf * st * cp - cf * sp) * y + (cf * st * cp + sf * sp) * z
    e = ct * sp * x + (sf * st * sp + cf * cp) * y + (cf * st * sp - sf * cp) * z
    d = -st * x + sf * ct * y + cf * ct * z
    return np.stack([n, e, d], axis=-1)


def air_data(truth: dict, position_error) -> dict[str, np.ndarray]:
    """True and indicated air data [B, N] SI; the indicated values use the static pressure with
    position error dp = qc (k0 + k_alpha alpha) and an exact total pressure."""
    k0, ka = position_error or (0.0, 0.0)
    p, mach, T = truth["p_air"], truth["mach"], truth["T_air"]
    p_ind, qc_ind, mach_ind, sat_ind = indicated(p, mach, T, truth["alpha"], k0, ka)
    tat = total_temperature(T, mach)
    h_ind = pressure_altitude(p_ind)
    dt = np.diff(truth["t"][0, :2]).item() if truth["t"].shape[1] > 1 else 1.0
    return {
        "p_static_ind": p_ind, "qc_ind": qc_ind, "h_ind": h_ind, "v_cas_ind": cas_from(qc_ind),
        "mach_ind": mach_ind, "v_tas_ind": mach_ind * speed_of_sound(sat_ind),
        "qbar_ind": 0.5 * GAMMA * p_ind * mach_ind**2, "rho_ind": p_ind / (R_AIR * sat_ind),
        "hdot_ind": np.gradient(h_ind, dt, axis=-1), "tat": tat, "sat": sat_ind,
        "v_cas": cas_from(impact_pressure(p, mach)), "h": truth["h"],
    }


def shaft_power(thrust, V, rho):
    """Shaft power (W) of one propeller giving `thrust` (N) at true airspeed V (m/s): momentum
    theory P = T (V + v_i) / eta, v_i = (sqrt(V^2 + 2 T / (rho A)) - V) / 2."""
    thrust = np.maximum(thrust, 0.0)
    vi = 0.5 * (np.sqrt(V**2 + 2.0 * thrust / (rho * PROP_DISK_M2)) - V)
    return thrust * (V + vi) / ETA_PROP


def fuel_flow(power):
    """Fuel flow (kg/s) of one engine at shaft power (W): 60 kg/h + 0.27 kg/kWh."""
    return (60.0 + 0.27e-3 * power) / 3600.0


def engines(truth: dict) -> dict[str, np.ndarray]:
    """Engine instruments [B, N] SI from thrust, airspeed and density: torque = P / P_ref,
    fuel flow, TGT, blade angle, governed rpm (small transient on torque changes), oil
    temperature."""
    V, rho = truth["V"], truth["rho"]
    dt = np.diff(truth["t"][0, :2]).item() if truth["t"].shape[1] > 1 else 1.0
    out = {}
    for i in (1, 2):
        power = shaft_power(truth[f"thrust_{i}"], V, rho)
        tq = power / P_REF_W
        rate = np.gradient(tq, dt, axis=-1) if tq.shape[-1] > 2 else 0.0 * tq
        out[f"torque_{i}"] = tq
        out[f"rpm_{i}"] = 1.0 + 0.002 * (tq - 0.5) + 0.01 * np.tanh(rate / 0.2)
        out[f"fuel_flow_{i}"] = fuel_flow(power)
        out[f"tgt_{i}"] = truth["T_air"] + 300.0 + 480.0 * tq
        out[f"blade_{i}"] = np.deg2rad(15.0 + 0.25 * V + 12.0 * tq)
        out[f"oil_temp_{i}"] = 273.15 + 72.0 + 6.0 * tq[:, :1] + 0.0 * tq
        out[f"thrust_{i}"] = truth[f"thrust_{i}"]
    return out


def _shift(t: np.ndarray, x: np.ndarray, dt: float) -> np.ndarray:
    """x(t - dt) of uniformly sampled rows [B, N], held at the ends."""
    return shift(x, dt / float(t[0, 1] - t[0, 0]))


def measurand(sensor: Sensor, truth: dict, info: dict, cache: dict) -> np.ndarray:
    """The true quantity `sensor` sees, [B, N] in SI."""
    m = sensor.measurand
    kind = MEASURANDS[m][0]
    if kind == "location":
        if m in ("alpha_boom", "beta_boom", "alpha_fus"):
            a, b = local_flow(truth, sensor.location)
            return b if m == "beta_boom" else a
        if m in ("ax_imu", "ay_imu", "az_imu", "ay_ckp", "az_ckp"):
            axis = "xyz".index(m[1])
            return specific_force(truth, sensor.location)[..., axis]
        d = lever_arm(truth, sensor.location)
        ned = body_to_ned(truth, _vec(truth, "u", "v", "w") + np.cross(_vec(truth, "p", "q", "r"), d))
        if m == "v_north":
            return ned[..., 0]
        if m == "v_east":
            return ned[..., 1]
        if m == "v_down":
            return ned[..., 2]
        if m == "v_ground":
            return np.hypot(ned[..., 0], ned[..., 1])
        return np.unwrap(np.arctan2(ned[..., 1], ned[..., 0]), axis=-1)  # track
    if kind == "air":
        if "air" not in cache:
            cache["air"] = air_data(truth, cache.get("position_error"))
        return cache["air"][m]
    if kind == "engine":
        if "engine" not in cache:
            cache["engine"] = engines(truth)
        return cache["engine"][m]
    if kind == "truth":
        return truth[m]
    return _derived(m, truth, info, cache)


def _derived(m: str, truth: dict, info: dict, cache: dict) -> np.ndarray:
    t = truth["t"]
    col = {k: v[:, None] for k, v in info.items()}
    if m == "da_l":
        return -truth["da"]
    if m == "da_r":
        return truth["da"]
    if m == "de_tab":
        return -1.2 * col["de_trim"] + 0.0 * t
    if m == "column":
        return -COLUMN_M_PER_RAD * truth["de"]
    if m == "wheel":
        return -WHEEL_PER_RAD * truth["da"]
    if m == "pedal":
        return -PEDAL_M_PER_RAD * truth["dr"]
    if m == "f_column":
        return -F_COLUMN * truth["qbar"] * (truth["de"] - col["de_trim"])
    if m == "f_wheel":
        return -F_WHEEL * truth["qbar"] * truth["da"]
    if m == "f_pedal":
        return -F_PEDAL * truth["qbar"] * truth["dr"]
    if m == "gear_nose":
        return np.clip(_shift(t, truth["gear"], -0.6), 0.0, 1.0)
    if m == "gear_right":
        return np.clip(_shift(t, truth["gear"], 0.4), 0.0, 1.0)
    if m == "gear_down":
        lo = np.minimum(np.minimum(_shift(t, truth["gear"], -0.6), _shift(t, truth["gear"], 0.4)), truth["gear"])
        return (lo >= 0.999).astype(float)
    if m == "ramp_open":
        return (truth["ramp"] >= 0.999).astype(float)
    if m == "load_release":
        return (t >= col["t_load0"]).astype(float)
    if m == "load_exit":
        return (t >= col["t_load_out"]).astype(float)
    if m == "pla":
        return np.deg2rad(20.0 + 60.0 * truth["pla"])
    if m == "psi_mag":
        return truth["psi"] - col["mag_var"]
    if m in ("wind_speed", "wind_dir"):
        gust = body_to_ned(truth, _vec(truth, "u_gust", "v_gust", "w_gust"))
        wn, we = truth["wind_n"] + gust[..., 0], truth["wind_e"] + gust[..., 1]
        if m == "wind_speed":
            return np.hypot(wn, we)
        return np.unwrap(np.arctan2(-we, -wn), axis=-1)
    if m == "lat":
        return col["lat0"] + truth["x_n"] / EARTH_R
    if m == "lon":
        return col["lon0"] + truth["y_e"] / (EARTH_R * np.cos(col["lat0"]))
    if m == "h_radio":
        return truth["h"] - col["terrain_m"]
    if m in ("fuel_used", "fuel_qty", "mass_computed"):
        if "fuel_used" not in cache:
            if "engine" not in cache:
                cache["engine"] = engines(truth)
            eng = cache["engine"]
            ff = eng["fuel_flow_1"] + eng["fuel_flow_2"]
            dt = np.diff(t, axis=-1)
            steps = np.cumsum(0.5 * (ff[:, 1:] + ff[:, :-1]) * dt, axis=-1)
            used = np.concatenate([np.zeros_like(ff[:, :1]), steps], axis=-1)
            cache["fuel_used"] = used
        used = cache["fuel_used"]
        if m == "fuel_used":
            return used
        if m == "fuel_qty":
            return col["fuel0"] - used
        return col["m_sheet"] - used - col["m_load"] * (t >= col["t_load_out"])
    if m == "xcg_mac_computed":
        return np.where(t >= col["t_load_out"], col["xcg_mac_after"], col["xcg_mac_sheet"])
    if m == "stall_warning":
        return (truth["alpha"] > col["alpha_warn"]).astype(float)
    if m == "weight_on_wheels":
        return 0.0 * t
    if m == "test_point":
        return col["test_point"] + 0.0 * t
    if m == "time_of_day":
        return col["clock0"] + t
    raise KeyError(m)  # pragma: no cover - MEASURANDS and _derived are kept in step by a test


# name -> (kind, description with SI unit)
MEASURANDS: dict[str, tuple[str, str]] = {
    "alpha_boom": ("location", "local angle of attack at the sensor, rad"),
    "beta_boom": ("location", "local sideslip at the sensor, rad"),
    "alpha_fus": ("location", "local angle of attack at a fuselage vane, rad"),
    "ax_imu": ("location", "specific force x at the sensor, m/s^2"),
    "ay_imu": ("location", "specific force y at the sensor, m/s^2"),
    "az_imu": ("location", "specific force z at the sensor, m/s^2"),
    "ay_ckp": ("location", "specific force y at the cockpit sensor, m/s^2"),
    "az_ckp": ("location", "specific force z at the cockpit sensor, m/s^2"),
    "v_north": ("location", "north ground velocity at the sensor, m/s"),
    "v_east": ("location", "east ground velocity at the sensor, m/s"),
    "v_down": ("location", "down ground velocity at the sensor, m/s"),
    "v_ground": ("location", "ground speed at the sensor, m/s"),
    "track": ("location", "ground track angle, rad"),
    "p_static_ind": ("air", "static pressure with position error, Pa"),
    "qc_ind": ("air", "impact pressure with position error, Pa"),
    "h_ind": ("air", "pressure altitude from the indicated static pressure, m"),
    "v_cas_ind": ("air", "calibrated airspeed from indicated pressures, m/s"),
    "mach_ind": ("air", "Mach number from indicated pressures, 1"),
    "v_tas_ind": ("air", "true airspeed from indicated Mach and SAT, m/s"),
    "qbar_ind": ("air", "dynamic pressure 0.7 p M^2 from indicated pressures, Pa"),
    "rho_ind": ("air", "density from indicated static pressure and SAT, kg/m^3"),
    "hdot_ind": ("air", "rate of the indicated pressure altitude, m/s"),
    "tat": ("air", "total air temperature (recovery 1), K"),
    "sat": ("air", "static air temperature from TAT and indicated Mach, K"),
    "v_cas": ("air", "true calibrated airspeed, m/s"),
    "h": ("air", "true pressure altitude, m"),
    "torque_1": ("engine", "engine 1 torque, fraction of 4550 kW"),
    "torque_2": ("engine", "engine 2 torque, fraction"),
    "rpm_1": ("engine", "engine 1 propeller speed, fraction"),
    "rpm_2": ("engine", "engine 2 propeller speed, fraction"),
    "fuel_flow_1": ("engine", "engine 1 fuel flow, kg/s"),
    "fuel_flow_2": ("engine", "engine 2 fuel flow, kg/s"),
    "tgt_1": ("engine", "engine 1 turbine gas temperature, K"),
    "tgt_2": ("engine", "engine 2 turbine gas temperature, K"),
    "blade_1": ("engine", "engine 1 blade angle, rad"),
    "blade_2": ("engine", "engine 2 blade angle, rad"),
    "oil_temp_1": ("engine", "engine 1 oil temperature, K"),
    "oil_temp_2": ("engine", "engine 2 oil temperature, K"),
    "thrust_1": ("engine", "engine 1 net thrust, N"),
    "thrust_2": ("engine", "engine 2 net thrust, N"),
    "p": ("truth", "roll rate, rad/s"),
    "q": ("truth", "pitch rate, rad/s"),
    "r": ("truth", "yaw rate, rad/s"),
    "phi": ("truth", "roll angle, rad"),
    "theta": ("truth", "pitch angle, rad"),
    "psi": ("truth", "true heading, rad (continuous)"),
    "de": ("truth", "elevator, rad"),
    "dr": ("truth", "rudder, rad"),
    "sp_l": ("truth", "left spoiler, rad"),
    "sp_r": ("truth", "right spoiler, rad"),
    "flap": ("truth", "flap, rad"),
    "dsb": ("truth", "speed brake, fraction"),
    "gear": ("truth", "main gear, fraction down"),
    "ramp": ("truth", "ramp door, fraction open"),
    "event": ("truth", "pilot event button, 0/1"),
    "da_l": ("derived", "left aileron, rad"),
    "da_r": ("derived", "right aileron, rad"),
    "de_tab": ("derived", "elevator trim tab, rad"),
    "column": ("derived", "column position, m"),
    "wheel": ("derived", "wheel angle, rad"),
    "pedal": ("derived", "pedal position, m"),
    "f_column": ("derived", "column force, N"),
    "f_wheel": ("derived", "wheel force, N"),
    "f_pedal": ("derived", "pedal force, N"),
    "gear_nose": ("derived", "nose gear, fraction down (leads the main gear by 0.6 s)"),
    "gear_right": ("derived", "right main gear, fraction down (lags by 0.4 s)"),
    "gear_down": ("derived", "all gear down and locked, 0/1"),
    "ramp_open": ("derived", "ramp fully open, 0/1"),
    "load_release": ("derived", "load unlatched, 0/1"),
    "load_exit": ("derived", "load out of the aircraft, 0/1"),
    "pla": ("derived", "power lever angle, rad (20 deg idle + 60 deg x lever fraction)"),
    "psi_mag": ("derived", "magnetic heading, rad"),
    "wind_speed": ("derived", "wind speed incl. gusts, m/s"),
    "wind_dir": ("derived", "wind direction (from), rad"),
    "lat": ("derived", "latitude, rad"),
    "lon": ("derived", "longitude, rad"),
    "h_radio": ("derived", "height above the terrain, m"),
    "fuel_used": ("derived", "fuel used since the record start, kg"),
    "fuel_qty": ("derived", "fuel on board, kg"),
    "mass_computed": ("derived", "gross mass by the mass-and-balance computer, kg"),
    "xcg_mac_computed": ("derived", "nomogram c.g., fraction of MAC"),
    "stall_warning": ("derived", "stall warning, 0/1"),
    "weight_on_wheels": ("derived", "weight on wheels, 0/1"),
    "test_point": ("derived", "test point number, 1"),
    "time_of_day": ("derived", "IRIG time of day, s"),
}


# ------------------------------------------------------------------------------- recording

def skewed(t: np.ndarray, x: np.ndarray, skew_s: float) -> np.ndarray:
    """x(t - skew_s) of uniformly sampled rows [B, N] by cubic interpolation, the cubic through
    the first (last) sample repeated outside the record."""
    if skew_s == 0.0:
        return x
    return shift(x, skew_s / float(t[0, 1] - t[0, 0]), ends="repeat")


def to_unit(si: np.ndarray, unit: U.Unit) -> np.ndarray:
    """SI values in the channel's engineering unit."""
    return (si - unit.offset) / unit.scale


def record(sensors: list[Sensor], truth: dict, info: dict, rngs: list[np.random.Generator],
           errors: bool = True) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Recorded columns {source: [B, N] in the channel unit} and the noise drawn {source: [B, N]}.

    `errors=False` records the measurands exactly (no bias, scale, skew, noise, quantisation),
    which is the withheld-sensor-errors twin. Noise is drawn per test from its own generator in
    channel-file order, so a test's record does not depend on the other tests in the batch."""
    cache: dict = {"position_error": next((s.position_error for s in sensors if s.position_error), None)}
    t = truth["t"]
    B, N = t.shape
    draws = np.stack([rng.standard_normal((len(sensors), N)) for rng in rngs], axis=1)
    cols, noise = {}, {}
    for j, s in enumerate(sensors):
        m = measurand(s, truth, info, cache)
        if errors:
            eng = s.scale * to_unit(skewed(t, m, s.skew_s), s.unit) + s.bias
            if s.bias_rate:
                eng = eng + s.bias_rate * (t - t[:, :1])
            n = s.noise * draws[j]
            y = eng + n
            if s.lsb > 0:
                y = np.round(y / s.lsb) * s.lsb
        else:
            y, n = to_unit(m, s.unit), np.zeros_like(m)
        if s.limits:
            y = np.clip(y, *s.limits)
        if s.wrap:
            y = np.mod(y, s.wrap)
        cols[s.source] = y
        noise[s.source] = n
    return cols, noise


def decimals(sensor: Sensor) -> int:
    """Digits after the decimal point that represent the channel's resolution."""
    if sensor.lsb > 0:
        return max(0, min(9, int(math.ceil(-math.log10(sensor.lsb) - 1e-9))))
    if sensor.unit.name == "bool" or sensor.measurand in ("test_point",):
        return 0
    return 6
