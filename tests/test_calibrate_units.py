"""Calibration building blocks against analytic truths: lever arms, air-data position error,
fractional time shifts, and the flight-path reconstruction on a synthetic flight whose sensor
errors are known (biases, scale factors, time skews recovered within their input-noise sigmas).
"""

from __future__ import annotations

import numpy as np
import pytest

from tsid_cli.calibrate import airdata, compat, levers
from tsid_cli.dynamics.integrate import integrate

G = 9.80665


def test_accel_lever_arm_round_trip_and_pure_rotation():
    rng = np.random.default_rng(1)
    a_cg = rng.normal(0, 3, (50, 3))
    w, wd, d = rng.normal(0, 0.3, (50, 3)), rng.normal(0, 1, (50, 3)), rng.normal(0, 5, (50, 3))
    a_s = levers.accel_at(a_cg, w, wd, d)
    assert np.allclose(levers.accel_to_cg(a_s, w, wd, d), a_cg, atol=1e-12)
    # steady rotation about z at rate r: a sensor 10 m forward feels the centripetal -r^2 * 10 along x
    a = levers.accel_at(np.zeros(3), np.array([0, 0, 0.2]), np.zeros(3), np.array([10.0, 0, 0]))
    assert np.allclose(a, [-0.4, 0, 0])


def test_air_to_cg_inverts_the_vane_model():
    rng = np.random.default_rng(2)
    n = 200
    V, al, be = rng.uniform(60, 120, n), rng.uniform(-0.05, 0.2, n), rng.uniform(-0.1, 0.1, n)
    w = rng.normal(0, 0.15, (n, 3))
    d_p, d_a, d_b = np.array([17.0, 0.0, 0.6]), np.array([16.8, 0.3, 0.6]), np.array([16.8, -0.3, 0.6])
    vel = levers.body_velocity(V, al, be)
    v_p = levers.air_data(levers.flow_at(vel, w, d_p))[0]
    a_s = levers.air_data(levers.flow_at(vel, w, d_a))[1]
    b_s = levers.air_data(levers.flow_at(vel, w, d_b))[2]
    assert np.max(np.abs(a_s - al)) > 0.01          # the lever arm matters at these rates
    v2, a2, b2 = levers.air_to_cg(v_p, a_s, b_s, w, d_p, d_a, d_b, iterations=10)
    assert np.max(np.abs(a2 - al)) < 1e-10 and np.max(np.abs(b2 - be)) < 1e-10 and np.max(np.abs(v2 - V)) < 1e-8
    _, a4, _ = levers.air_to_cg(v_p, a_s, b_s, w, d_p, d_a, d_b)
    assert np.max(np.abs(a4 - al)) < 1e-6


def test_position_error_round_trip():
    h = np.array([600.0, 2438.0, 4877.0, 7925.0])
    V = np.array([68.0, 110.0, 120.0, 150.0])
    alpha = np.array([0.1, 0.03, 0.06, 0.05])
    h_i, v_i = airdata.indicated(h, V, alpha, -0.012, 0.05)
    assert np.all(np.abs(h_i - h) > 0.5)              # the error is there to be corrected
    back = airdata.correct(h_i, v_i, alpha, -0.012, 0.05)
    assert np.allclose(back["h"], h, atol=1e-6) and np.allclose(back["v_tas"], V, atol=1e-8)
    # no error: the indicated values are the true ones
    h0, v0 = airdata.indicated(h, V, alpha, 0.0, 0.0)
    assert np.allclose(h0, h, atol=1e-6) and np.allclose(v0, V, atol=1e-9)


# ------------------------------------------------------------------------ synthetic reconstruction

TRUTH = {"bias_ax": 0.05, "bias_ay": -0.03, "bias_az": 0.08, "bias_p": 0.002, "bias_q": -0.0015,
         "bias_r": 0.001, "scale_alpha": 1.05, "bias_alpha": 0.01, "scale_beta": 0.97, "bias_beta": -0.005,
         "bias_theta": 0.002, "bias_phi": 0.001, "skew_alpha": 0.03, "skew_phi": 0.05}
NOISE_U = np.array([0.02, 0.02, 0.03, 0.00087, 0.00087, 0.00087])


def flight(T: float = 60.0, dt: float = 0.02, seed: int = 0):
    """A smooth manoeuvring flight: inputs from prescribed V, alpha, beta, phi, theta (exact
    inverse kinematics), then the states by integrating those inputs with the reconstruction's
    own equations (so the truth is exactly consistent with the model)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, T, dt)

    def bumps(amp, freqs):
        return sum(a * np.sin(2 * np.pi * f * t + ph) for a, f, ph in zip(amp, freqs, rng.uniform(0, 6, len(freqs)),
                                                                         strict=True))

    V = 90 + bumps([3, 1], [0.01, 0.05])
    alpha = 0.05 + bumps([0.02, 0.01], [0.2, 0.5])
    beta = bumps([0.02, 0.01], [0.15, 0.4])
    phi = bumps([0.4, 0.1], [0.03, 0.2])
    theta = 0.05 + bumps([0.05, 0.02], [0.05, 0.25])
    vel = levers.body_velocity(V, alpha, beta)
    psid = G * np.tan(phi) / V
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    phid, thd = np.gradient(phi, dt), np.gradient(theta, dt)
    om = np.stack([phid - psid * st, thd * cf + psid * ct * sf, -thd * sf + psid * ct * cf], -1)
    grav = np.stack([-G * st, G * ct * sf, G * ct * cf], -1)
    u = np.concatenate([np.gradient(vel, dt, axis=0) + np.cross(om, vel) - grav, om], -1)
    x0 = np.array([*vel[0], phi[0], theta[0], 1.0, 2000.0])
    um = 0.5 * (u[1:] + u[:-1])

    def rhs(x, k, c):
        a = u[k] if c == 0 else (um[k] if c == 0.5 else u[k + 1])
        return compat.kinematics(x, a[:, None])

    return t, u, integrate(rhs, x0[:, None], t.size - 1, dt)[:, :, 0]


def measure(t, u, xs, seed: int, segments: int = 2):
    """Measured data with the TRUTH sensor errors, nose-boom vanes and white sensor noise."""
    rng = np.random.default_rng(seed)
    n, dt = t.size, 0.02
    arms = {"pitot": np.zeros((n, 3)), "alpha": np.tile([12.0, 0.5, -0.3], (n, 1)),
            "beta": np.tile([12.0, -0.5, -0.3], (n, 1))}
    local = xs[:, :3] + np.cross(u[:, 3:], arms["alpha"])
    _, a_v, _ = levers.air_data(local)
    _, _, b_v = levers.air_data(xs[:, :3] + np.cross(u[:, 3:], arms["beta"]))
    speed = np.linalg.norm(xs[:, :3], axis=1)
    z = {"v_tas": speed + rng.normal(0, 0.08, n),
         "alpha": TRUTH["scale_alpha"] * compat.shift(a_v[None], np.array([TRUTH["skew_alpha"] / dt]))[0]
         + TRUTH["bias_alpha"] + rng.normal(0, 0.0009, n),
         "beta": TRUTH["scale_beta"] * b_v + TRUTH["bias_beta"] + rng.normal(0, 0.0009, n),
         "phi": compat.shift(xs[None, :, 3], np.array([TRUTH["skew_phi"] / dt]))[0] + TRUTH["bias_phi"]
         + rng.normal(0, 0.00035, n),
         "theta": xs[:, 4] + TRUTH["bias_theta"] + rng.normal(0, 0.00035, n),
         "psi": xs[:, 5] + rng.normal(0, 0.0005, n), "h": xs[:, 6] + rng.normal(0, 0.46, n)}
    um = u + np.array([TRUTH.get(f"bias_{c}", 0.0) for c in compat.INPUTS]) + rng.normal(0, 1, u.shape) * NOISE_U
    L = n // segments
    cut = segments * L
    return compat.FprData(
        t=t[:cut].reshape(segments, L), u=um[:cut].reshape(segments, L, 6),
        z=np.stack([z[c] for c in compat.OUTPUTS], -1)[:cut].reshape(segments, L, 7),
        mask=np.ones((segments, L), bool), dt=dt, outputs=compat.OUTPUTS,
        arms={k: v[:cut].reshape(segments, L, 3) for k, v in arms.items()},
        names=[f"s{i}" for i in range(segments)])


def fit_once(seed: int):
    t, u, xs = flight()
    data = measure(t, u, xs, seed)
    shared = compat.catalog(compat.OUTPUTS, set(TRUTH), skews=("alpha", "phi"))
    return compat.fit(data, shared)


def test_reconstruction_recovers_known_sensor_errors():
    res = fit_once(seed=3)
    assert res.converged
    est = {e["name"]: e for e in res.errors() if e["estimated"]}
    assert set(est) == set(TRUTH)
    dev = np.array([(est[k]["value"] - v) / est[k]["std_total"] for k, v in TRUTH.items()])
    assert np.all(np.abs(dev) < 3.0), dict(zip(TRUTH, dev.round(2), strict=True))
    # the input noise is estimated from the data (second differences), close to what was added
    assert np.allclose([res.input_noise[c] for c in compat.INPUTS], NOISE_U, rtol=0.15)
    # integrating noisy rates makes a random walk that white-noise Cramer-Rao bounds ignore
    i = [p.name for p in res.params].index("bias_q")
    assert res.std_total[i] > 5 * res.std[i]
    # residuals at the noise level of each output
    assert res.rms["alpha"] < 1.3e-3 and res.rms["h"] < 0.6


@pytest.mark.slow
def test_input_noise_sigma_matches_monte_carlo_scatter():
    """Over 20 noise realisations the scatter of each estimate agrees with its reported total
    sigma (ratio 0.6 .. 1.5), and the Cramer-Rao sigma alone is too small for the rate biases."""
    runs = [fit_once(seed) for seed in range(20)]
    for name in TRUTH:
        vals = np.array([r.value[[p.name for p in r.params].index(name)] for r in runs])
        tot = np.mean([r.std_total[[p.name for p in r.params].index(name)] for r in runs])
        assert 0.6 < np.std(vals) / tot < 1.5, name
