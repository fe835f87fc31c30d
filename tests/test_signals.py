"""common.signals against analytic cases: derivatives, smoothing, fractional shifts, noise level."""

from __future__ import annotations

import numpy as np
import pytest

from tsid_cli.common.signals import noise_std, rate_derivative, shift, smooth

DT = 0.02
T = np.arange(0, 10, DT)


@pytest.mark.parametrize("window_s, order, omega, tol", [(0.25, 3, np.pi, 2e-3), (0.2, 2, 1.5, 6e-3)])
def test_rate_derivative_of_a_sinusoid(window_s, order, omega, tol):
    x = np.sin(omega * T)
    exact = omega * np.cos(omega * T)
    d = rate_derivative(x, DT, window_s, order)
    assert np.max(np.abs(d - exact)[20:-20]) < tol


def test_rate_derivative_is_exact_on_a_polynomial_of_its_order_and_batches_on_any_axis():
    x = 0.5 - 2.0 * T + 0.3 * T**2 - 0.05 * T**3
    exact = -2.0 + 0.6 * T - 0.15 * T**2
    np.testing.assert_allclose(rate_derivative(x, DT, 0.25, 3), exact, atol=1e-9)
    both = np.stack([x, 2 * x])                       # [2, N]: time on the last axis
    d = rate_derivative(both, DT, 0.25, 3, axis=-1)
    np.testing.assert_allclose(d, np.stack([exact, 2 * exact]), atol=2e-9)
    np.testing.assert_allclose(rate_derivative(both.T, DT, 0.25, 3), d.T, atol=1e-12)


def test_rate_derivative_of_short_records():
    x = np.array([1.0, 3.0])
    np.testing.assert_allclose(rate_derivative(x, 0.5, 0.25, 3), [4.0, 4.0])     # difference
    x = np.array([0.0, 1.0, 4.0, 9.0])                # t^2 at dt 1: a 3-sample quadratic
    np.testing.assert_allclose(rate_derivative(x, 1.0, 5.0, 2)[1:3], [2.0, 4.0], atol=1e-12)


def test_smooth_keeps_a_quadratic_and_lowers_white_noise():
    x = 1.0 + 0.5 * T - 0.2 * T**2
    np.testing.assert_allclose(smooth(x, DT, 0.2, 2), x, atol=1e-10)
    rng = np.random.default_rng(1)
    n = rng.standard_normal(T.size)
    assert np.std(smooth(n, DT, 0.2, 2)) < 0.6 * np.std(n)
    short = np.arange(4.0)
    assert smooth(short, DT, 0.2, 2) is short


def test_shift_is_a_fractional_delay():
    t = np.arange(0, 20, 0.02)
    y = np.sin(2 * np.pi * 0.4 * t) + 0.3 * np.cos(2 * np.pi * 1.1 * t)
    lag_s = np.array([0.0, 0.013, 0.05, 0.1])
    out = shift(np.repeat(y[None], 4, axis=0), lag_s / 0.02)
    exact = np.sin(2 * np.pi * 0.4 * (t - lag_s[:, None])) + 0.3 * np.cos(2 * np.pi * 1.1 * (t - lag_s[:, None]))
    assert np.max(np.abs(out - exact)[:, 10:]) < 2.5e-3         # cubic (Catmull-Rom): 0.2 % at 1.1 Hz
    assert np.array_equal(out[0], y)


def test_shift_by_whole_samples_moves_the_samples():
    y = np.random.default_rng(2).standard_normal((3, 50))
    out = shift(y, 4.0)
    np.testing.assert_array_equal(out[:, 4:], y[:, :-4])
    np.testing.assert_array_equal(out[:, :4], np.repeat(y[:, :1], 4, axis=1))     # held
    back = shift(y, -3.0)
    np.testing.assert_array_equal(back[:, :-4], y[:, 3:-1])
    np.testing.assert_allclose(back[:, -4:], np.repeat(y[:, -1:], 4, axis=1), rtol=0, atol=1e-12)


def test_shift_ends_and_lags_per_row():
    y = np.cumsum(np.random.default_rng(3).standard_normal((4, 60)), axis=1)
    lags = np.array([0.5, 1.5, 0.5, -2.25])
    out = shift(y, lags)
    for i, lag in enumerate(lags):
        np.testing.assert_array_equal(out[i], shift(y[i], lag))
    # inside the record both end conventions agree; before it "hold" gives the first sample,
    # "repeat" the cubic through the repeated first sample
    rep = shift(y, 1.5, ends="repeat")
    hold = shift(y, 1.5)
    np.testing.assert_allclose(rep[:, 2:], hold[:, 2:], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(hold[:, :2], y[:, :1].repeat(2, axis=1))
    u = 0.5                                            # sample 1 lies half-way before sample 0
    y0, y1 = y[:, 0], y[:, 1]
    expect = y0 + 0.5 * u * u * (u * (y1 - y0) + (y0 - y1))
    np.testing.assert_allclose(rep[:, 1], expect, atol=1e-12)


def test_noise_std_of_white_noise_on_a_manoeuvre():
    rng = np.random.default_rng(4)
    t = np.arange(0, 60, DT)
    signal = np.where((t > 10) & (t < 13), 0.05, 0.0) - np.where((t > 13) & (t < 16), 0.05, 0.0)
    sigma = np.array([0.001, 0.004])
    x = signal[None, :, None] + sigma * rng.standard_normal((3, t.size, 2))
    got = noise_std(x, np.ones((3, t.size), bool))
    np.testing.assert_allclose(got, sigma, rtol=0.04)
    assert np.all(noise_std(x[:, :2], np.ones((3, 2), bool)) == 0.0)   # no second difference
