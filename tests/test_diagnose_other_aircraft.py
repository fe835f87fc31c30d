"""`tsid diagnose` on an aircraft that is not the Transall, with a model whose structure differs
from the truth: a light aircraft's short period (its own channel map, geometry and model), a basic
model identified by point-identify from a clean flight (its models/<fit>.toml) and diagnosed on
flights with a speed-brake event. The truth also has lift curvature the basic model lacks, so
model and truth differ by more than the withheld term."""

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from tsid_cli.model import model_from_text

TRUTH = """
kind = "state-space"
name = "light-twin-truth"
inputs = ["de", "v_tas", "qbar"]
signals = ["dsb"]
[constants]
S = 20.0
c = 1.5
m = 3000.0
Iyy = 8000.0
g = 9.80665
[definitions]
q_hat = "q * c / (2 * v_tas)"
CN = "CN0 + CN_a * alpha + CN_aa * (alpha - 0.1)**2 + CN_de * de + dCN_sb * dsb"
Cm = "Cm0 + Cm_a * alpha + Cm_q * q_hat + Cm_de * de + dCm_sb * dsb"
[states]
alpha = "q - qbar * S * CN / (m * v_tas) + g / v_tas"
q = "qbar * S * c * Cm / Iyy"
[outputs]
alpha = "alpha"
q = "q"
[parameters]
CN0 = 0.3
CN_a = 5.0
CN_aa = 15.0
CN_de = 0.4
dCN_sb = -0.12
Cm0 = 0.05
Cm_a = -0.8
Cm_q = -12.0
Cm_de = -1.2
dCm_sb = 0.03
"""

BASIC = """
kind = "state-space"
name = "light-twin-basic"
inputs = ["de", "v_tas", "qbar"]
[constants]
S = 20.0
c = 1.5
m = 3000.0
Iyy = 8000.0
g = 9.80665
[definitions]
q_hat = "q * c / (2 * v_tas)"
CN = "CN0 + CN_a * alpha + CN_de * de"
Cm = "Cm0 + Cm_a * alpha + Cm_q * q_hat + Cm_de * de"
[states]
alpha = "q - qbar * S * CN / (m * v_tas) + g / v_tas"
q = "qbar * S * c * Cm / Iyy"
[outputs]
alpha = "alpha"
q = "q"
[parameters]
CN0 = { value = 0.2, unit = "1" }
CN_a = { value = 4.0, unit = "1/rad" }
CN_de = { value = 0.3, unit = "1/rad" }
Cm0 = { value = 0.0, unit = "1" }
Cm_a = { value = -1.0, unit = "1/rad" }
Cm_q = { value = -10.0, unit = "1/rad" }
Cm_de = { value = -1.0, unit = "1/rad" }
"""

MAP = """
[map]
aircraft = "light twin (synthetic)"
sample_rate_hz = 50.0
header = "names"
configuration = ["dsb"]
[channels.t]
source = "TIME"
unit = "s"
[channels.alpha]
source = "AOA"
unit = "deg"
[channels.q]
source = "Q"
unit = "deg/s"
[channels.de]
source = "ELEV"
unit = "deg"
[channels.dsb]
source = "SPDBRK"
unit = "1"
[channels.v_tas]
source = "TAS"
unit = "m/s"
[channels.qbar]
source = "QBAR"
unit = "Pa"
"""


def pulse(t, t0, t1, rise=0.5):
    return np.clip((t - t0) / rise, 0, 1) - np.clip((t - t1) / rise, 0, 1)


def fly(truth, t, de, dsb, seed):
    """Noisy measured alpha, q (rad, rad/s) of the truth flying the inputs from trim."""
    data = truth.prepare([{"t": t, "de": de, "dsb": dsb, "v_tas": np.full_like(t, 60.0),
                           "qbar": np.full_like(t, 1800.0), "alpha": np.full_like(t, 0.0), "q": 0 * t}])
    x0 = np.array([[[0.1040, 0.0]]])
    y = truth.simulate(truth.theta0, data, x0=x0).y[0, 0]
    rng = np.random.default_rng(seed)
    return y[:, 0] + rng.normal(0, 0.0005, len(t)), y[:, 1] + rng.normal(0, 0.001, len(t))


def write_log(path: Path, t, de, dsb, alpha, q):
    cols = {"TIME": t, "AOA": np.degrees(alpha), "Q": np.degrees(q), "ELEV": np.degrees(de), "SPDBRK": dsb,
            "TAS": np.full_like(t, 60.0), "QBAR": np.full_like(t, 1800.0)}
    lines = [",".join(cols)] + [",".join(f"{v:.7g}" for v in row) for row in zip(*cols.values(), strict=True)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


TSID = Path(sys.executable).with_name("tsid")


def tsid(*args, cwd):
    return subprocess.run([str(TSID), *map(str, args)], cwd=cwd, capture_output=True, text=True)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    d = tmp_path_factory.mktemp("light")
    truth = model_from_text(TRUTH, "truth.toml")
    t = np.arange(0, 30.0, 0.02)
    de_trim = 0.0133
    u = 0.02 * (pulse(t, 3, 6) - pulse(t, 6, 8) + pulse(t, 8, 9) - pulse(t, 9, 10))
    flights = {"clean": (de_trim + u, 0 * t, 1), "brake1": (de_trim + 0.6 * u, pulse(t, 12, 20, 1.0), 2),
               "brake2": (de_trim + 0.6 * u, 0.5 * pulse(t, 14, 22, 1.0), 3)}
    for name, (de, dsb, seed) in flights.items():
        alpha, q = fly(truth, t, de, dsb, seed)
        write_log(d / f"{name}.csv", t, de, dsb, alpha, q)
    (d / "map.toml").write_text(MAP, encoding="utf-8")
    (d / "basic.toml").write_text(BASIC, encoding="utf-8")
    r = tsid("ingest", "clean.csv", "brake1.csv", "brake2.csv", "--channels", "map.toml", "--work", "ws", cwd=d)
    assert r.returncode == 0, r.stderr
    r = tsid("point-identify", "--work", "ws", "--model", "basic.toml", "--where", "flight == 'clean'",
             "--no-figures", cwd=d)
    assert r.returncode == 0, r.stderr
    return d


def test_point_identify_writes_the_fit_as_a_model_file(campaign):
    path = campaign / "ws" / "point-identify" / "models" / "fit.toml"
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    import pandas as pd

    from tsid_cli.stages.point_identify import DEFAULT_SIGMA

    est = pd.read_parquet(campaign / "ws" / "point-identify" / "estimates.parquet").set_index("parameter")
    for name in ("CN_a", "Cm_a", "Cm_de"):
        assert doc["parameters"][name]["value"] == pytest.approx(est.loc[name, "value"], rel=1e-12)
        assert doc["parameters"][name]["std"] == pytest.approx(est.loc[name, DEFAULT_SIGMA], rel=1e-12)
    ident = doc["identified"]
    assert ident["stage"] == "point-identify" and ident["fit"] == "fit" and ident["std"] == DEFAULT_SIGMA
    assert ident["segments"] == ["clean"]
    assert ident["range"]["alpha"][0] < 0.104 < ident["range"]["alpha"][1]


def test_diagnose_finds_the_speed_brake_on_another_aircraft(campaign):
    model = Path("ws/point-identify/models/fit.toml")
    r = tsid("diagnose", "--work", "ws", "--model", model, "--holdout", "flight == 'brake2'", "--fail-on", "effect",
             "--no-figures", "--json", cwd=campaign)
    assert r.returncode == 5, r.stderr
    verdict = json.loads(r.stdout)["verdict"]
    assert verdict["significant_effects"][0] == "speedbrake"
    doc = json.loads((campaign / "ws" / "diagnose" / "report.json").read_text(encoding="utf-8"))
    assert doc["schema"] == "tsid-diagnose/1"
    eff = doc["how_far"]["effects"][0]
    est = {e["parameter"]: e for e in eff["estimates"]}
    # the candidate's CL|CN term went to this model's CN; it has no drag equation
    assert any("CN" in t for t in eff["terms"]) and not any(t.startswith("CD") for t in eff["terms"])
    assert est["dCL"]["value"] == pytest.approx(-0.12, abs=4 * est["dCL"]["std_corrected"] + 0.01)
    assert est["dCm"]["value"] == pytest.approx(0.03, abs=4 * est["dCm"]["std_corrected"] + 0.003)
    assert doc["how_far"]["holdout"]["closed_total"] > 0.5
    assert doc["how_far"]["holdout"]["segments"] == ["brake2"]
    tested = {t["candidate"]: t for t in doc["which"]["steps"][0]["tested"]}
    assert tested["load_drop"]["status"] == "not applicable" and "needs" in tested["load_drop"]["reason"]
    assert tested["gear"]["status"] == "not testable"


def test_no_configuration_change_no_configuration_effect(campaign):
    r = tsid("diagnose", "--work", "ws2", "--model", "basic.toml", "--no-figures", "--json", cwd=campaign)
    assert r.returncode == 2 and "flights" in r.stderr
    r = tsid("diagnose", "--work", "ws", "--model", "ws/point-identify/models/fit.toml", "--where",
             "flight == 'clean'", "--holdout", "none", "--no-figures", "--json", "--fail-on", "part60", cwd=campaign)
    assert r.returncode == 0, r.stderr
    doc = json.loads((campaign / "ws" / "diagnose" / "report.json").read_text(encoding="utf-8"))
    assert "speedbrake" not in doc["verdict"]["significant_effects"]
    tested = {t["candidate"]: t for t in doc["which"]["steps"][0]["tested"]}
    assert tested["speedbrake"]["status"] == "not testable" and "dsb" in tested["speedbrake"]["reason"]


def test_user_candidate_figures_and_a_self_contained_report(campaign):
    """A candidate from the user's file (`--candidates`), tested alone (`--only`), found and
    drawn: the report embeds its figures and loads nothing from the network."""
    (campaign / "mine.toml").write_text(
        '[candidates.brake_pitch]\ndescription = "speed-brake pitching moment only"\nsignals = ["dsb"]\n'
        'parameters = { dCm = { value = 0.0, lower = -1.0, upper = 1.0 } }\nterms = { Cm = { sbp = "dCm * dsb" } }\n',
        encoding="utf-8")
    r = tsid("diagnose", "--work", "ws", "--model", "ws/point-identify/models/fit.toml", "--holdout",
             "flight == 'brake2'", "--candidates", "mine.toml", "--only", "brake_pitch", "--force", cwd=campaign)
    assert r.returncode == 0, r.stderr
    assert "brake_pitch" in r.stdout and "report.html" in r.stdout
    out = campaign / "ws" / "diagnose"
    doc = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert doc["verdict"]["significant_effects"] == ["brake_pitch"]
    import pandas as pd

    cands = pd.read_parquet(out / "candidates.parquet")
    assert set(cands["candidate"]) == {"brake_pitch"} and "accepted" in set(cands["status"])
    assert doc["figures"] and all((out / f).is_file() for f in doc["figures"])
    assert any(f.startswith("figures/step1_brake_pitch_") for f in doc["figures"])
    page = (out / "report.html").read_text(encoding="utf-8")
    assert page.count("data:image/png;base64,") == len(doc["figures"])
    assert "http://" not in page and "https://" not in page and "<script" not in page
    assert len(page) < 5e6
    final = tomllib.loads((out / "model.toml").read_text(encoding="utf-8"))
    assert final["identified"]["effects"] == ["brake_pitch"]
    assert "brake_pitch_dCm" in final["parameters"]
    r = tsid("report", "--work", "ws", cwd=campaign)          # the workspace's one page holds the diagnosis
    whole = (campaign / "ws" / "report.html").read_text(encoding="utf-8")
    assert r.returncode == 0 and "<section id='diagnose'" in whole and "<section id='point-identify'" in whole
    assert whole.count("data:image/png;base64,") >= len(doc["figures"]) and "https://" not in whole
