"""Stages as declared data (tsid_cli/stages/__init__.py): the order follows the declared needs,
which stage feeds a stage follows from the pipeline's stages (or the `source` key), never from
which stage folders exist, and what the stages write is what they declare."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from tsid_cli import stages
from tsid_cli.errors import TsidError
from tsid_cli.workspace import MANIFEST_FORMAT, Workspace

ROOT = Path(__file__).resolve().parents[1]


def test_order_follows_the_needs():
    assert stages.names() == ["ingest", "calibrate", "trim", "point-identify", "multipoint-identify",
                              "increment-identify", "diagnose"]
    assert stages.order(["multipoint-identify", "trim", "point-identify", "ingest", "calibrate"]) == [
        "ingest", "calibrate", "trim", "point-identify", "multipoint-identify"]     # the guidance: estimates
    assert stages.order(["point-identify", "trim", "ingest"]) == ["ingest", "trim", "point-identify"]
    assert stages.order(["trim", "calibrate", "ingest"]) == ["ingest", "calibrate", "trim"]
    assert stages.makers("flights") == ["ingest", "calibrate"]
    stages.check_order(["ingest", "calibrate", "trim", "point-identify"], "p.toml")
    stages.check_order(["ingest", "point-identify"], "p.toml")
    with pytest.raises(TsidError, match=r"p.toml: 'stages': calibrate reads 'flights', which ingest makes"):
        stages.check_order(["calibrate", "ingest"], "p.toml")


def _fake(work: Workspace, stage: str, artefacts: dict[str, dict[str, list[str]]]) -> None:
    folder = work.stage_dir(stage)
    folder.mkdir(parents=True)
    for parts in artefacts.values():
        for names in parts.values():
            for n in names:
                (folder / n).write_text("x")
    (folder / "manifest.json").write_text(json.dumps({
        "stage": stage, "manifest_format": MANIFEST_FORMAT, "outputs": [], "artefacts": artefacts}))


@pytest.fixture
def everything(tmp_path) -> Workspace:
    """A workspace where ingest, calibrate and trim have all run."""
    work = Workspace(tmp_path / "w")
    flights = {"flights": {"tables": ["a.parquet"], "index": ["flights.json"]}}
    _fake(work, "ingest", flights)
    _fake(work, "calibrate", flights)
    _fake(work, "trim", {"segments": {"table": ["segments.parquet"]}})
    return work


def test_feeds_come_from_the_pipeline_not_from_what_exists(everything):
    work = everything
    found = stages.inputs(work, "point-identify", ["ingest", "point-identify"])
    assert set(found) == {"flights"} and found["flights"].stage == "ingest"
    assert found["flights"]["tables"] == [work.stage_dir("ingest") / "a.parquet"]
    found = stages.inputs(work, "point-identify", ["ingest", "calibrate", "trim", "point-identify"])
    assert (found["flights"].stage, found["segments"].stage) == ("calibrate", "trim")
    found = stages.inputs(work, "trim", ["ingest", "calibrate", "trim"], {"source": "ingest"})
    assert found["flights"].stage == "ingest"
    with pytest.raises(TsidError, match=r"\[trim\] source = 'calibrate': it does not run before trim in the pipeline"):
        stages.inputs(work, "trim", ["ingest", "trim"], {"source": "calibrate"})
    with pytest.raises(TsidError, match=r"\[trim\] source = 'trim': it does not make 'flights'"):
        stages.inputs(work, "trim", ["ingest", "trim"], {"source": "trim"})


def test_without_a_pipeline_the_workspace_record_decides(everything):
    work = everything
    assert stages.chain_of(work, "point-identify") == ["point-identify"]
    with pytest.raises(TsidError, match="point-identify needs 'flights', made by ingest or calibrate; this workspace "
                                        "has none of them before point-identify: run one of them first"):
        stages.inputs(work, "point-identify")
    for s in ("trim", "ingest", "calibrate"):  # as the stage commands record them, in any order
        work.note_stage(s)
    assert stages.chain_of(work, "point-identify") == ["ingest", "calibrate", "trim", "point-identify"]
    found = stages.inputs(work, "point-identify")
    assert (found["flights"].stage, found["segments"].stage) == ("calibrate", "trim")
    work.write_record({"pipeline": "p/pipeline.toml", "stages": ["ingest", "point-identify"]})
    work.note_stage("trim")  # a pipeline's workspace keeps the pipeline's list
    assert work.read_record()["stages"] == ["ingest", "point-identify"]
    assert stages.inputs(work, "point-identify")["flights"].stage == "ingest"


def test_a_provider_that_has_not_run_is_named(tmp_path):
    work = Workspace(tmp_path / "w")
    with pytest.raises(TsidError, match=r"trim reads 'flights' from calibrate, which has not run in this workspace"):
        stages.inputs(work, "trim", ["ingest", "calibrate", "trim"])


def test_unknown_and_planned_stages(monkeypatch):
    with pytest.raises(TsidError, match="unknown stage 'trimm'; stages are: ingest, calibrate, trim, point-identify, "
                       "multipoint-identify, increment-identify, diagnose"):
        stages.get("trimm")
    monkeypatch.setattr(stages, "PLANNED", ("flight-test-report",))
    with pytest.raises(TsidError, match="stage 'flight-test-report' is not built yet"):
        stages.get("flight-test-report")


def test_outputs_are_the_declared_artefacts_with_their_columns(tmp_path):
    """ATTAS test case 3 (ingest -> point-identify): the manifest sorts every output into the
    declared artefacts, and the tables hold the declared columns."""
    from tsid_cli.pipeline import load_pipeline, run_pipeline

    work = Workspace(tmp_path / "w")
    pipe = load_pipeline(ROOT / "pipelines" / "attas-tc3")
    pipe.config["point-identify"] = {**pipe.config["point-identify"], "figures": False}
    run_pipeline(pipe, work)
    for name in ("ingest", "point-identify"):
        decl = stages.declaration(name)
        manifest = work.read_manifest(name)
        tagged = {f for parts in manifest["artefacts"].values() for files in parts.values() for f in files}
        assert tagged == {o["path"] for o in manifest["outputs"]}
        assert set(manifest["artefacts"]) <= {a.name for a in decl.makes}
        for art in decl.makes:
            for part, spec in art.parts.items():
                for f in manifest["artefacts"].get(art.name, {}).get(part, []):
                    if spec.columns and f.endswith(".parquet"):
                        assert set(spec.columns) <= set(pd.read_parquet(work.stage_dir(name) / f).columns), f


def test_the_fit_schema_covers_every_fit_option():
    from tsid_cli.estimation.problem import FIT_KEYS
    from tsid_cli.stages.point_identify import FIT

    assert set(FIT) == FIT_KEYS | {"model", "where"}
