"""Multipoint numerics against analytic cases: the dependence F-tests recover the degree of a
polynomial from noisy points with known sigmas (and its coefficients within their scatter), and
the sigmas of a function of the parameters are those of its linearisation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from tsid_cli.estimation.multipoint import dependence, derivative_sigmas


@pytest.mark.parametrize("coef, degree", [([-1.2], 0), ([-1.2, 4.0], 1), ([-1.2, 4.0, 60.0], 2)])
def test_dependence_recovers_the_degree(coef, degree):
    rng = np.random.default_rng(7)
    x = np.linspace(-0.02, 0.15, 12)                       # alpha (rad) of twelve conditions
    sigma = np.full_like(x, 0.02)
    truth = np.polynomial.polynomial.polyval(x, coef)
    hits = 0
    for _ in range(40):
        y = truth + sigma * rng.standard_normal(len(x))
        dep = dependence(x, y, sigma, alpha=0.01)
        hits += dep.degree == degree
    assert hits >= 34                                      # a 1 % test: the true degree almost always
    y = truth + sigma * rng.standard_normal(len(x))
    dep = dependence(x, y, sigma, alpha=0.01)
    c = dep.coef[len(coef) - 1]
    assert np.abs(np.polynomial.polynomial.polyval(x, c) - truth).max() < 4 * sigma[0]


def test_dependence_statistic_is_the_extra_sum_of_squares_F():
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    y = np.array([0.1, 0.9, 2.2, 2.8, 4.1, 5.0])
    s = np.full(6, 0.1)
    dep = dependence(x, y, s)
    r0 = np.sum(((y - y.mean()) / s) ** 2)
    b = np.polyfit(x, y, 1)
    r1 = np.sum(((y - np.polyval(b, x)) / s) ** 2)
    assert dep.chi2[0] == pytest.approx(r0) and dep.chi2[1] == pytest.approx(r1)
    assert dep.F[1] == pytest.approx((r0 - r1) / (r1 / 4))
    assert dep.p[1] == pytest.approx(stats.f.sf(dep.F[1], 1, 4))
    assert np.allclose(dep.coef[1], b[::-1])
    assert dep.degree >= 1


def test_too_few_points_support_no_dependence():
    dep = dependence(np.array([0.0, 1.0]), np.array([1.0, 3.0]), np.array([0.1, 0.1]))
    assert np.isnan(dep.p[1]) and dep.degree == 0


def test_derivative_sigmas_of_a_linear_map_are_exact():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((3, 5))
    L = rng.standard_normal((5, 5))
    cov = L @ L.T
    free = np.array([True, True, False, True, True])
    theta = rng.standard_normal(5)
    got = derivative_sigmas(lambda th: A @ th, theta, cov, free)
    Af = A[:, free]
    want = np.sqrt(np.diag(Af @ cov[np.ix_(free, free)] @ Af.T))
    assert np.allclose(got, want, rtol=1e-8)
