"""Slow study: the lateral-directional point model at other test points of the sample campaign.

`pipelines/transall/point-lateral.toml` as it is, fitted to each flight's bank-to-bank and rudder
segments after the campaign's pooled calibration of the flights below: its alpha_ref (where
Cl_beta is given) is bound to the trim table's alpha_trim of the fitted segments, so the same file
serves every test point. The truth is the sidecar's local derivatives in the fit's air-data frame
(tests/test_point_identify_lateral_truth.py, `truth_local`, Cl_beta at that alpha_ref).

Asserted: all 18 derivatives well excited and within 3 total sigmas (std_total: colored
residuals and input noise) at flap 60 / 117 KCAS, at 16,000 ft / 140 KCAS with the gear down,
and with the ramp closed at 130 KCAS (alpha 7 deg). Before the ADC-temperature fix in
calibrate/apply.py (a slow qbar error) the flap 60 flight had Cl_p at -4.0 total sigmas and the
gear-down flight Cn_p at +3.2 (its gear-up twin +6.1).
Not asserted (measured): the gear-up twin at 16,000 ft, Cl_p at 3.7 and Cl_sp_l at 3.2 total
sigmas, which refits with single channels swapped for the truth move by up to 5 sigma whichever
channel it is (a noise realisation beyond its sigma rather than a bias); the ramp-open flight,
whose sidecar derivatives are taken at the record start with the ramp still closed.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import test_point_identify_lateral_truth as lateral
from conftest import run_stage_in

from tsid_cli.pipeline import load_pipeline
from tsid_cli.stages import calibrate, ingest, point_identify, trim
from tsid_cli.workspace import Workspace

FLIGHTS = ["sysid_h08_v117_f60_cg28", "geardn_h16_v140_f00", "rampclosed_h08_v130_f00"]
POOL = ["sysid_h08_v190_f00_cg28", "turn_h08_v190_f00", *FLIGHTS]

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not (lateral.LOGS / "truth").is_dir(), reason="sample_logs/ campaign not present")]


def run(work: Workspace, module, config: dict, base: Path = lateral.PIPE) -> None:
    run_stage_in(work, module, config, base, force=True)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> Workspace:
    work = Workspace(tmp_path_factory.mktemp("lateral-conditions"))
    cfg = load_pipeline(lateral.PIPE).config
    run(work, ingest, {**cfg["ingest"], "logs": [str(lateral.LOGS / f"{f}.csv.gz") for f in POOL]})
    run(work, calibrate, {**cfg["calibrate"], "figures": False})
    run(work, trim, cfg["trim"])
    return work


@pytest.mark.parametrize("flight", FLIGHTS)
def test_lateral_derivatives_at_another_test_point(calibrated, flight, monkeypatch):
    where = f"(kind == 'bank_to_bank' or kind == 'rudder_doublet') and flight == '{flight}'"
    run(calibrated, point_identify, {"model": lateral.MODEL, "where": where, "figures": False, "workers": 1})
    out = calibrated.stage_dir("point-identify")
    est = pd.read_parquet(out / "estimates.parquet").set_index("parameter")
    monkeypatch.setattr(lateral, "FLIGHT", flight)
    result = {"est": est, "segments": pd.read_parquet(out / "segments.parquet"),
              "calibrated": pd.read_parquet(calibrated.stage_dir("calibrate") / f"{flight}.parquet")}
    truth = lateral.truth_local(result)
    names = lateral.DERIVATIVES
    assert all(est.std_corrected[n] / abs(est.value[n]) < lateral.WELL_EXCITED for n in names)
    off = {n: round((est.value[n] - truth[n]) / est.std_total[n], 1) for n in names
           if abs(est.value[n] - truth[n]) > lateral.NSIGMA * est.std_total[n]}
    assert off == {}
