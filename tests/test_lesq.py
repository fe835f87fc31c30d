"""Equation-error least squares and stepwise regression against analytic truths."""

import numpy as np
import pytest

from tsid_cli.estimation.lesq import ols
from tsid_cli.estimation.swr import stepwise


def design(n=500, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.02
    alpha = 0.05 + 0.03 * np.sin(1.3 * t) + 0.01 * rng.standard_normal(n)
    q = 0.02 * np.cos(2.1 * t) + 0.005 * rng.standard_normal(n)
    de = -0.02 * np.sign(np.sin(0.9 * t))
    junk = rng.standard_normal(n)
    return rng, np.column_stack([alpha, q, de, junk]), ["alpha", "q", "de", "junk"]


def test_ols_statistics_match_closed_form():
    rng, x, names = design()
    n = len(x)
    xx = np.column_stack([np.ones(n), x[:, :3]])
    truth = np.array([0.1, -0.9, -12.0, -1.5])
    z = xx @ truth + 0.002 * rng.standard_normal(n)
    res = ols(xx, z, ["Cm0", "Cm_alpha", "Cm_q", "Cm_de"])
    theta = np.linalg.solve(xx.T @ xx, xx.T @ z)
    np.testing.assert_allclose(res.value, theta, rtol=1e-10)
    e = z - xx @ theta
    s2 = e @ e / (n - 4)
    np.testing.assert_allclose(res.std, np.sqrt(s2 * np.diag(np.linalg.inv(xx.T @ xx))), rtol=1e-8)
    assert res.r2 == pytest.approx(1 - e @ e / np.sum((z - z.mean()) ** 2), rel=1e-12)
    assert res.f == pytest.approx(((np.sum((z - z.mean()) ** 2) - e @ e) / 3) / s2, rel=1e-10)
    h = np.diag(xx @ np.linalg.inv(xx.T @ xx) @ xx.T)
    assert res.press == pytest.approx(np.sum((e / (1 - h)) ** 2), rel=1e-10)
    assert np.all(np.abs(res.value - truth) < 4 * res.std)
    # white residuals: colored-residual sigma ~ classical sigma
    assert np.all(np.abs(res.std_corrected / res.std - 1) < 0.2)


def test_ols_colored_residuals_inflate_corrected_sigma():
    rng, x, _ = design(n=2000, seed=1)
    n = len(x)
    e = np.zeros(n)
    w = rng.standard_normal(n)
    for k in range(1, n):
        e[k] = 0.95 * e[k - 1] + w[k]
    xx = np.column_stack([np.ones(n), x[:, 0]])
    z = xx @ [0.1, 2.0] + 0.001 * e
    res = ols(xx, z)
    assert res.std_corrected[1] > 2 * res.std[1]


def test_stepwise_selects_true_structure():
    rng, x, names = design(seed=2)
    z = 0.05 - 0.8 * x[:, 0] - 10.0 * x[:, 1] - 1.4 * x[:, 2] + 0.003 * rng.standard_normal(len(x))
    res = stepwise(x, z, names)
    assert sorted(res.selected) == ["alpha", "de", "q"]
    assert res.steps[0].action == "start"
    assert [s.action for s in res.steps[1:4]] == ["add"] * 3
    assert res.fit.r2 > 0.99
    presses = [s.press for s in res.steps]
    assert presses[-1] < presses[0]
    for name, truth in (("alpha", -0.8), ("q", -10.0), ("de", -1.4)):
        i = res.fit.names.index(name)
        assert abs(res.fit.value[i] - truth) < 4 * res.fit.std[i]


def test_stepwise_removes_regressor_made_redundant():
    rng = np.random.default_rng(3)
    n = 400
    a = rng.standard_normal(n)
    b = rng.standard_normal(n)
    c = a + b + 0.5 * rng.standard_normal(n)  # c alone explains most of z first
    z = a + b + 0.3 * rng.standard_normal(n)
    res = stepwise(np.column_stack([a, b, c]), z, ["a", "b", "c"])
    assert res.steps[1].regressor == "c"
    assert any(s.action == "remove" and s.regressor == "c" for s in res.steps)
    assert sorted(res.selected) == ["a", "b"]


def test_measured_coefficients_invert_the_rigid_body_equations():
    """Forward: coefficients -> accelerations with the equations of docs/models.md; inverse must
    give the coefficients back (HFB-320 data gives a realistic flight condition)."""
    from tsid_cli.estimation import coeffs

    rng = np.random.default_rng(11)
    n = 50
    qbar, S, b, c, m = 4000.0, 30.1, 14.5, 2.43, 7472.0
    ixx, iyy, izz, ixz = 2.0e4, 5.0e4, 6.5e4, 1.5e3
    alpha = 0.1 + 0.02 * rng.standard_normal(n)
    p, q, r = (0.1 * rng.standard_normal(n) for _ in range(3))
    CL, CD, CY = 0.4 + 0.1 * rng.standard_normal(n), 0.05 + 0.01 * rng.standard_normal(n), 0.01 * rng.standard_normal(n)
    Cl, Cm, Cn = (0.01 * rng.standard_normal(n) for _ in range(3))
    thrust = (11000.0, 0.0, -580.0)
    CX = CL * np.sin(alpha) - CD * np.cos(alpha)
    CZ = -CL * np.cos(alpha) - CD * np.sin(alpha)
    ax, ay, az = (qbar * S * CX + thrust[0]) / m, qbar * S * CY / m, (qbar * S * CZ + thrust[2]) / m
    L, M, N = qbar * S * b * Cl, qbar * S * c * Cm, qbar * S * b * Cn
    inertia = np.array([[ixx, -ixz], [-ixz, izz]])
    pr = np.linalg.solve(inertia, np.stack([L + (iyy - izz) * q * r + ixz * p * q,
                                            N + (ixx - iyy) * p * q - ixz * q * r]))
    pdot, rdot = pr
    qdot = (M + (izz - ixx) * p * r + ixz * (r**2 - p**2)) / iyy
    got = coeffs.measured(qbar, S, b, c, m, ixx, iyy, izz, ixz, alpha, ax, ay, az, p, q, r, pdot, qdot, rdot,
                          thrust_body=thrust)
    for name, ref in (("CL", CL), ("CD", CD), ("CY", CY), ("Cl", Cl), ("Cm", Cm), ("Cn", Cn), ("CX", CX)):
        np.testing.assert_allclose(getattr(got, name), ref, rtol=1e-10, atol=1e-12)


def test_ols_warns_for_dead_and_collinear_regressors():
    rng = np.random.default_rng(5)
    n = 300
    a = rng.standard_normal(n)
    x = np.column_stack([np.ones(n), a, a + 1e-3 * rng.standard_normal(n), np.full(n, 2.0)])
    z = 1.0 + 2.0 * a + 0.1 * rng.standard_normal(n)
    res = ols(x, z, ["bias", "Cm_alpha", "Cm_alpha_copy", "Cm_gear"])
    assert "regressor Cm_gear: no excitation (constant)" in res.warnings
    assert "unidentifiable" in res.flags[3] and "unidentifiable" not in res.flags[0]
    assert any("Cm_alpha and Cm_alpha_copy: correlation" in w for w in res.warnings)
    assert "corr" in res.flags[1] and "corr" in res.flags[2]


AIRCRAFT = """
kind = "aircraft"
[geometry]
S = 160.0
b = 40.0
c = 4.15
mrp = [0.0, 0.0, 0.0]
x_mac_le = 1.0
[mass]
mass = 40000.0
xcg = 0.0
ixx = 1.1e6
iyy = 1.9e6
izz = 2.9e6
ixz = 5.0e4
[[engines]]
thrust = "thrust"
position = [2.0, 0.0, 0.0]
incline = 0.02
[parameters]
CL0 = 0.3
CL_alpha = 5.0
CL_de = 0.4
CD0 = 0.03
k_CD = 0.05
CY_beta = -0.8
Cl_beta = -0.1
Cl_p = -0.5
Cl_da = -0.15
Cm0 = 0.05
Cm_alpha = -1.2
Cm_q = -20.0
Cm_de = -1.5
Cn_beta = 0.1
Cn_r = -0.2
Cn_dr = -0.08
[aero]
axes = "wind"
CL = "CL0 + CL_alpha*alpha + CL_de*de"
CD = "CD0 + k_CD*(CL0 + CL_alpha*alpha)**2"
CY = "CY_beta*beta"
Cl = "Cl_beta*beta + Cl_p*p_hat + Cl_da*da"
Cm = "Cm0 + Cm_alpha*alpha + Cm_q*q_hat + Cm_de*de"
Cn = "Cn_beta*beta + Cn_r*r_hat + Cn_dr*dr"
[outputs]
v_tas = "V"
alpha = "alpha"
beta = "beta"
p = "p"
q = "q"
r = "r"
phi = "phi"
theta = "theta"
psi = "psi"
h = "h"
ax = "ax_cg"
ay = "ay_cg"
az = "az_cg"
pdot = "pdot"
qdot = "qdot"
rdot = "rdot"
[trim]
elevator = "de"
thrust = "thrust"
"""


def test_equation_error_aircraft_recovers_the_truth_exactly():
    """Aircraft kind: the model's specific forces and angular accelerations along a simulated
    (noise-free) trajectory are regressed on the recorded ax ay az pdot qdot rdot; from starts
    30 % off, every parameter (k_CD enters nonlinearly) comes back to rounding error."""
    from tsid_cli.estimation.equation_error import start_values
    from tsid_cli.model import model_from_text

    m = model_from_text(AIRCRAFT)
    seg = {k: np.asarray(v, float).copy() for k, v in m.trim({"h": 2400.0, "v_tas": 100.0}).segment(20.0, 0.02).items()}
    tt = seg["t"]
    seg["de"] = seg["de"] + 0.03 * np.sign(np.sin(0.8 * tt)) * (tt < 12)
    seg["da"] = 0.05 * np.sign(np.sin(0.5 * tt + 1)) * (tt > 3) * (tt < 15)
    seg["dr"] = 0.04 * np.sign(np.sin(0.6 * tt + 2)) * (tt > 5) * (tt < 17)
    res = m.simulate(m.theta0[None], m.prepare([seg], names=["s"]))
    for k, o in enumerate(m.outputs):
        seg[o] = res.y[0, 0, :, k]
    data = m.prepare([seg], names=["s"])
    theta, fit = start_values(m, [seg], data, 0.7 * m.theta0, m.free)
    np.testing.assert_allclose(theta, m.theta0, rtol=1e-9)
    assert np.all(fit.std < 1e-6 * np.maximum(np.abs(m.theta0), 1e-3))
