"""The reconstruction's compiled code (tsid_cli/calibrate/kernel.py) against the numpy path:
the integration (reconstruction.integrate_states: dynamics.integrate over the kinematics) gives
bit-identical states on the flat and the round, rotating earth, in one thread and split over
threads, a broken member staying its own; the flow at a lever arm and the cubic time shift are
the numpy ones bit for bit; and the calibrate stage writes the same bytes on either backend.
"""

from __future__ import annotations

import numpy as np
import pytest

from tsid_cli.calibrate import kernel, reconstruction
from tsid_cli.common.physics import G0

N, M, DT = 600, 9, 0.02


def flight(seed: int):
    """Inputs u [N, 6, M] (a manoeuvring aircraft's specific force and rates), states x0 [M, 7]
    and earth terms env [N, 6, M] at latitude 0.9 rad."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) * DT
    u = np.empty((N, 6, M))
    for j, (c, a) in enumerate([(0.3, 0.5), (0.0, 0.4), (-9.7, 2.0), (0.0, 0.1), (0.01, 0.08), (0.0, 0.05)]):
        w = rng.uniform(0.3, 2.0, M)
        u[:, j] = c + a * np.sin(np.outer(t, w) + rng.uniform(0, 6, M)) + 0.01 * a * rng.standard_normal((N, M))
    x0 = np.column_stack([rng.normal(110, 5, M), rng.normal(0, 2, M), rng.normal(6, 1, M),
                          rng.normal(0, 0.3, M), rng.normal(0.05, 0.05, M), rng.uniform(-3, 3, M),
                          rng.normal(3000, 100, M)])
    env = np.zeros((N, 6, M))
    env[:, 0] = G0 + 0.01 * np.sin(t)[:, None]
    env[:, 1], env[:, 2] = 7.292115e-5 * np.cos(0.9), -7.292115e-5 * np.sin(0.9)
    env[:, 3], env[:, 4], env[:, 5] = 1 / 6.37e6, 1 / 6.39e6, np.tan(0.9)
    return u, x0, env


def numpy_states(u, x0, env=None):
    return reconstruction.integrate_states(u, x0, DT, env)


@pytest.mark.parametrize("round_earth", [False, True], ids=["flat", "round"])
@pytest.mark.parametrize("threads", ["1", "3"])
def test_compiled_states_are_the_numpy_states_bit_for_bit(round_earth, threads, monkeypatch):
    monkeypatch.setenv("TSID_THREADS", threads)
    u, x0, env = flight(4)
    want = numpy_states(u, x0, env if round_earth else None)
    got = kernel.integrate(u.transpose(2, 0, 1), x0, DT, env.transpose(2, 0, 1) if round_earth else None)
    np.testing.assert_array_equal(got.transpose(1, 2, 0), want)


def test_a_broken_member_leaves_the_others_alone():
    u, x0, _ = flight(5)
    x0[3, 0] = np.nan
    x0[5, 4] = np.pi / 2 - 1e-9                # theta near 90 deg: phi and psi run away
    got = kernel.integrate(u.transpose(2, 0, 1), x0, DT)
    assert np.isnan(got[3, 1:][:, [0, 1, 2, 6]]).all() and np.abs(got[5, -1, 5]) > 1e4
    np.testing.assert_array_equal(got.transpose(1, 2, 0), numpy_states(u, x0))


def test_flow_at_a_lever_arm_and_the_time_shift_are_the_numpy_ones_bit_for_bit():
    from tsid_cli.common.signals import shift

    rng = np.random.default_rng(8)
    x = rng.normal(100, 5, (300, 7, 6))
    vel, omega = x[:, 0:3], rng.normal(0, 0.2, (300, 6, 6))[:, 3:6]          # strided, as the fit's
    arm = np.moveaxis(rng.normal(0, 6, (6, 300, 3)), 0, -1)
    local = vel + np.cross(omega, arm, axis=1)
    speed = np.sqrt((local * local).sum(axis=1))
    want = (speed, np.arctan2(local[:, 2], local[:, 0]), np.arcsin(local[:, 1] / speed))
    for which, w in enumerate(want):
        np.testing.assert_array_equal(kernel.air(vel, omega, arm, which), w.T)
    y = rng.standard_normal((6, 300)).cumsum(axis=1)
    lag = np.array([0.0, 0.37, -0.81, 2.5, 0.37, -400.0])                      # repeated, past the ends
    np.testing.assert_array_equal(kernel.shift(y, lag), shift(y, lag))
    np.testing.assert_array_equal(kernel.shift(y.T.copy().T, lag), shift(y, lag))


def test_the_stage_writes_the_same_bytes_on_either_backend(tmp_path, monkeypatch):
    from conftest import TRANSALL, run_stage_in, sample_log

    from tsid_cli.pipeline import load_pipeline
    from tsid_cli.stages import calibrate, ingest
    from tsid_cli.workspace import Workspace

    cfg = load_pipeline(TRANSALL).config
    out = {}
    for backend in ("numpy", "compiled"):
        monkeypatch.setenv("TSID_BACKEND", backend)
        work = Workspace(tmp_path / backend)
        run_stage_in(work, ingest, {**cfg["ingest"], "logs": [str(sample_log("sysid_h08_v190_f00_cg28"))]})
        run_stage_in(work, calibrate, {**cfg["calibrate"], "figures": False})
        out[backend] = (work.stage_dir("calibrate") / "compatibility.json").read_bytes()
    assert out["numpy"] == out["compiled"]
