"""Input-noise standard deviations (tsid_cli/estimation/inputnoise.py) against known truths.

- A short-period model (alpha, q from de) simulated from known derivatives; K = 200 recordings
  of the same flight, each with its own white noise on the measured elevator (0.086 deg) and on
  alpha and q (0.011 deg, 0.011 deg/s), each fitted by output error. The scatter of the K
  estimates is the truth. Measured (seeds fixed): scatter / std_corrected 0.62, 1.19, 1.39, 1.25,
  1.25 for Za Zde Ma Mq Mde (the colored-residual correction misses most of the elevator noise in
  the moment derivatives), scatter / std_total 0.97-1.07. Adding the input-noise variance to
  std_corrected^2 without removing the part the colored correction already holds would
  over-predict Ma, Mq, Mde by 20-25 %. Tolerance: 5 % sampling error of a 200-sample scatter and
  <= 4.4 % Monte-Carlo error of each prediction (4 predictions averaged) -> 15 %.
- The noise-std estimator on smooth signals with manoeuvre corners plus white noise of known std.
- Exact inputs (std 0 declared, or the option off) leave std_total equal to std_corrected.
"""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tsid_cli.errors import TsidError
from tsid_cli.estimation import inputnoise, stats
from tsid_cli.estimation.problem import FitOptions, fit_options, run_fit
from tsid_cli.model import model_from_text

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "sample_logs" / "flight"
PIPES = ROOT / "pipelines"

SHORT_PERIOD = '''
kind = "state-space"
[options]
input_hold = "linear"
[inputs]
de = "de"
[states]
alpha = "Za*alpha + q + Zde*de"
q = "Ma*alpha + Mq*q + Mde*de"
[outputs]
alpha = "alpha"
q = "q"
[parameters]
Za = -1.0
Zde = -0.1
Ma = -3.0
Mq = -1.0
Mde = -4.0
'''
TRUTH = np.array([-1.2, -0.08, -4.0, -1.5, -5.0])
DT = 0.02
SIGMA_DE = 0.0015          # rad
SIGMA_Y = 2e-4             # rad, rad/s
K = 200


def ramp_steps(t: np.ndarray, edges: list[tuple[float, float, float]], rise: float = 0.2) -> np.ndarray:
    """Sum of rate-limited steps (start s, end s, height) rising over `rise` s."""
    out = np.zeros_like(t)
    for a, b, h in edges:
        out += h * (np.clip((t - a) / rise, 0, 1) - np.clip((t - b) / rise, 0, 1))
    return out


def elevator_3211(t: np.ndarray) -> np.ndarray:
    return ramp_steps(t, [(1, 4, 0.035), (4, 6, -0.035), (6, 7, 0.035), (7, 8, -0.035)])


def noisy_recordings(model, k: int, sigma_de: float, seed: int = 1) -> list[tuple[dict, object]]:
    """k recordings (channels, prepared data) of one 3-2-1-1 of the short-period truth, each with
    its own white noise: sigma_de (rad) on the elevator, SIGMA_Y on alpha and q."""
    t = np.arange(0, 16, DT)
    de = elevator_3211(t)
    clean = {"t": t, "de": de, "alpha": np.zeros_like(t), "q": np.zeros_like(t)}
    y = model.simulate(TRUTH[None], model.prepare([clean], names=["s"])).y[0, 0]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(k):
        rec = {"t": t, "de": de + sigma_de * rng.standard_normal(len(t)),
               "alpha": y[:, 0] + SIGMA_Y * rng.standard_normal(len(t)),
               "q": y[:, 1] + SIGMA_Y * rng.standard_normal(len(t))}
        out.append((rec, model.prepare([rec], names=["s"])))
    return out


@pytest.fixture(scope="module")
def campaign():
    """K noisy recordings of one 3-2-1-1 of the short-period truth, each fitted."""
    model = model_from_text(SHORT_PERIOD)
    recordings = noisy_recordings(model, K, SIGMA_DE)
    fits = [run_fit(model, data, FitOptions(), ["s"], segments=[rec]) for rec, data in recordings]
    return model, fits, recordings


def test_std_total_matches_the_scatter_of_noisy_input_recordings(campaign):
    model, fits, recordings = campaign
    values = np.array([f.result.value for f in fits])
    scatter = values.std(axis=0, ddof=1)
    corrected = np.mean([f.result.std_corrected for f in fits], axis=0)
    total, naive = [], []
    for k in range(4):
        rec, data = recordings[k]
        noise = inputnoise.propagate(model, data, fits[k], [rec], seed=k)
        assert noise.members == inputnoise.MEMBERS
        assert noise.sigma[0] == pytest.approx(SIGMA_DE, rel=0.08)
        assert np.all(noise.mc_error < 1.4 / np.sqrt(2 * noise.members))   # bound 1/sqrt(2 K), itself estimated
        total.append(noise.total(fits[k].result.std_corrected))
        naive.append(np.hypot(fits[k].result.std_corrected, noise.std))
    total = np.mean(total, axis=0)
    assert np.all(np.abs(scatter / total - 1) < 0.15), scatter / total
    moments = [2, 3, 4]                      # Ma, Mq, Mde: dominated by the elevator noise
    assert np.all(scatter[moments] / corrected[moments] > 1.2), scatter / corrected
    assert np.all(scatter[moments] / np.mean(naive, axis=0)[moments] < 0.9)


def test_noise_std_estimator_recovers_white_noise_on_manoeuvres():
    rng = np.random.default_rng(3)
    t = np.arange(0, 60, DT)
    smooth = np.stack([
        0.05 * np.sin(0.7 * t) + 0.02 * np.sin(2.1 * t),                 # a motion variable
        elevator_3211(t) + ramp_steps(t, [(20, 25, 0.1), (30, 32, -0.08)]),  # steps with corners
        200.0 + 3.0 * t,                                                 # a ramp (airspeed, m/s)
    ], axis=-1)
    sigma = np.array([3e-4, 1e-3, 0.05])
    x = (smooth + sigma * rng.standard_normal(smooth.shape))[None]
    got = inputnoise.noise_std(x, np.ones(x.shape[:2], bool))
    np.testing.assert_allclose(got, sigma, rtol=0.05)
    # the smooth signals alone: their curvature x'' dt^2 only
    assert np.all(inputnoise.noise_std(smooth[None], np.ones(x.shape[:2], bool)) < 0.05 * sigma)
    # a surface resting on its stop (noise 0.05, LSB 0.1, clipped at 0) is not called noise-free
    rest = np.clip(0.05 * rng.standard_normal((1, len(t), 1)), 0.0, None)
    assert inputnoise.noise_std(np.round(rest / 0.1) * 0.1, np.ones((1, len(t)), bool))[0] > 0.01


def test_exact_inputs_leave_std_total_equal_to_std_corrected(campaign):
    model, fits, recordings = campaign
    rec, data = recordings[0]
    noise = inputnoise.propagate(model, data, fits[0], [rec], given={"de": 0.0})
    assert noise.members == 0 and noise.given == ["de"]
    np.testing.assert_array_equal(noise.std, 0.0)
    np.testing.assert_array_equal(noise.total(fits[0].result.std_corrected), fits[0].result.std_corrected)


def test_user_noise_std_scales_the_input_part(campaign):
    """std_input is linear in the declared noise std (same members, twice the std)."""
    model, fits, recordings = campaign
    rec, data = recordings[0]
    one = inputnoise.propagate(model, data, fits[0], [rec], given={"de": 1e-3}, members=64)
    two = inputnoise.propagate(model, data, fits[0], [rec], given={"de": 2e-3}, members=64)
    np.testing.assert_allclose(two.std, 2 * one.std, rtol=1e-4)
    with pytest.raises(TsidError, match="input_noise names 'dx'.*channels: de"):
        inputnoise.propagate(model, data, fits[0], [rec], given={"dx": 1e-3})


def test_channels_of_input_expressions_enter_through_their_jacobian():
    model = model_from_text('''
kind = "state-space"
[inputs]
da = "(da_r - da_l) / 2"
q = "qbar / 1000"
[states]
p = "Lp*p + Lda*da * q"
[outputs]
p = "p"
[parameters]
Lp = -2.0
Lda = -6.0
''')
    t = np.arange(0, 4, DT)
    seg = {"t": t, "da_l": -0.02 * np.sin(t), "da_r": 0.02 * np.sin(t), "qbar": 5000.0 + 10 * t, "p": 0 * t}
    data = model.prepare([seg], names=["s"])
    chans = inputnoise.recorded_channels(model)
    assert chans == ["da_l", "da_r", "qbar"]
    jac = {(j, c): col for j, c, col in inputnoise.channel_jacobian(model, data, [seg], chans, np.arange(3))}
    assert set(jac) == {(0, 0), (0, 1), (1, 2)}
    np.testing.assert_allclose(jac[0, 0], -0.5, rtol=1e-6)
    np.testing.assert_allclose(jac[0, 1], 0.5, rtol=1e-6)
    np.testing.assert_allclose(jac[1, 2], 1e-3, rtol=1e-6)


def test_seen_part_is_the_colored_correction_of_the_same_residual():
    """The colored-correction part of one member's output change equals stats.colored_info of it
    (the same Bartlett window), so std_total removes exactly what std_corrected holds."""
    rng = np.random.default_rng(5)
    s, n, ny, p = 2, 300, 2, 3
    mask = np.ones((s, n), bool)
    mask[1, 250:] = False
    w = rng.standard_normal((s, n, ny, p)) * mask[..., None, None]
    v = np.cumsum(rng.standard_normal((s, n, ny)), axis=1) * 0.1 * mask[..., None]
    cov = np.eye(p)
    sums = inputnoise._Sums(w, v, mask, cov)
    sums.add(v[None])
    _, _, seen = sums.finish()
    np.testing.assert_allclose(seen, np.diag(stats.colored_info(w, v, mask)), rtol=1e-9)


def test_fit_option_is_validated():
    assert fit_options({"input_noise": False}, "x").input_noise is False
    assert fit_options({"input_noise": {"de": 0.0005}}, "x").input_noise == {"de": 0.0005}
    assert FitOptions().input_noise is True
    with pytest.raises(TsidError, match="'input_noise' must be true, false or a table"):
        fit_options({"input_noise": {"de": -1.0}}, "x")
    with pytest.raises(TsidError, match="'input_noise_members' must be an integer >= 2"):
        fit_options({"input_noise_members": 1}, "x")


def test_stage_writes_std_input_and_std_total(tmp_path):
    """point-identify on ATTAS TC11: std_input and std_total columns, the noise std per channel
    in summary.json; `input_noise = false` and `{ de = 0 }` give std_total = std_corrected."""
    import json

    from tsid_cli.pipeline import load_pipeline, run_pipeline
    from tsid_cli.stages import point_identify as stage
    from tsid_cli.workspace import Workspace, run_stage

    ws = Workspace(tmp_path)
    run_pipeline(load_pipeline(PIPES / "attas-tc11"), ws, only="ingest")
    cfg = {"model": "model.toml", "dt": 0.04, "figures": False, "workers": 1, "fits": [
        {"name": "noise"}, {"name": "off", "input_noise": False}, {"name": "exact", "input_noise": {"de": 0.0}}]}
    with ws.lock():
        run_stage(ws, stage.plan(ws, cfg, PIPES / "attas-tc11"), stage.run)
    est = pd.read_parquet(tmp_path / "point-identify" / "estimates.parquet").set_index(["fit", "parameter"])
    summary = {f["fit"]: f for f in json.loads((tmp_path / "point-identify" / "summary.json").read_text())["fits"]}
    noisy = est.loc["noise"]
    free = noisy[noisy.free]
    assert (free.std_input > 0).all() and (free.std_total >= free.std_corrected * 0.999).all()
    assert set(summary["noise"]["input_noise"]) == {"de"} and 1e-5 < summary["noise"]["input_noise"]["de"] < 1e-2
    assert summary["off"]["input_noise"] is False and est.loc["off"].std_input.isna().all()
    for name in ("off", "exact"):
        got = est.loc[name]
        np.testing.assert_array_equal(got.std_total.to_numpy(), got.std_corrected.to_numpy())
    assert summary["exact"]["input_noise"] == {"de": 0.0} and summary["exact"]["input_noise_given"] == ["de"]


CONTROLS = ["da_l", "da_r", "dr", "sp_l", "sp_r"]
LATERAL_FLIGHT = "sysid_h08_v190_f00_cg28"


def rerecord(truth: pd.DataFrame, sensors: dict, seed: int) -> dict[str, np.ndarray]:
    """The control channels recorded again from the truth sidecar with the recorder's error model
    (scale, skew, bias, fresh white noise, quantisation, limits), in SI as ingest gives them."""
    from tsid_cli.simulate.sensors import skewed, to_unit

    rng = np.random.default_rng(seed)
    t = truth.t.to_numpy()[None]
    out = {}
    for ch in CONTROLS:
        s = sensors[ch]
        eng = s.scale * to_unit(skewed(t, truth[ch].to_numpy()[None], s.skew_s), s.unit) + s.bias
        eng = eng + s.noise * rng.standard_normal(eng.shape)
        if s.lsb > 0:
            eng = np.round(eng / s.lsb) * s.lsb
        if s.limits:
            eng = np.clip(eng, *s.limits)
        out[ch] = (eng * s.unit.scale + s.unit.offset)[0]
    out["da"] = (out["da_r"] - out["da_l"]) / 2
    return out


@pytest.mark.slow
@pytest.mark.skipif(not (ROOT / "sample_logs" / "truth").is_dir(), reason="sample_logs/ campaign not present")
def test_lateral_transall_scatter_of_rerecorded_controls(tmp_path):
    """The lateral Transall fit (pipelines/transall/point-lateral.toml, the bank-to-bank and rudder
    segments of sysid_h08_v190_f00_cg28, one-flight calibration) on 40 copies of the flight whose
    control channels are recorded again from the truth with fresh noise (everything else as
    recorded). The scatter of the 40 estimates against std_input with only the controls noisy:
    mean ratio 1.06 over the 25 model parameters (0.84-1.36; one ratio's sampling error 0.11).
    Against std_corrected the scatter is 2.0-2.2 for Cl_p, Cl_r, Cl_da, 3.4 for Cl_beta_alpha;
    std_total (every input noisy) / std_corrected is 2.1-2.3 for those three, 3.7 for the slope.
    About 3 min."""
    from tsid_cli.model import TRIM_ROW, load_model
    from tsid_cli.pipeline import load_pipeline
    from tsid_cli.simulate.sensors import load_sensors
    from tsid_cli.stages import calibrate, ingest, trim
    from tsid_cli.workspace import Workspace, run_stage

    pipe = PIPES / "transall"
    ws = Workspace(tmp_path)
    cfg = load_pipeline(pipe).config
    for module, conf in ((ingest, {**cfg["ingest"], "logs": [str(ROOT / "sample_logs" / f"{LATERAL_FLIGHT}.csv.gz")]}),
                         (calibrate, {**cfg["calibrate"], "figures": False}), (trim, cfg["trim"])):
        with ws.lock():
            run_stage(ws, module.plan(ws, conf, pipe), module.run)
    cal = pd.read_parquet(ws.stage_dir("calibrate") / f"{LATERAL_FLIGHT}.parquet")
    truth = pd.read_parquet(ROOT / "sample_logs" / "truth" / f"{LATERAL_FLIGHT}.parquet")
    table = pd.read_parquet(ws.stage_dir("trim") / "segments.parquet")
    sel = table[table.kind.isin(["bank_to_bank", "rudder_doublet"]) & (table.flight == LATERAL_FLIGHT)]
    names = list(sel.segment)
    model = load_model(pipe / "point-lateral.toml")
    t = cal.t.to_numpy()
    cuts = [(t >= a - 1e-9) & (t <= b + 1e-9) for a, b in zip(sel.t0, sel.t1, strict=True)]

    rows = sel.to_dict("records")

    def fit(df: pd.DataFrame):
        segs = [{**{c: df[c].to_numpy(float)[k] for c in df.columns}, TRIM_ROW: row}
                for k, row in zip(cuts, rows, strict=True)]
        data = model.prepare(segs, names=names)
        return run_fit(model, data, fit_options({}, "lateral"), names, segments=segs), data, segs

    base, data, segs = fit(cal)
    others = {c: 0.0 for c in inputnoise.recorded_channels(model) if c not in ("da", "dr", "sp_l", "sp_r")}
    controls = inputnoise.propagate(model, data, base, segs, given=others)
    every = inputnoise.propagate(model, data, base, segs)
    sensors = {s.channel: s for s in load_sensors(pipe / "channels.toml") if s.channel in CONTROLS}
    values = []
    for k in range(40):
        df = cal.copy()
        for ch, v in rerecord(truth, sensors, 100 + k).items():
            df[ch] = v
        values.append(fit(df)[0].result.value)
    scatter = np.std(values, axis=0, ddof=1)
    r = base.result
    model_par = np.array(base.kinds) == "model"
    ratio = (scatter / controls.std)[model_par]
    assert 0.9 < ratio.mean() < 1.2 and np.all((ratio > 0.65) & (ratio < 1.5)), ratio
    roll = [r.names.index(n) for n in ("Cl_p", "Cl_r", "Cl_da", "Cl_beta_alpha")]
    assert np.all(scatter[roll] / r.std_corrected[roll] > 1.7)
    assert np.all(every.total(r.std_corrected)[roll] > 0.85 * scatter[roll])
