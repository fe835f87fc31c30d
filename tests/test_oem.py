"""Output-error estimator against analytic truths (engine-independent).

The models here are written in the test file: a static linear map (where output error with one
output is ordinary least squares) and a 2-state linear system integrated with RK4 (truth known,
noise added), so each claim is checked against a known answer.
"""

import numpy as np
import pytest

from tsid_cli.errors import FitFailed
from tsid_cli.estimation import stats
from tsid_cli.estimation.oem import estimate

DT = 0.05
SHORT_PERIOD = """
kind = "state-space"
[inputs]
de = "de"
[states]
alpha = "Za*alpha + q + Zde*de"
q = "Ma*alpha + Mq*q + Mde*de{q_extra}"
[outputs]
alpha = "alpha"
q = "q"
[parameters]
Za = -0.8
Zde = -0.1
Ma = -4.0
Mq = -1.5
Mde = -6.0
{k2}
"""   # a short-period model (with q_extra, k2: a nonlinear pitch term) for the fits below


def doublet_inputs(n: int, s: int, rng) -> np.ndarray:
    """Two inputs per segment: a 3-2-1-1 like square wave and a random telegraph, [S,N,2]."""
    k = np.arange(n)
    u1 = np.where((k // 30) % 2 == 0, 1.0, -1.0) * (k < 0.7 * n) * 0.1
    u = np.empty((s, n, 2))
    for i in range(s):
        u[i, :, 0] = np.roll(u1, 7 * i)
        u[i, :, 1] = 0.05 * np.sign(np.sin(0.07 * k * (1 + 0.3 * i) + rng.uniform(0, 3)))
    return u


class LinearSystem:
    """x' = [[a11, a12], [a21, a22]] x + [[b11, b12], [b21, b22]] u + [c1, c2]; y = x (and x0 given).

    theta = [a11, a12, a21, a22, b11, b12, b21, b22, c1, c2]; RK4 with the input linear over the step.
    """

    names = ["a11", "a12", "a21", "a22", "b11", "b12", "b21", "b22", "c1", "c2"]
    truth = np.array([-1.2, 0.9, -4.0, -1.5, 0.5, 0.0, -6.0, 1.5, 0.02, -0.05])

    def __init__(self, u: np.ndarray, x0: np.ndarray, blowup: float = 1e8):
        self.u = u
        self.x0 = x0
        self.blowup = blowup
        self.calls = []

    def __call__(self, theta: np.ndarray):
        self.calls.append(theta.shape[0])
        b = theta.shape[0]
        a = theta[:, :4].reshape(b, 2, 2)
        bm = theta[:, 4:8].reshape(b, 2, 2)
        c = theta[:, 8:10]
        s, n, _ = self.u.shape

        def f(x, uu):
            return np.einsum("bij,bsj->bsi", a, x) + np.einsum("bij,sj->bsi", bm, uu) + c[:, None]

        x = np.broadcast_to(self.x0, (b, s, 2)).copy()
        y = np.empty((b, s, n, 2))
        y[:, :, 0] = x
        with np.errstate(all="ignore"):
            for k in range(n - 1):
                u0, u1 = self.u[:, k], self.u[:, k + 1]
                um = 0.5 * (u0 + u1)
                k1 = f(x, u0)
                k2 = f(x + 0.5 * DT * k1, um)
                k3 = f(x + 0.5 * DT * k2, um)
                k4 = f(x + DT * k3, u1)
                x = x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                x = np.where(np.abs(x) > self.blowup, np.nan, x)
                y[:, :, k + 1] = x
        diverged = ~np.isfinite(y).all(axis=(2, 3))
        return y, diverged


def make_case(seed=0, s=2, n=400, sigma=(0.01, 0.02), colored=0.0):
    rng = np.random.default_rng(seed)
    u = doublet_inputs(n, s, rng)
    x0 = np.array([[0.01, -0.02], [0.0, 0.03]])[:s]
    sim = LinearSystem(u, x0)
    y, _ = sim(LinearSystem.truth[None])
    e = rng.standard_normal((s, n, 2)) * np.array(sigma)
    if colored:
        for k in range(1, n):
            e[:, k] = colored * e[:, k - 1] + np.sqrt(1 - colored**2) * e[:, k]
    return sim, y[0] + e, np.ones((s, n), bool)


def test_static_single_output_equals_ordinary_least_squares():
    rng = np.random.default_rng(3)
    n = 300
    x = np.column_stack([np.ones(n), rng.standard_normal(n), np.sin(np.arange(n) / 9.0)])
    truth = np.array([0.3, -1.1, 2.0])
    z = (x @ truth + 0.1 * rng.standard_normal(n))[None, :, None]

    def simulate(theta):
        return (theta @ x.T)[:, None, :, None], np.zeros((theta.shape[0], 1), bool)

    res = estimate(simulate, z, np.ones((1, n), bool), np.zeros(3))
    ols, *_ = np.linalg.lstsq(x, z[0, :, 0], rcond=None)
    np.testing.assert_allclose(res.value, ols, rtol=1e-7, atol=1e-9)
    sigma2 = np.mean((z[0, :, 0] - x @ ols) ** 2)
    np.testing.assert_allclose(res.std, np.sqrt(sigma2 * np.diag(np.linalg.inv(x.T @ x))), rtol=1e-5)
    assert res.converged
    np.testing.assert_allclose(res.r[0], sigma2, rtol=1e-8)


def test_linear_system_recovers_truth_within_crb_and_converges_fast():
    sim, z, mask = make_case(seed=1)
    start = LinearSystem.truth * 0.6
    res = estimate(sim, z, mask, start, names=LinearSystem.names)
    assert res.converged and res.iterations <= 10
    dev = (res.value - LinearSystem.truth) / res.std
    assert np.all(np.abs(dev) < 4.5), dict(zip(res.names, dev.round(2), strict=True))
    dets = [h.det_r for h in res.history]
    assert all(b <= a for a, b in zip(dets, dets[1:], strict=False))
    assert res.history[-1].rel_change < 1e-4
    np.testing.assert_allclose(np.sqrt(res.r), [0.01, 0.02], rtol=0.1)
    # one batched call of 1 + n_free members per sensitivity evaluation
    assert max(sim.calls) == 1 + len(LinearSystem.truth)
    assert res.rms.shape == (2, 2) and np.all(res.theil < 0.2)


def test_crb_matches_monte_carlo_spread_and_colored_correction():
    """White noise: sample spread of estimates ~ CRB sigma, corrected sigma ~ CRB.
    AR(1) noise (rho 0.9): CRB is optimistic; the Morelli-corrected sigma tracks the spread."""
    for colored, check in ((0.0, "white"), (0.9, "colored")):
        vals, crb, corr_std = [], [], []
        for seed in range(12):
            sim, z, mask = make_case(seed=100 + seed, n=300, colored=colored)
            res = estimate(sim, z, mask, LinearSystem.truth, tol=1e-6)
            vals.append(res.value)
            crb.append(res.std)
            corr_std.append(res.std_corrected)
        spread = np.std(vals, axis=0, ddof=1)
        crb = np.mean(crb, axis=0)
        corr_std = np.mean(corr_std, axis=0)
        ratio_crb = np.median(spread / crb)
        ratio_cor = np.median(spread / corr_std)
        if check == "white":
            assert 0.6 < ratio_crb < 1.5, ratio_crb
            assert 0.6 < np.median(corr_std / crb) < 1.4
        else:
            assert ratio_crb > 2.0, ratio_crb
            assert 0.5 < ratio_cor < 1.6, ratio_cor


def test_fixed_and_bounded_parameters():
    sim, z, mask = make_case(seed=2)
    free = np.ones(10, bool)
    free[[5, 8]] = False
    start = LinearSystem.truth * 0.8
    start[5] = 0.0
    start[8] = 0.02
    upper = np.full(10, np.inf)
    upper[0] = -1.3  # truth -1.2 lies outside: estimate must sit on the bound
    start[0] = -1.5
    res = estimate(sim, z, mask, start, names=LinearSystem.names, free=free, upper=upper)
    assert res.value[5] == 0.0 and res.value[8] == 0.02
    assert np.isnan(res.std[5]) and "fixed" in res.flags[5]
    assert res.value[0] == pytest.approx(-1.3)
    assert "bound" in res.flags[0]
    assert any("a11" in w and "bound" in w for w in res.warnings)


def test_per_segment_output_biases_are_estimated():
    sim, z, mask = make_case(seed=4)
    bias = np.array([[0.05, 0.0], [-0.03, 0.0]])
    z = z + bias[:, None, :]
    which = np.array([[True, False], [True, False]])
    res = estimate(sim, z, mask, LinearSystem.truth * 0.9, names=LinearSystem.names, biases=which,
                   output_names=["x1", "x2"])
    i0, i1 = res.names.index("bias_x1_0"), res.names.index("bias_x1_1")
    assert abs(res.value[i0] - 0.05) < 4 * res.std[i0]
    assert abs(res.value[i1] + 0.03) < 4 * res.std[i1]
    assert res.std[i0] < 0.01


def test_unidentifiable_parameter_is_warned():
    sim, z, mask = make_case(seed=5)
    sim.u[:, :, 1] = 0.0  # second input never moves: b12, b22 have no sensitivity
    y, _ = sim(LinearSystem.truth[None])
    z = y[0] + 0.01 * np.random.default_rng(0).standard_normal(y[0].shape)
    res = estimate(sim, z, mask, LinearSystem.truth * 0.9, names=LinearSystem.names)
    for name in ("b12", "b22"):
        i = res.names.index(name)
        assert "unidentifiable" in res.flags[i]
        assert any(name in w and "not identifiable" in w for w in res.warnings)
    assert res.converged
    ex = stats.excitation_warnings(sim.u, mask, ["de", "dr"])
    assert ex == ["input dr: no excitation (constant in every segment)"]


def test_weak_parameter_gets_relative_sigma_warning():
    sim, z, mask = make_case(seed=6, sigma=(0.2, 0.4))
    res = estimate(sim, z, mask, LinearSystem.truth, names=LinearSystem.names)
    i = res.names.index("c1")  # 0.02 under heavy noise
    assert res.rel_std[i] > 0.5
    assert "rel_std" in res.flags[i]
    assert any(w.startswith("parameter c1: relative sigma") for w in res.warnings)


def test_start_that_diverges_is_a_clear_fit_failure():
    sim, z, mask = make_case(seed=7)
    sim.blowup = 1e3
    bad = LinearSystem.truth.copy()
    bad[0] = bad[3] = 25.0  # unstable: grows past the blow-up limit
    with pytest.raises(FitFailed, match="diverges from the start values in segment"):
        estimate(sim, z, mask, bad)
    assert FitFailed.exit_code == 4


def test_step_into_divergence_is_halved():
    """y = exp(theta * t) with overflow reported as divergence: the first Gauss-Newton step from
    a start far below the optimum overshoots into blow-up, and halving recovers the optimum."""
    t = np.linspace(0, 10, 201)
    truth = 0.3
    z = np.exp(truth * t)[None, :, None] * (1 + 0.01 * np.random.default_rng(1).standard_normal((1, 201, 1)))

    def simulate(theta):
        with np.errstate(over="ignore", invalid="ignore"):
            y = np.exp(theta[:, 0, None] * t)
            y = np.where(y > 1e3, np.inf, y)
        return y[:, None, :, None], ~np.isfinite(y).all(axis=1)[:, None]

    res = estimate(simulate, z, np.ones((1, 201), bool), np.array([-1.0]))
    assert res.converged
    assert res.value[0] == pytest.approx(truth, rel=2e-3)
    assert sum(h.halvings for h in res.history) >= 1 or sum(h.damping > 0 for h in res.history) >= 1


def test_max_iterations_reports_not_converged():
    sim, z, mask = make_case(seed=8)
    res = estimate(sim, z, mask, LinearSystem.truth * 0.5, max_iter=1)
    assert not res.converged
    assert any("not converged after 1 iterations" in w for w in res.warnings)


def test_colored_info_equals_double_sum_definition():
    rng = np.random.default_rng(9)
    s, n, ny, p = 2, 37, 3, 4
    w = rng.standard_normal((s, n, ny, p))
    v = rng.standard_normal((s, n, ny))
    mask = np.ones((s, n), bool)
    mask[1, 30:] = False
    w[1, 30:] = 0.0
    v[1, 30:] = 0.0
    for half in (0, 4, 36):
        q = stats.colored_info(w, v, mask, lags=half)
        ref = np.zeros((p, p))
        for seg in range(s):
            m = mask[seg].sum()
            vv, ww = v[seg, :m], w[seg, :m]
            h = min(half, m - 1)
            rvv = {k: sum(np.outer(vv[t + k], vv[t]) for t in range(max(0, -k), m - max(0, k))) / m
                   * max(0.0, 1 - abs(k) / (h + 1)) for k in range(-m + 1, m)}
            for i in range(m):
                for j in range(m):
                    ref += ww[i].T @ rvv[i - j] @ ww[j]
        np.testing.assert_allclose(q, ref, rtol=1e-9, atol=1e-9)


def test_residual_lag_window_follows_residual_color():
    rng = np.random.default_rng(10)
    white = rng.standard_normal((2000, 2))
    ar = np.zeros_like(white)
    for k in range(1, 2000):
        ar[k] = 0.9 * ar[k - 1] + white[k]
    assert stats.residual_lags(white, 2000) <= 9
    assert 60 <= stats.residual_lags(ar, 2000) <= 300


def test_theil_and_rms():
    z = np.array([[[1.0], [2.0], [3.0]]])
    mask = np.ones((1, 3), bool)
    assert stats.theil(z, z, mask)[0, 0] == 0.0
    assert stats.theil(z, -z, mask)[0, 0] == pytest.approx(1.0)
    assert stats.rms(z, mask)[0, 0] == pytest.approx(np.sqrt(14 / 3))


def test_time_delay_parameter_through_the_engine():
    """x' = a x + b delay(u, tau): the delay (0.13 s at dt 0.02 s, between samples) is estimated
    with the other parameters from a noisy simulation of the truth."""
    from tsid_cli.estimation.problem import FitOptions, run_fit
    from tsid_cli.model import model_from_text

    model = model_from_text('''
kind = "state-space"
[inputs]
u = "de"
[states]
x = "a*x + b*delay(u, tau)"
[outputs]
x = "x"
[parameters]
a = -1.0
b = 1.0
tau = { value = 0.05, lower = 0.0, upper = 0.5, unit = "s" }
''')
    rng = np.random.default_rng(12)
    t = np.arange(0, 20, 0.02)
    de = 0.1 * np.sign(np.sin(0.9 * t + 0.3 * np.sin(2.3 * t)))
    seg = {"t": t, "de": de, "x": np.zeros_like(t)}
    data = model.prepare([seg], names=["s"])
    truth = np.array([-2.0, 3.0, 0.13])
    y = model.simulate(truth[None], data).y[0, 0, :, 0]
    seg["x"] = y + 0.002 * rng.standard_normal(len(t))
    data = model.prepare([seg], names=["s"])
    fit = run_fit(model, data, FitOptions(), ["s"])
    r = fit.result
    assert r.converged
    assert np.all(np.abs(r.value - truth) < 4 * r.std), (r.value, r.std)
    assert r.std[2] < 0.01


def test_estimated_initial_states_and_output_biases_through_the_engine():
    """Two segments whose true initial states differ from their (noisy, biased) first samples:
    with initial_state = "estimated" and a bias on alpha the fit recovers x0, the biases and the
    derivatives; starting from the first samples it cannot."""
    from tsid_cli.estimation.problem import FitOptions, run_fit
    from tsid_cli.model import model_from_text

    model = model_from_text(SHORT_PERIOD.format(q_extra="", k2=""))
    rng = np.random.default_rng(13)
    truth = np.array([-0.6, -0.08, -5.0, -2.0, -7.2])
    x0_true = np.array([[0.02, -0.01], [-0.015, 0.02]])
    bias = np.array([0.01, -0.005])
    t = np.arange(0, 12, 0.04)
    segs = []
    for s in range(2):
        de = 0.03 * np.sign(np.sin(1.1 * t + s)) * (t < 8)
        segs.append({"t": t, "de": de, "alpha": np.zeros_like(t), "q": np.zeros_like(t)})
    data = model.prepare(segs, names=["a", "b"])
    y = model.simulate(truth[None], data, x0=x0_true[None]).y[0]
    for s in range(2):
        segs[s]["alpha"] = y[s, :, 0] + bias[s] + 0.0005 * rng.standard_normal(len(t))
        segs[s]["q"] = y[s, :, 1] + 0.001 * rng.standard_normal(len(t))
    data = model.prepare(segs, names=["a", "b"])
    fit = run_fit(model, data, FitOptions(initial_state="estimated", biases=["alpha"]), ["a", "b"])
    r = fit.result
    got = dict(zip(r.names, r.value, strict=True))
    sig = dict(zip(r.names, r.std, strict=True))
    expect = dict(zip(model.param_names, truth, strict=True))
    expect.update({"alpha0_a": x0_true[0, 0], "q0_a": x0_true[0, 1], "alpha0_b": x0_true[1, 0],
                   "q0_b": x0_true[1, 1], "bias_alpha_a": bias[0], "bias_alpha_b": bias[1]})
    for k, v in expect.items():
        assert abs(got[k] - v) < 4.5 * sig[k], (k, got[k], v, sig[k])
    assert fit.kinds.count("x0") == 4 and fit.kinds.count("bias") == 2
    plain = run_fit(model, data, FitOptions(), ["a", "b"]).result
    assert plain.det_r > 3 * r.det_r


def test_segments_of_different_lengths_padded_with_nan():
    """A shorter segment is padded (mask False, model output NaN past its end, as the engine
    returns it); the padding must not reach the information matrix."""
    sim, z, mask = make_case(seed=5)
    mask[1, 250:] = False
    z[1, 250:] = np.nan

    def padded(theta):
        y, diverged = sim(theta)
        y[:, 1, 250:] = np.nan
        return y, diverged

    res = estimate(padded, z, mask, LinearSystem.truth * 0.8, names=LinearSystem.names)
    assert res.converged and np.all(np.isfinite(res.std))
    dev = (res.value - LinearSystem.truth) / res.std
    assert np.all(np.abs(dev) < 4.5), dict(zip(res.names, dev.round(2), strict=True))


def test_replacing_perturbed_members_mixes_dense_and_distinct_histories():
    # a perturbation retried with the opposite sign may come back dense while the first batch
    # came back as distinct histories (or the reverse): the result is the same either way
    from tsid_cli.estimation.oem import Rows, _replace_members

    rng = np.random.default_rng(0)
    rows = rng.normal(size=(3, 5, 2))
    y = Rows(rows, np.array([[0, 0], [1, 0], [2, 0]]))
    y2_dense = rng.normal(size=(1, 2, 5, 2))
    want = y.dense().copy()
    want[[2]] = y2_dense
    got = _replace_members(y, np.array([2]), y2_dense)
    assert np.array_equal(got, want)
    got = _replace_members(want.copy(), np.array([1]), Rows(rows[:1], np.array([[0, 0]])))
    assert np.array_equal(got[1], rows[[0, 0]]) and np.array_equal(got[2], want[2])
    both = _replace_members(y, np.array([1]), Rows(rows[2:], np.array([[0, 0]])))
    assert isinstance(both, Rows) and np.array_equal(both.dense(1), rows[[2, 2]])


@pytest.mark.parametrize("split", [True, False])
def test_distinct_histories_are_the_dense_batch(monkeypatch, split):
    """A sensitivity batch with estimated initial states (the nominal member, perturbed model
    parameters, one perturbed initial state each) on segments of unequal length: simulating
    each parameter vector only on the starts it uses, in calls by segment length cut to their
    longest segment (CALL_MEMBERS 0: as on the compiled kernel), or every vector on every start
    in one call (split False), gives every member the dense batch's outputs and divergence."""
    from tsid_cli.estimation import problem
    from tsid_cli.estimation.oem import Rows
    from tsid_cli.model import model_from_text

    model = model_from_text(SHORT_PERIOD.format(q_extra=" + k2*alpha*abs(alpha)", k2="k2 = 3.0"))
    segs = []
    for s, n in enumerate((120, 300, 75, 210, 160)):
        t = 0.04 * np.arange(n)
        segs.append({"t": t, "de": 0.03 * np.sign(np.sin(1.1 * t + s)), "alpha": np.zeros(n), "q": np.zeros(n)})
    data = model.prepare(segs)
    theta0 = np.array([p.value for p in model.parameters])
    x00 = np.asarray(model.initial_state(theta0[None], data), float)[0]
    P, S, nx = len(theta0), data.S, x00.shape[1]
    theta = np.repeat(theta0[None], 1 + P + S * nx, axis=0)
    theta[1 + np.arange(P), np.arange(P)] *= 1.001
    x0 = np.repeat(x00[None], len(theta), axis=0)
    for j, (s, k) in enumerate((s, k) for s in range(S) for k in range(nx)):
        x0[1 + P + j, s, k] += 0.01
    x0[1 + P, 2, 0] = 50.0                                   # this member's segment 2 diverges
    monkeypatch.setattr(problem, "CALL_MEMBERS", 0)
    rows, bad = problem.simulate_rows(model, data, theta, x0, split=split)
    with np.errstate(all="ignore"):
        ref = model.simulate(theta, data, x0=x0, detail=False)
    if split:                                                # the nominal, the perturbed and the diverging starts
        assert len(rows.rows) == (1 + P) * S + S * nx + 1
    else:                                                    # every vector on every start: more than the batch
        assert not isinstance(rows, Rows) and (1 + P) * (S + S * nx + 1) > len(theta) * S
    assert np.array_equal(rows.dense() if split else rows, ref.y, equal_nan=True)
    assert np.array_equal(bad, ref.diverged) and bad[1 + P, 2] and bad.sum() == 1


class _Clock:
    """time.perf_counter for oem.estimate: the first two intervals it measures are one member's
    simulation (1 s) and a sensitivity batch's (`batch_s`), then 1 ms a call."""

    def __init__(self, batch_s: float):
        self.times = iter([0.0, 0.0, 1.0, 1.0, 1.0 + batch_s])
        self.last = 1.0 + batch_s

    def perf_counter(self) -> float:
        self.last = next(self.times, self.last + 1e-3)
        return self.last


def test_the_clock_chosen_sensitivity_path_changes_no_bit(monkeypatch):
    """estimate() simulates each trial point together with its perturbations when a batch costs
    about one member (a choice made by the clock, so by the machine's load); the estimates must
    not depend on it, or the artefacts would differ between machines (docs/scale.md): both
    paths, forced, give the same bits, on a clean fit and on one whose first step is halved."""
    from tsid_cli.estimation import oem

    def both(case):
        out = {}
        for name, batch_s in (("speculative", 1.0), ("plain", 10.0)):
            monkeypatch.setattr(oem, "time", _Clock(batch_s))
            out[name] = case()
        return out

    def linear():
        sim, z, mask = make_case(seed=1)
        res = estimate(sim, z, mask, LinearSystem.truth * 0.6, names=LinearSystem.names)
        return res, sim.calls.count(1)

    got = both(linear)
    (a, ones_a), (b, ones_b) = got["speculative"], got["plain"]
    assert ones_a < ones_b                     # the paths differ: plain simulates trial points alone
    for field in ("value", "std", "std_corrected", "r"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert a.iterations == b.iterations

    t = np.linspace(0, 10, 201)
    z = np.exp(0.3 * t)[None, :, None] * (1 + 0.01 * np.random.default_rng(1).standard_normal((1, 201, 1)))

    def simulate(theta):
        with np.errstate(over="ignore", invalid="ignore"):
            y = np.exp(theta[:, 0, None] * t)
            y = np.where(y > 1e3, np.inf, y)
        return y[:, None, :, None], ~np.isfinite(y).all(axis=1)[:, None]

    got = both(lambda: estimate(simulate, z, np.ones((1, 201), bool), np.array([-1.0])))
    assert sum(h.halvings for h in got["plain"].history) >= 1
    assert np.array_equal(got["speculative"].value, got["plain"].value)
    assert np.array_equal(got["speculative"].std, got["plain"].std)
