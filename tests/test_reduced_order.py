"""The reduced-order aircraft form (options.integrate) against the full 6-DoF form, includes, and
reference values bound per segment ([references]).

Known truth: the full form's own simulation. With every motion variable integrated the reduced
form is the same rigid-body model in wind-axes variables (no wind); with a subset integrated and
the others fed from the full form's recorded motion, its state derivatives at any sample equal the
full form's exactly, and its simulation follows the full one up to the linear interpolation of the
held channels between samples; lift and drag taken from the recorded specific force ([aero]
measured) give the same side-force equation; its level-flight trim is the full form's.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from test_aircraft import AIRCRAFT

from tsid_cli.errors import TsidError
from tsid_cli.model import TRIM_ROW, load_model, model_files, model_from_text

FULL = AIRCRAFT.format(position="false")
ALL = ["V", "alpha", "beta", "p", "q", "r", "phi", "theta", "psi", "h"]
HELD = ("v_tas", "alpha", "beta", "p", "q", "r", "phi", "theta", "psi", "h", "ax_cg", "ay_cg", "az_cg", "qbar",
        "rho", "mach")


def reduced(integ: list[str], options: str = "", aero: str = "", drop: tuple[str, ...] = ()) -> str:
    text = FULL.replace("[options]\nposition = false",
                        "[options]\nintegrate = [" + ", ".join(f'"{v}"' for v in integ) + "]\n" + options)
    text = text.replace('[aero]\naxes = "wind"\n', '[aero]\naxes = "wind"\n' + aero)
    for coef in drop:
        start = text.index(f"[aero.{coef}]")
        end = text.index("[aero.", start + 1)
        text = text[:start] + text[end:]
    return text


@pytest.fixture(scope="module")
def flown():
    """The full form flown through an elevator, aileron and rudder input from trim: the model, its
    result, and the record of every motion variable, specific force and air-data value."""
    full = model_from_text(FULL, "full.toml")
    tr = full.trim({"h": 2400.0, "v_tas": 80.0})
    seg = tr.segment(6.0, 0.01)
    t = seg["t"]
    seg["de"] = seg["de"] + 0.03 * np.sin(1.5 * (t - 1)) * (t > 1)
    seg["da"] = 0.15 * np.sin(0.9 * (t - 2)) * (t > 2)
    seg["dr"] = 0.03 * np.sin(0.6 * (t - 3)) * (t > 3)
    res = full.simulate(full.theta0, full.prepare([seg]))
    x, d = res.x[0, 0], res.definitions
    rec = dict(seg)
    for k in ("p", "q", "r", "phi", "theta", "psi", "h"):
        rec[k] = x[:, full.states.index(k)]
    for k, v in (("v_tas", "V"), ("alpha", "alpha"), ("beta", "beta"), ("ax_cg", "ax_cg"), ("ay_cg", "ay_cg"),
                 ("az_cg", "az_cg"), ("qbar", "qbar"), ("rho", "rho"), ("mach", "mach")):
        rec[k] = d[v][0, 0]
    return full, res, rec


def outputs(model, res) -> dict[str, np.ndarray]:
    return dict(zip(model.outputs, res.y[0, 0].T, strict=True))


def test_every_motion_variable_integrated_is_the_full_form(flown):
    full, res, rec = flown
    m = model_from_text(reduced(ALL), "red.toml")
    assert m.states == ALL and m.kind == "aircraft"
    seg = {k: rec[k] for k in ("t", "de", "da", "dr", "thrust", *HELD)}
    got, ref = outputs(m, m.simulate(m.theta0, m.prepare([seg]))), outputs(full, res)
    for k in ref:
        assert np.abs(got[k] - ref[k]).max() < 1e-9 * max(1.0, np.abs(ref[k]).max()), k


def test_held_variables_give_the_full_forms_derivatives_and_trajectory(flown):
    full, res, rec = flown
    m = model_from_text(reduced(["alpha", "q"]), "red.toml")
    assert m.states == ["alpha", "q"]
    assert set(m.exo) == {"de", "da", "dr", "thrust", "v_tas", "beta", "p", "r", "phi", "theta", "h"}
    for k in (0, 150, 320, 599):
        pt = m.evaluate(m.theta0, {"alpha": rec["alpha"][k], "q": rec["q"][k]}, {n: rec[n][k] for n in m.exo})
        w = res.x[0, 0, k]
        fp = full.evaluate(full.theta0, w, {n: rec[n][k] for n in full.exo})
        assert pt["alpha_dot"][0] == pytest.approx(fp["alpha_dot"][0], abs=1e-13)
        assert pt["qdot"][0] == pytest.approx(fp["qdot"][0], abs=1e-13)
        for n in ("CL", "CD", "Cm", "az_cg", "udot", "wdot", "pdot", "rdot"):
            assert pt[n][0] == pytest.approx(fp[n][0], abs=1e-11), n
    got = outputs(m, m.simulate(m.theta0, m.prepare([rec])))
    assert np.abs(got["alpha"] - rec["alpha"]).max() < 2e-7
    assert np.abs(got["q"] - rec["q"]).max() < 2e-7


def test_lift_and_drag_from_the_accelerometers(flown):
    """The lateral form: beta, p, r, phi integrated, no lift or drag model ([aero] measured): the
    side-force equation takes the stability-axis specific force from ax_cg, az_cg."""
    full, res, rec = flown
    m = model_from_text(reduced(["beta", "p", "r", "phi"], 'air_data = "measured"\n', 'measured = ["CL", "CD"]\n',
                                drop=("CL", "CD")), "lat.toml")
    assert {"ax_cg", "az_cg", "qbar", "alpha", "q", "theta", "v_tas"} <= set(m.exo) and "h" not in m.exo
    assert m.terms["CL"] == [] and m.terms["CD"] == []
    for k in (100, 400):
        pt = m.evaluate(m.theta0, {s: rec[s][k] for s in m.states}, {n: rec[n][k] for n in m.exo})
        fp = full.evaluate(full.theta0, res.x[0, 0, k], {n: rec[n][k] for n in full.exo})
        for n in ("pdot", "rdot", "CL", "CD", "Cl", "Cn", "ay_cg"):
            assert pt[n][0] == pytest.approx(fp[n][0], rel=1e-10, abs=1e-13), n
        vdot = fp["vdot"][0]
        V, beta = rec["v_tas"][k], rec["beta"][k]
        u, v, w = res.x[0, 0, k, :3]
        Vdot = (u * fp["udot"][0] + v * vdot + w * fp["wdot"][0]) / V
        assert pt["beta_dot"][0] == pytest.approx((vdot * V - v * Vdot) / (V * V * np.cos(beta)), abs=1e-12)
        terms = pt.terms("Cl")
        assert sum(terms.values())[0] == pytest.approx(pt["Cl"][0], abs=1e-15)
    got = m.simulate(m.theta0, m.prepare([rec])).x[0, 0]
    for j, s in enumerate(m.states):
        assert np.abs(got[:, j] - rec[s]).max() < 1e-6, s


def test_measured_overrides_and_measured_air_data(flown):
    _, _, rec = flown
    text = reduced(["alpha", "q"], 'air_data = "measured"\n') + '\n[measured]\ntheta = "theta + d_theta"\n'
    text = text.replace("[parameters]\n", "[parameters]\nd_theta = 0.0\n")
    m = model_from_text(text, "m.toml")
    k = 200
    exo = {n: rec[n][k] for n in m.exo}
    th = m.theta0.copy()
    th[m.param_names.index("d_theta")] = 0.01
    pt = m.evaluate(th, {"alpha": rec["alpha"][k], "q": rec["q"][k]}, exo)
    assert pt["theta"][0] == pytest.approx(rec["theta"][k] + 0.01, abs=1e-15)
    assert pt["qbar"][0] == rec["qbar"][k] and "h" not in m.exo
    v = model_from_text(reduced(["V", "alpha", "q"], 'air_data = "measured"\n'), "v.toml")
    assert v.spec.estimation["measured"] == {"V": "v_tas"}          # the equation-error start's channel
    pt = v.evaluate(v.theta0, {"V": 70.0, "alpha": rec["alpha"][k], "q": rec["q"][k]}, {n: rec[n][k] for n in v.exo})
    assert pt["qbar"][0] == pytest.approx(0.5 * rec["rho"][k] * 70.0**2, rel=1e-14)


def test_reduced_trim_is_the_full_forms(flown):
    full = flown[0]
    ref = full.trim({"h": 2400.0, "v_tas": 80.0})
    for integ, cond in ((["V", "alpha", "q", "theta"], {}), (["alpha", "q"], {"thrust": ref.thrust})):
        m = model_from_text(reduced(integ), "red.toml")
        tr = m.trim({"h": 2400.0, "v_tas": 80.0, **cond})
        assert tr.alpha == pytest.approx(ref.alpha, abs=1e-12)
        assert tr.elevator == pytest.approx(ref.elevator, abs=1e-12)
        assert tr.thrust == pytest.approx(ref.thrust, rel=1e-9)
        res = m.simulate(m.theta0, m.prepare([tr.segment(2.0, 0.02)]))
        assert np.abs(res.x[0, 0] - res.x[0, 0, 0]).max() < 1e-12
    with pytest.raises(TsidError, match="trim needs a model that integrates alpha and q"):
        model_from_text(reduced(["beta", "p", "r", "phi"]), "lat.toml").trim({"h": 2400.0, "v_tas": 80.0})


def test_with_terms_on_the_reduced_form(flown):
    _, _, rec = flown
    m = model_from_text(reduced(["alpha", "q"]), "red.toml")
    new = m.with_terms({"Cm": {"extra": "dCm * 1"}}, {"dCm": 0.01}, candidate="offset")
    back = pickle.loads(pickle.dumps(new))
    k = 50
    st, exo = {"alpha": rec["alpha"][k], "q": rec["q"][k]}, {n: rec[n][k] for n in m.exo}
    a, b = m.evaluate(m.theta0, st, exo), back.evaluate(back.theta0, st, exo)
    assert b["Cm"][0] - a["Cm"][0] == pytest.approx(0.01, abs=1e-15) and b["Cm.extra"][0] == 0.01
    assert back.terms["Cm"][-1] == "extra" and back.states == ["alpha", "q"]


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace('integrate = ["alpha", "q"]', 'integrate = ["alpha", "w"]'), "'w' is not a motion variable"),
    (lambda t: t.replace('integrate = ["alpha", "q"]', 'integrate = ["alpha", "alpha"]'), "listed twice"),
    (lambda t: t.replace("[aero.CL]", "[aero.CLx]"), "unknown coefficient 'CLx'"),
    (lambda t: t.replace('[aero]\naxes = "wind"\n', '[aero]\naxes = "wind"\nmeasured = ["CL"]\n'),
     "CL: listed in [aero] measured"),
    (lambda t: t + '\n[measured]\nalpha = "alpha"\n', "[measured] alpha: not a measured input"),
    (lambda t: t + '\n[measured]\nbeta = "tail"\n[definitions]\ntail = "q"\n', "'tail' is not a channel"),
    (lambda t: t + '\n[wind]\nnorth = "3"\n', "[wind] needs the full 6-DoF form"),
    (lambda t: t.replace('inputs = ["de", "da", "dr", "thrust"]', 'inputs = ["de", "da", "dr", "thrust", "theta"]'),
     "name 'theta' is already defined"),
    (lambda t: t.replace('inputs = ["de", "da", "dr", "thrust"]', 'inputs = ["de", "da", "dr", "thrust", "v_tas"]'),
     "[inputs] v_tas: the reduced-order form reads the channel 'v_tas' for V"),
    (lambda t: t.replace("integrate = [\"alpha\", \"q\"]", "integrate = [\"alpha\", \"q\"]\nposition = true"),
     "position = true needs the full 6-DoF form"),
])
def test_reduced_form_errors(edit, message):
    with pytest.raises(TsidError, match=None) as err:
        model_from_text(edit(reduced(["alpha", "q"])), "red.toml")
    assert message in str(err.value)


def test_an_integrated_variable_needs_its_coefficients():
    with pytest.raises(TsidError, match="the equation of 'alpha' needs CL; give \\[aero.CL\\] terms or list it in"):
        model_from_text(reduced(["alpha", "q"], drop=("CL",)), "red.toml")
    with pytest.raises(TsidError, match="the equation of 'q' needs Cm; give \\[aero.Cm\\] terms$"):
        model_from_text(reduced(["alpha", "q"], drop=("Cm",)), "red.toml")
    with pytest.raises(TsidError, match="air_data: only the reduced-order form"):
        model_from_text(FULL.replace("position = false", 'air_data = "measured"'), "full.toml")


# -- include --------------------------------------------------------------------------------
GEOMETRY = """
description = "an aircraft"
[geometry]
S = 160.0
b = 40.0
c = 4.2
[constants]
m_ref = 40000.0
[mass]
mass = "m_ref"
ixx = 1.3e6
iyy = 2.2e6
izz = 3.3e6
"""


def including(tmp_path, head: str = 'include = ["plane.toml"]', extra: str = "") -> str:
    text = FULL
    for table in ("geometry", "mass"):
        start = text.index(f"[{table}]")
        end = text.index("\n[", start + 1)
        text = text[:start] + text[end + 1:]
    (tmp_path / "plane.toml").write_text(GEOMETRY)
    return head + "\n" + text + extra


def test_an_include_merges_geometry_mass_and_constants(tmp_path):
    (tmp_path / "m.toml").write_text(including(tmp_path))
    m = load_model(tmp_path / "m.toml")
    assert m.spec.aircraft.S == 160.0 and m.spec.constants["m_ref"] == 40000.0
    assert m.spec.includes == [str(tmp_path / "plane.toml")]
    assert model_files(tmp_path / "m.toml") == [(tmp_path / "m.toml").resolve(), (tmp_path / "plane.toml").resolve()]
    tr = m.trim({"h": 2400.0, "v_tas": 80.0})
    assert tr.channels["thrust"] > 0
    again = pickle.loads(pickle.dumps(m))               # the merged file travels whole
    assert "include" not in again.spec.source and again.spec.aircraft.b == 40.0
    assert again.param_names == m.param_names


@pytest.mark.parametrize("extra, included, message", [
    ("\n[constants]\nm_ref = 1.0\n", GEOMETRY, "[constants] m_ref is defined both here and in"),
    ("", GEOMETRY.replace("ixx = 1.3e6", 'ixx = "1.3e6 * bad"'), "[mass] ixx (from"),
    ("", GEOMETRY + '\n[outputs]\nq = "q"\n', "'outputs' cannot be included"),
    ("", 'include = ["other.toml"]\n' + GEOMETRY, "an included file may not include others"),
    ("", GEOMETRY.replace("[geometry]", "[geometry]\nspan = 3"), "[geometry] unknown key 'span' (from"),
])
def test_include_errors_name_both_files(tmp_path, extra, included, message):
    text = including(tmp_path, extra=extra)
    (tmp_path / "plane.toml").write_text(included)
    (tmp_path / "m.toml").write_text(text)
    with pytest.raises(TsidError) as err:
        load_model(tmp_path / "m.toml")
    msg = str(err.value)
    assert message in msg and str(tmp_path / "m.toml") in msg and "plane.toml" in msg, msg


def test_a_missing_include_is_named(tmp_path):
    (tmp_path / "m.toml").write_text(including(tmp_path, head='include = ["gone.toml"]'))
    with pytest.raises(TsidError, match="include .*gone.toml.*included file not found"):
        load_model(tmp_path / "m.toml")


# -- references -----------------------------------------------------------------------------
LINEAR = """
kind = "state-space"
inputs = ["u"]
[references]
x_ref = "x_trim"
u_ref = { column = "u_trim", shared = true }
[states]
x = "a * (x - x_ref) + b * (u - u_ref)"
[outputs]
x = "x"
[parameters]
a = -2.0
b = 1.0
"""


def segment(n: int, x0: float, row: dict | None) -> dict:
    seg = {"t": 0.1 * np.arange(n), "u": np.linspace(0.0, 1.0, n), "x": np.full(n, x0)}
    if row is not None:
        seg[TRIM_ROW] = row
    return seg


def test_references_are_bound_per_segment_or_shared():
    m = model_from_text(LINEAR, "lin.toml")
    assert m.exo == ["u", "x_ref", "u_ref"] and m.inputs == ["u"]
    segs = [segment(30, 0.2, {"x_trim": 0.2, "u_trim": 0.1}), segment(20, -0.1, {"x_trim": -0.1, "u_trim": 0.5})]
    data = m.prepare(segs)
    assert np.all(data.E[0, :, 1] == 0.2) and np.all(data.E[1, :, 1] == -0.1)
    assert np.all(data.E[:, :, 2] == pytest.approx(0.3))
    res = m.simulate(m.theta0, data)
    assert res.linear                                        # references are data: the fast path holds
    m.system.linear_fast_path = False
    slow = m.simulate(m.theta0, data)
    np.testing.assert_allclose(res.y[0, :, :20], slow.y[0, :, :20], atol=1e-12)
    for s, (xr, ur) in enumerate(((0.2, 0.3), (-0.1, 0.3))):      # the same model with the values written in
        head, tail = LINEAR.split("[states]")
        fixed = model_from_text(f"{head.split('[references]')[0]}[constants]\nx_ref = {xr}\nu_ref = {ur}\n"
                                f"[states]{tail}", "fixed.toml")
        one = fixed.simulate(fixed.theta0, fixed.prepare([{k: v for k, v in segs[s].items() if k != TRIM_ROW}]))
        n = len(segs[s]["t"])
        np.testing.assert_allclose(res.y[0, s, :n], one.y[0, 0], rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("row, message", [
    (None, "no row in the trim stage's segment table (segments given by hand?)"),
    ({"x_trim": 0.1}, "has no column 'u_trim'"),
    ({"x_trim": float("nan"), "u_trim": 0.0}, "column 'x_trim' is nan for this segment"),
])
def test_a_segment_without_its_trim_row_is_named(row, message):
    m = model_from_text(LINEAR, "lin.toml")
    with pytest.raises(TsidError) as err:
        m.prepare([segment(10, 0.0, {"x_trim": 0.0, "u_trim": 0.0}), segment(10, 0.0, row)], names=["a", "b@3-4"])
    msg = str(err.value)
    assert msg.startswith("b@3-4: lin.toml: [references]") and message in msg, msg


def test_a_dataframe_segment_carries_its_row_in_attrs():
    import pandas as pd

    m = model_from_text(LINEAR, "lin.toml")
    df = pd.DataFrame({k: v for k, v in segment(10, 0.0, None).items()})
    df.attrs[TRIM_ROW] = {"x_trim": 0.5, "u_trim": 0.25}
    assert m.prepare([df]).E[0, 0, 1:].tolist() == [0.5, 0.25]
