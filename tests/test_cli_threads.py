"""The command line runs BLAS on one thread unless the user chose (tsid_cli.cli module doc)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

SHOW = "import os, tsid_cli.cli; print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])"


@pytest.mark.parametrize("env, shown", [
    ({}, "1 1"),
    ({"TSID_BLAS_THREADS": "2"}, "2 2"),
    ({"OPENBLAS_NUM_THREADS": "3"}, "3 1"),
])
def test_blas_threads(env, shown):
    base = {k: v for k, v in os.environ.items()
            if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "TSID_BLAS_THREADS")}
    run = subprocess.run([sys.executable, "-c", SHOW], capture_output=True, text=True, env={**base, **env})
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == shown.split()
