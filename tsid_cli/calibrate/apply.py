"""A flight's channels in and out of the flight-path reconstruction.

`Setup` says which data channels play the reconstruction's roles (the alpha and beta vanes, the
accelerometers), where the sensors sit (m, body axes from the datum) and where the c.g. is
(`xcg` channel in m, else a fixed position). `sensor_positions(map_path)` reads the installation
(`location_m` of `[channels.<name>.sensor]`) from a channel map.
`fpr_data(cols, setup, segment_s)` cuts the flight into reconstruction segments of about
`segment_s` seconds (accelerations moved to the c.g. with the measured rates and their
derivatives). `correct(cols, setup, values, varying)` applies estimated sensor errors (scale
factors, biases, time skews, position error; `varying`: biases and scale factors that change
over the flight, from `schedule`) and the lever arms, and returns the corrected channels:
p q r, ax ay az (bias-free, at the accelerometer), ax_cg ay_cg az_cg, alpha and beta at the c.g.,
phi theta psi (psi continuous, not wrapped), h and v_tas (and mach, qbar, rho, v_cas when the
position error is estimated), pdot qdot rdot when the flight lacks them, and `<name>_meas` copies
of every measured channel that changed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..common.files import read_toml
from ..common.signals import rate_derivative, shift, smooth
from ..errors import TsidError
from . import airdata, levers
from .names import GROUND, INPUTS, OUTPUTS
from .reconstruction import FprData, wind_basis

ACCEL = ("ax", "ay", "az")
RATES = ("p", "q", "r")
RATE_DOTS = ("pdot", "qdot", "rdot")
RATE_DOT_WINDOW_S = 0.25  # Savitzky-Golay window (cubic) for angular accelerations from rates
RATE_SMOOTH_S = 0.2       # low-pass window (quadratic) of the rates in the lever-arm terms


@dataclass
class Setup:
    """channels: reconstruction output -> data channel; positions: 'alpha', 'beta', 'pitot',
    'accel', 'ins' -> (x, y, z) m or None (at the c.g.); cg: fixed c.g. (m) used without an xcg channel."""

    channels: dict[str, str]
    positions: dict[str, tuple[float, float, float] | None] = field(default_factory=dict)
    cg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def outputs(self) -> tuple[str, ...]:
        return tuple(o for o in (*OUTPUTS, *GROUND) if o in self.channels)


def sensor_positions(map_path: Path | str | None) -> dict[str, tuple[float, float, float]]:
    """Channel name -> sensor location (m) declared in a channel map; {} when there is none."""
    if not map_path or not Path(map_path).is_file():
        return {}
    doc = read_toml(map_path, "channel map")
    out = {}
    for name, ch in doc.get("channels", {}).items():
        loc = ch.get("sensor", {}).get("location_m") if isinstance(ch, dict) else None
        if isinstance(loc, list) and len(loc) == 3:
            out[name] = tuple(float(v) for v in loc)
    return out


def cg_position(cols: dict[str, np.ndarray], setup: Setup) -> np.ndarray:
    """c.g. position [N, 3] m: the xcg channel when the flight has one, else the fixed one."""
    n = cols["t"].size
    out = np.tile(np.asarray(setup.cg, float), (n, 1))
    if "xcg" in cols:
        out[:, 0] = cols["xcg"]
    return out


def arm(cols: dict[str, np.ndarray], setup: Setup, role: str) -> np.ndarray:
    """Lever arm [N, 3] m of a sensor role from the c.g. (zero when the sensor is at the c.g.)."""
    pos = setup.positions.get(role)
    r_cg = cg_position(cols, setup)
    return np.zeros_like(r_cg) if pos is None else np.asarray(pos, float)[None, :] - r_cg


def omega_dot(cols: dict[str, np.ndarray], omega: np.ndarray, dt: float) -> np.ndarray:
    """Angular accelerations [N, 3] rad/s^2: the pdot qdot rdot channels, else the rates
    differentiated (local cubic over RATE_DOT_WINDOW_S)."""
    if all(c in cols for c in RATE_DOTS):
        return np.stack([cols[c] for c in RATE_DOTS], axis=-1)
    return rate_derivative(omega, dt, RATE_DOT_WINDOW_S, 3)


def fpr_data(cols: dict[str, np.ndarray], setup: Setup, segment_s: float,
             breaks: list[tuple[float, float]] = (), min_s: float = 5.0, earth: np.ndarray | None = None,
             terms: dict[str, np.ndarray] | None = None, wind: str = "none", knot_s: float = 2.0) -> FprData:
    """The flight cut into reconstruction segments of about segment_s (padded, masked).

    breaks: time windows (s) where the kinematics do not hold for this data (e.g. a load moving
    the c.g. faster than the recorded c.g. follows); they are left out and start new segments.
    Pieces shorter than min_s are dropped. earth [N, 6]: per-sample earth terms of a round,
    rotating earth (earth.environment), None for the flat, still one; terms: the same with each
    left-out term added (earth.variants); wind: "none" (air-relative states), "steady" (a
    constant wind per segment) or "varying" (knots about knot_s apart; reconstruction.wind_basis)."""
    t = cols["t"]
    dt = float(np.median(np.diff(t)))
    omega = np.stack([cols[c] for c in RATES], axis=-1)
    acc = levers.accel_to_cg(np.stack([cols[c] for c in ACCEL], axis=-1), omega, omega_dot(cols, omega, dt),
                             arm(cols, setup, "accel"))
    u = np.concatenate([acc, omega], axis=-1)
    outs = setup.outputs
    z = np.stack([measured(cols, setup, o) for o in outs], axis=-1)
    ok = np.isfinite(z).all(axis=1) & np.isfinite(u).all(axis=1)
    arms = {role: arm(cols, setup, role) for role in ("alpha", "beta", "pitot", "ins")}
    keep = np.ones(t.size, bool)
    for a, b in breaks:
        keep &= ~((t >= a) & (t <= b))
    parts = []
    for i0, i1 in _runs(keep):
        if (i1 - i0) * dt < min_s:
            continue
        n_seg = max(1, int(round((i1 - i0) * dt / segment_s)))
        parts += np.array_split(np.arange(i0, i1), n_seg)
    if not parts:
        raise TsidError(f"fewer than {min_s:g} s of data outside the excluded windows")
    n = max(p.size for p in parts)

    def pad(x, p):
        out = np.repeat(x[p[-1:]], n, axis=0)
        out[: p.size] = x[p]
        return out

    mask = np.zeros((len(parts), n), bool)
    for s, p in enumerate(parts):
        mask[s, : p.size] = ok[p]
    rates = smooth(omega, dt, RATE_SMOOTH_S, 2)
    times = np.stack([np.concatenate([t[p], t[p[-1]] + dt * np.arange(1, n - p.size + 1)]) for p in parts])
    return FprData(
        wind=None if wind == "none" else wind_basis(mask, times, knot_s if wind == "varying" else None, segment_s),
        rates=np.stack([pad(rates, p) for p in parts]),
        t=times, u=np.stack([pad(u, p) for p in parts]), z=np.stack([pad(z, p) for p in parts]), mask=mask, dt=dt,
        outputs=outs, arms={k: np.stack([pad(v, p) for p in parts]) for k, v in arms.items()},
        names=[f"{s + 1}" for s in range(len(parts))],
        earth=None if earth is None else np.stack([pad(earth, p) for p in parts]),
        terms={k: np.stack([pad(v, p) for p in parts]) for k, v in (terms or {}).items()},
    )


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], mask, [False]])
    e = np.flatnonzero(m[1:] != m[:-1])
    return list(zip(e[0::2].tolist(), e[1::2].tolist(), strict=True))


def measured(cols: dict[str, np.ndarray], setup: Setup, output: str) -> np.ndarray:
    """A reconstruction output's measured channel (psi unwrapped)."""
    x = cols[setup.channels[output]].astype(float)
    return np.unwrap(x) if output == "psi" else x


def adc_temperature(cols: dict[str, np.ndarray], v_tas: np.ndarray, dt: float, window_s: float = 5.0):
    """Static air temperature (K) the air-data computer used, from its own true airspeed and Mach
    as recorded ((V / M)^2 / (gamma R), smoothed over window_s); None (ISA) without a mach channel.
    v_tas must be the recorded channel, not the corrected one: both come from the ADC with one
    time skew, and a skew-corrected V over the recorded M makes a temperature error that follows
    every speed change (0.1 % of qbar in the manoeuvres at 16,000 ft). The SAT probe channel is
    not used: its own bias would leak into every corrected air-data channel."""
    from scipy.ndimage import uniform_filter1d

    from ..common.physics import GAMMA, R_AIR

    if "mach" not in cols:
        return None
    ratio = np.where(cols["mach"] > 0.05, v_tas / np.maximum(cols["mach"], 1e-6), np.nan)
    sat = ratio**2 / (GAMMA * R_AIR)
    ok = np.isfinite(sat)
    if not ok.any():
        return None
    sat = np.interp(np.arange(sat.size), np.flatnonzero(ok), sat[ok])
    return uniform_filter1d(sat, max(1, int(round(window_s / dt))), mode="nearest")


def schedule(t: np.ndarray, t_mid: np.ndarray, value: np.ndarray) -> np.ndarray:
    """A per-segment sensor error over the flight's times t [N] (s): linear between the segments'
    mid-times t_mid [S] (ascending) through their values [S], held at the first and last value
    before and after them (continuous: no jump in the corrected channel)."""
    return np.interp(t, t_mid, value)


def correct(cols: dict[str, np.ndarray], setup: Setup, values: dict[str, float],
            varying: dict[str, np.ndarray] | None = None) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Corrected channels (see module doc) and, per written channel, what was applied. varying:
    bias_<ch> / scale_<ch> -> value at every sample [N], in place of its value in values."""
    t = cols["t"]
    dt = float(np.median(np.diff(t)))
    out: dict[str, np.ndarray] = {}
    notes: dict[str, str] = {}
    varying = varying or {}

    def fix(ch, data_ch, x):
        k, b, tau = values.get(f"scale_{ch}", 1.0), values.get(f"bias_{ch}", 0.0), values.get(f"skew_{ch}", 0.0)
        k, b = varying.get(f"scale_{ch}", k), varying.get(f"bias_{ch}", b)
        if tau:
            x = shift(x, -tau / dt)
        parts = []
        for what, v, nominal in (("scale", k, 1.0), ("bias", b, 0.0)):
            if np.ndim(v):
                parts.append(f"{what} per segment {np.min(v):.6g} to {np.max(v):.6g} (linear between segment "
                             "mid-times, held at the ends)")
            elif v != nominal:
                parts.append(f"{what} {v:.6g}")
        parts += [f"skew {tau:.4g} s"] if tau else []
        notes[data_ch] = ", ".join(parts) or "none"
        return (x - b) / k

    for ch in INPUTS:
        out[ch] = fix(ch, ch, cols[ch].astype(float))
    omega = np.stack([out[c] for c in RATES], axis=-1)
    wdot = omega_dot(cols, omega, dt)
    if not all(c in cols for c in RATE_DOTS):
        for j, c in enumerate(RATE_DOTS):
            out[c] = wdot[:, j]
            notes[c] = "derived: Savitzky-Golay derivative of the corrected rate"
    acc = levers.accel_to_cg(np.stack([out[c] for c in ACCEL], axis=-1), omega, wdot, arm(cols, setup, "accel"))
    for j, c in enumerate(ACCEL):
        out[f"{c}_cg"] = acc[:, j]
        notes[f"{c}_cg"] = f"{notes[c]}; moved to the c.g. (lever arm, rates, angular accelerations)"
    sensed = {o: fix(o, setup.channels[o], measured(cols, setup, o)) for o in setup.outputs}
    for o in ("phi", "theta", "psi"):
        if o in sensed:
            out[o] = sensed[o]
    speed = sensed.get("v_tas", cols.get("v_tas"))
    alpha_s = sensed.get("alpha", np.zeros_like(t))
    beta_s = sensed.get("beta", np.zeros_like(t))
    v_cg, a_cg, b_cg = levers.air_to_cg(speed, alpha_s, beta_s, omega, arm(cols, setup, "pitot"),
                                        arm(cols, setup, "alpha"), arm(cols, setup, "beta"))
    for o, val in (("alpha", a_cg), ("beta", b_cg)):
        if o in sensed:
            out[o] = val
            notes[o] = f"from {setup.channels[o]}: {notes[setup.channels[o]]}; moved to the c.g."
    if "v_tas" in sensed:
        out["v_tas"] = v_cg
    if "h" in sensed:
        out["h"] = sensed["h"]
    for o in GROUND:
        if o in sensed:
            out[o] = sensed[o]
    if "pe_k0" in values and "v_tas" in sensed and "h" in sensed:
        air = airdata.correct(out["h"], out["v_tas"], out.get("alpha", alpha_s), values["pe_k0"],
                              values["pe_kalpha"], adc_temperature(cols, measured(cols, setup, "v_tas"), dt))
        pe = f"position error dp/qc = {values['pe_k0']:.5g} + {values['pe_kalpha']:.5g} alpha"
        for c in ("h", "v_tas", "mach", "qbar", "rho", "v_cas"):
            if c in ("h", "v_tas") or c in cols:
                out[c] = air[c]
                notes[c] = f"{notes.get(c, 'none')}; {pe}" if c in notes else pe
    for c in list(out):
        if c in cols:
            out[f"{c}_meas"] = cols[c].astype(float)
    for c, x in out.items():
        if np.isfinite(cols.get(c, x)).all() and not np.isfinite(x).all():
            raise TsidError(f"channel '{c}': the correction gives non-finite values ({notes.get(c, '')})")
    return out, notes
