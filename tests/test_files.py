"""common.files: TOML reading with one kind of error, the atomic writer, Parquet with units."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tsid_cli.common.files import atomic_open, atomic_write, loads_toml, read_toml, sha256_file, write_parquet
from tsid_cli.errors import TsidError


def test_read_toml_document_raw_bytes_and_errors(tmp_path):
    good = tmp_path / "a.toml"
    good.write_bytes(b'[x]\nk = 1.5\n')
    assert read_toml(good, "model file") == {"x": {"k": 1.5}}
    doc, raw = read_toml(good, "model file", raw=True)
    assert raw == good.read_bytes() and doc["x"]["k"] == 1.5
    with pytest.raises(TsidError, match=r"nope.toml: channel map not found$"):
        read_toml(tmp_path / "nope.toml", "channel map")
    bad = tmp_path / "b.toml"
    bad.write_bytes(b"k = '\xff'\n")
    with pytest.raises(TsidError, match=r"b.toml: campaign file is not UTF-8 text$"):
        read_toml(bad, "campaign file")
    bad.write_text("[x\n", encoding="utf-8")
    with pytest.raises(TsidError, match=r"b.toml: not valid TOML \(.*line 1"):
        read_toml(bad)
    with pytest.raises(TsidError, match=r"^label: not valid TOML"):
        loads_toml("= 1", "label")


def test_atomic_writes_leave_the_old_file_on_failure_and_no_temporary(tmp_path):
    path = tmp_path / "sub" / "out.json"
    atomic_write(path, "first\n")
    atomic_write(path, b"second\n")
    assert path.read_bytes() == b"second\n"
    with pytest.raises(RuntimeError), atomic_open(path) as f:
        f.write(b"partial")
        raise RuntimeError("writer failed")
    assert path.read_bytes() == b"second\n"
    assert sorted(p.name for p in path.parent.iterdir()) == ["out.json"]
    assert sha256_file(path) == hashlib.sha256(b"second\n").hexdigest()


def test_parquet_with_units_fields_types_and_metadata(tmp_path):
    path = tmp_path / "t.parquet"
    cols = {"t": np.arange(3.0), "alpha": np.array([0.1, 0.2, 0.3]), "kind": ["a", None, "b"],
            "f32": np.ones(3, np.float32)}
    write_parquet(path, cols, {"t": "s", "alpha": "rad", "kind": ""}, fields={"alpha": {"description": "aoa"}},
                  types={"kind": pa.string()}, metadata={"flight": "x1", "n": 3}, atomic=True, compression="zstd")
    table = pq.read_table(path)
    fld = {f.name: f for f in table.schema}
    assert fld["t"].metadata == {b"unit": b"s"}
    assert fld["alpha"].metadata == {b"unit": b"rad", b"description": b"aoa"}
    assert fld["kind"].metadata is None and fld["kind"].type == pa.string()
    assert fld["f32"].type == pa.float32() and fld["t"].type == pa.float64()
    assert json.loads(table.schema.metadata[b"flight"]) == "x1" and json.loads(table.schema.metadata[b"n"]) == 3
    assert table.column("kind").to_pylist() == ["a", None, "b"]
    write_parquet(path, {"x": [1.0]}, metadata={"stage": "trim"}, encode=False)
    assert pq.read_table(path).schema.metadata == {b"stage": b"trim"}


def test_parquet_from_a_dataframe_keeps_pandas_metadata(tmp_path):
    path = tmp_path / "d.parquet"
    df = pd.DataFrame({"t": [0.0, 0.1], "name": ["a", "b"]})
    write_parquet(path, df, {"t": "s"})
    table = pq.read_table(path)
    assert table.schema.field("t").metadata == {b"unit": b"s"} and b"pandas" in table.schema.metadata
    pd.testing.assert_frame_equal(pd.read_parquet(path), df)
