"""The compiled backend (tsid_cli/model/compiled.py) against the numpy runtime, the reference.

Checked: every model file of the repository (pipelines/*/*.toml; the affine ones through the
generic integration, which is what the kernel replaces), the aircraft models of the tests and
the docs (full 6-DoF with and without position, wind, sensors, body axes; the reduced form),
and a model using every operator, function, table form and delay() kind, for each integration
method and input hold, over a batch of parameter vectors and segments of unequal length:
outputs, states, definitions, coefficients and terms agree to 1e-10 relative. What the backend
cannot run it names, a file asking for it is refused, TSID_BACKEND leaves it on numpy. Kernels
are cached on disk by the hash of their source.
"""

from __future__ import annotations

import gc
import sys
from pathlib import Path

import numpy as np
import pytest
from test_aircraft import AIRCRAFT, docs_models

from tsid_cli.errors import TsidError
from tsid_cli.model import TRIM_ROW, compiled, load_model, model_from_text
from tsid_cli.model.spec import spec_from_text

ROOT = Path(__file__).resolve().parents[1]
REL = 1e-10


@pytest.fixture(scope="module", autouse=True)
def cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    folder = tmp_path_factory.mktemp("tsid-cache")
    mp.setenv("TSID_CACHE", str(folder))
    yield folder
    mp.undo()
    # this module's cyclic garbage (compiled models, numba objects) is collected here: left to a
    # later collection, the full suite's tests/test_model_api.py met CPython 3.11's "AST
    # constructor recursion depth mismatch" SystemError in ast.parse (cpython gh-106905)
    gc.collect()


def model_files() -> list[Path]:
    return sorted(p for p in ROOT.glob("pipelines/*/*.toml")
                  if p.name not in ("pipeline.toml", "reference.toml") and "kind" in p.read_text())


def state_space_files() -> list[Path]:
    return [p for p in model_files() if 'kind = "state-space"' in p.read_text()]


def waves(m, lengths, dt, seed, value):
    """One segment per length with a smooth random wave w for every exogenous, first-sample,
    output and signal channel c, recorded as value(c, w)."""
    rng = np.random.default_rng(seed)
    out = []
    for i, n in enumerate(lengths):
        t = 0.3 * i + dt * np.arange(n)
        seg = {"t": t}
        for c in dict.fromkeys(m.exo + m.first_sample_channels() + m.outputs + m.signals):
            f, ph = rng.uniform(0.2, 1.5), rng.uniform(0, 6)
            seg[c] = value(c, np.sin(f * t + ph) + 0.3 * np.sign(np.sin(2.1 * f * t)))
        out.append(seg)
    return out


def segments(m, lengths, dt, seed):
    """Smooth random channels for every exogenous, first-sample and output channel."""
    return waves(m, lengths, dt, seed,
                 lambda c, w: 2000.0 * w + 5000.0 if "thrust" in c else 0.05 * w)


# plausible flight values (SI) for the channels an aircraft file reads; others: small signals
FLIGHT = {"v_tas": 100.0, "v_trim": 100.0, "h": 2000.0, "alpha": 0.05, "theta": 0.05, "qbar": 5500.0,
          "rho": 1.0, "mach": 0.3, "a_sound": 332.0, "thrust_1": 3.0e4, "thrust_2": 3.0e4, "thrust": 6.0e4,
          "mass": 4.0e4, "m_plane0": 4.0e4, "xcg": 0.1, "x_plane": 0.1, "x_load0": 0.83, "m_load": 0.0,
          "t_load0": 100.0, "t_load_out": 101.0, "fuel_rate": 0.5, "pla": 0.6, "load_exit": 0.0,
          "trim_de": -0.02, "alpha_trim": 0.05}


def flight_segments(m, lengths, dt, seed):
    """Smooth random channels about FLIGHT's values (a tenth of a radian, a percent of the
    others), every exogenous, first-sample, output and signal channel; the trim-table row."""
    def value(c, w):
        base = FLIGHT.get(c, 0.0)
        return base + (0.01 * base if base and c not in ("alpha", "theta", "trim_de") else 0.02) * w

    out = waves(m, lengths, dt, seed, value)
    for seg in out:
        seg[TRIM_ROW] = {r.column: FLIGHT.get(r.column, 0.02) for r in m.spec.references.values() if r.column}
    return out


def compare(m, data, theta):
    """Numpy generic integration against the kernel: worst relative difference."""
    m.system.linear_fast_path = False
    kernel = compiled.Kernel(m.spec, m.system)
    m.system.kernel = None
    ref = m.simulate(theta, data)
    m.system.kernel = kernel
    new = m.simulate(theta, data)
    assert not ref.diverged.any()
    assert np.array_equal(ref.diverged, new.diverged)
    worst = 0.0
    pairs = [(ref.y, new.y), (ref.x, new.x)]
    for group in ("definitions", "coefficients"):
        a, b = getattr(ref, group), getattr(new, group)
        assert set(a) == set(b), group
        pairs += [(a[k][..., None], b[k][..., None]) for k in a]
    for a, b in pairs:
        assert np.array_equal(np.isnan(a), np.isnan(b))
        scale = np.nanmax(np.abs(a), axis=(0, 1, 2)) + 1e-300
        worst = max(worst, float(np.nanmax(np.abs(a - b) / scale, initial=0.0)))
    return worst


@pytest.mark.parametrize("path", state_space_files(), ids=lambda p: p.parent.name)
def test_every_state_space_file_agrees_with_numpy(path):
    m = load_model(path)
    assert compiled.unsupported(m.spec) is None
    data = m.prepare(segments(m, [120, 87], 0.05, 1))
    rng = np.random.default_rng(2)
    theta = m.theta0 * (1 + 0.02 * rng.standard_normal((3, len(m.theta0))))
    assert compare(m, data, theta) < REL


EVERY_OP = """
kind = "state-space"
inputs = ["u", "v"]
signals = ["s"]
[options]
method = "{method}"
input_hold = "{hold}"
initial_state = "given"
[initial]
x1 = 0.1
x2 = -0.2
x3 = 0.05
[constants]
k0 = 0.5
[tables.one]
x = [-1.0, 0.0, 0.5, 2.0]
y = [1.0, 0.0, 0.3, 2.0]
[tables.two]
x = [-1.0, 0.0, 1.0]
y = [0.0, 1.0]
z = [[0.0, 1.0], [0.5, 2.0], [1.0, -1.0]]
[definitions]
a = "table('one', u + x1) + table('two', v, x2 + 0.5) * k0"
b = "where(x1 > 0 and not (x2 >= 0.3), sin(x1) * cos(x2), tanh(x2) - abs(x1))"
c = "clip(x3, -0.04, 0.04) + min(x1, x2, 0.01) - max(x1, -x2) + sign(x2) * 0.01"
e = "exp(-x1**2) + log(1 + x3**2) + sqrt(abs(x2)) + x1**3 + abs(x2)**1.7 + abs(x1)**0.5"
f = "atan(x1) + atan2(x2, 1 + x1) + hypot(x1, x3) + asin(0.5 * tanh(x3)) + acos(0.5 * tanh(x1))"
g = "tan(0.3 * x2) + (x1 < x2 or x3 != 0) - (x1 <= x3) + (x2 == x2) + 0.1 * s + 0.01 * t"
dd = "delay(u, 0.07) + delay(s * v, p4 * 0.1)"
sd = "delay(x1 + a, 0.13) + delay(x2, 0.025 + 0.01 * s) + delay(x3 * u, p2 * 0.02)"
[states]
x1 = "x2"
x2 = "-p1 * x1 - p2 * x2 + p3 * a + 0.1 * b + c / (1 + x3**2) + 0.3 * sd"
x3 = "-x3 / p4 + 0.05 * e + 0.02 * f - 0.01 * g + 0.02 * v + 0.1 * dd"
[outputs]
y1 = "x1"
y2 = "a + b * c"
y3 = "e - f / (2 + g)"
y4 = "p5 * x3 + 0.5 * u"
[parameters]
p1 = 4.0
p2 = 0.8
p3 = 1.5
p4 = 0.7
p5 = 2.0
"""


@pytest.mark.parametrize("method,hold", [("rk4", "linear"), ("rk2", "average"), ("euler", "zoh")])
def test_every_operator_function_table_method_and_hold_agrees(method, hold):
    m = model_from_text(EVERY_OP.format(method=method, hold=hold), "every_op.toml")
    assert compiled.unsupported(m.spec) is None
    data = m.prepare(segments(m, [150, 101], 0.04, 3))
    rng = np.random.default_rng(4)
    theta = m.theta0 * (1 + 0.05 * rng.standard_normal((2, len(m.theta0))))
    assert compare(m, data, theta) < REL


def aircraft_texts() -> list[tuple[str, str]]:
    """(label, text) of every aircraft model: the repository's files, the tests' C-160 (with
    and without position), its body-axes form, and the docs' complete aircraft examples."""
    out = [(p.name, p.read_text()) for p in model_files() if 'kind = "aircraft"' in p.read_text()]
    out += [("test-c160", AIRCRAFT.format(position="false")), ("test-c160-position", AIRCRAFT.format(position="true"))]
    out += [(f"docs-{i}", b) for i, b in enumerate(docs_models()) if 'kind = "aircraft"' in b]
    return out


HEAVY = ("truth.toml", "simulator.toml")      # their kernels compile in 15-30 s: in `make bench`


@pytest.mark.parametrize("label,text", [pytest.param(*a, marks=pytest.mark.slow) if a[0] in HEAVY else a
                                        for a in aircraft_texts()], ids=lambda v: v if len(v) < 40 else "")
def test_every_aircraft_model_agrees_with_numpy(label, text):
    path = next((p for p in model_files() if p.name == label), None)
    m = load_model(path) if path else model_from_text(text, f"{label}.toml")
    assert compiled.unsupported(m.spec) is None
    data = m.prepare(flight_segments(m, [120, 87], 0.02, 5))
    rng = np.random.default_rng(6)
    theta = m.theta0 * (1 + 0.01 * rng.standard_normal((3, len(m.theta0))))
    assert compare(m, data, theta) < REL


@pytest.mark.parametrize("label,text", [a for a in aircraft_texts() if a[0] not in HEAVY][:4] + [
    ("every-op", EVERY_OP.format(method="rk4", hold="linear"))], ids=lambda v: v if len(v) < 40 else "")
def test_points_agree_with_evaluate(label, text):
    """Model.at_points on the kernel (delays steady) gives evaluate's state derivatives and
    every point variable to rounding (bit for bit on the aircraft files; the every-operator
    model within 3e-16, as its simulation), at points along a simulated trajectory; on numpy it
    is evaluate."""
    path = next((p for p in model_files() if p.name == label), None)
    m = load_model(path) if path else model_from_text(text, f"{label}.toml")
    make = flight_segments if m.kind == "aircraft" else segments
    data = m.prepare(make(m, [60], 0.02, 7))
    x = m.simulate(m.theta0, data).x[0, 0, ::7]
    w = data.E[0, ::7]
    names = m.system.kernel.point_names
    assert len(names) >= 3
    xdot, got = m.at_points(m.theta0, x, w, 0.3, [*names, *m.states[:2], *m.exo[:1]])
    pt = m.evaluate(m.theta0, x, w, 0.3)
    np.testing.assert_allclose(xdot, pt.xdot, rtol=1e-13, atol=0)
    for n, v in got.items():
        np.testing.assert_allclose(v, np.broadcast_to(pt[n], v.shape), rtol=1e-13, atol=1e-300, err_msg=n)
    m.use_backend("numpy")
    assert np.array_equal(m.at_points(m.theta0, x, w, 0.3, names[:2])[0], pt.xdot)


def test_the_backend_switch_for_both_kinds(monkeypatch):
    """The compiled backend is the default (numpy where numba is missing, while a file asking
    for it is told it needs numba); TSID_BACKEND and [options] backend choose the kernel for
    either kind, the file's word first; what the backend cannot run (a delay inside a delay's
    argument, which the numpy runtime refuses too) is named; models with delays or of the
    aircraft kind have no exact sensitivities (None: the estimator takes differences); an
    unknown backend is a user error."""
    text = EVERY_OP.format(method="rk4", hold="linear")
    nested = text.replace('[definitions]\n', '[definitions]\nlagged = "delay(u, 0.1)"\n', 1).replace(
        '"x2"\nx2 =', '"delay(lagged + x1, 0.1)"\nx2 =', 1)
    assert "delay() inside" in compiled.unsupported(spec_from_text(nested))
    truth = ROOT / "pipelines" / "transall" / "truth.toml"
    monkeypatch.delenv("TSID_BACKEND", raising=False)
    assert load_model(truth).backend == "compiled"                     # the default
    monkeypatch.setenv("TSID_BACKEND", "numpy")
    assert load_model(truth).system.kernel is None
    asked = EVERY_OP.format(method="rk4", hold="linear").replace('input_hold = "linear"',
                                                                   'input_hold = "linear"\nbackend = "compiled"')
    assert model_from_text(asked).backend == "compiled"                # the file's word beats the environment
    monkeypatch.delenv("TSID_BACKEND")
    monkeypatch.setattr(compiled, "available", lambda: False)         # numba not installed:
    monkeypatch.setitem(sys.modules, "numba", None)
    assert load_model(truth).backend == "numpy"                        # the default falls back,
    with pytest.raises(TsidError, match="needs numba"):                # a file asking for it is told why
        m = model_from_text(asked)
        m.simulate(m.theta0, m.prepare(flight_segments(m, [30], 0.02, 1)))
    monkeypatch.undo()
    monkeypatch.setenv("TSID_BACKEND", "compiled")
    assert load_model(truth).backend == "compiled"
    assert load_model(truth).use_backend("numpy").backend == "numpy"
    assert model_from_text(text).system.kernel is not None
    for m in (load_model(truth), model_from_text(text)):             # delays: no exact sensitivities
        data = m.prepare(flight_segments(m, [30], 0.02, 1))
        assert m.backend == "compiled" and m.sensitivities(m.theta0, data, [0]) is None
    monkeypatch.setenv("TSID_BACKEND", "fortran")
    with pytest.raises(TsidError, match="TSID_BACKEND"):
        model_from_text(text)
    with pytest.raises(TsidError, match=r"\[options\] backend = 'fast'"):
        model_from_text(text.replace('input_hold = "linear"', 'input_hold = "linear"\nbackend = "fast"'))


def test_numba_refusing_a_kernel_is_a_bug_said_in_one_line(monkeypatch):
    """Generated code numba cannot compile is tsid's bug: exit code 1, one line naming the model
    and the reference backend as the way round it, not numba's traceback."""
    from numba.core.errors import TypingError

    from tsid_cli.errors import BUG, BackendFailed

    m = model_from_text(EVERY_OP.format(method="rk4", hold="linear"), "every_op.toml")
    data = m.prepare(segments(m, [20], 0.04, 3))
    mod = m.system.kernel.module()

    def refuse(*args):
        raise TypingError("Failed in nopython mode pipeline (step: nopython frontend)\nmore lines")

    monkeypatch.setattr(mod, "run", refuse)
    with pytest.raises(BackendFailed) as err:
        m.simulate(m.theta0, data)
    assert err.value.exit_code == BUG and "\n" not in str(err.value)
    assert "every_op.toml" in str(err.value) and "TSID_BACKEND=numpy" in str(err.value)


def test_kernels_are_cached_on_disk_by_source_hash(cache):
    text = EVERY_OP.format(method="rk4", hold="linear")
    a = compiled.Kernel(model_from_text(text).spec)
    a.module()
    files = sorted((cache / "kernels").glob("k_*.py"))
    assert [f.read_text() for f in files].count(a.source) == 1
    b = compiled.Kernel(model_from_text(text.replace("p5 = 2.0", "p5 = 3.0")).spec)
    assert b.source == a.source                      # parameter values are data, not code
    c = compiled.Kernel(model_from_text(text.replace("k0 = 0.5", "k0 = 0.25")).spec)
    assert c.source != a.source                      # constants are compiled in
    c.module()
    assert len(list((cache / "kernels").glob("k_*.py"))) == len(files) + 1
    assert any((cache / "kernels" / "__pycache__").glob("*.nbi"))


def test_diverging_members_are_masked_alike():
    """A member that blows up inside its segment: NaN from that sample on, the others unchanged;
    one that blows up only in the padding past its segment is not diverged."""
    m = model_from_text("""
kind = "state-space"
inputs = ["u"]
[options]
initial_state = "given"
[initial]
x = 1.0
[definitions]
r = "a * x"
[states]
x = "r + u"
[outputs]
y = "x + 0.5 * r"
[parameters]
a = 1.0
""")
    data = m.prepare([{"t": 0.1 * np.arange(n), "u": np.zeros(n)} for n in (400, 120)])
    theta = np.array([[-1.0], [1.0], [0.3]])       # decays; past 1e10 at 23 s; at 77 s (never)
    m.system.linear_fast_path = False
    ref = m.simulate(theta, data)
    m.system.kernel = compiled.Kernel(m.spec)
    new = m.simulate(theta, data)
    assert ref.diverged.tolist() == new.diverged.tolist() == [[False, False], [True, False], [False, False]]
    for a, b in [(ref.y, new.y), (ref.x, new.x), (ref.definitions["r"], new.definitions["r"])]:
        assert np.array_equal(np.isnan(a), np.isnan(b))
        assert np.allclose(a, b, rtol=REL, atol=0.0, equal_nan=True)
    assert np.isnan(new.y[1, 1, 120:]).all() and not np.isnan(new.x[1, 1]).any()


@pytest.mark.parametrize("lengths, batch", [((50, 80, 65, 70, 33), 3), ((90,), 13)], ids=["by-segment", "by-vector"])
def test_threaded_runs_equal_one_serial_run(monkeypatch, lengths, batch):
    """A kernel run split over threads (by segment, or by parameter vector for one segment)
    gives every member the numbers of one serial run, delays and detail histories included."""
    m = model_from_text(EVERY_OP.format(method="rk4", hold="linear"))
    data = m.prepare(segments(m, lengths, 0.05, seed=4))
    theta = np.array([p.value for p in m.parameters])[None] * np.linspace(0.95, 1.05, batch)[:, None]
    m.system.linear_fast_path = False
    m.system.kernel = compiled.Kernel(m.spec, m.system)
    monkeypatch.setenv("TSID_THREADS", "1")
    ref = m.simulate(theta, data)
    monkeypatch.setenv("TSID_THREADS", "3")
    assert compiled.threads() == 3
    new = m.simulate(theta, data)
    assert np.array_equal(ref.diverged, new.diverged)
    for a, b in [(ref.y, new.y), (ref.x, new.x), *((ref.definitions[k], new.definitions[k]) for k in ref.definitions)]:
        assert np.array_equal(a, b, equal_nan=True)
    monkeypatch.setenv("TSID_THREADS", "two")
    with pytest.raises(TsidError, match="TSID_THREADS"):
        compiled.threads()


# -- exact sensitivities ------------------------------------------------------------------------

def central_differences(m, data, theta, cols, rel=1e-5):
    out = []
    for j in cols:
        h = rel * max(abs(theta[j]), 1e-3)
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] -= h
        out.append((m.simulate(tp, data, detail=False).y[0] - m.simulate(tm, data, detail=False).y[0]) / (2 * h))
    return np.stack(out, axis=-1)                                      # [S, N, ny, nf]


def worst_relative(a, b):
    scale = np.nanmax(np.abs(b), axis=(0, 1)) + 1e-300                 # per output and column
    return float(np.nanmax(np.abs(a - b) / scale))


def without_delays(text: str) -> str:
    """EVERY_OP without its delay() definitions (exact sensitivities have no delays)."""
    lines = [ln for ln in text.splitlines() if not ln.startswith(("dd = ", "sd = "))]
    return "\n".join(lines).replace(" + 0.3 * sd", "").replace(" + 0.1 * dd", "") + "\n"


INITIAL_PARAM = (without_delays(EVERY_OP.format(method="rk4", hold="linear")).replace("x1 = 0.1\n", 'x1 = "x10"\n')
                 .replace("p5 = 2.0\n", "p5 = 2.0\nx10 = 0.1\n"))


@pytest.mark.parametrize("path", [ROOT / "pipelines" / "hfb320" / "model.toml",
                                  pytest.param(None, marks=pytest.mark.slow)], ids=["hfb320", "every-op"])
def test_exact_sensitivities_are_the_limit_of_differences(path):
    """Forward mode through the RK4 step against central differences of simulate: they agree to
    the differences' error, which shrinks as h^2 (on the HFB-320 file and on the every-operator
    model with tables, branches and a parameter in [initial])."""
    from tsid_cli.estimation.problem import exact_jacobian

    m = load_model(path) if path else model_from_text(INITIAL_PARAM, "initial_param.toml")
    data = m.prepare(segments(m, [140, 90], 0.04 if path is None else 0.1, 5))
    m.use_backend("compiled")
    assert m.sensitivities(m.theta0, data, [0]) is None or m.system.exact_sensitivities()
    m.simulate(m.theta0, data)                                          # settles the affine check
    theta = m.theta0 * 1.01
    cols = np.arange(len(theta))
    y, dy, diverged = exact_jacobian(m, data, theta, cols, None, 1e-7)
    ref = m.simulate(theta, data, detail=False)
    assert not diverged.any() and np.array_equal(y, ref.y[0], equal_nan=True)
    coarse = worst_relative(dy, central_differences(m, data, theta, cols, 1e-5))
    fine = worst_relative(dy, central_differences(m, data, theta, cols, 1e-6))
    # equal to the differences' rounding, or their error falls as h^2
    assert fine < 1e-5 and (min(coarse, fine) < 1e-7 or fine < coarse / 30)
    assert m.use_backend("numpy").sensitivities(theta, data, cols) is None


def test_exact_sensitivities_in_the_hfb320_fit(tmp_path):
    """The published HFB-320 fit with exact sensitivities: forward differences (rel_step 1e-6)
    stop off the optimum by an error proportional to their step, exact ones reach a det R at
    least as low; they agree to a small fraction of a sigma."""
    import pandas as pd

    from tsid_cli.estimation.problem import FitOptions, fit_options, run_fit
    from tsid_cli.pipeline import load_pipeline, run_pipeline
    from tsid_cli.workspace import Workspace

    run_pipeline(load_pipeline(ROOT / "pipelines" / "hfb320"), Workspace(tmp_path), only="ingest")
    seg = {c: v.to_numpy() for c, v in pd.read_parquet(tmp_path / "ingest" / "hfb320_1_10.parquet").items()}
    m = load_model(ROOT / "pipelines" / "hfb320" / "model.toml").use_backend("compiled")
    data = m.prepare([seg], names=["hfb320_1_10"], dt=0.1)
    fd = run_fit(m, data, FitOptions(tol=1e-9), ["hfb320_1_10"]).result
    ex = run_fit(m, data, FitOptions(tol=1e-9, sensitivities="exact"), ["hfb320_1_10"]).result
    assert ex.converged and ex.det_r <= fd.det_r
    shift = np.abs(ex.value - fd.value) / fd.std
    assert 0 < shift.max() < 1e-2
    assert np.allclose(ex.std, fd.std, rtol=1e-4)
    with pytest.raises(TsidError, match="'sensitivities' must be one of"):
        fit_options({"sensitivities": "adjoint"}, "fits[0]")
