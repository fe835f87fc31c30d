"""The reconstruction's wind model against an analytic truth: a synthetic flight whose velocity
states are ground velocities, flown through a known wind (steady, or varying slowly), measured
by nose-boom vanes, a pitot and an INS off the c.g.; the fit recovers the sensor errors within
their sigmas and the wind itself. Plus the stage's checks of the wind settings.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_calibrate_units import NOISE_U, flight

from tsid_cli.calibrate import compat, levers
from tsid_cli.calibrate.reconstruction import body_to_ned, ned_to_body
from tsid_cli.errors import TsidError
from tsid_cli.stages import calibrate as stage

TRUTH = {"bias_ax": 0.05, "bias_ay": -0.03, "bias_az": 0.08, "bias_p": 0.002, "bias_q": -0.0015,
         "bias_r": 0.001, "scale_alpha": 1.05, "bias_alpha": 0.01, "scale_beta": 0.97, "bias_beta": -0.005}
OUTPUTS = (*compat.OUTPUTS, *compat.GROUND)
INS = np.array([6.0, 0.3, 0.9])


def wind_ned(t: np.ndarray, varying: bool) -> np.ndarray:
    """[N, 3] m/s: 8 m/s from the north-west and, when varying, slow changes of 1.5-2 m/s."""
    w = np.tile([5.7, -5.7, 0.0], (t.size, 1))
    if varying:
        w += np.stack([1.5 * np.sin(2 * np.pi * t / 40.0), 2.0 * np.cos(2 * np.pi * t / 55.0),
                       0.8 * np.sin(2 * np.pi * t / 30.0 + 1.0)], -1)
    return w


def measure(t, u, xs, wind: np.ndarray, knot_s: float | None, seed: int = 4, segments: int = 2):
    rng = np.random.default_rng(seed)
    n, dt = t.size, 0.02
    phi, th, psi = xs[:, 3], xs[:, 4], xs[:, 5]
    air = xs[:, :3] - ned_to_body(wind.T, phi, th, psi).T
    arms = {"pitot": np.zeros((n, 3)), "alpha": np.tile([12.0, 0.5, -0.3], (n, 1)),
            "beta": np.tile([12.0, -0.5, -0.3], (n, 1)), "ins": np.tile(INS, (n, 1))}
    _, a_v, _ = levers.air_data(air + np.cross(u[:, 3:], arms["alpha"]))
    _, _, b_v = levers.air_data(air + np.cross(u[:, 3:], arms["beta"]))
    ins = body_to_ned((xs[:, :3] + np.cross(u[:, 3:], arms["ins"])).T, phi, th, psi).T
    z = {"v_tas": np.linalg.norm(air, axis=1) + rng.normal(0, 0.08, n),
         "alpha": TRUTH["scale_alpha"] * a_v + TRUTH["bias_alpha"] + rng.normal(0, 0.0009, n),
         "beta": TRUTH["scale_beta"] * b_v + TRUTH["bias_beta"] + rng.normal(0, 0.0009, n),
         "phi": phi + rng.normal(0, 0.00035, n), "theta": th + rng.normal(0, 0.00035, n),
         "psi": psi + rng.normal(0, 0.0005, n), "h": xs[:, 6] + rng.normal(0, 0.46, n),
         **{c: ins[:, j] + rng.normal(0, 0.05, n) for j, c in enumerate(compat.GROUND)}}
    um = u + np.array([TRUTH.get(f"bias_{c}", 0.0) for c in compat.INPUTS]) + rng.normal(0, 1, u.shape) * NOISE_U
    L = n // segments
    cut = segments * L
    tt = t[:cut].reshape(segments, L)
    mask = np.ones((segments, L), bool)
    return compat.FprData(
        t=tt, u=um[:cut].reshape(segments, L, 6),
        z=np.stack([z[c] for c in OUTPUTS], -1)[:cut].reshape(segments, L, len(OUTPUTS)),
        mask=mask, dt=dt, outputs=OUTPUTS, arms={k: v[:cut].reshape(segments, L, 3) for k, v in arms.items()},
        names=[f"s{i}" for i in range(segments)], wind=compat.wind_basis(mask, tt, knot_s, 30.0))


@pytest.mark.parametrize("varying", [False, True])
def test_wind_model_recovers_sensor_errors_and_the_wind(varying):
    t, u, xs = flight()
    wind = wind_ned(t, varying)
    data = measure(t, u, xs, wind, knot_s=5.0 if varying else None)
    res = compat.fit(data, compat.catalog(OUTPUTS, set(TRUTH)))
    assert res.converged
    est = {e["name"]: e for e in res.errors() if e["estimated"]}
    dev = {k: (est[k]["value"] - v) / est[k]["std_total"] for k, v in TRUTH.items()}
    assert all(abs(d) < 3.0 for d in dev.values()), {k: round(d, 2) for k, d in dev.items()}
    true = wind[: data.t.size].reshape(data.segments, -1, 3)
    err = np.sqrt(np.mean((compat.wind_history(res, data) - true) ** 2, axis=(0, 1)))
    assert np.all(err < 0.25), err                                      # m/s, against an 8 m/s wind
    assert res.rms["alpha"] < 1.3e-3 and res.rms["h"] < 0.6 and res.rms["v_north"] < 0.07


@pytest.mark.slow
def test_without_a_wind_model_a_varying_wind_biases_the_air_data_errors():
    """The air-relative reconstruction (no wind parameters) is exact only in a steady wind: in
    the varying one the same data move scale_alpha and bias_alpha by more than 4 sigmas."""
    t, u, xs = flight()
    data = measure(t, u, xs, wind_ned(t, True), knot_s=None)
    keep = [OUTPUTS.index(o) for o in compat.OUTPUTS]
    air = compat.FprData(t=data.t, u=data.u, z=data.z[..., keep], mask=data.mask, dt=data.dt, outputs=compat.OUTPUTS,
                         arms={k: v for k, v in data.arms.items() if k != "ins"}, names=data.names)
    res = compat.fit(air, compat.catalog(compat.OUTPUTS, set(TRUTH)))
    est = {e["name"]: e for e in res.errors() if e["estimated"]}
    dev = [abs(est[k]["value"] - TRUTH[k]) / est[k]["std_total"] for k in ("scale_alpha", "bias_alpha", "bias_beta")]
    assert max(dev) > 4.0


def test_wind_basis_is_a_partition_of_unity_with_knots_at_the_ends():
    t = np.tile(np.arange(0.0, 30.0, 0.02), (2, 1))
    mask = np.ones(t.shape, bool)
    mask[1, 1000:] = False
    b = compat.wind_basis(mask, t, 5.0, 30.0)
    assert b.shape == (2, t.shape[1], 7)
    assert np.allclose(b.sum(axis=2), 1.0)
    assert b[0, 0, 0] == 1.0 and b[0, -1, -1] == 1.0
    last = np.flatnonzero(mask[1])[-1]
    assert b[1, last, -1] == 1.0 and np.all(b[1, last:, -1] == 1.0)    # held beyond the valid span
    assert np.allclose(compat.wind_basis(mask, t, None, 30.0), 1.0)


@pytest.mark.parametrize("config, says", [
    ({"wind": "varying"}, "'wind': a wind model needs the ground velocities"),
    ({"outputs": ["v_tas", "alpha", "beta", "phi", "theta", "psi", "h", "v_north", "v_east"]},
     "'outputs': the ground velocities (v_north, v_east) need a wind model"),
    ({"wind": "gusty"}, "wind"),
])
def test_wind_settings_are_checked(config, says):
    with pytest.raises(TsidError) as err:
        stage.options(config)
    assert says in str(err.value)


def test_ground_velocity_errors_are_known_with_a_wind_model():
    cfg = stage.options({"wind": "steady", "outputs": ["v_tas", "alpha", "beta", "phi", "theta", "psi", "h",
                                                       *compat.GROUND],
                         "skews": ["v_north"], "estimate": ["bias_alpha", "bias_v_north", "skew_v_north"]})
    assert cfg["wind"] == "steady" and "v_down" in cfg["outputs"]


def test_wind_model_without_the_vertical_ground_velocity():
    """v_north and v_east alone (h ties the vertical velocity): the start values take the air
    data's vertical velocity, and the fit still recovers the sensor errors and the steady wind."""
    t, u, xs = flight()
    wind = wind_ned(t, False)
    full = measure(t, u, xs, wind, knot_s=None)
    keep = [j for j, o in enumerate(full.outputs) if o != "v_down"]
    outs = tuple(full.outputs[j] for j in keep)
    data = compat.FprData(t=full.t, u=full.u, z=full.z[..., keep], mask=full.mask, dt=full.dt, outputs=outs,
                          arms=full.arms, names=full.names, wind=full.wind)
    res = compat.fit(data, compat.catalog(outs, set(TRUTH)))
    est = {e["name"]: e for e in res.errors() if e["estimated"]}
    dev = {k: (est[k]["value"] - v) / est[k]["std_total"] for k, v in TRUTH.items()}
    assert all(abs(d) < 3.0 for d in dev.values()), {k: round(d, 2) for k, d in dev.items()}
    err = np.abs(compat.wind_history(res, data)[..., :2].mean(axis=(0, 1)) - wind[0, :2])
    assert np.all(err < 0.25), err
