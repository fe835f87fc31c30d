"""Colored-residual bounds: the two definitions (`colored = "bartlett"` / `"all-lags"`) against
hand computations, and the published cases under the reference definition.

- Regression (Morelli & Klein, SIDPAC r_colores): Cov = (X^T X)^-1 X^T R_v X (X^T X)^-1, no s^2,
  R_v the Toeplitz matrix of the biased residual autocorrelation over every lag.
- Output error (SIDPAC m_colores): Cov = M^-1 Q M^-1, Q = sum_i sum_j S_i^T R^-1 Rvv(|i-j|) R^-1 S_j,
  Rvv(k) the unbiased residual auto- and cross-correlation, the same matrix for both signs of k.
The hand computations are plain loops over samples and lags.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import reference, tc3_run

from tsid_cli.errors import TsidError
from tsid_cli.estimation import inputnoise, stats
from tsid_cli.estimation.lesq import ols
from tsid_cli.estimation.oem import estimate
from tsid_cli.estimation.problem import FitOptions, fit_options
from tsid_cli.estimation.swr import stepwise

ROOT = Path(__file__).resolve().parents[1]


def ar1(rng, n, rho, shape=()):
    e = rng.standard_normal((n,) + shape)
    for k in range(1, n):
        e[k] = rho * e[k - 1] + np.sqrt(1 - rho**2) * e[k]
    return e


def unbiased_lags(v: np.ndarray) -> list[np.ndarray]:
    """R(k)[a, b] = sum_{t=0}^{m-1-k} v[t+k, a] v[t, b] / (m - k), k = 0 .. m-1 (plain loops)."""
    m, ny = v.shape
    out = []
    for k in range(m):
        r = np.zeros((ny, ny))
        for t in range(m - k):
            for a in range(ny):
                for b in range(ny):
                    r[a, b] += v[t + k, a] * v[t, b]
        out.append(r / (m - k))
    return out


def test_regression_all_lags_is_the_sandwich_of_the_biased_toeplitz_autocorrelation():
    rng = np.random.default_rng(11)
    n = 48
    x = np.column_stack([np.ones(n), np.sin(np.arange(n) / 5.0), rng.standard_normal(n)])
    z = x @ [0.2, -1.0, 0.5] + 0.05 * ar1(rng, n, 0.8)
    res = ols(x, z, ["c", "a", "b"], colored="all-lags")
    assert res.colored == "all-lags"
    e = res.residuals
    r = [sum(e[t + k] * e[t] for t in range(n - k)) / n for k in range(n)]      # biased, every lag
    rv = np.array([[r[abs(i - j)] for j in range(n)] for i in range(n)])
    xtx_inv = np.linalg.inv(x.T @ x)
    middle = np.zeros((3, 3))
    for i in range(n):
        for j in range(n):
            middle += rv[i, j] * np.outer(x[i], x[j])
    hand = xtx_inv @ middle @ xtx_inv
    np.testing.assert_allclose(res.std_corrected, np.sqrt(np.diag(hand)), rtol=1e-10)
    default = ols(x, z, ["c", "a", "b"])
    assert default.colored == "bartlett"
    np.testing.assert_array_equal(default.value, res.value)
    assert np.max(np.abs(default.std_corrected / res.std_corrected - 1)) > 0.01
    sw = stepwise(x[:, 1:], z, ["a", "b"], colored="all-lags")
    assert sw.fit.colored == "all-lags" and sorted(sw.selected) == ["a", "b"]
    np.testing.assert_allclose(sw.fit.std_corrected, res.std_corrected, rtol=1e-9)


def test_output_error_all_lags_is_the_unbiased_double_sum_with_r_of_abs_k():
    rng = np.random.default_rng(9)
    s, n, ny, p = 2, 31, 2, 3
    w = rng.standard_normal((s, n, ny, p))
    v = ar1(rng, n, 0.7, (s, ny)).transpose(1, 0, 2).copy()
    v[:, :, 1] += 0.6 * np.roll(v[:, :, 0], 2, axis=1)          # cross-correlated outputs
    mask = np.ones((s, n), bool)
    mask[1, 24:] = False
    w[1, 24:] = 0.0
    v[1, 24:] = 0.0
    q = stats.colored_info(w, v, mask, colored="all-lags")
    ref = np.zeros((p, p))
    ref_transposed = np.zeros((p, p))
    for seg in range(s):
        m = int(mask[seg].sum())
        rk = unbiased_lags(v[seg, :m])
        for i in range(m):
            for j in range(m):
                ref += w[seg, i].T @ rk[abs(i - j)] @ w[seg, j]
                rij = rk[i - j] if i >= j else rk[j - i].T
                ref_transposed += w[seg, i].T @ rij @ w[seg, j]
    np.testing.assert_allclose(q, ref, rtol=1e-9, atol=1e-12)
    # the reference uses R(|k|) for both signs, not R(-k) = R(k)^T: the two differ here
    assert np.max(np.abs(ref_transposed - ref)) > 1e-2 * np.max(np.abs(ref))


def test_estimate_all_lags_equals_direct_covariance():
    """Static two-output model (the estimate is exact after one Gauss-Newton step); the corrected
    sigmas equal M^-1 Q M^-1 computed from the result's residuals and the analytic sensitivities."""
    rng = np.random.default_rng(4)
    n = 60
    u1 = np.sign(np.sin(np.arange(n) / 4.0))
    u2 = np.cos(np.arange(n) / 7.0)
    sens = np.zeros((n, 2, 3))                                   # dy/dtheta, theta = [a, b, c]
    sens[:, 0, 0] = 1.0
    sens[:, 0, 1] = u1
    sens[:, 1, 1] = 0.5 * u1
    sens[:, 1, 2] = u2
    truth = np.array([0.1, -0.4, 0.8])
    noise = ar1(rng, n, 0.85, (2,)) * [0.02, 0.03]
    noise[:, 1] += 0.5 * noise[:, 0]
    z = (sens @ truth + noise)[None]

    def simulate(theta):
        return np.einsum("nyp,bp->bny", sens, theta)[:, None], np.zeros((len(theta), 1), bool)

    res = estimate(simulate, z, np.ones((1, n), bool), np.zeros(3), colored="all-lags")
    assert res.converged and res.colored == "all-lags"
    rinv = 1.0 / res.r
    info = sum(sens[t].T @ np.diag(rinv) @ sens[t] for t in range(n))
    rk = unbiased_lags(res.residuals[0])
    q = np.zeros((3, 3))
    for i in range(n):
        for j in range(n):
            q += (rinv[:, None] * sens[i]).T @ rk[abs(i - j)] @ (rinv[:, None] * sens[j])
    minv = np.linalg.inv(info)
    direct = np.sqrt(np.diag(minv @ q @ minv))
    np.testing.assert_allclose(res.std_corrected, direct, rtol=1e-6)
    np.testing.assert_allclose(res.std, np.sqrt(np.diag(minv)), rtol=1e-6)
    default = estimate(simulate, z, np.ones((1, n), bool), np.zeros(3))
    assert default.colored == "bartlett"
    assert np.max(np.abs(default.std_corrected / res.std_corrected - 1)) > 0.01


def test_input_noise_seen_part_follows_the_fit_definition():
    rng = np.random.default_rng(5)
    s, n, ny, p = 2, 120, 2, 3
    mask = np.ones((s, n), bool)
    mask[1, 100:] = False
    w = rng.standard_normal((s, n, ny, p)) * mask[..., None, None]
    v = np.cumsum(rng.standard_normal((s, n, ny)), axis=1) * 0.1 * mask[..., None]
    sums = inputnoise._Sums(w, v, mask, np.eye(p), "all-lags")
    sums.add(v[None])
    _, _, seen = sums.finish()
    np.testing.assert_allclose(seen, np.diag(stats.colored_info(w, v, mask, colored="all-lags")), rtol=1e-9)


def test_fit_option_colored_is_validated():
    assert FitOptions().colored == "bartlett"
    assert fit_options({"colored": "all-lags"}, "x").colored == "all-lags"
    assert fit_options({}, "x", {"colored": "all-lags"}).colored == "all-lags"
    with pytest.raises(TsidError, match="'colored' must be one of bartlett, all-lags"):
        fit_options({"colored": "sidpac"}, "[point-identify] fits[0]")


TC3 = reference("attas-tc3", "fit")


def test_tc3_reproduces_published_estimates_under_both_definitions(tmp_path):
    """ATTAS TC3 fitted twice, once per definition: identical estimates (the definition changes
    only the corrected sigmas), both on the published values; the column and summary say which."""
    work, est = tc3_run(tmp_path, "tc3-colored", """
input_noise = false
figures = false
fits = [{ name = "bartlett" }, { name = "all-lags", colored = "all-lags" }]
""")
    b = est[est.fit == "bartlett"].set_index("parameter")
    a = est[est.fit == "all-lags"].set_index("parameter")
    assert set(b.colored) == {"bartlett"} and set(a.colored) == {"all-lags"}
    np.testing.assert_array_equal(a.value, b.value)
    np.testing.assert_array_equal(a["std"], b["std"])
    dev = {k: abs(a.value[k] / v - 1) for k, v in TC3.items()}
    assert max(dev.values()) < 1e-4, dev
    ratio = a.std_corrected / b.std_corrected
    assert (a.std_corrected > a["std"]).all() and ratio.between(0.5, 2.0).all(), ratio
    assert not np.allclose(ratio, 1.0, rtol=1e-3)
    summary = json.loads((work / "point-identify" / "summary.json").read_text())["fits"]
    assert [f["colored"] for f in summary] == ["bartlett", "all-lags"]
