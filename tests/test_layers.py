"""The import layers of tsid_cli (contract in pyproject.toml, checked by import-linter).

Top to bottom: cli; pipeline; stages; report; calibrate | simulate | segment (independent of each
other); estimation; model; io | dynamics; workspace; common; errors. A module imports only from
layers below its own (imports inside functions count). The contract is also run on a small
package with an upward import, to show that it fails on one.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")

# (importer, imported) -> why it is still there; the lead removes entries as they are fixed.
KNOWN: dict[tuple[str, str], str] = {}


def lint(config: Path, cwd: Path, path: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(path)}
    return subprocess.run([str(LINT), "--no-cache", str(config)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def violations(output: str) -> set[tuple[str, str]]:
    """(importer, imported) of every forbidden direct import import-linter reports."""
    return set(re.findall(r"^- (\S+) -> (\S+) \(l\.\d+", output, re.M))


def contract() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["importlinter"]


def test_the_package_keeps_its_layers():
    rc = lint(ROOT / "pyproject.toml", ROOT, ROOT)
    found = violations(rc.stdout)
    unexplained = found - set(KNOWN)
    assert not unexplained, f"upward imports: {sorted(unexplained)}\n{rc.stdout[-3000:]}"
    fixed = set(KNOWN) - found
    assert not fixed, f"known violations no longer there, remove them from KNOWN: {sorted(fixed)}"
    assert rc.returncode == (1 if KNOWN else 0), rc.stdout[-3000:] + rc.stderr[-2000:]


def test_the_contract_fails_on_an_upward_and_a_sideways_import(tmp_path):
    layers = contract()["contracts"][0]["layers"]
    pkg = tmp_path / "fake"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for layer in layers:
        for name in (n.strip() for n in layer.split("|")):
            (pkg / f"{name}.py").write_text("")
    (pkg / "common.py").write_text("from . import errors\n")                     # down: allowed
    (pkg / "io.py").write_text("def f():\n    from . import stages\n")           # up, inside a function
    (pkg / "calibrate.py").write_text("from . import simulate\n")                # sideways in one layer
    config = tmp_path / "pyproject.toml"
    body = [line.replace('"tsid_cli"', '"fake"') for line in
            (ROOT / "pyproject.toml").read_text(encoding="utf-8").splitlines()]
    start = body.index("[tool.importlinter]")
    ends = [i for i in range(start + 1, len(body)) if body[i].startswith("[tool.") and "importlinter" not in body[i]]
    end = ends[0] if ends else len(body)
    config.write_text("\n".join(body[start:end]) + "\n", encoding="utf-8")
    rc = lint(config, tmp_path, tmp_path)
    assert rc.returncode == 1, rc.stdout + rc.stderr
    assert violations(rc.stdout) == {("fake.io", "fake.stages"), ("fake.calibrate", "fake.simulate")}, rc.stdout
