"""`tsid diagnose` end to end on the committed campaign (sample_logs), through `tsid run`: the
speed-brake tests at flap 60 (sb040_h08_v100_f60) and flap 30 (sb100_h08_v110_f30), ingested,
calibrated (pooled with the identification flight sysid_h08_v190_f00_cg28) and trimmed, then
diagnosed with the simulator database (pipelines/transall/simulator.toml) whose speed-brake
increments are switched off as campaign.toml [effects] withholds them. The truth's increments
are dCD_sb = 0.045 and dCL_sb, dCm_sb = -0.10, 0.02 per rad of flap (truth.toml); the default
split holds out the flap-30 speed-brake segment. Slow (calibrate and the refits: minutes)."""

import json
import tomllib
from pathlib import Path

import pytest
from conftest import ROOT, tsid

from tsid_cli.model import load_model

TRANSALL = ROOT / "pipelines" / "transall"
FLIGHTS = ["sysid_h08_v190_f00_cg28", "sb040_h08_v100_f60", "sb100_h08_v110_f30"]


@pytest.mark.slow
def test_speed_brakes_found_on_the_sample_campaign_and_checked_on_withheld_segments(tmp_path):
    effects = tomllib.loads((TRANSALL / "campaign.toml").read_text(encoding="utf-8"))["effects"]
    model = load_model(TRANSALL / "simulator.toml").with_values(effects["speedbrake"]["set"])
    (tmp_path / "no-speedbrake.toml").write_text(model.spec.source, encoding="utf-8")
    base = tomllib.loads((TRANSALL / "pipeline.toml").read_text(encoding="utf-8"))
    cal = {**base["calibrate"], "fit_flights": [FLIGHTS[0]]}
    logs = ", ".join(f'"{(ROOT / "sample_logs" / f"{f}.csv.gz").as_posix()}"' for f in FLIGHTS)
    lines = ['name = "sb"', 'stages = ["ingest", "calibrate", "trim", "diagnose"]', f"logs = [{logs}]",
             "[ingest]", f'channels = "{(TRANSALL / "channels.toml").as_posix()}"', "[calibrate]",
             *(f"{k} = {json.dumps(v)}" for k, v in cal.items()), "[trim]",
             f"detents_deg = {json.dumps(base['trim']['detents_deg'])}",
             "geometry = { x_mac_le = 1.0375, c = 4.15 }", "[diagnose]", 'model = "no-speedbrake.toml"',
             "where = \"flight != 'sysid_h08_v190_f00_cg28'\""]
    (tmp_path / "pipeline.toml").write_text("\n".join(lines) + "\n", encoding="utf-8")
    r = tsid("run", tmp_path, "--work", tmp_path / "work")
    assert r.returncode == 0, r.stderr
    r = tsid("diagnose", "--work", tmp_path / "work", "--fail-on", "effect")
    assert r.returncode == 5 and "unmodelled effect: speedbrake" in r.stdout, r.stdout + r.stderr
    out = tmp_path / "work" / "diagnose"
    doc = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert doc["verdict"]["significant_effects"][0] == "speedbrake"
    est = {e["parameter"]: e for e in doc["how_far"]["effects"][0]["estimates"]}
    flap60 = 1.047198
    for name, truth in (("dCD", 0.045), ("dCL", -0.10 * flap60), ("dCm", 0.02 * flap60)):
        assert est[name]["value"] == pytest.approx(truth, abs=4 * est[name]["std_corrected"] + 0.005), name
    hold = doc["how_far"]["holdout"]
    assert "sb100_h08_v110_f30.01" in hold["segments"] and hold["closed_total"] > 0.5
    p60 = {r["segment"]: r for r in doc["part60"] if r["number"] == "2.c.3"}
    assert p60["sb100_h08_v110_f30.01"]["before"]["pass"] is False
    assert p60["sb100_h08_v110_f30.01"]["after"]["pass"] is True
    assert (out / "report.html").stat().st_size < 5e6 and doc["figures"]
    assert Path(out / doc["figures"][0]).is_file()
