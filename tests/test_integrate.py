"""Batched integrators: matrix exponential, convergence order, linear fast path, batching,
segments of different lengths, divergence, and delays arriving exactly tau later."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.linalg import expm

from tsid_cli.errors import TsidError
from tsid_cli.model import model_from_text

LINEAR = """
kind = "state-space"
inputs = ["u1", "u2"]
[options]
method = "{method}"
input_hold = "{hold}"
initial_state = "given"
[initial]
x1 = "x10"
x2 = 0.0
x3 = -0.2
[definitions]
acc = "a21*x1 + a22*x2 + b2*u1"
[states]
x1 = "x2"
x2 = "acc + 0.3*x3 + c2"
x3 = "-x3/tau3 + 0.5*(u2 - x1)"
[outputs]
y1 = "x1"
y2 = "acc + d2*u2"
y3 = "2*x3 - x2 + 1"
[parameters]
a21 = -4.0
a22 = -0.8
b2 = 2.0
c2 = 0.1
tau3 = 0.7
d2 = 0.5
x10 = 0.3
"""


def lin_model(method="rk4", hold="linear"):
    return model_from_text(LINEAR.format(method=method, hold=hold))


def A_B(theta):
    a21, a22, b2, c2, tau3 = theta[:5]
    A = np.array([[0, 1, 0], [a21, a22, 0.3], [-0.5, 0, -1 / tau3]])
    B = np.array([[0, 0], [b2, 0], [0, 0.5]])
    c = np.array([0, c2, 0])
    return A, B, c


def segment(n, dt, seed, t0=0.0):
    rng = np.random.default_rng(seed)
    t = t0 + dt * np.arange(n)
    return {"t": t, "u1": np.sin(1.3 * t) + 0.2 * rng.standard_normal(n), "u2": np.cos(0.7 * t)}


@pytest.mark.parametrize("generic", [False, True])
def test_linear_model_matches_matrix_exponential(generic):
    m = lin_model()
    if generic:
        m.system.linear_fast_path = False
    dt, n = 0.005, 801
    t = dt * np.arange(n)
    seg = {"t": t, "u1": np.full(n, 0.7), "u2": np.full(n, -0.4)}
    data = m.prepare([seg])
    res = m.simulate(m.theta0, data)
    assert res.linear is (not generic)
    A, B, c = A_B(m.theta0)
    x0 = np.array([0.3, 0.0, -0.2])
    f = B @ np.array([0.7, -0.4]) + c
    Ainv_f = np.linalg.solve(A, f)
    exact = np.array([expm(A * tk) @ (x0 + Ainv_f) - Ainv_f for tk in t])
    assert np.max(np.abs(res.x[0, 0] - exact)) < 1e-10
    assert np.max(np.abs(res.x[0, 0] - exact)) > 0  # not a copy of the reference


@pytest.mark.parametrize("method, order", [("rk4", 4), ("rk2", 2), ("euler", 1)])
def test_convergence_order(method, order):
    m = lin_model(method)
    m.system.linear_fast_path = False
    A, B, c = A_B(m.theta0)
    x0 = np.array([0.3, 0.0, -0.2])
    T = 2.0
    errs = []
    for dt in (0.04, 0.02):
        n = int(round(T / dt)) + 1
        seg = {"t": dt * np.arange(n), "u1": np.full(n, 0.7), "u2": np.full(n, -0.4)}
        res = m.simulate(m.theta0, m.prepare([seg]))
        f = B @ np.array([0.7, -0.4]) + c
        Af = np.linalg.solve(A, f)
        exact = expm(A * T) @ (x0 + Af) - Af
        errs.append(np.max(np.abs(res.x[0, 0, -1] - exact)))
    ratio = errs[0] / errs[1]
    assert 2 ** order * 0.8 < ratio < 2 ** order * 1.25


@pytest.mark.parametrize("method", ["rk4", "rk2", "euler"])
@pytest.mark.parametrize("hold", ["linear", "average"])
def test_linear_fast_path_equals_generic_path(method, hold):
    m = lin_model(method, hold)
    data = m.prepare([segment(400, 0.02, 1), segment(250, 0.02, 2, t0=5.0)])
    rng = np.random.default_rng(3)
    theta = m.theta0 * (1 + 0.2 * rng.standard_normal((4, len(m.theta0))))
    fast = m.simulate(theta, data)
    m.system.linear_fast_path = False
    slow = m.simulate(theta, data)
    assert fast.linear and not slow.linear
    ok = data.mask[None, :, :, None]
    scale = np.nanmax(np.abs(slow.y))
    assert np.nanmax(np.abs(fast.y - slow.y)) < 1e-12 * scale
    assert np.array_equal(np.isnan(fast.y), np.isnan(slow.y))
    assert np.isfinite(np.where(ok, fast.y, 0)).all()
    assert np.allclose(fast.definitions["acc"], slow.definitions["acc"], rtol=0, atol=1e-12 * scale,
                       equal_nan=True)


def test_hold_conventions_differ_and_linear_uses_stage_inputs():
    """One RK4 step of x' = u from x=0 with u ramping 0 -> 1: 'linear' gives the exact 0.5 dt,
    'average' also 0.5 dt; with x' = u*u they differ (1/3 dt exact vs 1/4 dt held)."""
    text = """
kind = "state-space"
inputs = ["u"]
[options]
input_hold = "{hold}"
initial_state = "given"
[initial]
x = 0.0
[states]
x = "u*u"
[outputs]
x = "x"
"""
    seg = {"t": np.array([0.0, 1.0]), "u": np.array([0.0, 1.0])}
    lin = model_from_text(text.format(hold="linear"))
    avg = model_from_text(text.format(hold="average"))
    x_lin = lin.simulate(np.zeros((1, 0)), lin.prepare([seg])).x[0, 0, 1, 0]
    x_avg = avg.simulate(np.zeros((1, 0)), avg.prepare([seg])).x[0, 0, 1, 0]
    assert x_lin == pytest.approx(1 / 3, abs=1e-15)
    assert x_avg == pytest.approx(1 / 4, abs=1e-15)


PENDULUM = """
kind = "state-space"
inputs = ["m_ext"]
[options]
initial_state = "first-sample"
[initial]
th = "th_meas + dth0"
[definitions]
acc = "-g_l*sin(th) - c*w*abs(w) + m_ext"
[states]
th = "w"
w = "acc"
[outputs]
th_meas = "th"
acc_meas = "acc"
[parameters]
g_l = 9.0
c = 0.3
dth0 = 0.0
"""


def pendulum_data(m):
    segs = []
    for i, n in enumerate((300, 180, 240)):
        t = 0.01 * np.arange(n) + 3 * i
        segs.append({"t": t, "m_ext": 0.5 * np.sin(2 * t + i), "th_meas": np.full(n, 0.4 + 0.3 * i),
                     "w": np.zeros(n)})
    return m.prepare(segs)


def test_batch_equals_member_by_member():
    m = model_from_text(PENDULUM)
    data = pendulum_data(m)
    rng = np.random.default_rng(0)
    theta = m.theta0 + rng.uniform(-0.5, 0.5, (5, 3)) * [4, 0.2, 0.2]
    batch = m.simulate(theta, data)
    assert not batch.linear
    for b in range(5):
        for s in range(3):
            one = m.prepare([{k: v for k, v in seg_of(data, s).items()}])
            single = m.simulate(theta[b], one)
            n = data.n[s]
            assert np.allclose(single.y[0, 0, :n], batch.y[b, s, :n], rtol=1e-13, atol=1e-13)
    assert np.isnan(batch.y[:, 1, data.n[1]:]).all()
    assert np.isfinite(batch.y[:, 1, : data.n[1]]).all()


def seg_of(data, s):
    n = data.n[s]
    return {"t": data.t[s, :n], "m_ext": data.u[s, :n, 0], "th_meas": data.z[s, :n, 0], "w": np.zeros(n)}


def test_first_sample_initial_state_with_initial_expression():
    m = model_from_text(PENDULUM)
    data = pendulum_data(m)
    res = m.simulate([[9.0, 0.3, 0.05]], data)
    assert np.allclose(res.x[0, :, 0, 0], [0.45, 0.75, 1.05])


def test_divergence_is_reported_per_member_without_warnings():
    m = lin_model()
    data = m.prepare([segment(400, 0.05, 1), segment(300, 0.05, 2)])
    theta = np.tile(m.theta0, (3, 1))
    theta[1, 1] = 40.0     # a22 = +40: explodes
    for generic in (False, True):
        m.system.linear_fast_path = not generic
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            res = m.simulate(theta, data)
        assert res.diverged.tolist() == [[False, False], [True, True], [False, False]]
        assert np.isfinite(res.y[0, :, :300]).all() and np.isfinite(res.y[2, :, :300]).all()
        bad = res.y[1, 0, :, 0]
        k = int(np.argmax(np.isnan(bad)))
        assert 0 < k < 400 and np.isnan(bad[k:]).all() and np.isfinite(bad[:k]).all()


DELAY = """
kind = "state-space"
inputs = ["u"]
[options]
initial_state = "given"
[initial]
x1 = 0.0
x2 = 0.0
x3 = 0.0
[states]
x1 = "u"                     # ramp after the step
x2 = "delay(u, tau)"         # ramp starting tau later (data delay)
x3 = "delay(x1, tau) - x1"   # state delay inside the dynamics
[outputs]
ud = "delay(u, tau)"
x1d = "delay(x1, tau)"
x1 = "x1"
x2 = "x2"
x3 = "x3"
[parameters]
tau = { value = 0.3, lower = 0.0, upper = 2.0, unit = "s" }
"""


@pytest.mark.parametrize("tau", [0.0, 0.3, 0.55, 0.137])
def test_delayed_step_arrives_exactly_tau_later(tau):
    m = model_from_text(DELAY)
    dt, n, ts = 0.01, 400, 1.0
    t = dt * np.arange(n)
    u = (t >= ts - 1e-9).astype(float)
    data = m.prepare([{"t": t, "u": u}])
    res = m.simulate([[tau]], data)
    y = dict(zip(m.outputs, np.moveaxis(res.y[0, 0], -1, 0), strict=True))
    # the recorded step (0 at ts - dt, 1 at ts) seen at t - tau, linearly interpolated
    expect_u = np.interp(t - tau, t, u, left=0.0)
    assert np.max(np.abs(y["ud"] - expect_u)) < 1e-12
    # x1 is the integral of the sampled step (linear between samples): a ramp from ts - dt/2 area
    ramp = lambda s: np.interp(s, t, y["x1"], left=0.0)  # noqa: E731
    assert np.max(np.abs(y["x1d"] - ramp(t - tau))) < 1e-12
    assert np.max(np.abs(y["x2"] - ramp(t - tau))) < 1e-9
    # x3' = x1(t - tau) - x1(t): after both have started, x3 falls at rate -tau per second
    late = t > ts + tau + 0.1
    if tau > 0:
        slope = np.diff(y["x3"][late]) / dt
        assert np.allclose(slope, -tau, atol=2e-3 * max(tau, 0.01) + 1e-9)
    else:
        assert np.max(np.abs(y["x3"])) < 1e-12


def test_delay_time_per_batch_member():
    m = model_from_text(DELAY)
    dt, n = 0.01, 300
    t = dt * np.arange(n)
    u = (t >= 0.5).astype(float)
    data = m.prepare([{"t": t, "u": u}])
    taus = np.array([[0.0], [0.2], [0.41]])
    res = m.simulate(taus, data)
    for b, tau in enumerate(taus[:, 0]):
        assert np.max(np.abs(res.y[b, 0, :, 0] - np.interp(t - tau, t, u, left=0.0))) < 1e-12
        k_arrive = int(np.argmax(res.y[b, 0, :, 0] > 0.999))
        assert t[k_arrive] == pytest.approx(np.ceil((0.5 + tau) / dt - 1e-9) * dt)


def test_prepare_errors_name_segment_and_channel():
    m = lin_model()
    seg = segment(50, 0.02, 1)
    del seg["u2"]
    with pytest.raises(TsidError, match=r"segment 0: missing channel 'u2'"):
        m.prepare([seg])
    seg = segment(50, 0.02, 1)
    seg["t"][10] += 0.01
    with pytest.raises(TsidError, match=r"segment 0: time 't' is not uniformly sampled"):
        m.prepare([seg])
    seg = segment(50, 0.02, 1)
    seg["u1"][7] = np.nan
    with pytest.raises(TsidError, match=r"input 'u1' is not finite at sample 7"):
        m.prepare([seg], names=["run 3"])
    with pytest.raises(TsidError, match="differs from the other segments"):
        m.prepare([segment(50, 0.02, 1), segment(50, 0.04, 1)])


def test_model_is_copied_as_its_text():
    """__reduce__ (used by process pools to ship a model) rebuilds the model from its file text."""
    import copy

    m = lin_model()
    data = m.prepare([segment(100, 0.02, 1)])
    m2 = copy.deepcopy(m)
    assert m2.system is not m.system
    assert m2.param_names == m.param_names and m2.path == m.path
    assert np.array_equal(m2.simulate(m.theta0, data).y, m.simulate(m.theta0, data).y)


SIGNAL_DELAY = """
kind = "state-space"
inputs = ["u"]
signals = ["v0"]
[options]
initial_state = "given"
[initial]
x1 = 0.0
[constants]
l = 15.0
[states]
x1 = "-x1 + u"
[outputs]
ud = "delay(u, l / v0)"
x1d = "delay(x1, k * l / v0)"
x1 = "x1"
[parameters]
k = 1.0
"""


def test_delay_time_from_a_signal_at_each_segments_first_sample():
    """tau = l / v0 with v0 a per-segment signal, taken at the segment's first sample (later
    samples of v0 do not move it), against the series shifted by hand; per member, with the
    parameter k scaling it."""
    m = model_from_text(SIGNAL_DELAY)
    dt, n = 0.01, 300
    t = dt * np.arange(n)
    u = (t >= 0.5).astype(float)
    v0s = [150.0, 50.0, 100.0]                       # tau = 0.1, 0.3, 0.15 s
    segs = [{"t": t, "u": u, "v0": v0 + 40.0 * t} for v0 in v0s]
    data = m.prepare(segs)
    res = m.simulate([[1.0], [0.5]], data)
    for b, k in enumerate([1.0, 0.5]):
        for s, v0 in enumerate(v0s):
            y = dict(zip(m.outputs, np.moveaxis(res.y[b, s], -1, 0), strict=True))
            tau = 15.0 / v0
            assert np.max(np.abs(y["ud"] - np.interp(t - tau, t, u, left=0.0))) < 1e-12
            x1_shift = np.interp(t - k * tau, t, y["x1"], left=0.0)
            assert np.max(np.abs(y["x1d"] - x1_shift)) < 1e-12


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_negative_delay_of_data_reads_ahead_and_of_states_is_zero(backend):
    """delay(u, tau) with tau < 0 advances a recorded series (an input's skew removed: the
    recorder's channel is late, its future samples are on file), interpolated linearly between
    samples and held at the segment's last sample; a state's history has no future, so a state
    delay's negative tau counts as 0."""
    m = model_from_text(DELAY).use_backend(backend)
    dt, n = 0.01, 300
    t = dt * np.arange(n)
    u = np.sin(3.0 * t) + (t >= 1.5)
    data = m.prepare([{"t": t, "u": u}])
    for tau in (-0.005, -0.137):
        y = dict(zip(m.outputs, np.moveaxis(m.simulate([[tau]], data).y[0, 0], -1, 0), strict=True))
        assert np.max(np.abs(y["ud"] - np.interp(t - tau, t, u))) < 1e-12
        assert y["ud"][-1] == u[-1]
        assert np.max(np.abs(y["x1d"] - y["x1"])) < 1e-12
