"""Per-segment sensor errors in `tsid calibrate` against the simulator's truth: a pitch-rate gyro
whose bias drifts during the flight.

One system-identification test (sysid_h08_v190_f00_cg28, 140 s) is flown with the Transall
installation, except that the q gyro's bias drifts linearly (`bias_rate`, 4e-4 deg/s per s: from
-0.02 deg/s at the record start to +0.036 deg/s at its end). Calibrated per flight with the
pipeline's sensor errors, a single q bias cannot follow the drift; with `per_segment =
["bias_q"]` each 35 s reconstruction segment gets its own. Measured (seed 160):
- per-segment bias_q within 1.4 std_total of the truth's mean bias over each of the 4 segments;
- residual RMS theta 0.130 deg and alpha 0.107 deg with one q bias, 0.027 and 0.053 deg with one
  per segment (0.0235 and 0.051 deg on the same flight without drift);
- the corrected q follows the drift (its error low-passed over 10 s: RMS 4.8e-5 rad/s against
  2.7e-4 with one bias) and is continuous (the correction changes by at most 1.5e-7 rad/s per
  sample; the segment values step by 2.4e-4 rad/s).
A pooled fit (pool = true) over this flight and an unexcited speed-brake flight of the sample
campaign (its q bias constant): the check flight's per-segment biases match its truth, and a
per-segment roll-rate scale factor is reported not identifiable in the segments without roll
excitation (the correction interpolates over them, or leaves the channel alone).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from tsid_cli.errors import TsidError
from tsid_cli.io import read_flight
from tsid_cli.pipeline import load_pipeline
from tsid_cli.simulate.run import simulate_campaign
from tsid_cli.simulate.sensors import load_sensors, record
from tsid_cli.stages import calibrate as cal
from tsid_cli.stages import ingest
from tsid_cli.workspace import Workspace, run_stage

ROOT = Path(__file__).resolve().parents[1]
PIPE = ROOT / "pipelines" / "transall"
LOGS = ROOT / "sample_logs"
FLIGHT = "sysid_h08_v190_f00_cg28"
CHECK = "sb040_h16_v195_f00"
RATE = 4e-4                                  # deg/s per s
Q_SENSOR = '[channels.q.sensor]\nmeasurand = "q"\nnoise = 0.05\nbias = -0.02\n'


@pytest.fixture(scope="module")
def drifting(tmp_path_factory) -> Path:
    """The test flown with a drifting q gyro: DIR/channels.toml, DIR/logs/<FLIGHT>.csv and truth."""
    root = tmp_path_factory.mktemp("segbias")
    channels = (PIPE / "channels.toml").read_text(encoding="utf-8")
    assert channels.count(Q_SENSOR) == 1
    (root / "channels.toml").write_text(channels.replace(Q_SENSOR, Q_SENSOR + f"bias_rate = {RATE}\n"),
                                        encoding="utf-8")
    campaign = (PIPE / "campaign.toml").read_text(encoding="utf-8")
    campaign = campaign.replace('truth = "truth.toml"', f'truth = "{(PIPE / "truth.toml").as_posix()}"')
    campaign = campaign.replace('channels = "channels.toml"', f'channels = "{(root / "channels.toml").as_posix()}"')
    (root / "campaign.toml").write_text(campaign, encoding="utf-8")
    simulate_campaign(root / "campaign.toml", root / "logs", only=[FLIGHT])
    return root


def calibrated(root: Path, tag: str, config: dict, logs: list[Path] | None = None):
    """Ingest and calibrate into WORK root/<tag>: (workspace, compatibility.json, warnings)."""
    work = Workspace(root / tag)
    logs = logs or [root / "logs" / f"{FLIGHT}.csv"]
    with work.lock():
        run_stage(work, ingest.plan(work, {"channels": str(root / "channels.toml"), "logs": [str(p) for p in logs]},
                                    PIPE), ingest.run)
        outcome = run_stage(work, cal.plan(work, config, PIPE), cal.run)
    report = json.loads((work.stage_dir("calibrate") / "compatibility.json").read_text(encoding="utf-8"))
    return work, report, outcome.warnings


def per_flight(**extra) -> dict:
    return {**load_pipeline(PIPE).config["calibrate"], "pool": False, **extra}


def truth_bias_q(truth_json: Path, t: float) -> float:
    """The q bias (rad/s) the simulator applied at time t (s)."""
    q = next(s for s in json.loads(truth_json.read_text())["sensors"] if s["channel"] == "q")
    return float(np.deg2rad(q["bias"] + q.get("bias_rate", 0.0) * t))


def test_sensor_drift_key(drifting, tmp_path):
    """bias_rate adds bias_rate * (t - t_start) in the channel unit; sensors without it declare
    what they did before (no key), and a bad value names the file and the channel."""
    sensors = {s.channel: s for s in load_sensors(drifting / "channels.toml")}
    q = dataclasses.replace(sensors["q"], noise=0.0, lsb=0.0)
    t = 10.0 + np.arange(0.0, 20.0, 0.02)[None]
    cols, _ = record([q], {"t": t, "q": np.zeros_like(t)}, {}, [np.random.default_rng(0)])
    assert np.allclose(cols["Q"], -0.02 + RATE * (t - 10.0), atol=1e-12)
    assert sensors["q"].declared()["bias_rate"] == RATE and "bias_rate" not in sensors["p"].declared()
    bad = drifting / "channels.toml"
    (tmp_path / "channels.toml").write_text(bad.read_text().replace(f"bias_rate = {RATE}", 'bias_rate = "fast"'))
    with pytest.raises(TsidError, match=r"\[channels.q.sensor\]: 'bias_rate' must be a number"):
        load_sensors(tmp_path / "channels.toml")


@pytest.fixture(scope="module")
def fits(drifting):
    return {"constant": calibrated(drifting, "constant", per_flight()),
            "segments": calibrated(drifting, "segments", per_flight(per_segment=["bias_q"]))}


def test_per_segment_bias_follows_the_drift(drifting, fits):
    _, report, _ = fits["segments"]
    assert report["per_segment"] == ["bias_q"]
    flight = report["flights"][FLIGHT]
    assert "bias_q" not in {e["name"] for e in flight["errors"]}
    (entry,) = flight["segment_errors"]
    assert (entry["name"], entry["channel"], entry["kind"], entry["unit"]) == ("bias_q", "q", "bias", "rad/s")
    rows = entry["segments"]
    assert len(rows) == 4 and all(r["identifiable"] for r in rows)
    assert [[r["t0"], r["t1"]] for r in rows] == flight["segments"]
    truth = drifting / "logs" / "truth" / f"{FLIGHT}.json"
    dev = [(r["value"] - truth_bias_q(truth, r["t_mid"])) / r["std_total"] for r in rows]
    assert sum(abs(d) <= 2.0 for d in dev) >= 0.95 * len(dev), np.round(dev, 2)
    # the drift between segments is resolved many times over, not hidden in wide sigmas
    step = np.diff([r["value"] for r in rows])
    assert np.all(step > 5 * max(r["std_total"] for r in rows)), step


def test_one_bias_per_flight_leaves_the_drift_in_the_residuals(fits):
    deg = np.deg2rad(1.0)
    one = fits["constant"][1]["flights"][FLIGHT]["residual_rms"]
    seg = fits["segments"][1]["flights"][FLIGHT]["residual_rms"]
    assert one["theta"] > 3.0 * seg["theta"] and one["alpha"] > 1.5 * seg["alpha"], (one, seg)
    assert seg["theta"] < 0.035 * deg and seg["alpha"] < 0.06 * deg, seg     # sensor noise 0.02 and 0.05 deg


def test_corrected_rate_is_continuous_and_follows_the_truth(drifting, fits):
    tr = pq.read_table(drifting / "logs" / "truth" / f"{FLIGHT}.parquet").column("q").to_numpy().astype(float)
    lowpass = {}
    for tag in ("constant", "segments"):
        work = fits[tag][0]
        cols, meta, fields = read_flight(work.stage_dir("calibrate") / f"{FLIGHT}.parquet")
        err = np.convolve(cols["q"] - tr, np.ones(500) / 500, mode="valid")       # 10 s means
        lowpass[tag] = float(np.sqrt(np.mean(err**2)))
        if tag == "segments":
            correction = cols["q_meas"] - cols["q"]
            assert np.max(np.abs(np.diff(correction))) < 1e-6                     # no jump (steps ~2.4e-4)
            rows = fits[tag][1]["flights"][FLIGHT]["segment_errors"][0]["segments"]
            mids, vals = [r["t_mid"] for r in rows], [r["value"] for r in rows]
            assert np.allclose(np.interp(cols["t"], mids, vals), correction, atol=1e-12)
            assert correction[0] == pytest.approx(vals[0]) and correction[-1] == pytest.approx(vals[-1])
            assert "per segment" in fields["q"]["calibration"]
            table = meta["calibration"]
            assert "bias_q" not in table["sensor_errors"] and len(table["segment_errors"]["bias_q"]) == 4
    assert lowpass["segments"] < 0.3 * lowpass["constant"], lowpass


@pytest.mark.skipif(not (LOGS / "truth").is_dir(), reason="sample_logs/ campaign not present")
def test_pooled_fit_with_per_segment_errors_and_unexcited_segments(drifting):
    """Pooled over the excited flight; the speed-brake flight (no p, q, r excitation) is checked
    with the pooled errors and its own per-segment errors. The roll-rate scale factor per segment
    is only identifiable where the aircraft rolls (the bank-to-bank segments)."""
    estimate = [*load_pipeline(PIPE).config["calibrate"]["estimate"], "scale_p"]
    cfg = {**load_pipeline(PIPE).config["calibrate"], "estimate": estimate, "per_segment": ["bias_q", "scale_p"]}
    work, report, warnings = calibrated(drifting, "pooled", cfg, [drifting / "logs" / f"{FLIGHT}.csv",
                                                                   LOGS / f"{CHECK}.csv.gz"])
    assert report["mode"] == "pooled" and report["fit_flights"] == [FLIGHT]
    assert {"bias_q", "scale_p"}.isdisjoint(e["name"] for e in report["errors"])
    table = {f: {e["name"]: e["segments"] for e in report["flights"][f]["segment_errors"]} for f in (FLIGHT, CHECK)}
    dev = []
    truths = {FLIGHT: drifting / "logs" / "truth" / f"{FLIGHT}.json", CHECK: LOGS / "truth" / f"{CHECK}.json"}
    for f, truth in truths.items():
        assert report["flights"][f]["pass"]
        dev += [(r["value"] - truth_bias_q(truth, r["t_mid"])) / r["std_total"] for r in table[f]["bias_q"]]
    assert sum(abs(d) <= 2.0 for d in dev) >= 0.95 * len(dev), np.round(dev, 2)
    # roll excitation only in the bank-to-bank manoeuvres (55 s and 76 s) of the excited flight:
    # none in the first segment (elevator inputs) and the last (thrust step); the check flight's
    # one segment is judged against the pooled fit's segments
    ident = [r["identifiable"] for r in table[FLIGHT]["scale_p"]]
    assert ident[2] and not ident[0] and not ident[3], ident
    assert not any(r["identifiable"] for r in table[CHECK]["scale_p"])
    assert all(r["identifiable"] for f in table for r in table[f]["bias_q"])
    lines = [w for w in warnings if "per-segment scale_p" in w]
    assert len(lines) == 2 and any(f"flight {FLIGHT}:" in w and "interpolates over it" in w for w in lines)
    assert any(f"flight {CHECK}:" in w and "nominal value (no correction)" in w for w in lines)
    # the check flight's p keeps its measured scale; the excited flight's from its rolling segments
    check, _, _ = read_flight(work.stage_dir("calibrate") / f"{CHECK}.parquet")
    bias_p = next(e["value"] for e in report["errors"] if e["name"] == "bias_p")
    assert np.allclose(check["p"], check["p_meas"] - bias_p)
    good = [r for r in table[FLIGHT]["scale_p"] if r["identifiable"]]
    assert all(abs(r["value"] - 1.0) < 2.0 * r["std_total"] for r in good)


@pytest.mark.parametrize("extra, message", [
    ({"per_segment": ["bias_h"]}, r"'per_segment': 'bias_h' is not in 'estimate'"),
    ({"per_segment": ["skew_alpha"], "skews": ["alpha"], "estimate": ["bias_q", "skew_alpha"]},
     r"'per_segment': 'skew_alpha' cannot vary by segment"),
    ({"per_segment": "bias_q"}, r"'per_segment' must be a list"),
])
def test_bad_per_segment_names_the_entry(extra, message):
    with pytest.raises(TsidError, match=message):
        cal.options(extra)


@pytest.mark.slow
@pytest.mark.skipif(not (LOGS / "truth").is_dir(), reason="sample_logs/ campaign not present")
def test_per_segment_rate_biases_over_the_sample_campaign(tmp_path):
    """The twelve sample logs (constant gyro biases), the pipeline's pooled fit with per-segment
    p and q biases (about 1 to 3 minutes): 34 segments, every one identifiable, every flight
    passes. Measured: 64 of the 68 values within 2 std_total of the truth (94.1 %; a Gaussian
    scatter puts 3.1 beyond on average), the largest -3.9 (bias_p in the last segment of
    ramp_h08_v130_f00) and -3.2 (bias_q, first segment of gearup_h16_v140_f00)."""
    logs = sorted(LOGS.glob("*.csv.gz"))
    cfg = {**load_pipeline(PIPE).config["calibrate"], "per_segment": ["bias_q", "bias_p"]}
    shutil.copy(PIPE / "channels.toml", tmp_path / "channels.toml")
    _, report, _ = calibrated(tmp_path, "w", cfg, logs)
    truth = LOGS / "truth" / "sysid_h08_v190_f00_cg28.json"
    sensors = {s["channel"]: s for s in json.loads(truth.read_text())["sensors"]}
    dev = []
    for f in report["flights"].values():
        assert f["pass"]
        for e in f["segment_errors"]:
            value = np.deg2rad(sensors[e["channel"]]["bias"])
            assert all(r["identifiable"] for r in e["segments"])
            dev += [(r["value"] - value) / r["std_total"] for r in e["segments"]]
    dev = np.abs(dev)
    assert len(dev) == 68
    assert np.mean(dev <= 2.0) >= 0.9 and dev.max() < 4.5, np.round(np.sort(dev)[-6:], 2)
