"""The interim sample log: its documented script reproduces the committed file byte for byte,
the demo pipeline ingests it, and the ingested SI values match the simulation they came from to
within the stated sensor noise."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from tsid_cli.io import read_flight
from tsid_cli.pipeline import load_pipeline, run_pipeline
from tsid_cli.workspace import Workspace

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "sample_logs" / "interim_shortperiod.csv"


def _script():
    spec = importlib.util.spec_from_file_location("make_interim_log", ROOT / "sample_logs" / "make_interim_log.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_script_reproduces_the_committed_log(tmp_path, monkeypatch):
    gen = _script()
    monkeypatch.setattr(gen, "OUT", tmp_path / "again.csv")
    gen.main()
    assert (tmp_path / "again.csv").read_bytes() == LOG.read_bytes()


def test_demo_pipeline_ingests_the_sample_within_noise_of_its_model(tmp_path):
    pipe = load_pipeline(ROOT / "pipelines" / "demo")
    assert pipe.logs == [LOG]
    (outcome,) = run_pipeline(pipe, Workspace(tmp_path / "w"))
    assert outcome.status == "ran" and not outcome.warnings
    cols, meta, fields = read_flight(tmp_path / "w" / "ingest" / "interim_shortperiod.parquet")
    assert meta["sample_rate_hz_measured"] == pytest.approx(50.0) and cols["t"].size == 1501
    gen = _script()
    t = cols["t"]
    de = gen.elevator(t)
    x, _ = gen.simulate(t, de)
    for name, truth, sigma_deg in (("alpha", gen.ALPHA0 + x[:, 0], gen.NOISE["alpha"]),
                                   ("q", x[:, 1], gen.NOISE["q"]), ("de", gen.DE0 + de, gen.NOISE["de"])):
        resid = cols[name] - truth
        sigma = np.deg2rad(sigma_deg)
        assert abs(resid.mean()) < 4 * sigma / np.sqrt(t.size), name
        assert resid.std() == pytest.approx(sigma, rel=0.1), name  # rounding to 1e-4 deg adds little
    assert cols["az"].mean() == pytest.approx(-9.8, abs=0.3)
    assert fields["q"]["unit"] == "rad/s" and fields["v_tas"]["raw_unit"] == "kt"
    v_resid = cols["v_tas"] - (gen.V + 0.2 * np.sin(0.05 * t))
    assert v_resid.std() == pytest.approx(gen.NOISE["v"] * 1852 / 3600, rel=0.1)
