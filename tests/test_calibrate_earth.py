"""Calibrate on data from a round, rotating earth (calibrate options `gravity`, `earth_rotation`;
tsid_cli/calibrate/earth.py, common/physics.normal_gravity).

The flight is built here, independently of the reconstruction's body-axis equations: smooth
airspeed, flow angles and attitudes flown at 4,500 m near the equator heading north, the
position integrated on the WGS-84 ellipsoid, the specific force from the NED navigation equation
f^n = v^n' + (2 w_ie + w_en) x v^n - g^n with WGS-84 normal gravity, the gyros reading the
inertial rate w_nb + C_bn (w_ie + w_en); perfect sensors but white noise. The flat-earth
reconstruction with g0 = 9.80665 m/s^2 turns that physics into sensor errors (bias_az about
g0 - g = +0.040 m/s^2, bias_q about -V/R) and says so; with the options on, every bias is zero
within its sigma.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_stage_in
from scipy.integrate import solve_ivp

from tsid_cli.calibrate import earth, reconstruction
from tsid_cli.common.physics import G0, OMEGA_EARTH, earth_radii, normal_gravity
from tsid_cli.errors import TsidError
from tsid_cli.stages import calibrate, ingest
from tsid_cli.workspace import Workspace

LAT0, H0, T, DT = 0.1, 4500.0, 140.0, 0.02
NOISE = {"ax": 0.005, "ay": 0.005, "az": 0.005, "p": 1e-4, "q": 1e-4, "r": 1e-4, "v_tas": 0.05, "alpha": 5e-4,
         "beta": 5e-4, "phi": 2e-4, "theta": 2e-4, "psi": 3e-4, "h": 0.3}


def test_normal_gravity_is_wgs84():
    """Somigliana on the ellipsoid: the WGS-84 values at the equator and the pole (NIMA
    TR8350.2), the 1980 international gravity series to its truncation (2e-6 m/s^2) at every
    latitude, and the free-air gradient -0.3086 mGal/m."""
    assert normal_gravity(0.0) == pytest.approx(9.7803253359, abs=1e-10)
    assert normal_gravity(np.pi / 2) == pytest.approx(9.8321849378, abs=1e-9)
    lat = np.deg2rad(np.arange(0.0, 90.1, 5.0))
    series = 9.780327 * (1 + 0.0053024 * np.sin(lat) ** 2 - 0.0000058 * np.sin(2 * lat) ** 2)
    assert np.max(np.abs(normal_gravity(lat) - series)) < 3e-6
    assert (normal_gravity(0.0, 100.0) - normal_gravity(0.0)) / 100.0 == pytest.approx(-3.086e-6, rel=2e-3)
    rn, re = earth_radii(0.0)
    assert re == pytest.approx(6378137.0) and rn == pytest.approx(6335439.327, abs=1e-3)


def test_round_earth_kinematics_reduce_to_the_flat_ones():
    rng = np.random.default_rng(1)
    x = np.vstack([rng.normal(100, 5, 20), rng.normal(0, 3, 20), rng.normal(5, 2, 20),
                   rng.normal(0, 0.3, (3, 20)), rng.normal(3000, 10, 20)])
    a = rng.normal(0, 0.5, (6, 20))
    env = np.zeros((6, 20))
    env[0] = G0
    np.testing.assert_allclose(earth.kinematics(x, a, env), reconstruction.kinematics(x, a), rtol=1e-13, atol=1e-12)


def wave(t, c, *terms):
    """c + sum a sin(w t + p) and its time derivative."""
    f = c + sum(a * np.sin(w * t + p) for a, w, p in terms)
    return f, sum(a * w * np.cos(w * t + p) for a, w, p in terms)


def motion(t):
    """Airspeed, flow angles, attitudes (and derivatives) of the flight at times t (s)."""
    return {
        "V": wave(t, 120.0, (3.0, 0.05, 0.0), (1.0, 0.3, 1.0)),
        "alpha": wave(t, 0.06, (0.02, 0.7, 0.0), (0.01, 1.9, 1.0)),
        "beta": wave(t, 0.0, (0.02, 0.5, 0.0), (0.01, 1.3, 2.0)),
        "phi": wave(t, 0.0, (0.35, 0.15, 0.0), (0.1, 0.9, 0.5)),
        "theta": wave(t, 0.05, (0.04, 0.2, 1.0), (0.02, 1.1, 0.0)),
        "psi": wave(t, 0.0, (0.3, 0.03, 0.0), (0.05, 0.4, 1.0)),
    }


def kinematic(t):
    """Body velocity and its derivative, body rates relative to NED, C_bn and NED velocity and
    its derivative [N, ...] at times t."""
    m = motion(t)
    (V, dV), (al, dal), (be, dbe) = m["V"], m["alpha"], m["beta"]
    (phi, dphi), (th, dth), (psi, dpsi) = m["phi"], m["theta"], m["psi"]
    ca, sa, cb, sb = np.cos(al), np.sin(al), np.cos(be), np.sin(be)
    v_b = np.stack([V * ca * cb, V * sb, V * sa * cb], -1)
    dv_b = np.stack([dV * ca * cb - V * sa * dal * cb - V * ca * sb * dbe, dV * sb + V * cb * dbe,
                     dV * sa * cb + V * ca * dal * cb - V * sa * sb * dbe], -1)
    sf, cf, st, ct = np.sin(phi), np.cos(phi), np.sin(th), np.cos(th)
    w_nb = np.stack([dphi - dpsi * st, dth * cf + dpsi * ct * sf, -dth * sf + dpsi * ct * cf], -1)
    c_bn = earth.dcm_bn(phi, th, psi)
    c_nb = np.swapaxes(c_bn, -1, -2)
    v_n = np.einsum("nij,nj->ni", c_nb, v_b)
    dv_n = np.einsum("nij,nj->ni", c_nb, np.cross(w_nb, v_b) + dv_b)
    return {"v_b": v_b, "w_nb": w_nb, "c_bn": c_bn, "v_n": v_n, "dv_n": dv_n, **{k: v[0] for k, v in m.items()}}


def round_earth_flight(seed: int = 0) -> dict[str, np.ndarray]:
    """The flight's channels (SI) at 50 Hz, recorded with white noise only."""
    def position_rate(t, y):
        lat, _, h = y
        v = kinematic(np.array([t]))["v_n"][0]
        rn, re = earth_radii(lat)
        return [v[0] / (rn + h), v[1] / ((re + h) * np.cos(lat)), -v[2]]

    t = np.arange(0.0, T, DT)
    pos = solve_ivp(position_rate, (0.0, t[-1]), [LAT0, 0.3, H0], t_eval=t, rtol=1e-12, atol=1e-9).y
    lat, h = pos[0], pos[2]
    k = kinematic(t)
    rn, re = earth_radii(lat)
    v_n = k["v_n"]
    w_ie = OMEGA_EARTH * np.stack([np.cos(lat), np.zeros_like(lat), -np.sin(lat)], -1)
    w_en = np.stack([v_n[:, 1] / (re + h), -v_n[:, 0] / (rn + h), -v_n[:, 1] * np.tan(lat) / (re + h)], -1)
    g_n = np.stack([np.zeros_like(lat), np.zeros_like(lat), normal_gravity(lat, h)], -1)
    f_n = k["dv_n"] + np.cross(2 * w_ie + w_en, v_n) - g_n
    f_b = np.einsum("nij,nj->ni", k["c_bn"], f_n)
    w_ib = k["w_nb"] + np.einsum("nij,nj->ni", k["c_bn"], w_ie + w_en)
    cols = {"t": t, "ax": f_b[:, 0], "ay": f_b[:, 1], "az": f_b[:, 2], "p": w_ib[:, 0], "q": w_ib[:, 1],
            "r": w_ib[:, 2], "v_tas": k["V"], "alpha": k["alpha"], "beta": k["beta"], "phi": k["phi"],
            "theta": k["theta"], "psi": k["psi"], "h": h}
    rng = np.random.default_rng(seed)
    for c, s in NOISE.items():
        cols[c] = cols[c] + rng.normal(0.0, s, t.size)
    cols["lat"], cols["lon"] = lat, pos[1]
    return cols


MAP = """
[map]
aircraft = "ROUND-EARTH"
sample_rate_hz = 50.0
""" + "".join(f'\n[channels.{c}]\nsource = "{c.upper()}"\nunit = "{u}"\n' for c, u in (
    ("t", "s"), ("ax", "m/s^2"), ("ay", "m/s^2"), ("az", "m/s^2"), ("p", "rad/s"), ("q", "rad/s"), ("r", "rad/s"),
    ("v_tas", "m/s"), ("alpha", "rad"), ("beta", "rad"), ("phi", "rad"), ("theta", "rad"), ("psi", "rad"),
    ("h", "m"), ("lat", "rad"), ("lon", "rad")))


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    root = tmp_path_factory.mktemp("round")
    cols = round_earth_flight()
    names = list(cols)
    rows = np.column_stack([cols[c] for c in names])
    head = ",".join(c.upper() for c in names)
    np.savetxt(root / "round.csv", rows, delimiter=",", header=head, comments="", fmt="%.12g")
    (root / "map.toml").write_text(MAP)
    work = Workspace(root / "work")
    run_stage_in(work, ingest, {"channels": str(root / "map.toml"), "logs": [str(root / "round.csv")]}, base=root)
    return work, root, cols


def calibrated(ingested, **options):
    work, root, _ = ingested
    out = run_stage_in(work, calibrate, {"figures": False, **options}, base=root, force=True)
    doc = json.loads((work.root / "calibrate" / "compatibility.json").read_text())
    flight = doc["flights"]["round"]
    return {e["name"]: e for e in flight["errors"] if e["estimated"]}, out.warnings, doc, flight


def test_flat_earth_turns_the_round_earth_into_sensor_errors_and_says_so(ingested):
    """Defaults: bias_az takes the gravity offset (about g0 - g = +0.040 m/s^2 at lat 5.7 deg,
    4,500 m; +0.0446 with the Coriolis terms), bias_q the transport rate (-V/R = -1.9e-5 rad/s
    flying north) and part of the earth rate (-2.7e-5 in all), bias_p the earth rate
    (Omega cos(lat) = 7.3e-5 rad/s along the roll axis). The stage warns for each, naming the
    option."""
    _, _, cols = ingested
    est, warnings, doc, flight = calibrated(ingested)
    g_offset = float(np.mean(G0 - normal_gravity(cols["lat"], cols["h"])))
    v_over_r = float(np.mean(cols["v_tas"])) / earth_radii(LAT0)[0]
    assert est["bias_az"]["value"] == pytest.approx(g_offset, rel=0.15)
    assert -2 * v_over_r < est["bias_q"]["value"] < -v_over_r      # with the earth rate's share as psi wanders
    assert est["bias_p"]["value"] == pytest.approx(OMEGA_EARTH * np.cos(LAT0), rel=0.05)
    for name, words in (("bias_az", ('gravity = "wgs84"', "gravity offset")),
                        ("bias_q", ("earth_rotation = true", "transport rate")),
                        ("bias_p", ("earth_rotation = true", "earth rate"))):
        hint = [w for w in warnings if w.startswith(f"flight round: {name} = ")]
        assert hint and all(word in hint[0] for word in words), (name, warnings)
        assert f"lat {np.rad2deg(np.mean(cols['lat'])):.1f} deg" in hint[0]
        assert "model error, not a sensor error" in hint[0]
    assert len(doc["model_error_hints"]) == len([w for w in warnings if "model error" in w])
    assert "earth" not in doc and flight["pass"]


def test_term_shifts_predict_the_flat_fit(ingested):
    """The first-order shifts that explain the warnings: their sum over the three terms is each
    estimated bias within 2 std_total, the gravity offset's share of bias_az is g0 - g and the
    transport rate's share of bias_q is -V/R, each to 5 %."""
    from tsid_cli.calibrate import compat
    from tsid_cli.calibrate.apply import Setup, fpr_data

    _, _, cols = ingested
    setup = Setup(channels={o: o for o in compat.OUTPUTS})
    data = fpr_data(cols, setup, 35.0, terms=earth.variants(cols, "standard", False))
    assert set(data.terms) == {"gravity offset", "earth rate", "transport rate"}
    res = compat.fit(data, compat.catalog(compat.OUTPUTS, set(compat.DEFAULT_FREE)))
    est = {e["name"]: e for e in res.errors() if e["estimated"]}
    for name in ("bias_az", "bias_q", "bias_p"):
        total = sum(v[name] for v in res.term_shifts.values())
        assert abs(est[name]["value"] - total) < 2 * est[name]["std_total"], (name, est[name], total)
    g_offset = float(np.mean(G0 - normal_gravity(cols["lat"], cols["h"])))
    assert res.term_shifts["gravity offset"]["bias_az"] == pytest.approx(g_offset, rel=0.05)
    v_over_r = float(np.mean(cols["v_tas"])) / earth_radii(LAT0)[0]
    assert res.term_shifts["transport rate"]["bias_q"] == pytest.approx(-v_over_r, rel=0.05)


@pytest.mark.slow
def test_gravity_and_rotation_options_make_the_biases_vanish(ingested):
    """gravity = "wgs84" and earth_rotation = true: the kinematics are those of the flight, every
    estimated bias is zero within 3 of its sigmas and nothing is warned; gravity alone removes
    the gravity offset and leaves the rotation's terms (0.004 m/s^2 of Coriolis in bias_az, the
    rates in bias_p, bias_q: still warned)."""
    est, warnings, doc, flight = calibrated(ingested, gravity="wgs84", earth_rotation=True)
    for name, e in est.items():
        if name.startswith("bias_"):
            assert abs(e["value"]) < 3 * e["std_total"], (name, e)
    assert abs(est["scale_alpha"]["value"] - 1) < 3 * est["scale_alpha"]["std_total"]
    assert not any("matches what the flat-earth model" in w for w in warnings), warnings
    assert doc["earth"] == {"gravity": "wgs84", "earth_rotation": True} and "model_error_hints" not in doc
    assert flight["residual_rms"]["alpha"] < 2 * NOISE["alpha"]
    est, warnings, _, _ = calibrated(ingested, gravity="wgs84")
    assert 0.002 < est["bias_az"]["value"] < 0.006      # the Coriolis terms (2 w_ie + w_en) x v are left
    assert not any('gravity = "wgs84"' in w for w in warnings)
    assert any("bias_q" in w and "earth_rotation = true" in w for w in warnings)


def test_round_earth_options_need_the_latitude(ingested, tmp_path):
    work, root, cols = ingested
    with pytest.raises(TsidError, match="flight x: earth_rotation = true needs the latitude channel 'lat'"):
        earth.environment({k: v for k, v in cols.items() if k != "lat"}, "standard", True, "x")
    bad = dict(cols, lat=np.full(cols["t"].size, 2.0))
    with pytest.raises(TsidError, match="'lat' must be a finite latitude"):
        earth.environment(bad, "wgs84", False, "x")
    with pytest.raises(TsidError, match="'gravity' must be one of standard, wgs84"):
        calibrate.options({"gravity": "round"})
