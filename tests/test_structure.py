"""The structure flag (tsid_cli/estimation/structure.py) on a linear case with an exact truth: the
ATTAS TC3 model (p, r from da, dr, beta) simulated at the published values on the records'
inputs (benchmarks/sigma_mc.py's linear case), fitted with estimated initial states; windows
are the two records and the first and second halves of both (the model reads no alpha or speed).

- Noise-free, with a term the model lacks (the rudder's roll moment Ldr dr, or a dihedral
  quadratic in sideslip Lbb beta |beta| that adds 14 % to Lbeta beta at 4 deg): the parameters
  the missing term biases and the windows disagree on are flagged, and each flagged one is biased.
- Noise-free, complete model: nothing flagged.
- Complete model, white plus AR(1) noise (sigma_mc's linear case, 12 seeds): no flag, and the
  moves' z values have unit variance in every window (each parameter's mean z^2 inside its
  chi-square interval, Bonferroni over windows and parameters), so the yardstick is the noise's
  and Z_LIMIT's rate holds.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import ROOT
from scipy import stats

from tsid_cli.estimation import structure
from tsid_cli.estimation.problem import fit_options, run_fit
from tsid_cli.model import load_model

sys.path.insert(0, str(ROOT / "benchmarks"))
import sigma_mc  # noqa: E402

SEEDS = 12
ALPHA = 1e-3


@pytest.fixture(scope="module")
def tc3():
    return sigma_mc._tc3()


def variant(tmp_path, tc3, old: str, new: str, extra: str = "") -> object:
    """The TC3 model with `old` replaced by `new` in its text (and `extra` parameter lines)."""
    text = (tc3["pipe"] / "model.toml").read_text()
    assert old in text
    path = tmp_path / f"variant{len(list(tmp_path.glob('*.toml')))}.toml"
    path.write_text(text.replace(old, new).replace("[parameters]\n", "[parameters]\n" + extra))
    return load_model(path)


def simulate(tc3, model, values: dict[str, float] | None = None) -> np.ndarray:
    """Outputs [S, N, 2] of `model` at the published values (and `values`) from the records'
    inputs and first samples."""
    data = model.prepare(tc3["segments"], names=tc3["names"], dt=0.04)
    truth = {**tc3["truth"], **(values or {})}
    theta = np.array([truth.get(p.name, p.value) for p in model.parameters])
    x0 = np.stack([data.first[s] for s in ("p", "r")], axis=-1)[None]
    return np.asarray(model.simulate(theta[None], data, x0=x0, detail=False).y)[0]


def records(tc3, y: np.ndarray, seed: int | None = None, white: float = 0.002, colored: float = 0.004,
            a: float = 0.95) -> list[dict]:
    """The records with p, r replaced by y, plus white (std `white`, rad/s) and AR(1) noise
    (stationary std `colored`, pole `a` per sample) unless seed is None."""
    rng = None if seed is None else np.random.default_rng(seed)
    out = []
    for s, seg in enumerate(tc3["segments"]):
        n = len(seg["p"])
        yy = y[s, :n].copy()
        if rng is not None:
            e = rng.standard_normal((n, 2))
            ar = np.zeros((n, 2))
            ar[0] = e[0]
            for k in range(1, n):
                ar[k] = a * ar[k - 1] + np.sqrt(1 - a * a) * e[k]
            yy += white * rng.standard_normal((n, 2)) + colored * ar
        out.append({**seg, "p": yy[:, 0], "r": yy[:, 1]})
    return out


def check(tc3, model, segs):
    data = model.prepare(segs, names=tc3["names"], dt=0.04)
    opt = fit_options({"initial_state": "estimated", "input_noise": False, "tol_sigma": 1e-3}, "structure")
    fit = run_fit(model, data, opt, tc3["names"])
    return fit, structure.structure_check(model, data, fit)


def biased(fit, truth: dict[str, float], rel: float = 1e-3) -> set[str]:
    r = fit.result
    return {n for n, v, k in zip(r.names, r.value, fit.kinds, strict=True)
            if k == "model" and n in truth and abs(v / truth[n] - 1) > rel}


def test_complete_model_on_noise_free_data_is_not_flagged(tc3):
    model = load_model(tc3["pipe"] / "model.toml")
    fit, st = check(tc3, model, records(tc3, simulate(tc3, model)))
    assert biased(fit, tc3["truth"], 1e-6) == set()
    assert st.flagged == [] and st.warnings == []


def test_missing_control_term_is_flagged(tc3, tmp_path):
    """Ldr dr left out of the roll equation: Lp, Lr, Lbeta take it up differently in the two
    records (Lbeta -14 %, Lr -10 %, Lp +3 %) and are flagged; so is what the yaw equation absorbs
    through p and r. The offsets take it up alike in both records: L0 is biased, not flagged."""
    full = load_model(tc3["pipe"] / "model.toml")
    model = variant(tmp_path, tc3, "Ldr*dr + ", "")
    fit, st = check(tc3, model, records(tc3, simulate(tc3, full)))
    assert {"Lp", "Lr", "Lbeta"} <= set(st.flagged), st.flagged
    assert set(st.flagged) <= biased(fit, tc3["truth"]), st.flagged
    assert all("structure" in w for w in st.warnings) and len(st.warnings) == len(st.flagged)


def test_missing_nonlinear_term_is_flagged(tc3, tmp_path):
    """A truth with the dihedral quadratic in sideslip, Lbb beta |beta|, Lbb = 2 Lbeta (+14 % of
    the linear term at 4 deg, 26 % at the second record's 7.4 deg), fitted by the linear model:
    Lbeta (+14 %), Lp and Lda (-1 %) are flagged."""
    truth = variant(tmp_path, tc3, "Lbeta*beta + L0", "Lbeta*beta + Lbb*beta*abs(beta) + L0",
                    'Lbb = { value = 0.0, unit = "1/s^2" }\n')
    y = simulate(tc3, truth, {"Lbb": 2.0 * tc3["truth"]["Lbeta"]})
    fit, st = check(tc3, load_model(tc3["pipe"] / "model.toml"), records(tc3, y))
    assert {"Lbeta", "Lp", "Lda"} <= set(st.flagged), st.flagged
    assert set(st.flagged) <= biased(fit, tc3["truth"]), st.flagged


def test_no_false_flag_and_unit_z_under_colored_noise(tc3):
    model = load_model(tc3["pipe"] / "model.toml")
    y = simulate(tc3, model)
    z2, flagged = [], []
    for seed in range(1, SEEDS + 1):
        fit, st = check(tc3, model, records(tc3, y, seed))
        free = [j for j, k in enumerate(fit.kinds) if k == "model" and fit.result.free[j]]
        z2.append(st.z[:, free] ** 2)
        flagged += st.flagged
    assert flagged == []
    assert st.windows == ["fAttasAilRud1", "fAttasAilRud2", "first half of every segment",
                          "second half of every segment"]
    mean = np.mean(z2, axis=0)                                # [window, parameter]
    lo, hi = stats.chi2.ppf([ALPHA / mean.size / 2, 1 - ALPHA / mean.size / 2], SEEDS) / SEEDS
    assert np.all((mean > lo) & (mean < hi)), mean


def test_noise_spectrum_keeps_white_noise_and_drops_what_the_sensitivities_carry():
    """Analytic: white noise of variance 4 plus a response exactly in the sensitivities' span
    (a constant times each of two regressors per output): the spectrum is the noise's, flat at
    4 (within its sampling error), whatever the response's size."""
    rng = np.random.default_rng(5)
    n = 4000
    x = np.zeros((n, 2, 3))
    x[:, 0, 0] = np.sin(np.arange(n) * 0.05)
    x[:, 0, 1] = np.cumsum(rng.standard_normal(n)) * 0.1
    x[:, 1, 2] = np.cos(np.arange(n) * 0.02) * np.linspace(0, 1, n)
    noise = 2.0 * rng.standard_normal((n, 2))
    for size in (0.0, 1e3):
        e = noise + size * np.stack([x[:, 0, 0] + 2 * x[:, 0, 1], x[:, 1, 2]], axis=1)
        phi = structure.noise_spectrum(e, x, n)
        assert phi.shape == (n // 2 + 1, 2, 2)
        assert abs(phi[:, 0, 0].mean() / 4 - 1) < 0.05 and abs(phi[:, 1, 1].mean() / 4 - 1) < 0.05
        assert abs(phi[:, 0, 1].mean()) < 0.2
        # the variance of a gain's sum over the noise: Parseval against the white closed form
        b = rng.standard_normal((n, 2, 1))
        assert abs(structure.move_variance(b, np.broadcast_to(4 * np.eye(2), phi.shape))[0]
                   / (4 * (b ** 2).sum()) - 1) < 1e-9


@pytest.mark.parametrize("seed", [1, 2])
def test_missing_terms_are_flagged_under_white_noise(tc3, tmp_path, seed):
    """The two incomplete cases with white noise of 0.002 rad/s on p and r (sigma_mc's white
    part): the largest biases still stand out of the windows' noise (Lbeta and Lr without Ldr;
    Lbeta, Lp, Lda without the quadratic dihedral). Under the AR(1) part as well (0.004 rad/s,
    correlation time 0.8 s) they do not: that noise moves the windows as much as the missing
    terms do (docs/estimation.md)."""
    full = load_model(tc3["pipe"] / "model.toml")
    nodr = variant(tmp_path, tc3, "Ldr*dr + ", "")
    _, st = check(tc3, nodr, records(tc3, simulate(tc3, full), seed, colored=0.0))
    assert {"Lr", "Lbeta"} <= set(st.flagged), st.flagged
    truth = variant(tmp_path, tc3, "Lbeta*beta + L0", "Lbeta*beta + Lbb*beta*abs(beta) + L0",
                    'Lbb = { value = 0.0, unit = "1/s^2" }\n')
    y = simulate(tc3, truth, {"Lbb": 2.0 * tc3["truth"]["Lbeta"]})
    _, st = check(tc3, full, records(tc3, y, seed, colored=0.0))
    assert {"Lbeta", "Lp", "Lda"} <= set(st.flagged), st.flagged


def test_smoothing_span_is_the_narrowest_with_enough_degrees_of_freedom():
    rng = np.random.default_rng(1)
    for nf in (1, 5, 50, 301):
        keep = rng.uniform(0.0, 1.0, nf)
        keep[:3] = 0.05                       # bins a fit took nearly all of
        lo, hi = structure.smoothing_span(keep, 9.0)
        c = np.concatenate([[0.0], np.cumsum(keep)])
        for f in range(nf):
            k = next((k for k in range(nf) if c[min(f + k + 1, nf)] - c[max(f - k, 0)] >= 9.0 - 1e-9), nf - 1)
            assert (lo[f], hi[f]) == (max(f - k, 0), min(f + k + 1, nf))


def test_input_variance_is_the_members_mean_square_move():
    """input_variance on the members' mean cross-periodogram (as inputnoise._Sums keeps it) of
    stationary, colored and cross-correlated output changes (AR(1), pole 0.9) is the members'
    mean of (sum_t b_t^T dy_t)^2, within the Monte-Carlo error of 4000 members (2 %) and the
    biased correlation's taper at long lags (a few %)."""
    rng = np.random.default_rng(2)
    n, ny, k, n_fft = 400, 2, 4000, 1024
    e = rng.standard_normal((k, n + 200, ny))
    dy = np.zeros_like(e)
    for t in range(1, n + 200):
        dy[:, t] = 0.9 * dy[:, t - 1] + e[:, t]
    dy = dy[:, 200:]
    dy[:, :, 1] += 0.5 * dy[:, :, 0]
    f = np.fft.rfft(dy, n=n_fft, axis=1).transpose(1, 2, 0)            # [nf, ny, K]
    pbar = f @ np.conj(f).transpose(0, 2, 1) / k
    b = rng.standard_normal((n, ny, 3)) + np.sin(np.arange(n) / 20.0)[:, None, None]
    moves = np.einsum("nyi,kny->ki", b, dy)
    assert np.allclose(structure.input_variance(b, n_fft, pbar, n), (moves ** 2).mean(axis=0), rtol=0.08)


def test_windows_split_by_segment_time_and_condition():
    """The windows: each segment (two or more), every segment's first and second half pooled, and
    the samples below and above the median of alpha and v_tas where the model reads or outputs
    them; a channel that does not vary gives no split."""
    from types import SimpleNamespace

    mask = np.ones((2, 6), bool)
    mask[1, 4:] = False
    alpha = np.array([[1, 2, 3, 4, 5, 6], [6, 5, 4, 3, 0, 0]], float)
    data = SimpleNamespace(mask=mask, names=["a", "b"], z=alpha[..., None], E=np.full((2, 6, 1), 100.0))
    model = SimpleNamespace(exo=["v_tas"], outputs=["alpha"])
    wins = dict(structure.windows_of(data, model))
    assert list(wins) == ["a", "b", "first half of every segment", "second half of every segment",
                          "alpha below its median", "alpha above its median"]
    assert wins["first half of every segment"].tolist() == [[1, 1, 1, 0, 0, 0], [1, 1, 0, 0, 0, 0]]
    assert (wins["first half of every segment"] | wins["second half of every segment"]).tolist() == mask.tolist()
    assert wins["alpha below its median"].sum() == 6 and not (wins["alpha above its median"] & ~mask).any()
    lone = SimpleNamespace(mask=mask[:1], names=["a"], z=alpha[:1, :, None], E=np.zeros((1, 6, 1)))
    bare = SimpleNamespace(exo=[], outputs=[])
    assert [w for w, _ in structure.windows_of(lone, bare)] == ["first half of a", "second half of a"]
