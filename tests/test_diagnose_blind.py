"""A fast subset of the blind benchmark (benchmarks/gap_blind.py): the committed speed-brake test
at 16,000 ft, 195 KCAS, flap 0 (sample_logs, truth sidecar with the effect present) and its null
twin flown with the speed-brake increments withheld from the truth (`tsid simulate --withhold`),
both diagnosed with the simulator model that lacks them.

The subset skips the recorder and the calibration to stay fast: the data are the sidecar's true
channels plus white noise of the recorder's size, decimated to 10 Hz, and the record is cut in
two segments (one fitted, one held out). Scores as the benchmark's: the top-1 effect, nothing
configuration-related found in the twin, the window overlap with the truth's (IoU >= 0.7), and
the holdout shrinkage within 10 points of the truth model's."""

import tomllib
from pathlib import Path

import numpy as np
import pytest

from tsid_cli.diagnose import fit as F
from tsid_cli.diagnose import where as W
from tsid_cli.diagnose.build import Data
from tsid_cli.diagnose.library import load_library
from tsid_cli.diagnose.search import Selection, diagnose
from tsid_cli.estimation.inputnoise import noise_std
from tsid_cli.model import load_model
from tsid_cli.simulate.run import simulate_campaign
from tsid_cli.simulate.truth import read_truth

ROOT = Path(__file__).resolve().parents[1]
TEST = "sb040_h16_v195_f00"
CAMPAIGN = ROOT / "pipelines" / "transall" / "campaign.toml"
NOISE = {"v_tas": 0.07, "alpha": 5e-4, "beta": 5e-4, "p": 9e-4, "q": 9e-4, "r": 9e-4, "phi": 2e-4, "theta": 2e-4,
         "ax_cg": 0.02, "ay_cg": 0.02, "az_cg": 0.03, "de": 3e-4, "da": 3e-4, "dr": 3e-4, "thrust_1": 180.0,
         "thrust_2": 180.0}
KEEP = ["t", "v_tas", "alpha", "beta", "p", "q", "r", "phi", "theta", "psi", "h", "ax_cg", "ay_cg", "az_cg", "de",
        "da", "dr", "sp_l", "sp_r", "dsb", "flap", "gear", "ramp", "load_release", "load_exit", "thrust_1",
        "thrust_2", "mass", "xcg", "mach"]
SPANS = [(3.8, 11.0), (11.0, 22.0)]
STEP = 5                      # 50 Hz -> 10 Hz


def recorded(cols: dict, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    out = {}
    for k in KEEP:
        x = np.asarray(cols[k], float)[::STEP]
        out[k] = x + rng.normal(0, NOISE[k], len(x)) if k in NOISE else x
    return out


def selection(rec: dict, flight: str, hold: bool) -> Selection:
    segs, rows, names = [], [], []
    for i, (a, b) in enumerate(SPANS):
        if (i == 1) != hold:
            continue
        k = (rec["t"] >= a) & (rec["t"] <= b)
        segs.append({c: v[k] for c, v in rec.items()})
        names.append(f"{flight}.{i + 1:02d}")
        rows.append({"segment": names[-1], "flight": flight, "kind": "speed_brake", "t0": a, "t1": b,
                     "t_input0": 4.8, "t_input1": 14.8, "flap_deg": 0.0, "dsb": 0.0, "dsb_max": 0.4})
    return Selection(Data(segs, [flight] * len(segs), {flight: rec}, 0.02 * STEP), names, rows)


@pytest.fixture(scope="module")
def cases(tmp_path_factory):
    out = tmp_path_factory.mktemp("blind")
    simulate_campaign(CAMPAIGN, out, only=[TEST], withhold=["speedbrake"])
    present, _ = read_truth(ROOT / "sample_logs" / "truth" / TEST)
    absent, meta = read_truth(out / "truth" / TEST)
    assert meta["withheld"] == ["speedbrake"]
    sim = load_model(ROOT / "pipelines" / "transall" / "simulator.toml")
    withheld = sim.with_values(tomllib.loads(CAMPAIGN.read_text())["effects"]["speedbrake"]["set"])
    return sim, withheld, present, recorded(present, 1), recorded(absent, 1)


def test_blind_subset_finds_the_effect_and_not_its_absence(cases):
    sim, withheld, truth, rec, twin = cases
    settings = F.Settings()
    lib = load_library()
    fit, hold = selection(rec, TEST, False), selection(rec, TEST, True)
    d = diagnose(withheld, fit, hold, lib, settings)
    assert [a.candidate for a in d.accepted][:1] == ["speedbrake"]
    est = {e["parameter"]: e for e in d.accepted[0].estimates}
    assert est["dCD"]["value"] == pytest.approx(0.045, abs=3 * est["dCD"]["std_corrected"] + 0.002)
    # window overlap with where the truth's speed-brake terms act
    noise = noise_std(d.equations_after.residual, d.final.data.mask)
    _, flag = W.effect_windows(d.contributions["speedbrake"], noise, d.final.data.t, d.final.data.mask, fit.names)
    t = d.final.data.t[0, d.final.data.mask[0]]
    idx = np.searchsorted(truth["t"], t - 1e-6)
    cd = np.abs(truth["CD.speedbrake"][idx])
    true_flag = cd > 0.1 * np.abs(truth["CD.speedbrake"]).max()
    mine = flag[0, : len(t)]
    assert (mine & true_flag).sum() / (mine | true_flag).sum() >= 0.7
    # holdout: the diagnosed model closes about what the truth's own model closes
    before = F.gap(d.hold_before)
    closed = F.closed(before, F.gap(d.hold_after, before.floor))[1]
    truth_run = F.run(sim, hold.data.segments, hold.names, settings, dt=hold.data.dt)
    closed_truth = F.closed(before, F.gap(truth_run, before.floor))[1]
    assert closed > 0.5 and abs(closed - closed_truth) <= 0.10
    # the null twin: the same test, the effect absent from the truth too
    d0 = diagnose(withheld, selection(twin, TEST, False), selection(twin, TEST, True), lib, settings)
    assert not {"speedbrake", "speedbrake_lag", "gear", "ramp", "load_drop"} & {a.candidate for a in d0.accepted}
