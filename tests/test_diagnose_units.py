"""The diagnose package's parts against known truths: the candidate library as data, screening
statistics under colored residuals, the equation residuals of an aircraft model along its own
trajectory (exact delays), candidate values from the data, Part 60 checks, windows and events,
and the model-file keys std / [identified]."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from tsid_cli.diagnose import equations as EQ
from tsid_cli.diagnose import part60 as P60
from tsid_cli.diagnose import screen as SC
from tsid_cli.diagnose import where as W
from tsid_cli.diagnose.build import Data, NotApplicable, build, drop, rise
from tsid_cli.diagnose.library import load_library, parse_library
from tsid_cli.errors import TsidError
from tsid_cli.model import model_from_text

AIRCRAFT = """
kind = "aircraft"
name = "small-test-aircraft"
signals = ["gear"]
[geometry]
S = 30.0
b = 15.0
c = 2.0
mrp = [0.1, 0.0, 0.0]
[constants]
l_H = 6.0
[mass]
mass = 5000.0
xcg = 0.0
ixx = 2.0e4
iyy = 3.0e4
izz = 4.5e4
ixz = 1.0e3
[[engines]]
thrust = "thrust"
position = [1.0, 0.0, 0.2]
[parameters]
CL0 = 0.3
CLa = 5.0
CD0 = 0.03
k = 0.05
Cm0 = 0.02
Cma = -0.9
Cmq = -15.0
Cmde = -1.2
Cm_lag = 0.4
tau = 0.15
dCD_gear = 0.02
[definitions]
alpha_late = "delay(alpha, tau)"
[aero]
axes = "wind"
[aero.CL]
basic = "CL0 + CLa * alpha"
[aero.CD]
basic = "CD0 + k * (CL0 + CLa * alpha)**2"
gear = "dCD_gear * gear"
[aero.CY]
beta = "-0.8 * beta"
[aero.Cl]
beta = "-0.08 * beta - 0.45 * p_hat"
[aero.Cm]
basic = "Cm0 + Cma * alpha + Cmq * q_hat + Cmde * de"
lag = "Cm_lag * (alpha_late - alpha)"
[aero.Cn]
beta = "0.09 * beta - 0.15 * r_hat"
[outputs]
v_tas = "V"
alpha = "alpha"
beta = "beta"
p = "p"
q = "q"
r = "r"
phi = "phi"
theta = "theta"
psi = "psi"
h = "h"
ax_cg = "ax_cg"
ay_cg = "ay_cg"
az_cg = "az_cg"
pdot = "pdot"
qdot = "qdot"
rdot = "rdot"
"""


# -- library ------------------------------------------------------------------------------------
def test_shipped_library_covers_the_issue_minimum():
    lib = load_library()
    for name in ("speedbrake", "speedbrake_lag", "gear", "ramp", "load_drop", "delay_de", "sensor_alpha",
                 "mach_lift_slope", "flap_stability", "alpha_nonlinear"):
        assert name in lib
    assert lib["speedbrake_lag"].values["l_H"] == ("constant", "l_H", "")
    assert lib["gear"].signals == ["gear"]


def test_user_file_adds_and_replaces(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('[candidates.gear]\ndescription = "mine"\nsignals = ["gear"]\nparameters = { d = 0.0 }\n'
                 'terms = { CD = { g = "d * gear" } }\n[candidates.flap_drag]\nsignals = ["flap"]\n'
                 'parameters = { d = 0.0 }\nterms = { CD = { f = "d * flap" } }\n', encoding="utf-8")
    lib = load_library(f)
    assert lib["gear"].description == "mine" and "flap_drag" in lib and "speedbrake" in lib


@pytest.mark.parametrize("text, message", [
    ("[candidates.x]\nsignal = []\n", "[candidates.x] unknown key 'signal'"),
    ("[candidates.x]\nvalues = { a = \"median(v)\" }\nterms = { CD = { t = \"a\" } }\n", "values.a"),
    ("[candidates.x]\nparameters = { d = { value = \"l / V\" } }\nterms = { CD = { t = \"d\" } }\n",
     "parameters.d.value: 'V' is not one of the candidate's values"),
    ("[candidates.x]\nterms = { \"CD||CX\" = { t = \"1\" } }\n", "target 'CD||CX'"),
    ("[candidates.x]\nterms = { CD = { t = \"a.b\" } }\n", "attribute access"),
    ("[candidates.x]\ndescription = \"nothing\"\n", "adds nothing"),
])
def test_library_errors_name_the_file_candidate_and_key(text, message):
    with pytest.raises(TsidError) as err:
        parse_library(text, "mine.toml")
    assert str(err.value).startswith("mine.toml:") and message in str(err.value)


# -- screening under colored residuals --------------------------------------------------------------
def ar1(rng, n, rho, size):
    e = rng.normal(0, 1, (size, n))
    x = np.zeros_like(e)
    for k in range(1, n):
        x[:, k] = rho * x[:, k - 1] + e[:, k]
    return x


def test_colored_screening_holds_its_level_where_plain_t_values_false_alarm():
    rng = np.random.default_rng(11)
    trials, n = 60, 1500
    resid = ar1(rng, n, 0.98, trials)            # a model's own slow error
    signal = ar1(rng, n, 0.995, trials)          # a slowly varying signal it does not depend on
    plain, colored = 0, 0
    for i in range(trials):
        sc = SC.regress(resid[i][None, :, None], signal[i][None, :, None, None], np.ones((1, n), bool))
        plain += sc.t_plain > 3.29               # two-sided 0.001
        colored += sc.p_value < 0.001
    assert plain / trials > 0.4
    assert colored / trials <= 0.1


def test_screening_recovers_a_coefficient_in_white_noise():
    rng = np.random.default_rng(3)
    n = 4000
    x = np.sin(np.linspace(0, 30, n))[None, :, None, None]
    r = 0.02 * x[..., 0] + 0.01 * rng.normal(size=(1, n, 1)) + 0.5
    sc = SC.regress(r, x, np.ones((1, n), bool))
    assert abs(sc.value[0] - 0.02) < 3 * sc.std_colored[0]
    assert sc.std_colored[0] == pytest.approx(sc.std_plain[0], rel=0.3)
    assert sc.p_value < 1e-12


# -- equation residuals of an aircraft along its own trajectory ------------------------------------
@pytest.fixture(scope="module")
def flown():
    model = model_from_text(AIRCRAFT, "small.toml")
    t = np.arange(0, 12.0, 0.02)
    de = -0.02 + 0.02 * ((t > 2) & (t < 3)) - 0.02 * ((t > 3) & (t < 4))
    seg = {"t": t, "de": de, "thrust": np.full_like(t, 9000.0), "gear": np.ones_like(t), "v_tas": np.full_like(t, 70),
           "alpha": np.full_like(t, 0.05), "beta": np.full_like(t, 0.01), "p": 0 * t, "q": 0 * t, "r": 0 * t,
           "phi": np.full_like(t, 0.02), "theta": np.full_like(t, 0.05), "psi": 0 * t, "h": np.full_like(t, 1000.0)}
    data = model.prepare([seg])
    res = model.simulate(model.theta0, data)
    y = res.y[0, 0]
    meas = dict(seg)
    meas.update({o: y[:, k] for k, o in enumerate(model.outputs)})
    return model, [meas], res.x[0]


def test_equations_vanish_along_the_models_own_trajectory_with_exact_delays(flown):
    model, segs, x = flown
    data = model.prepare(segs)
    states = EQ.trajectory(model, data, segs, x)
    eq = EQ.equations(model, model.theta0, data, segs, states)
    assert np.abs(eq.residual).max() < 1e-6
    named, delays = EQ.named_delays(model)
    assert [d[1:] for d in delays] == [("alpha", "tau")]
    # with the delay taken steady (its value now) the moment residual is not zero
    exo = {n: data.E[0][:, j] for j, n in enumerate(model.exo)}
    point = named.evaluate(model.theta0, states[0], {**exo, "dly0": segs[0]["alpha"]}, t=data.t[0])
    cm = EQ.to_coefficients(EQ.measured_part(model, data, segs)[2][0] - EQ.model_part(
        named, point, np.arange(data.N), (1, data.N), ["ax_cg", "ay_cg", "az_cg", "pdot", "qdot", "rdot"])[0],
        {k: v[0] for k, v in eq.scale.items()})[:, 4]
    assert np.abs(cm).max() > 1e-3


def test_a_withheld_increment_shows_in_its_coefficient_and_the_candidate_recovers_it(flown):
    model, segs, x = flown
    base = model.with_values({"dCD_gear": 0.0})
    data = base.prepare(segs)
    states = EQ.trajectory(base, data, segs, x)
    eq = EQ.equations(base, base.theta0, data, segs, states)
    cd = eq.residual[0, :, eq.names.index("CD")]
    assert cd == pytest.approx(0.02, abs=1e-6)
    assert np.abs(eq.residual[0, :, eq.names.index("CL")]).max() < 1e-6
    cand = parse_library('[candidates.g]\nsignals = ["gear"]\nparameters = { d = 0.0 }\n'
                         'terms = { CD = { g = "d * gear" } }\n', "t.toml")["g"]
    b = build(cand, base, Data(segs, ["f"], {"f": segs[0]}, 0.02))
    X = EQ.regressors(b.model, b.model.theta0, [b.model.param_names.index("g_d")], np.array([1e-4]), data, segs,
                      states, eq.scale)
    # the constant is the screening's own intercept: gear must vary for the increment to be told from it
    sc = SC.regress(eq.residual, X, data.mask)
    assert sc.df == 1 and np.isfinite(sc.value[0])


def test_inflation_against_the_ungated_regressor():
    rng = np.random.default_rng(3)
    mask = np.ones((2, 200), bool)
    beta = rng.normal(0, 0.02, (2, 200, 1))
    res = rng.normal(0, 1, (2, 200, 1))
    gear = np.array([1.0, 0.0])[:, None, None]
    assert SC.inflation(res, gear * beta, beta, mask) == pytest.approx(2.0, rel=0.1)    # half the excitation is gear up
    assert SC.inflation(res, gear * beta, beta * gear, mask) == np.inf
    assert SC.inflation(res, gear * np.ones_like(beta), np.ones_like(beta), mask) == pytest.approx(1.0)
    assert SC.inflation(res, gear * beta, 0 * beta, mask) == 1.0


@pytest.mark.parametrize("beta_when_up, held", [(False, ["g_d"]), (True, [])])
def test_an_increment_flown_at_one_setting_where_its_term_is_excited_is_held(flown, beta_when_up, held):
    from types import SimpleNamespace

    from tsid_cli.diagnose.search import confounded

    model, segs, x = flown
    t = segs[0]["t"]
    down = {**segs[0], "beta": 0.01 + 0.03 * np.sin(1.3 * t)}
    up = {**segs[0], "gear": np.zeros_like(t), "beta": 0.01 + (0.03 * np.sin(0.9 * t) if beta_when_up else 0 * t)}
    two = [down, up]
    cand = parse_library('[candidates.g]\nsignals = ["gear"]\nparameters = { d = 0.0, c = 0.0 }\n'
                         'terms = { Cn = { g = "d * gear * beta" }, CD = { h = "c * gear" } }\n', "t.toml")["g"]
    b = build(cand, model, Data(two, ["dn", "up"], {"dn": down, "up": up}, 0.02))
    data = b.model.prepare(two)
    states = EQ.trajectory(b.model, data, two, np.stack([x, x]))
    eq = EQ.equations(b.model, b.model.theta0, data, two, states)
    cols = [b.model.param_names.index(n) for n in b.free]

    def regress_on(p, s):
        return EQ.regressors(b.model, b.model.theta0, cols, np.full(len(cols), 1e-4), p, s, states, eq.scale)

    current = SimpleNamespace(names=["dn.01", "up.01"], data=SimpleNamespace(dt=0.02))
    bad = confounded(b, two, current, eq.residual, regress_on(data, two), data.mask, regress_on)
    assert sorted(bad) == held and all(v > 10 for v in bad.values())


# -- candidate values -------------------------------------------------------------------------------
def test_event_times_and_drops_from_the_data():
    t = np.arange(0, 10, 0.1)
    rel = (t >= 4.0).astype(float)
    assert rise(t, rel) == pytest.approx(3.95)
    assert rise(t, 0 * t) == pytest.approx(t[-1] + 1.0)
    mass = 40000 - 4000 * (t >= 6.0)
    assert drop(t, mass, (t >= 6.0).astype(float)) == pytest.approx(4000.0)


def test_a_candidate_missing_a_model_constant_is_not_applicable(flown):
    model, segs, _ = flown
    with pytest.raises(NotApplicable, match="needs the model constant 'x_load0'"):
        build(load_library()["load_drop"], model, Data(segs, ["f"], {"f": {**segs[0], "load_release": 0 * segs[0]["t"],
                                                                           "load_exit": 0 * segs[0]["t"],
                                                                           "mass": 0 * segs[0]["t"] + 5000}}, 0.02))
    b = build(load_library()["speedbrake_lag"], model, Data(segs, ["f"], {"f": segs[0]}, 0.02))
    v = float(np.mean(segs[0]["v_tas"]))
    tau = b.model.parameters[b.model.param_names.index("speedbrake_lag_tau")]
    assert tau.value == pytest.approx(6.0 / v) and tau.upper == pytest.approx(18.0 / v)


# -- Part 60 --------------------------------------------------------------------------------------
def test_damped_oscillation_period_and_time_to_half():
    t = np.arange(0, 25, 0.02)
    x = 0.3 + 0.01 * t + np.exp(-0.15 * t) * np.cos(1.2 * t + 0.4)
    period, half = P60.damped(t, x + np.random.default_rng(1).normal(0, 0.01, len(t)))
    assert period == pytest.approx(2 * math.pi / 1.2, rel=0.01)
    assert half == pytest.approx(math.log(2) / 0.15, rel=0.03)
    assert P60.damped(t[:200], x[:200]) is None       # shorter than a period


def stub_run(flight: dict, model: dict, outputs: list[str]):
    n = len(flight["t"])
    y = np.stack([model[o] for o in outputs], axis=-1)[None]
    return SimpleNamespace(segments=[flight], data=SimpleNamespace(mask=np.ones((1, n), bool), t=flight["t"][None]),
                           model=SimpleNamespace(outputs=outputs, states=[]), y=y, x=np.zeros((1, n, 0)))


def test_part60_trace_tolerances_and_alternatives():
    tests = P60.load_tests()
    t = np.arange(0, 10, 0.02)
    theta = 0.05 * np.sin(t)
    flight = {"t": t, "theta": theta, "q": 0.05 * np.cos(t), "az_cg": -9.80665 + 0 * t}
    near = {"theta": theta + np.radians(1.0), "q": 0.05 * np.cos(t) + np.radians(3.0), "az_cg": -9.80665 + 0.5 + 0 * t}
    res = P60.check(stub_run(flight, near, ["theta", "q", "az_cg"]), 0, tests["short_period"])
    rows = {c["quantity"]: c for c in res["checks"]}
    assert rows["theta"]["pass"] and not rows["q"]["pass"]          # pitch within 1.5 deg: the group passes
    assert rows["nz"]["error"] == pytest.approx(0.5 / 9.80665) and rows["nz"]["pass"]
    assert res["pass"] is True
    far = dict(near, theta=theta + np.radians(2.0))
    assert P60.check(stub_run(flight, far, ["theta", "q", "az_cg"]), 0, tests["short_period"])["pass"] is False
    sb = P60.check(stub_run(flight, near, ["theta", "q", "az_cg"]), 0, tests["speedbrake_change"])
    assert sb["pass"] is None                                        # no airspeed, no altitude: not evaluable


# -- where --------------------------------------------------------------------------------------
def test_windows_and_events_find_a_step_and_its_configuration_change():
    t = np.arange(0, 30, 0.02)
    dsb = 0.4 * ((t > 10) & (t < 18))
    rng = np.random.default_rng(5)
    resid = 0.001 * rng.normal(size=t.size) + 0.02 * dsb
    evts = W.events({"f": {"t": t, "dsb": dsb}}, 0.02)
    assert [(e["channel"], round(e["t"]), e["after"]) for e in evts] == [("dsb", 10, 0.4), ("dsb", 18, 0.0)]
    wins = W.windows(resid[None, :, None], ["CD"], ["1"], t[None], np.ones((1, t.size), bool), ["f.01"], ["f"],
                     [{"kind": "speed_brake", "t_input0": 10.0, "t_input1": 18.0}], evts, 0.02, 4.0, 0.5, 0.5, 1.0)
    assert len(wins) == 1
    w = wins[0]
    assert abs(w["t0"] - 10) < 0.5 and abs(w["t1"] - 18) < 0.5 and w["phase"] == "input" and len(w["events"]) == 2


# -- model files: std and [identified] -----------------------------------------------------------
def test_identified_values_round_trip_and_bad_keys_are_refused(flown):
    model, _, _ = flown
    ident = {"stage": "point-identify", "fit": "sp", "std": "std_corrected", "range": {"alpha": [0, 0.1]}}
    m = model.with_values({"Cma": -0.95}, {"Cma": 0.01}, ident)
    again = model_from_text(m.spec.source, "again.toml")
    p = again.parameters[again.param_names.index("Cma")]
    assert p.value == -0.95 and p.std == 0.01 and again.spec.identified["fit"] == "sp"
    assert again.theta0.tolist() == m.theta0.tolist()
    with pytest.raises(TsidError, match="std must be"):
        model_from_text(AIRCRAFT.replace("Cmq = -15.0", "Cmq = { value = -15.0, std = -1 }"), "x.toml")
    with pytest.raises(TsidError, match=r"\[identified.range\] alpha"):
        model_from_text(AIRCRAFT + '\n[identified]\nrange = { alpha = [1] }\n', "x.toml")
    ext = model.with_terms({"mass.xcg": {"dx": "0.1 * gear"}, "mass.zcg": {"dz": "0.0"}})
    assert 'xcg = "(0.0) + dx"' in ext.spec.source and 'zcg = "(0.0) + dz"' in ext.spec.source


# -- the stage's settings and its default split ----------------------------------------------------
@pytest.mark.parametrize("table, message", [
    ({"model": "m.toml", "alhpa": 0.01}, "unknown key 'alhpa'"),
    ({"model": "m.toml", "alpha": 2.0}, "'alpha'"),
    ({"model": "m.toml", "max_steps": 0}, "'max_steps'"),
    ({}, "'model'"),
])
def test_stage_settings_are_checked(tmp_path, table, message):
    from tsid_cli import stages

    (tmp_path / "m.toml").write_text(AIRCRAFT, encoding="utf-8")
    with pytest.raises(TsidError, match=message):
        stages.check("diagnose", table, "[diagnose]", tmp_path)


def test_default_holdout_is_every_other_segment_of_each_kind():
    import pandas as pd

    from tsid_cli.stages.diagnose import split

    table = pd.DataFrame({"flight": ["dn", "dn", "dn", "up", "up", "up"], "t0": [0.0, 10, 20, 0, 10, 20],
                          "kind": ["trim", "elevator_3211", "rudder_doublet"] * 2, "segment": list("abcdef")})
    flags = split(table, None)
    # each kind has one segment in each set, and each set holds segments of both flights
    for kind in set(table["kind"]):
        assert sorted(flags[table["kind"] == kind]) == [False, True]
    for flight in ("dn", "up"):
        assert sorted(set(flags[table["flight"] == flight])) == [False, True]
    assert not split(table, "none").any()
    assert split(table, "flight == 'up'").tolist() == [False, False, False, True, True, True]


def test_default_holdout_keeps_both_configurations_of_a_kind_together():
    import pandas as pd

    from tsid_cli.stages.diagnose import configurations, split

    t = np.arange(0, 10, 0.02)
    kinds = ["elevator_3211", "bank_to_bank", "bank_to_bank", "rudder_doublet"]
    table = pd.DataFrame({"flight": ["dn"] * 4 + ["up"] * 4, "t0": [0.0, 10, 20, 30] * 2, "kind": kinds * 2,
                          "segment": list("abcdefgh")})
    rng = np.random.default_rng(1)
    segs = [{"t": t, "gear": np.full_like(t, g) + rng.normal(0, 1e-3, len(t))} for g in [1.0] * 4 + [0.0] * 4]
    settings = configurations(segs, 0.02)
    assert settings[0] == (("gear", 1.0),) and settings[4] == (("gear", 0.0),)
    flags = split(table, None, settings)
    fit = table[~flags]
    # the kind flown twice per setting is split within each setting; a kind flown once per
    # setting goes whole to one set, so no fitted kind is seen at one gear setting only
    for kind, rows in fit.groupby("kind"):
        assert set(rows["flight"]) == {"dn", "up"}, kind
    assert sorted(flags[table["kind"] == "bank_to_bank"]) == [False, False, True, True]
    assert set(table[flags]["kind"]) == {"bank_to_bank", "rudder_doublet"}
    # a switch that moves within a segment is one setting ("varies"), whatever its level
    moving = {"t": t, "dsb": np.where((t > 3) & (t < 6), 0.4, 0.0)}
    assert configurations([moving, {**moving, "dsb": 2.5 * moving["dsb"]}], 0.02) == [(("dsb", "varies"),)] * 2


def test_significant_candidates_are_ranked_on_one_kappa():
    # the issue's flap-30 case: increments with the larger corrected LR (their own kappa is 3x
    # the lag's) against the lag that fits better with fewer parameters
    from tsid_cli.diagnose.search import Tested, ranked

    step = Tested("speedbrake", 1, "significant", evidence={"lr": 25355.0, "kappa": 0.0277, "df": 3})
    lag = Tested("speedbrake_lag", 1, "significant", evidence={"lr": 27108.0, "kappa": 0.0098, "df": 1})
    assert -0.0277 * 25355 + 6 < -0.0098 * 27108 + 2          # each on its own kappa: the step wins
    best = ranked([(step, None, None), (lag, None, None)])
    assert best[0] is lag
    assert step.evidence["aic_ranked"] == pytest.approx(-np.median([0.0277, 0.0098]) * 25355 + 6)
    assert ranked([]) is None
