"""The simulator end to end against known truths: trimmed flight stays level; the short period
after a 3-2-1-1 matches the truth derivatives' approximation; speed brakes at flap 0 are pure
drag and at flap 60 pitch the aircraft through the tail with the transit lag; the load-drop c.g.
follows Eqs. 2-3 and the 23/45/25 % shape; recorded noise, biases, scale factors and skews are
the declared ones; runs are deterministic; withheld effects are absent; ingest reads the logs.

One small campaign (flown in a module fixture, ~3 engine calls) serves all tests.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.csv as pacsv
import pytest

from tsid_cli.common.progress import Progress
from tsid_cli.errors import TsidError
from tsid_cli.model import load_model
from tsid_cli.simulate import campaign as C
from tsid_cli.simulate import sensors as SN
from tsid_cli.simulate.run import condition, sensor_truth, simulate_campaign, truth_sha256
from tsid_cli.simulate.truth import read_truth

ROOT = Path(__file__).resolve().parents[1]
TRANSALL = ROOT / "pipelines" / "transall"
DEG = math.pi / 180.0

CAMPAIGN = f"""
[campaign]
name = "test"
truth = "{(TRANSALL / 'truth.toml').as_posix()}"
channels = "{(TRANSALL / 'channels.toml').as_posix()}"
seed = 7

[defaults]
wind_kt = 15.0
wind_from_deg = 300.0
pilot_noise_deg = 0.0
pilot_noise_pla = 0.0

[speedbrake]
conditions = [
  {{ altitude_ft = 16000, speed_kcas = 195, flap_deg = 0 }},
  {{ altitude_ft = 8000, speed_kcas = 100, flap_deg = 60 }},
]
levels = [0.4]
apply_s = 5.0
hold_s = 8.0
duration_s = 22.0

[loaddrop]
altitude_ft = 2000
speed_kcas = 130
flap_deg = 20
aircraft_kg = 41400.0
cg_after_mac = 0.25
load_x0_m = 0.83
loads_kg = [4600]
release_s = 4.0
travel_s = 1.5
ramp_close_s = 12.0
duration_s = 16.0

[[tests]]
name = "hold"
kind = "hold"
altitude_ft = 8000
speed_kcas = 190
duration_s = 40.0

[[tests]]
name = "sp3211"
altitude_ft = 8000
speed_kcas = 160
duration_s = 24.0
manoeuvres = [{{ kind = "elevator_3211", at_s = 2.0, amplitude_deg = -2.0, unit_s = 1.0 }}]

[[tests]]
name = "noisy"
altitude_ft = 8000
speed_kcas = 150
flap_deg = 20
duration_s = 30.0
pilot_noise_deg = 0.05
pilot_noise_pla = 0.002
turbulence = "light"
manoeuvres = [{{ kind = "bank_to_bank", at_s = 3.0, amplitude_deg = 7.0, width_s = 1.0 }}]

[effects.speedbrake]
set = {{ dCD_sb = 0.0, dCL_sb_flap = 0.0, dCm_sb_flap = 0.0 }}
[effects.speedbrake_downwash]
set = {{ deps_dsb_flap = 0.0 }}
[effects.load_drop]
set = {{ k_load = 0.0 }}
"""


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    base = tmp_path_factory.mktemp("sim")
    camp = base / "campaign.toml"
    camp.write_text(CAMPAIGN)
    full = simulate_campaign(camp, base / "full")
    no_sb = simulate_campaign(camp, base / "no_sb", only=["sb*"], withhold=["speedbrake"])
    no_dw = simulate_campaign(camp, base / "no_dw", only=["sb*_f60"], withhold=["speedbrake_downwash"])
    return {"dir": base, "campaign": camp, "full": full, "no_sb": no_sb, "no_dw": no_dw}


def _log(folder: Path, name: str) -> dict[str, np.ndarray]:
    table = pacsv.read_csv(folder / f"{name}.csv", read_options=pacsv.ReadOptions(skip_rows_after_names=1))
    return {c: table.column(c).to_numpy().astype(float) for c in table.column_names}


def _truth(folder: Path, name: str):
    return read_truth(folder / "truth" / name)


def test_campaign_outputs_and_index(flown):
    full = flown["full"]
    names = [t["name"] for t in full["tests"]]
    assert names == ["sb040_h16_v195_f00", "sb040_h08_v100_f60", "drop4600_h02_v130_f20", "hold", "sp3211", "noisy"]
    index = json.loads((flown["dir"] / "full" / "campaign.json").read_text())
    assert index["seed"] == 7 and index["withheld"] == []
    for t in full["tests"]:
        log = flown["dir"] / "full" / t["log"]
        with open(log) as f:
            header, units = f.readline().strip().split(","), f.readline().strip().split(",")
        assert len(header) == 92 and header[0] == "TIME" and units[0] == "s"
        assert units[header.index("ALPHA_B")] == "deg" and units[header.index("AZ")] == "g"
        cols, meta = _truth(flown["dir"] / "full", t["name"])
        assert len(cols["t"]) == t["rows"] == int(round(t["duration_s"] * 50)) + 1
        # each coefficient is the sum of its terms
        for coef in ("CL", "CD", "CY", "Cl", "Cm", "Cn"):
            terms = [k for k in cols if k.startswith(coef + ".")]
            assert terms, coef
            assert np.allclose(sum(cols[k] for k in terms), cols[coef], atol=2e-6)
        assert meta["test"]["name"] == t["name"] and meta["log_sha256"] == t["log_sha256"]


def test_trimmed_flight_stays_level(flown):
    cols, meta = _truth(flown["dir"] / "full", "hold")
    log = _log(flown["dir"] / "full", "hold")
    # truth: level within a fraction of the sensors' noise over 40 s (fuel burn climbs it slowly)
    assert np.ptp(cols["h"]) < 0.5
    assert np.abs(cols["q"]).max() < 2e-5 and np.ptp(cols["theta"]) < 2e-4
    assert np.abs(cols["phi"]).max() < 1e-6 and np.abs(cols["beta"]).max() < 1e-6
    assert np.ptp(cols["v_tas"]) < 0.05
    # recorded: every motion channel scatters about its mean only by its declared noise
    sensors = {s.source: s for s in SN.load_sensors(TRANSALL / "channels.toml")}
    for src in ("HP", "THETA", "Q", "P", "R", "PHI", "AZ", "ALPHA_B", "VTAS"):
        s = sensors[src]
        spread = np.std(log[src] - np.polyval(np.polyfit(log["TIME"], log[src], 1), log["TIME"]))
        assert spread < 1.3 * math.hypot(s.noise, s.lsb / math.sqrt(12)) + 1e-12, src


def _short_period_truth(model, test: C.Test):
    """Short-period frequency and damping from the truth model's derivatives at the trim point:
    omega^2 = Z_a M_q - M_a, 2 zeta omega = -(Z_a + M_q + M_adot), with M_adot from the wing-tail
    transit time (d Cm / d alpha(t - tau) times -tau)."""
    theta = model.theta0
    cond = condition(test, np.zeros(3), C.Mac(4.15, 1.0375))
    trim = model.trim(cond, theta)
    ix = {s: i for i, s in enumerate(model.states)}
    V = cond["v_tas"]

    def at(alpha, q):
        x = trim.x0.copy()
        x[ix["u"]], x[ix["w"]], x[ix["q"]] = V * math.cos(alpha), V * math.sin(alpha), q
        p = model.evaluate(theta, x, trim.signals)
        f = {k: float(p[k][0]) for k in ("udot", "wdot", "qdot", "qbar", "I_yy")}
        f["alpha_dot"] = (x[ix["u"]] * f["wdot"] - x[ix["w"]] * f["udot"]) / V**2
        return f

    a0, da, dq = trim.alpha, 1e-4, 1e-4
    up, dn = at(a0 + da, 0.0), at(a0 - da, 0.0)
    Z_a = (up["alpha_dot"] - dn["alpha_dot"]) / (2 * da)
    M_a = (up["qdot"] - dn["qdot"]) / (2 * da)
    M_q = (at(a0, dq)["qdot"] - at(a0, -dq)["qdot"]) / (2 * dq)
    p = dict(zip(model.param_names, theta, strict=True))
    km = model.spec.constants["km"]
    deps_total = p["deps_a0"] + 2 * p["deps_a1"] * a0 + 3 * p["deps_a2"] * a0**2   # d(deps(a) a)/da
    f0 = at(a0, 0.0)
    dCm_dalpha_d = km * p["a_H"] * p["eta_H0"] * deps_total
    tau_alpha = p["k_transit"] * model.spec.constants["l_H"] / cond["v_trim"]
    M_adot = -tau_alpha * dCm_dalpha_d * f0["qbar"] * 160.0 * 4.15 / f0["I_yy"]
    omega = math.sqrt(Z_a * M_q - M_a)
    return omega, -(Z_a + M_q + M_adot) / (2 * omega)


def _short_period_flown(cols: dict, t0: float, t1: float):
    """Frequency and damping of the flown short period: least-squares fit of
    alpha_dot = Z_a da + Z_q q + Z_e de, q_dot = M_a da + M_q q + M_e de on the noise-free truth
    over [t0, t1], then the eigenvalues of [[Z_a, Z_q], [M_a, M_q]]."""
    t = cols["t"]
    k = (t >= t0) & (t <= t1)
    alpha, q, de = cols["alpha"], cols["q"], cols["de"]
    adot = np.gradient(alpha, t)
    X = np.column_stack([alpha - alpha[0], q, de - de[0], np.ones_like(t)])[k]
    za = np.linalg.lstsq(X, adot[k], rcond=None)[0]
    mq = np.linalg.lstsq(X, cols["qdot"][k], rcond=None)[0]
    ev = np.linalg.eigvals(np.array([[za[0], za[1]], [mq[0], mq[1]]]))
    omega = abs(ev[0])
    return omega, -ev[0].real / omega


def test_short_period_matches_the_truth_derivatives(flown):
    model = load_model(TRANSALL / "truth.toml")
    test = C.Test(name="sp3211", kind="sysid", altitude_ft=8000, speed_kcas=160, wind_kt=15.0, wind_from_deg=300.0)
    w_truth, z_truth = _short_period_truth(model, test)
    cols, _ = _truth(flown["dir"] / "full", "sp3211")
    w_flown, z_flown = _short_period_flown(cols, 2.0, 16.0)
    assert 1.0 < w_truth < 3.0 and 0.3 < z_truth < 0.9          # a transport's short period
    assert w_flown == pytest.approx(w_truth, rel=0.06)
    assert z_flown == pytest.approx(z_truth, abs=0.06)


def test_speed_brake_flap0_is_pure_drag(flown):
    name = "sb040_h16_v195_f00"
    with_sb, without = _log(flown["dir"] / "full", name), _log(flown["dir"] / "no_sb", name)
    cols, meta = _truth(flown["dir"] / "full", name)
    t = with_sb["TIME"]
    t_apply = next(e["t"] for e in meta["events"] if e["event"] == "speedbrake_apply")
    sensors = {s.source: s for s in SN.load_sensors(TRANSALL / "channels.toml")}
    win = (t > t_apply + 1.5) & (t < t_apply + 7.0)
    d_ax = (with_sb["AX"] - without["AX"])[win]
    assert d_ax.mean() < -20 * sensors["AX"].noise                 # clearly decelerates
    early = (t >= t_apply) & (t < t_apply + 5.0)
    d_q = np.abs(with_sb["Q"] - without["Q"])[early]
    assert d_q.max() < 3 * sensors["Q"].noise                      # pitch rate within the noise
    assert np.abs(cols["Cm.speedbrake"]).max() == 0 and np.abs(cols["Cm.speedbrake_downwash"]).max() == 0
    assert np.abs(cols["CL.speedbrake"]).max() == 0
    assert cols["CD.speedbrake"].max() == pytest.approx(0.4 * 0.045, rel=1e-5)


def test_speed_brake_flap60_pitches_with_the_transit_lag(flown):
    name = "sb040_h08_v100_f60"
    full, _ = _truth(flown["dir"] / "full", name)
    twin, meta = _truth(flown["dir"] / "no_dw", name)
    tau = meta["parameters"]["k_transit"] * 14.5 / meta["condition"]["v_trim"]    # l_H / V
    assert meta["parameters"]["deps_dsb_flap"] == 0.0
    t = full["t"]
    t_apply = next(e["t"] for e in meta["events"] if e["event"] == "speedbrake_apply")
    # the tail term is the brake deflection delayed by the transit time
    term = full["Cm.speedbrake_downwash"]
    shifted = np.interp(t - tau, t, full["dsb"])
    scale = term.min() / full["dsb"].max()
    assert scale < -0.01                                           # nose-down moment from the tail
    assert np.abs(term - scale * shifted).max() < 2e-3 * abs(scale)
    # the pitch-rate difference it causes starts only after the transit time, then grows
    dq = full["q"] - twin["q"]
    assert np.abs(dq[t < t_apply + tau - 0.02]).max() < 1e-7
    q_noise = 0.05 * DEG
    late = (t > t_apply + tau) & (t < t_apply + tau + 2.0)
    assert np.abs(dq[late]).max() > 10 * q_noise
    onset = t[np.argmax(np.abs(dq) > 3 * q_noise)]
    assert t_apply + tau < onset < t_apply + tau + 1.0


def test_load_drop_follows_eqs_2_3(flown):
    name = "drop4600_h02_v130_f20"
    cols, meta = _truth(flown["dir"] / "full", name)
    log = _log(flown["dir"] / "full", name)
    cond = meta["condition"]
    t, x0, t0, t_out = cols["t"], cond["x_load0"], cond["t_load0"], cond["t_load_out"]
    x_R = load_model(TRANSALL / "truth.toml").spec.constants["x_R"]
    assert x0 - x_R == pytest.approx(10.0)                          # pulled 10 m
    assert t_out - t0 == pytest.approx(1.5)
    a_pull = 2 * (x_R - x0) / (t_out - t0) ** 2                     # Eq. 2
    x_load = np.where(t > t0, x0 + 0.5 * a_pull * (np.minimum(t, t_out) - t0) ** 2, x0)   # Eq. 3
    m_ac = cond["m_plane0"] - cond["fuel_rate"] * t
    on = t < t_out
    xcg = np.where(on, (m_ac * cond["x_plane"] + 4600.0 * x_load) / (m_ac + 4600.0 * on), cond["x_plane"])
    assert np.abs(cols["xcg"] - xcg).max() < 2e-4
    assert np.abs(cols["mass"] - (m_ac + 4600.0 * on)).max() < 0.02
    mac = cols["xcg_mac"]
    assert mac[t < t0].mean() == pytest.approx(23.0, abs=0.3)                 # forward
    assert 44.0 < mac.max() < 48.0 and t_out - 0.05 < t[np.argmax(mac)] < t_out  # ~45 % as it leaves
    assert mac[t > t_out + 0.1].mean() == pytest.approx(25.0, abs=0.3)        # then ~25 %
    assert cols["iyy"].max() > 1.1 * cols["iyy"][0]
    # discretes and the nomogram c.g. (which does not follow the load along the rails)
    assert t[np.argmax(log["LOAD_REL"] > 0.5)] == pytest.approx(t0, abs=0.021)
    assert t[np.argmax(log["LOAD_EXT"] > 0.5)] == pytest.approx(t_out, abs=0.021)
    assert set(np.round(log["CG"], 2)) == {23.0, 25.0}
    assert (np.diff(log["GW"]) <= 1.0).all() and log["GW"][0] - log["GW"][-1] > 4600.0


def test_recorded_errors_are_the_declared_ones(flown):
    """Rebuild every channel's measurand from the truth sidecar and compare with the log:
    mean residual = 0 (so bias, scale and skew are as declared), spread = declared noise."""
    sensors = SN.load_sensors(TRANSALL / "channels.toml")
    checked = 0
    for name in ("noisy", "hold", "sb040_h08_v100_f60"):
        cols, meta = _truth(flown["dir"] / "full", name)
        log = _log(flown["dir"] / "full", name)
        truth = sensor_truth(cols)
        info = {k: np.array([v]) for k, v in meta["info"].items()}
        cache = {"position_error": next(s.position_error for s in sensors if s.position_error)}
        declared = {d["source"]: d for d in meta["sensors"]}
        for s in sensors:
            assert declared[s.source]["noise"] == s.noise and declared[s.source]["bias"] == s.bias
            m = SN.measurand(s, truth, info, cache)
            expect = s.scale * SN.to_unit(SN.skewed(truth["t"], m, s.skew_s), s.unit)[0] + s.bias
            keep = np.ones(expect.size, bool)
            keep[:3] = keep[-3:] = False
            if s.limits:
                margin = 5 * s.noise + s.lsb
                keep &= (expect > s.limits[0] + margin) & (expect < s.limits[1] - margin)
                if not keep.any():
                    continue
            r = log[s.source] - expect
            if s.wrap:
                r = (r + s.wrap / 2) % s.wrap - s.wrap / 2
            r = r[keep]
            floor = abs(expect).max() * 2e-6 + 1e-9                    # float32 sidecar
            if s.noise == 0:
                assert np.abs(r).max() <= s.lsb / 2 + floor + 1e-9, s.source
                continue
            sigma = math.hypot(s.noise, s.lsb / math.sqrt(12))
            assert abs(r.mean()) < 5 * sigma / math.sqrt(r.size) + floor, (name, s.source, r.mean())
            if s.lsb <= s.noise:
                assert r.std() == pytest.approx(sigma, rel=0.12), (name, s.source)
            checked += 1
    assert checked > 150


class Told(Progress):
    """A progress reporter that keeps what it is told."""

    def __init__(self):
        self.tasks, self.done = [], []

    def task(self, label, total=None):
        self.tasks.append((label, total))

    def advance(self, step=1, item=""):
        self.done.append(item)


def test_deterministic_per_seed_and_test(flown, tmp_path):
    camp = flown["campaign"]
    told = Told()
    a = simulate_campaign(camp, tmp_path / "a", only=["hold"], progress=told)
    assert told.tasks == [("trim and inputs of tests", 1), ("tests flown and recorded", 1)]
    assert told.done == ["hold", "hold"]
    b = simulate_campaign(camp, tmp_path / "b", only=["hold"], seed=8)
    first = (flown["dir"] / "full" / "hold.csv").read_bytes()
    assert (tmp_path / "a" / "hold.csv").read_bytes() == first              # alone or in a batch
    assert (tmp_path / "b" / "hold.csv").read_bytes() != first
    assert a["tests"][0]["log_sha256"] != b["tests"][0]["log_sha256"]


def test_withheld_effects(flown, tmp_path):
    twin, meta = _truth(flown["dir"] / "no_sb", "sb040_h16_v195_f00")
    assert meta["withheld"] == ["speedbrake"] and meta["parameters"]["dCD_sb"] == 0.0
    assert np.abs(twin["CD.speedbrake"]).max() == 0 and twin["dsb"].max() == pytest.approx(0.4)
    camp = flown["campaign"]
    out = simulate_campaign(camp, tmp_path / "w", only=["drop*"], withhold=["load_drop", "sensor_errors"])
    cols, meta = _truth(tmp_path / "w", out["tests"][0]["name"])
    assert np.ptp(cols["xcg"]) < 1e-4 and np.ptp(cols["mass"]) < 10.0      # held (fuel burn only)
    log = _log(tmp_path / "w", out["tests"][0]["name"])
    assert np.abs(log["Q"] - np.rad2deg(cols["q"])).max() < 0.5e-3 + 1e-6    # only the print resolution
    with pytest.raises(TsidError, match="unknown effect"):
        simulate_campaign(camp, tmp_path / "x", only=["hold"], withhold=["gremlins"])


def test_ingest_reads_the_logs(flown, tmp_path):
    from tsid_cli.stages import ingest as stage
    from tsid_cli.workspace import Workspace, run_stage

    ws = Workspace(tmp_path / "work")
    logs = sorted((flown["dir"] / "full").glob("*.csv"))
    request = stage.plan(ws, {"logs": [str(p) for p in logs], "channels": str(TRANSALL / "channels.toml")}, ROOT)
    outcome = run_stage(ws, request, stage.run)
    assert outcome.status == "ran"
    quality = json.loads((ws.stage_dir("ingest") / "quality.json").read_text())["flights"]
    assert set(quality) == {p.name[:-4] for p in logs}
    for flight, q in quality.items():
        assert not [f for f in q["findings"] if f["severity"] != "warning"], flight


def test_cli_simulate_and_bad_input(flown, tmp_path):
    tsid = [str(Path(sys.executable).with_name("tsid"))]
    ok = subprocess.run([*tsid, "simulate", str(flown["campaign"]), "--out", str(tmp_path / "o"), "--only", "hold",
                         "--gzip", "--json"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["tests"][0]["log"] == "hold.csv.gz"
    assert (tmp_path / "o" / "hold.csv.gz").stat().st_size > 1000
    bad = subprocess.run([*tsid, "simulate", str(flown["campaign"]), "--out", str(tmp_path / "p"), "--withhold",
                          "gremlins"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "gremlins" in bad.stderr
    missing = subprocess.run([*tsid, "simulate", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "q")],
                             capture_output=True, text=True)
    assert missing.returncode == 2 and "campaign file not found" in missing.stderr


def test_sample_logs_ingest_and_match_the_truth_model(tmp_path):
    """The committed campaign: every test type, within ~20 MB, from the current truth model, and
    ingest reads every log without a fatal finding."""
    from tsid_cli.stages import ingest as stage
    from tsid_cli.workspace import Workspace, run_stage, sha256_file

    folder = ROOT / "sample_logs"
    index = json.loads((folder / "campaign.json").read_text())
    assert index["truth_sha256"] == truth_sha256(TRANSALL / "truth.toml"), "regenerate sample_logs (README)"
    assert {t["kind"] for t in index["tests"]} == {"sysid", "speedbrake", "gear", "ramp", "loaddrop", "turn", "stall"}
    logs = [folder / t["log"] for t in index["tests"]]
    for t, log in zip(index["tests"], logs, strict=True):
        assert sha256_file(log) == t["log_sha256"]
        assert all((folder / p).is_file() for p in t["truth"])
    campaign = [p for p in folder.rglob("*") if p.is_file() and "flight" not in p.relative_to(folder).parts]
    assert sum(p.stat().st_size for p in campaign) < 30e6      # about 30 MB (issue 12); flight/: the real records
    ws = Workspace(tmp_path / "work")
    request = stage.plan(ws, {"logs": [str(p) for p in logs], "channels": str(TRANSALL / "channels.toml")}, ROOT)
    assert run_stage(ws, request, stage.run).status == "ran"
    quality = json.loads((ws.stage_dir("ingest") / "quality.json").read_text())["flights"]
    assert len(quality) == len(logs)
    for flight, q in quality.items():
        assert not [f for f in q["findings"] if f["severity"] != "warning"], flight


def test_local_derivatives_in_the_sidecar(flown):
    """The truth's derivatives at the trim point, for checking point identification."""
    _, meta = _truth(flown["dir"] / "full", "hold")
    d, p = meta["local_derivatives"], meta["parameters"]
    assert d["Cl_p"] == pytest.approx(p["Cl_p"], rel=1e-6)
    assert d["Cl_da"] == pytest.approx(p["Cl_da"], rel=1e-6)
    assert d["CD_dsb"] == pytest.approx(p["dCD_sb"], rel=1e-6) and abs(d["CL_dsb"]) < 1e-9   # flap 0
    assert d["CL_gear"] == pytest.approx(p["dCL_gear"], rel=1e-6)
    km, l_c = 0.956476, 14.5 / 4.15
    cm_q = p["Cm_q_wb"] - 2 * km * p["a_H"] * p["eta_H0"] * l_c     # tail pitch damping, q l_H / V
    assert d["Cm_q"] == pytest.approx(cm_q, rel=0.03)
    cg = meta["condition"]["x_plane"]
    assert d["Cm_alpha"] < 0 and 0.40 < 0.25 - d["Cm_alpha"] / d["CL_alpha"] - (cg / 4.15) < 0.55   # neutral point
    assert 5.4 < d["CL_alpha"] < 6.2 and d["Cn_beta"] > 0 and d["Cl_beta"] < 0 and d["Cm_de"] < 0
