"""`tsid calibrate` on real flight data: the six DLR ATTAS records of sample_logs/flight/.

No published sensor errors exist for these records, so this is a plausibility check on real data:
the flight-path reconstruction fits every record (per flight, with attitude biases and time
skews) to residuals of a few tenths of a degree, the estimated scale factors, biases and skews
are of the sizes flight-test installations have, and the time skews of roll attitude and sideslip
agree between the six independent records (about -0.015 s and 0.1 s).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tsid_cli.stages import calibrate as cal
from tsid_cli.stages import ingest
from tsid_cli.workspace import Workspace, run_stage

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "sample_logs" / "flight"
FILES = ["fAttasElv1", "fAttasElv2", "fAttasAilRud1", "fAttasAilRud2", "fAttasAil1", "fAttasRud1"]
SKEWS = ["alpha", "beta", "phi", "theta", "psi", "v_tas", "h"]



def test_attas_records_are_kinematically_consistent(tmp_path):
    work = Workspace(tmp_path / "w")
    with work.lock():
        run_stage(work, ingest.plan(work, {"channels": str(ROOT / "pipelines" / "attas" / "channels.toml"),
                                           "logs": [str(DATA / f"{f}.mat") for f in FILES]}, ROOT), ingest.run)
        config = {"skews": SKEWS, "estimate": cal.DEFAULTS["estimate"] + ["bias_phi", "bias_theta"]
                  + [f"skew_{c}" for c in SKEWS]}
        run_stage(work, cal.plan(work, config, ROOT), cal.run)
    report = json.loads((work.stage_dir("calibrate") / "compatibility.json").read_text())
    deg = np.deg2rad(1.0)
    skews = []
    for name in FILES:
        f = report["flights"][name]
        assert f["pass"], name
        assert f["residual_rms"]["alpha"] < 0.15 * deg and f["residual_rms"]["theta"] < 0.2 * deg
        assert f["residual_rms"]["phi"] < 0.3 * deg and f["residual_rms"]["v_tas"] < 0.2
        est = {e["name"]: e for e in f["errors"] if e["estimated"]}
        for k in ("scale_alpha", "scale_beta"):                 # where the record excites the vane
            if est[k]["std_total"] < 0.03:
                assert 0.75 < est[k]["value"] < 1.25, (name, k, est[k])
        assert abs(est["bias_alpha"]["value"]) < 2 * deg and abs(est["bias_q"]["value"]) < 0.5 * deg
        # attitudes and vanes within 0.2 s; the air-data computer's V and h lag up to a second
        assert all(abs(est[f"skew_{c}"]["value"]) < 0.2 for c in ("alpha", "beta", "phi", "theta", "psi"))
        assert all(abs(est[f"skew_{c}"]["value"]) < 0.95 for c in ("v_tas", "h"))
        skews.append([est["skew_phi"]["value"], est["skew_beta"]["value"]])
    # the same installation in six independent records: the phi and beta skews agree
    assert np.all(np.std(skews, axis=0) < [0.01, 0.02]), skews
