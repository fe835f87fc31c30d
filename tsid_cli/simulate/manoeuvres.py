"""The input signals of a test: pilot commands, actuators, configuration travel and events.

`schedule(test, trim, t, rng)` builds a test's input time histories (SI, one array per signal on
the time grid t in s): pilot commands (trim + manoeuvres + band-limited stick noise, pilot
amplitude and timing scatter), control-surface actuators (first-order lags), the spoiler schedule
(0 below 3 deg aileron, proportional to 45 deg at 10 deg, 45 deg beyond), speed brake, gear and
ramp travel, the load-drop times and the pilot's event button; for the piloted manoeuvres the
`Plan` the pilot model (pilot.py) flies. The building blocks (`pulses`, `smooth_step`,
`first_order`, `band_noise`, `travel`, `spoiler(s)`) are pure functions of their arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import TsidError
from .programme import DEG, MANOEUVRES, PILOTED, Manoeuvre, Test

SPOILER_START_DEG = 3.0
SPOILER_FULL_DEG = 10.0
SPOILER_MAX_DEG = 45.0
TAU_ELEVATOR_S = 0.05
TAU_AILERON_S = 0.05
TAU_RUDDER_S = 0.06
TAU_SPOILER_S = 0.08
TAU_PILOT_NOISE_S = 0.5
PILOT_RISE_S = 0.15       # a pilot's "step" takes this long
EVENT_S = 0.5
STALL_KICK_DEG = 0.5      # a stall approach starts with a definite pull: alpha +0.5 deg in 1 s
STALL_KICK_S = 1.0


def smooth_step(t: np.ndarray, t0: float, rise: float) -> np.ndarray:
    """0 before t0, 1 after t0 + rise, a C1 smoothstep in between."""
    x = np.clip((t - t0) / max(rise, 1e-9), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def pulses(t: np.ndarray, edges: list[float], levels: list[float], rise: float) -> np.ndarray:
    """Piecewise-constant signal: levels[i] from edges[i] to edges[i+1] (last level ends at the
    last edge), each change taking `rise` seconds."""
    out = np.zeros_like(t)
    prev = 0.0
    for e, lev in zip(edges, [*levels, 0.0], strict=True):
        out += (lev - prev) * smooth_step(t, e, rise)
        prev = lev
    return out


def first_order(x: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """First-order lag 1 / (tau s + 1) of samples x (exact for a piecewise-linear input's mean,
    starting at rest at x[0])."""
    from scipy.signal import lfilter

    a = math.exp(-dt / tau)
    y, _ = lfilter([1.0 - a], [1.0, -a], x, zi=[a * x[0]])
    return y


def band_noise(n: int, dt: float, sigma: float, tau: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary first-order Gauss-Markov noise with standard deviation sigma, starting at 0."""
    from scipy.signal import lfilter

    a = math.exp(-dt / tau)
    return lfilter([sigma * math.sqrt(1.0 - a * a)], [1.0, -a], rng.standard_normal(n))


def travel(t: np.ndarray, start: float, moves) -> np.ndarray:
    """Position 0..1 of a door/gear/brake moving between targets: moves = (t_start, target,
    travel_s) with a smooth profile over travel_s."""
    out = np.full_like(t, start)
    pos = start
    for t0, target, dur in moves:
        out += (target - pos) * smooth_step(t, t0, dur)
        pos = target
    return out


def spoiler(aileron_up_deg: np.ndarray) -> np.ndarray:
    """Spoiler deflection (deg) for an aileron's trailing-edge-up deflection (deg): zero below
    3 deg, proportional to 45 deg at 10 deg, 45 deg beyond."""
    frac = (aileron_up_deg - SPOILER_START_DEG) / (SPOILER_FULL_DEG - SPOILER_START_DEG)
    return SPOILER_MAX_DEG * np.clip(frac, 0.0, 1.0)


def amplitude_scale(test: Test, qbar: float) -> float:
    """Pilot amplitudes are given at the campaign's reference dynamic pressure: scaled by
    q_ref / qbar, within 0.5..2."""
    return float(np.clip(test.amplitude_qbar_pa / qbar, 0.5, 2.0))


@dataclass
class Plan:
    """What the pilot model (pilot.py) holds in a piloted test, per sample: the bank reference
    phi_ref (rad) and its rate p_ref (rad/s); alpha_ref (rad) when the pilot flies alpha (stall
    approaches), else None and he holds the altitude of the start."""

    phi_ref: np.ndarray
    p_ref: np.ndarray
    alpha_ref: np.ndarray | None = None


def doublet(t: np.ndarray, at_s: float, amplitude: float, width_s: float, rng: np.random.Generator) -> np.ndarray:
    """+A for width_s then -A for width_s from at_s, each edge scattered by 5 % of the width."""
    e = [at_s]
    for _ in range(2):
        e.append(e[-1] + width_s * (1.0 + 0.05 * rng.standard_normal()))
    return pulses(t, e, [amplitude, -amplitude], PILOT_RISE_S)


def _turn(m: Manoeuvre, t: np.ndarray, rng, scale: float, cmd: dict, plan: Plan) -> list[tuple[float, str]]:
    """Roll into a steady bank at roll_rate, hold it hold_s with elevator doublets, roll out:
    the bank reference the pilot flies, the doublets on his elevator command, the events."""
    from scipy.integrate import cumulative_trapezoid

    sign = -1.0 if m.direction == "left" else 1.0
    roll = m.bank_deg / m.roll_rate_deg_s
    t0 = m.at_s + 0.1 * rng.standard_normal()
    t_out = t0 + roll + m.hold_s
    p = pulses(t, [t0, t0 + roll], [1.0], PILOT_RISE_S) - pulses(t, [t_out, t_out + roll], [1.0], PILOT_RISE_S)
    p *= sign * m.roll_rate_deg_s * DEG
    plan.p_ref += p
    plan.phi_ref += cumulative_trapezoid(p, t, initial=0.0)
    events = [(t0, "level_turn")]
    for d in m.doublets:
        td = t0 + roll + d.at_s + 0.1 * rng.standard_normal()
        amp = d.amplitude_deg * scale * (1.0 + 0.05 * rng.standard_normal())
        cmd[d.surface] += doublet(t, td, amp, d.width_s, rng) * DEG
        events.append((td, f"doublet_{d.surface}"))
    return events + [(t_out, "roll_out"), (t_out + roll, "level_turn_end")]


def _stall(m: Manoeuvre, test: Test, trim: dict, t: np.ndarray, rng, scale: float, cmd: dict,
           plan: Plan) -> list[tuple[float, str]]:
    """From trim raise alpha so that the speed bleeds at bleed_kt_s (level-flight lift at the
    falling speed: CL = CL_trim (V0 / V)^2, power held) up to alpha_deg, starting with a pull of
    STALL_KICK_DEG in STALL_KICK_S that fades out by the end; then recover: alpha lowered by
    recover_deg in recover_s and held; doublets on the pilot's commands; the events."""
    a0, cl0, cla = trim["alpha"], trim["cl"], trim["cl_alpha"]
    a1 = m.alpha_deg * DEG
    if a1 < a0 + 2.0 * DEG:
        raise TsidError(f"test '{test.name}': stall approach to alpha {m.alpha_deg:g} deg is not 2 deg above the "
                        f"trim alpha ({math.degrees(a0):.1f} deg); fly it slower or to a higher alpha")
    ratio = math.sqrt(cl0 / (cl0 + cla * (a1 - a0)))          # speed at alpha_deg / trim speed
    dur = test.speed_kcas * (1.0 - ratio) / m.bleed_kt_s
    t0 = m.at_s + 0.1 * rng.standard_normal()
    t1 = t0 + dur
    s = np.clip((t - t0) / dur, 0.0, 1.0)
    v = 1.0 - (1.0 - ratio) * s
    rise = cl0 * (1.0 / v ** 2 - 1.0) / cla + STALL_KICK_DEG * DEG * smooth_step(t, t0, STALL_KICK_S) * (1.0 - s)
    back = (a1 - a0) - m.recover_deg * DEG * smooth_step(t, t1, m.recover_s)
    if plan.alpha_ref is None:
        plan.alpha_ref = np.full(t.size, a0)
    plan.alpha_ref += np.where(t < t1, rise, back)
    events = [(t0, "stall_approach")]
    for d in m.doublets:
        td = t0 + d.at_s + 0.1 * rng.standard_normal()
        if td + 2.2 * d.width_s > t1:
            raise TsidError(f"test '{test.name}': stall-approach doublet at {d.at_s:g} s ends after the recovery "
                            f"starts ({dur:.1f} s into the approach)")
        amp = d.amplitude_deg * scale * (1.0 + 0.05 * rng.standard_normal())
        cmd[d.surface] += doublet(t, td, amp, d.width_s, rng) * DEG
        events.append((td, f"doublet_{d.surface}"))
    return events + [(t1, "stall_recovery"), (t1 + m.recover_s, "stall_approach_end")]


def schedule(test: Test, trim: dict[str, float], t: np.ndarray, rng: np.random.Generator) -> tuple[dict, list]:
    """Input time histories (SI) of one test and its events [(t s, label)].

    trim: de (rad), pla (lever fraction), v_tas (m/s), qbar (Pa) of the trimmed start; tests
    with a stall approach also alpha (rad), cl and cl_alpha (1/rad) of the trim. A test with
    piloted manoeuvres gets sig["pilot"], the `Plan` that pilot.fly closes the loop on (its
    surfaces here are trim + doublets + stick noise, without the pilot's corrections)."""
    dt = float(t[1] - t[0])
    n = t.size
    scale = amplitude_scale(test, trim["qbar"])
    cmd = {k: np.zeros(n) for k in ("de", "da", "dr", "pla")}
    events: list[tuple[float, str]] = []
    plan = Plan(np.zeros(n), np.zeros(n)) if any(m.kind in PILOTED for m in test.manoeuvres) else None
    for m in test.manoeuvres:
        if m.kind == "level_turn":
            events += _turn(m, t, rng, scale, cmd, plan)
            continue
        if m.kind == "stall_approach":
            events += _stall(m, test, trim, t, rng, scale, cmd, plan)
            continue
        jit = 1.0 + 0.05 * rng.standard_normal()
        amp = m.amplitude * (1.0 if m.kind in ("throttle_step", "elevator_step") else scale) * jit
        if m.max_deg is not None:
            amp = math.copysign(min(abs(amp), m.max_deg), amp)
        if m.min_deg is not None:
            amp = math.copysign(max(abs(amp), m.min_deg), amp)
        w = float(np.clip(75.0 / trim["v_tas"], 0.4, 1.2)) if m.auto_unit else m.width_s
        t0 = m.at_s + 0.1 * rng.standard_normal()

        def edges(durs, t0=t0):
            e = [t0]
            for d in durs:
                e.append(e[-1] + d * (1.0 + 0.05 * rng.standard_normal()))
            return e

        if m.kind == "elevator_3211":
            cmd["de"] += pulses(t, edges([3 * w, 2 * w, w, w]), [amp, -amp, amp, -amp], PILOT_RISE_S) * DEG
        elif m.kind == "elevator_pulse":
            cmd["de"] += pulses(t, edges([w]), [amp], PILOT_RISE_S) * DEG
        elif m.kind == "elevator_step":
            cmd["de"] += amp * DEG * smooth_step(t, t0, PILOT_RISE_S)
        elif m.kind == "bank_to_bank":
            hold = 2.0 * w
            cmd["da"] += pulses(t, edges([w, hold, 2 * w, hold, w]), [-amp, 0.0, amp, 0.0, -amp], PILOT_RISE_S) * DEG
        elif m.kind == "rudder_doublet":
            cmd["dr"] += pulses(t, edges([w, w]), [amp, -amp], PILOT_RISE_S) * DEG
        elif m.kind == "throttle_step":
            cmd["pla"] += pulses(t, edges([w]), [amp], 1.0)
        if m.kind != "hold":
            events.append((t0, m.kind))
    noise = test.pilot_noise_deg * DEG
    for k in ("de", "da", "dr"):
        cmd[k] += band_noise(n, dt, noise, TAU_PILOT_NOISE_S, rng)
    cmd["pla"] += band_noise(n, dt, test.pilot_noise_pla, 2.0, rng)
    de = trim["de"] + first_order(cmd["de"], dt, TAU_ELEVATOR_S)
    da = first_order(cmd["da"], dt, TAU_AILERON_S)
    dr = first_order(cmd["dr"], dt, TAU_RUDDER_S)
    sp_l, sp_r = spoilers(da, dt)
    pla = np.clip(trim["pla"] + cmd["pla"], 0.0, 1.0)
    dsb = np.zeros(n)
    if test.sb_level > 0:
        move = test.sb_level / test.sb_rate_per_s
        t_ret = test.sb_apply_s + move + test.sb_hold_s
        dsb = travel(t, 0.0, [(test.sb_apply_s, test.sb_level, move), (t_ret, 0.0, move)])
        events += [(test.sb_apply_s, "speedbrake_apply"), (t_ret, "speedbrake_retract")]
    gear = travel(t, test.gear, test.gear_moves)
    ramp = travel(t, test.ramp, test.ramp_moves)
    for t0, target, _ in test.ramp_moves:
        events.append((t0, "ramp_open" if target > 0.5 else "ramp_close"))
    for t0, target, _ in test.gear_moves:
        events.append((t0, "gear_down" if target > 0.5 else "gear_up"))
    if test.load_kg > 0:
        events += [(test.load_release_s, "load_release"), (test.t_load_out, "load_out")]
    button = np.zeros(n)
    for t0, label in events:
        if label in MANOEUVRES or label in ("speedbrake_apply", "load_release", "ramp_open"):
            button[(t >= t0) & (t < t0 + EVENT_S)] = 1.0
    sig = {"de": de, "da": da, "dr": dr, "sp_l": sp_l, "sp_r": sp_r, "pla": pla, "dsb": dsb,
           "flap": np.full(n, test.flap_deg * DEG), "gear": gear, "ramp": ramp, "event": button}
    if plan is not None:
        sig["pilot"] = plan
    return sig, sorted(events)


def spoilers(da: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right spoiler deflections (rad) for an aileron history da (rad): the spoiler of
    the wing whose aileron goes up, by the schedule, through its actuator."""
    sp_r = first_order(spoiler(np.maximum(-da, 0.0) / DEG), dt, TAU_SPOILER_S) * DEG
    sp_l = first_order(spoiler(np.maximum(da, 0.0) / DEG), dt, TAU_SPOILER_S) * DEG
    return sp_l, sp_r


__all__ = [
    "EVENT_S",
    "PILOT_RISE_S",
    "Plan",
    "SPOILER_FULL_DEG",
    "SPOILER_MAX_DEG",
    "SPOILER_START_DEG",
    "STALL_KICK_DEG",
    "STALL_KICK_S",
    "TAU_AILERON_S",
    "TAU_ELEVATOR_S",
    "TAU_PILOT_NOISE_S",
    "TAU_RUDDER_S",
    "TAU_SPOILER_S",
    "amplitude_scale",
    "band_noise",
    "doublet",
    "first_order",
    "pulses",
    "schedule",
    "smooth_step",
    "spoiler",
    "spoilers",
    "travel",
]
