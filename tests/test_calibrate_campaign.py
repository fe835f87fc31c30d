"""`tsid calibrate` against the simulator's truth sidecars (sample_logs/, pipelines/transall).

A small workspace with two excited test flights and one unexcited speed-brake flight: the pooled
sensor errors lie within two (input-noise) sigmas of the truth for at least 95 % of them, the
corrected channels match the true c.g. air data and accelerations, every flight passes the
compatibility check, and bad input (an air-data channel missing, a stuck vane, a vane that does
not fit the reconstruction) fails with a message naming the flight and the channel.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import LOGS, ROOT, run_stage_in, sample_log
from conftest import TRANSALL as PIPE

from tsid_cli.errors import TsidError
from tsid_cli.io import read_flight
from tsid_cli.io import units as U
from tsid_cli.pipeline import load_pipeline
from tsid_cli.stages import calibrate as cal
from tsid_cli.stages import ingest
from tsid_cli.workspace import Workspace

FLIGHTS = ["sysid_h08_v190_f00_cg28", "geardn_h16_v140_f00", "sb040_h16_v195_f00"]
VANES = {"alpha": "alpha_vane", "beta": "beta_vane"}

pytestmark = pytest.mark.skipif(not (LOGS / "truth").is_dir(), reason="sample_logs/ campaign not present")


def ingest_into(work: Workspace, names: list[str]) -> None:
    run_stage_in(work, ingest, {"channels": str(PIPE / "channels.toml"), "logs": [str(sample_log(n)) for n in names]})


def calibrate(work: Workspace, config: dict):
    return run_stage_in(work, cal, config)


def truth_errors(flight: str) -> dict[str, float]:
    """The sensor errors the simulator applied, in the reconstruction's parameter names (SI)."""
    meta = json.loads((LOGS / "truth" / f"{flight}.json").read_text())
    sensors = {s["channel"]: s for s in meta["sensors"]}
    out = {}
    for ch in ("ax", "ay", "az", "p", "q", "r", "v_tas", "alpha", "beta", "phi", "theta", "psi", "h"):
        s = sensors[VANES.get(ch, ch)]
        out[f"bias_{ch}"] = s["bias"] * U.lookup(s["unit"]).scale
        out[f"scale_{ch}"] = s["scale"]
        out[f"skew_{ch}"] = s["skew_s"]
    out["pe_k0"], out["pe_kalpha"] = sensors["p_static"]["position_error"]
    return out


def truth_columns(flight: str) -> dict[str, np.ndarray]:
    t = pq.read_table(LOGS / "truth" / f"{flight}.parquet")
    return {n: t.column(n).to_numpy().astype(float) for n in t.column_names}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    work = Workspace(tmp_path_factory.mktemp("calibrate"))
    ingest_into(work, FLIGHTS)
    outcome = calibrate(work, load_pipeline(PIPE).config["calibrate"])
    report = json.loads((work.stage_dir("calibrate") / "compatibility.json").read_text())
    return work, outcome, report


def test_pooled_sensor_errors_within_two_sigma_of_truth(campaign):
    _, _, report = campaign
    truth = truth_errors(FLIGHTS[0])
    est = [e for e in report["errors"] if e["estimated"]]
    assert len(est) == 22
    dev = {e["name"]: (e["value"] - truth[e["name"]]) / e["std_total"] for e in est}
    within = sum(abs(d) <= 2.0 for d in dev.values())
    assert within >= 0.95 * len(dev), {k: round(v, 2) for k, v in dev.items()}
    assert all(abs(d) <= 3.0 for d in dev.values()), {k: round(v, 2) for k, v in dev.items()}
    # the scale factors and skews are recovered tightly, not just inside wide sigmas
    by = {e["name"]: e for e in est}
    assert abs(by["scale_alpha"]["value"] - 1.07) < 0.003 and abs(by["skew_beta"]["value"] - 0.03) < 0.003
    assert abs(by["pe_k0"]["value"] - truth["pe_k0"]) < 0.002


def test_pooled_fit_uses_the_excited_flights_and_every_flight_passes(campaign):
    work, outcome, report = campaign
    assert report["mode"] == "pooled"
    assert report["fit_flights"] == sorted(FLIGHTS[:2])
    for name in FLIGHTS:
        f = report["flights"][name]
        assert f["pass"], (name, f["residual_rms"])
        assert f["source"] == "pooled"
        assert f["residual_rms"]["alpha"] < np.deg2rad(0.08)          # vane noise 0.05 deg / 1.07
        assert (work.stage_dir("calibrate") / "figures" / f"{name}.png").stat().st_size > 10_000
    assert {f"{n}.parquet" for n in FLIGHTS} <= set(outcome.outputs)


def test_report_shows_every_estimated_error_with_its_sigmas_and_each_flight(campaign):
    from tsid_cli.report import page

    work, _, report = campaign
    text = page.section_calibrate(work)
    est = [e for e in report["errors"] if e["estimated"]]
    for e in est:
        assert f"<td>{e['name']}</td>" in text and f"data-v='{float(e['value'])!r}'" in text
    assert "std_total [in unit]" in text and "rms alpha [deg]" in text and "rms v_tas [m/s]" in text
    assert text.count("<img ") == 2 * len(FLIGHTS)     # 7 outputs with residuals: two figures each


@pytest.mark.parametrize("flight", FLIGHTS)
def test_corrected_channels_match_the_truth(campaign, flight):
    work, _, _ = campaign
    cols, meta, fields = read_flight(work.stage_dir("calibrate") / f"{flight}.parquet")
    tr = truth_columns(flight)
    assert np.allclose(cols["t"], tr["t"])

    def err(a, b):
        e = a - b
        return abs(float(np.mean(e))), float(np.sqrt(np.mean(e * e)))

    # mean errors within the estimates' sigmas (bias_alpha about 0.03 deg), RMS at the noise level
    deg = np.deg2rad(1.0)
    m, r = err(cols["alpha"], tr["alpha"])
    assert m < 0.06 * deg and r < 0.07 * deg, (m / deg, r / deg)
    m, r = err(cols["beta"], tr["beta"])
    assert m < 0.06 * deg and r < 0.07 * deg, (m / deg, r / deg)
    m, r = err(cols["v_tas"], tr["v_tas"])
    assert m < 0.15 and r < 0.2, (m, r)                       # raw error: about 0.6 m/s
    m, r = err(cols["h"], tr["h"])
    raw, _ = err(cols["h_meas"], tr["h"])                      # static-source position error, metres
    assert m < 2.0 and r < 2.2 and m < 0.5 * raw, (m, r, raw)
    for c in ("ax", "ay", "az"):
        m, r = err(cols[f"{c}_cg"], tr[f"{c}_cg"])
        assert m < 0.01 and r < 0.04, (c, m, r)
    for c in ("p", "q", "r"):
        m, _ = err(cols[c], tr[c])
        assert m < 6e-5, (c, m)                                # raw biases: 3.5e-4 to 7e-4 rad/s
    m, _ = err(cols["qbar"], tr["qbar"])
    raw, _ = err(cols["qbar_meas"], tr["qbar"])
    assert m < 0.003 * np.mean(tr["qbar"]) and m < 0.5 * raw, (m, raw)
    # and no slow error following the manoeuvres: std of 1 s means 0.019-0.031 % of qbar (it was
    # 0.034-0.083 %, the 16,000 ft flight worst, while the ADC temperature took the skew-corrected V
    # over the recorded Mach)
    slow = np.convolve(cols["qbar"] - tr["qbar"], np.ones(50) / 50, mode="valid")
    assert np.std(slow) < 4e-4 * np.mean(tr["qbar"]), np.std(slow) / np.mean(tr["qbar"])
    # the measured channels are kept, and they were off: the correction mattered
    assert abs(np.mean(cols["alpha_vane"] - tr["alpha"])) > 0.3 * deg
    assert abs(np.mean(cols["h_meas"] - tr["h"])) > 1.0
    assert "calibration" in meta and fields["alpha"]["calibration"].startswith("from alpha_vane")


def write_modified(work: Workspace, flight: str, change) -> None:
    """Rewrite an ingested flight's Parquet with change(columns) applied (schema metadata kept)."""
    path = work.stage_dir("ingest") / f"{flight}.parquet"
    table = pq.read_table(path)
    cols = {n: table.column(n).to_numpy().astype(float) for n in table.column_names}
    change(cols)
    fields = [table.schema.field(n) if n in table.column_names else pa.field(n, pa.float64()) for n in cols]
    pq.write_table(pa.Table.from_arrays([pa.array(v) for v in cols.values()],
                                        schema=pa.schema(fields, metadata=table.schema.metadata)), path)


@pytest.fixture()
def one_flight(tmp_path):
    work = Workspace(tmp_path / "w")
    ingest_into(work, ["sb040_h16_v195_f00"])
    return work


def test_missing_air_data_channel_names_flight_and_channel(one_flight):
    write_modified(one_flight, "sb040_h16_v195_f00", lambda c: c.pop("beta_vane"))
    with pytest.raises(TsidError, match=r"flight sb040_h16_v195_f00: air-data channel 'beta' is missing "
                                        r"\(looked for 'beta_vane' and 'beta'\)"):
        calibrate(one_flight, {})


def test_stuck_vane_names_flight_and_channel_through_the_cli(one_flight):
    def stick(c):
        k = (c["t"] >= 12.0) & (c["t"] <= 30.0)
        c["alpha_vane"][k] = c["alpha_vane"][k][0]

    write_modified(one_flight, "sb040_h16_v195_f00", stick)
    tsid = Path(sys.executable).with_name("tsid")
    run = subprocess.run([str(tsid), "calibrate", "--work", str(one_flight.root)], capture_output=True, text=True,
                         cwd=ROOT)
    assert run.returncode == 2, run.stderr
    line = run.stderr.strip()
    assert "\n" not in line and "Traceback" not in line
    assert "flight sb040_h16_v195_f00: channel 'alpha_vane' is stuck" in line and "12.0" in line
    assert not (one_flight.stage_dir("calibrate") / "manifest.json").exists()


def test_vane_that_does_not_fit_fails_naming_flight_and_channel(one_flight):
    def disturb(c):
        c["alpha_vane"] = c["alpha_vane"] + np.deg2rad(1.0) * np.sin(2 * np.pi * 0.3 * c["t"])

    write_modified(one_flight, "sb040_h16_v195_f00", disturb)
    with pytest.raises(TsidError, match=r"flight sb040_h16_v195_f00: channel 'alpha_vane' does not fit"):
        calibrate(one_flight, {})


@pytest.mark.slow
def test_whole_sample_campaign_as_the_pipeline_runs_it(tmp_path):
    """All twelve logs, the pipeline's [calibrate] table (about 3 minutes): >= 95 % of the 22 pooled
    sensor errors within 2 sigma of the truth, every flight passes; the fit pools the flights
    excited in p, q and r (the six with the identification sequence and the level turns, not the
    speed-brake, load-drop and stall-approach records)."""
    work = Workspace(tmp_path / "w")
    ingest_into(work, sorted(p.name[: -len(".csv.gz")] for p in LOGS.glob("*.csv.gz")))
    calibrate(work, load_pipeline(PIPE).config["calibrate"])
    report = json.loads((work.stage_dir("calibrate") / "compatibility.json").read_text())
    truth = truth_errors(FLIGHTS[0])
    dev = [(e["value"] - truth[e["name"]]) / e["std_total"] for e in report["errors"] if e["estimated"]]
    assert sum(abs(d) <= 2 for d in dev) >= 0.95 * len(dev) and max(map(abs, dev)) <= 3
    assert sorted(report["fit_flights"]) == [
        "geardn_h16_v140_f00", "gearup_h16_v140_f00", "ramp_h08_v130_f00", "rampclosed_h08_v130_f00",
        "sysid_h08_v117_f60_cg28", "sysid_h08_v190_f00_cg28", "turn_h08_v190_f00"]
    assert all(f["pass"] for f in report["flights"].values())



def test_wind_model_on_a_flight_in_a_steady_wind(one_flight):
    """With `wind = "varying"` the INS velocities join the outputs (fitted at their noise level)
    and compatibility.json and the report page carry the fitted wind, which in the campaign's
    steady wind varies by far less than the turbulence warning's limit.
    (How well the wind itself comes out is tested on an analytic flight, test_calibrate_wind.py:
    on this unexcited flight the vertical and cross-track wind trade with the vane biases.)"""
    outcome = calibrate(one_flight, {"wind": "varying", "outputs": [*cal.OUTPUTS], "decimate": 2})
    report = json.loads((one_flight.stage_dir("calibrate") / "compatibility.json").read_text())
    flight = report["flights"]["sb040_h16_v195_f00"]
    assert flight["pass"] and all(flight["residual_rms"][c] < 0.1 for c in ("v_north", "v_east", "v_down"))
    assert len(flight["wind"]["mean"]) == 3 and max(flight["wind"]["variation_rms"]) < cal.TURBULENT_M_S
    assert not any("turbulence" in w for w in outcome.warnings)
    from tsid_cli.report.page import page

    assert "fitted wind per flight" in page(one_flight)
