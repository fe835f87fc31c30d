"""Integration convention against the published ATTAS estimates (sample_logs/flight/README.md).

At the published output-error estimates, the ML cost log det(R) must be stationary. With
input_hold = "linear" (RK4 with u_k, u_mid, u_mid, u_k+1, u_mid the mid-step average) it is, to
the rounding of the published table; with "average" (input held at the mid-step average for all
stages) it is not. The linear fast path gives the numbers here; it equals the generic path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io
from conftest import reference

from tsid_cli.model import model_from_text

DATA = Path(__file__).resolve().parents[1] / "sample_logs" / "flight"
R2D = np.pi / 180

TC3 = """
kind = "state-space"
[options]
input_hold = "{hold}"
[inputs]
da = "(da_r - da_l) / 2"
dr = "dr"
beta = "beta"
[states]
p = "Lp*p + Lr*r + Lda*da + Ldr*dr + Lbeta*beta + L0"
r = "Np*p + Nr*r + Nda*da + Ndr*dr + Nbeta*beta + N0"
[outputs]
p = "p"
r = "r"
[parameters]
{parameters}
"""

TC11 = """
kind = "state-space"
inputs = ["de"]
[options]
input_hold = "{hold}"
[states]
alpha = "Z0 + Za*alpha + (1 + Zq)*q + Zde*de"
q = "M0 + Ma*alpha + Mq*q + Mde*de"
[outputs]
alpha = "alpha"
q = "q"
[parameters]
{parameters}
"""


def published(pipeline: str, fit: str) -> str:
    """The [parameters] lines of a model at the published estimates (the pipeline's reference.toml)."""
    return "\n".join(f"{k} = {v!r}" for k, v in reference(pipeline, fit).items())


def attas(name: str) -> np.ndarray:
    d = scipy.io.loadmat(DATA / f"{name}.mat")
    return next(v for k, v in d.items() if not k.startswith("__"))


def tc3_segment(name):
    a = attas(name)
    return {"t": a[:, 0], "p": a[:, 6] * R2D, "r": a[:, 8] * R2D, "da_l": a[:, 27] * R2D,
            "da_r": a[:, 28] * R2D, "dr": a[:, 29] * R2D, "beta": a[:, 13] * R2D}


def tc11_segment(name):
    a = attas(name)
    return {"t": a[:, 0], "alpha": a[:, 12] * R2D, "q": a[:, 7] * R2D, "de": a[:, 21] * R2D}


def cost_gradient(m, data, x0=None, rel=1e-4):
    """d log det(R) / d log(theta_i) by central differences, one batched simulation."""
    th = m.theta0
    P = len(th)
    T = np.tile(th, (2 * P, 1))
    for i in range(P):
        T[i, i] *= 1 + rel
        T[P + i, i] *= 1 - rel
    if x0 is not None:
        x0 = np.broadcast_to(x0, (2 * P,) + x0.shape[1:])
    res = m.simulate(T, data, x0=x0, detail=False)
    r = res.y - data.z[None]
    R = np.nanmean(r.reshape(2 * P, -1, r.shape[-1]) ** 2, axis=1)
    f = np.log(np.prod(R, axis=1))
    return (f[:P] - f[P:]) / (2 * rel)


def test_tc3_published_estimates_are_stationary_with_linear_hold():
    lin = model_from_text(TC3.format(hold="linear", parameters=published("attas-tc3", "fit")))
    avg = model_from_text(TC3.format(hold="average", parameters=published("attas-tc3", "fit")))
    segs = [tc3_segment("fAttasAilRud1"), tc3_segment("fAttasAilRud2")]
    g_lin = cost_gradient(lin, lin.prepare(segs, dt=0.04))
    g_avg = cost_gradient(avg, avg.prepare(segs, dt=0.04))
    assert np.max(np.abs(g_lin)) < 5e-3
    assert np.max(np.abs(g_avg)) > 5e-2


def test_tc11_published_estimates_are_stationary_with_linear_hold():
    segs = [tc11_segment("fAttasElv1"), tc11_segment("fAttasElv2")]
    out = {}
    for hold in ("linear", "average"):
        m = model_from_text(TC11.format(hold=hold, parameters=published("attas-tc11", "published")))
        data = m.prepare(segs, dt=0.04)
        x0 = np.broadcast_to(data.z[0, 0], (1, 2, 2))       # both from segment 1's first sample
        out[hold] = cost_gradient(m, data, x0)
    assert np.max(np.abs(out["linear"])) < 5e-3
    assert np.max(np.abs(out["average"])) > 5e-2


def test_hfb320_docs_model_reproduces_published_output_error_cost():
    """The HFB-320 example of docs/models.md at the published tight output-error estimates gives
    the published det(R) = 3.0161391e-24 (an independent check of definitions, qdot outputs and
    the integration convention on a nonlinear model); the start values are far worse."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "models.md").read_text()
    i = text.index('kind = "state-space"\nname = "hfb320-long"')
    m = model_from_text(text[i:text.index("```", i)], "hfb320.toml")
    a = np.loadtxt(DATA / "hfb320_1_10.asc")
    cols = {"t": 0, "de": 1, "thrust": 3, "v_tas": 4, "alpha": 5, "theta": 6, "q": 7, "qdot": 8,
            "ax": 9, "az": 10}
    data = m.prepare([{k: a[:, j] for k, j in cols.items()}])
    ref = reference("hfb320", "tight")
    tight = [ref[n] for n in m.param_names]
    res = m.simulate(np.array([tight, m.theta0]), data)
    assert not res.linear
    r = res.y - data.z[None]
    det = np.prod(np.mean(r[:, 0] ** 2, axis=1), axis=1)
    assert det[0] == pytest.approx(3.0161391e-24, rel=2e-4)
    assert det[1] > 100 * det[0]
