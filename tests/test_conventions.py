"""The channel registry (common.channels) against docs/conventions.md and the repository's maps."""

from __future__ import annotations

import math
import re

import pytest
from conftest import DOCS, PIPELINES, ROOT

from tsid_cli.common import channels as C
from tsid_cli.io import units as U
from tsid_cli.io.channelmap import load_map


def doc_table() -> list[tuple[str, str, str]]:
    text = (DOCS / "conventions.md").read_text(encoding="utf-8")
    part = text[text.index("## Canonical channels"):]
    return [(m[1], m[2].strip(), m[3].strip()) for m in re.finditer(r"^\| `([^`]+)` \| ([^|]+) \| ([^|]+) \|$",
                                                                      part, re.M)]


def test_the_docs_table_is_the_registry():
    assert doc_table() == C.table()


def test_registry_units_are_si_and_angles_are_rad():
    for name, unit, _ in C.table():
        assert unit in U.SI_UNITS or unit == "kg*m^2", name
        assert C.channel(name.replace("<n>", "1")).angle == (unit == "rad"), name
    assert C.ANGLES >= {"alpha", "beta", "phi", "theta", "psi", "de", "da", "dr", "flap"}


def test_lookups_patterns_and_measured_copies():
    assert C.unit("thrust_2") == "N" and C.unit("torque_11") == "1" and C.is_canonical("pla_1")
    assert C.unit("alpha_meas") == "rad" and C.is_angle("theta_meas")
    assert C.unit("thrust_x") == "" and not C.is_canonical("my_extension") and C.unit("_meas") == ""
    assert C.PATTERN_RE.match("fuel_flow_2") and not C.PATTERN_RE.match("fuel_flow")
    assert C.display("alpha") == (180.0 / math.pi, "deg") and C.display("q") == (180.0 / math.pi, "deg/s")
    assert C.display("v_tas") == (1.0, "m/s") and C.display("unknown") == (1.0, "")


@pytest.mark.parametrize("path", sorted(PIPELINES.glob("*/channels*.toml")), ids=lambda p: p.parent.name + "/" + p.name)
def test_every_mapped_canonical_channel_has_its_registered_unit(path):
    cmap = load_map(path)            # refuses a canonical channel in another SI unit
    for ch in cmap.channels:
        if C.is_canonical(ch.name) and ch.unit is not None:
            assert ch.unit.si == C.unit(ch.name), ch.name


def test_no_document_cites_a_missing_conventions_file():
    cited = [p for p in [*ROOT.glob("*.md"), *DOCS.glob("*.md"), *PIPELINES.rglob("*.toml")]
             if "CONVENTIONS.md" in p.read_text(encoding="utf-8")]
    assert not cited
