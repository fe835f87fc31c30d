"""The Transall point models in the reduced-order aircraft form, and reference values bound per
segment in the point-identify stage.

Known truth: the state-space equations the two files replaced (written out below as they were,
with the reference values that were constants then): on the truth trajectory of the campaign's
identification flight, with one parameter vector, the reduced-order files give the same outputs
to rounding (the short period with the lateral motion held at zero, as those equations had it).
The stage hands each segment of the trim table its row, so [references] read it; segments given
by hand have none, and the error names the segment and the column.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tsid_cli.errors import TsidError
from tsid_cli.model import TRIM_ROW, load_model, model_files, model_from_text
from tsid_cli.pipeline import load_pipeline, run_pipeline
from tsid_cli.stages import point_identify as stage
from tsid_cli.workspace import Workspace, run_stage

ROOT = Path(__file__).resolve().parents[1]
PIPE = ROOT / "pipelines" / "transall"
TRUTH = ROOT / "sample_logs" / "truth" / "sysid_h08_v190_f00_cg28.parquet"

SHORT_PERIOD = """
kind = "state-space"
inputs = ["de", "v_tas", "qbar", "phi", "theta", "mass"]
[constants]
g = 9.80665
S = 160.0
c = 4.15
m_ref = 40000.0
Iyy_ref = 1.70e6
de_ref = {de_ref}
h_s = 0.02
l_H = 14.5
[definitions]
de_c = "de + tau_u * (de - delay(de, h_s)) / h_s"
q_hat = "q * c / (2 * v_tas)"
lag = "delay(alpha, l_H / v_tas) - alpha"
CN = "CN0 + CN_alpha*alpha - c / l_H * Cm_dw * lag + CN_q*q_hat + CN_de*de_c"
Cm = "Cm0 + Cm_alpha*alpha + Cm_dw*lag + Cm_q*q_hat + Cm_de*de_c + Cm_dd*(de_c - de_ref)**2"
gravity = "g / v_tas * (cos(phi) * cos(theta) * cos(alpha) + sin(theta) * sin(alpha))"
Iyy = "Iyy_ref * mass / m_ref"
[states]
alpha = "q - qbar * S * CN / (mass * v_tas) + gravity"
q = "qbar * S * c * Cm / Iyy"
[outputs]
alpha = "alpha"
q = "q"
"""

LATERAL = """
kind = "state-space"
inputs = ["da", "dr", "sp_l", "sp_r", "qbar", "v_tas", "alpha", "theta", "q", "ax_cg", "az_cg", "mass"]
[constants]
g = 9.80665
S = 160.0
b = 40.0
m_ref = 40000.0
Ixx_ref = 1.10e6
Iyy_ref = 1.70e6
Izz_ref = 2.60e6
Ixz_ref = 0.06e6
alpha_ref = {alpha_ref}
h_s = 0.02
[definitions]
alpha_c = "alpha + d_alpha"
da_c = "delay(da, -tau_u)"
dr_c = "delay(dr, -tau_u)"
sp_l_c = "delay(sp_l, -tau_u)"
sp_r_c = "delay(sp_r, -tau_u)"
p_hat = "p * b / (2 * v_tas)"
r_hat = "r * b / (2 * v_tas)"
CY = "CY0 + CY_beta*beta + CY_p*p_hat + CY_r*r_hat + CY_dr*dr_c"
Cl_motion = "Cl0 + (Cl_beta + Cl_beta_alpha*(alpha_c - alpha_ref))*beta + Cl_p*p_hat + Cl_r*r_hat"
Cl = "Cl_motion + Cl_da*da_c + Cl_dr*dr_c + Cl_sp_l*sp_l_c + Cl_sp_r*sp_r_c"
Cn = "Cn0 + Cn_beta*beta + Cn_p*p_hat + Cn_r*r_hat + Cn_da*da_c + Cn_dr*dr_c + Cn_sp_l*sp_l_c + Cn_sp_r*sp_r_c"
ay_aero = "qbar * S * CY / mass"
A_y = "ay_aero + g * cos(theta) * sin(phi)"
A_x = "cos(alpha_c) * (ax_cg - g * sin(theta)) + sin(alpha_c) * (az_cg + g * cos(theta) * cos(phi))"
Ixx = "Ixx_ref * mass / m_ref"
Iyy = "Iyy_ref * mass / m_ref"
Izz = "Izz_ref * mass / m_ref"
Ixz = "Ixz_ref * mass / m_ref"
L = "qbar * S * b * Cl + (Iyy - Izz) * q * r + Ixz * p * q"
N = "qbar * S * b * Cn + (Ixx - Iyy) * p * q - Ixz * q * r"
det_I = "Ixx * Izz - Ixz**2"
[states]
beta = "p * sin(alpha_c) - r * cos(alpha_c) + (cos(beta) * A_y - sin(beta) * A_x) / v_tas"
p = "(Izz * L + Ixz * N) / det_I"
r = "(Ixz * L + Ixx * N) / det_I"
phi = "p + (q * sin(phi) + r * cos(phi)) * tan(theta)"
[outputs]
beta = "k_beta * beta"
p = "p"
r = "r"
phi = "phi"
ay_cg = "ay_aero"
"""

# a parameter vector near the fitted one, every nuisance term active
VALUES = {"CN0": 0.247, "CN_alpha": 5.7, "CN_q": 6.7, "CN_de": 0.37, "Cm0": 0.0035, "Cm_alpha": -1.22,
          "Cm_dw": 1.58, "Cm_q": -25.5, "Cm_de": -1.35, "Cm_dd": -1.7, "tau_u": 0.0104, "CY0": -2.8e-4,
          "CY_beta": -0.95, "CY_p": -0.1, "CY_r": 0.36, "CY_dr": 0.22, "Cl0": -1.8e-4, "Cl_beta": -0.097,
          "Cl_beta_alpha": -0.64, "Cl_p": -0.5, "Cl_r": 0.2, "Cl_da": -0.16, "Cl_dr": 0.018, "Cl_sp_l": -0.06,
          "Cl_sp_r": 0.06, "Cn0": 1.5e-4, "Cn_beta": 0.092, "Cn_p": -0.04, "Cn_r": -0.17, "Cn_da": 0.0099,
          "Cn_dr": -0.084, "Cn_sp_l": -0.01, "Cn_sp_r": 0.01, "k_beta": 0.999, "d_alpha": 0.001}


def replaced(template: str, model, **refs) -> tuple:
    """The state-space model the file replaced, with the file's parameters, and both theta."""
    params = "\n".join(f"{p.name} = {{ value = {p.value!r}, free = {str(p.free).lower()} }}" for p in model.parameters)
    old = model_from_text(template.format(**refs) + "[parameters]\n" + params + "\n", "replaced.toml")
    theta = np.array([VALUES.get(n, v) for n, v in zip(model.param_names, model.theta0, strict=True)])
    return old, theta


def window(t0: float, t1: float, row: dict) -> dict:
    tr = pd.read_parquet(TRUTH).astype(float)
    keep = (tr.t >= t0) & (tr.t <= t1)
    return {**{c: tr[c].to_numpy()[keep.to_numpy()] for c in tr.columns}, TRIM_ROW: row}


@pytest.mark.skipif(not TRUTH.is_file(), reason="sample_logs/ campaign not present")
@pytest.mark.parametrize("name, template, ref, column, t0, t1, value", [
    ("point-short-period-lag.toml", SHORT_PERIOD, "de_ref", "trim_de", 4.0, 16.0, -0.026),
    ("point-lateral.toml", LATERAL, "alpha_ref", "alpha_trim", 54.0, 76.0, 0.031),
])
def test_the_rewritten_point_models_are_the_replaced_equations(name, template, ref, column, t0, t1, value):
    new = load_model(PIPE / name)
    assert new.kind == "aircraft" and new.spec.includes == [str(PIPE / "aircraft.toml")]
    assert new.spec.references[ref].column == column and new.spec.references[ref].shared
    old, theta = replaced(template, new, **{ref: value})
    seg = window(t0, t1, {column: value, "kind": "whatever"})
    a = new.simulate(theta, new.prepare([seg]))
    b = old.simulate(theta, old.prepare([seg]))
    assert new.outputs == old.outputs and new.states == old.states
    scale = np.abs(b.y[0, 0]).max(axis=0)
    assert np.all(np.abs(a.y[0, 0] - b.y[0, 0]).max(axis=0) < 1e-12 * scale)


@pytest.fixture(scope="module")
def elv(tmp_path_factory):
    """A workspace with the two ATTAS elevator records ingested (no trim stage)."""
    work = tmp_path_factory.mktemp("elv")
    run_pipeline(load_pipeline(ROOT / "pipelines" / "attas-tc11"), Workspace(work), only="ingest")
    return work


MODEL = """
kind = "state-space"
inputs = ["de"]
[references]
de_ref = "{column}"
[states]
q = "Mq * q + Mde * (de - de_ref)"
[outputs]
q = "q"
[parameters]
Mq = -2.0
Mde = -7.0
"""


def test_hand_given_segments_have_no_trim_row_and_the_error_names_segment_and_column(elv, tmp_path):
    (tmp_path / "m.toml").write_text(MODEL.format(column="trim_de"))
    cfg = {"model": str(tmp_path / "m.toml"), "dt": 0.04, "figures": False, "workers": 1,
           "segments": [{"flight": "fAttasElv1", "t0": 0.0, "t1": 10.0}]}
    ws = Workspace(elv)
    with ws.lock(), pytest.raises(TsidError) as err:
        run_stage(ws, stage.plan(ws, cfg, ROOT / "pipelines" / "attas-tc11"), stage.run, force=True)
    msg = str(err.value)
    assert msg.startswith("fAttasElv1@0-10: ") and "column 'trim_de'" in msg and "segments given by hand" in msg, msg


def test_trim_table_segments_carry_their_row(tmp_path):
    flight = pd.DataFrame({"t": np.arange(0.0, 10.0, 0.5), "de": np.zeros(20)})
    flight.to_parquet(tmp_path / "f.parquet")
    base = {"flight": ["f", "f"], "segment": ["f.01", "f.02"], "t0": [0.0, 5.0], "t1": [4.0, 9.0],
            "duration": [4.0, 4.0], "parquet": [str(tmp_path / "f.parquet")] * 2}
    hand = stage.load_segments(pd.DataFrame(base))
    assert all(TRIM_ROW not in s for s in hand)
    trim = stage.load_segments(pd.DataFrame({**base, "kind": ["turn", "turn"], "trim_de": [-0.02, -0.03]}))
    assert [s[TRIM_ROW]["trim_de"] for s in trim] == [-0.02, -0.03]
    assert trim[1][TRIM_ROW]["segment"] == "f.02" and "parquet" not in trim[1][TRIM_ROW]
    m = model_from_text(MODEL.format(column="trim_de"), "m.toml")
    assert m.prepare(trim).E[:, 0, 1].tolist() == [-0.02, -0.03]


def test_an_included_file_is_a_config_of_the_stage(elv, tmp_path):
    """Editing aircraft.toml reruns the point fits that include it."""
    model = PIPE / "point-lateral.toml"
    assert model_files(model) == [model.resolve(), (PIPE / "aircraft.toml").resolve()]
    (tmp_path / "inc.toml").write_text("[constants]\nMde0 = -7.0\n")
    (tmp_path / "m.toml").write_text('include = ["inc.toml"]\n' + MODEL.format(column="trim_de"))
    req = stage.plan(Workspace(elv), {"model": str(tmp_path / "m.toml")}, ROOT)
    assert [Path(c).name for c in req.configs] == ["m.toml", "inc.toml"]
