"""Files in and out: TOML reading, atomic writes, hashes and Parquet tables with units.

- `read_toml(path, what, raw=False)`: a TOML file of ours as a dict (with `raw`, also its bytes,
  for hashing); a missing, unreadable, non-UTF-8 or invalid file is a `TsidError` naming the file.
  `loads_toml(text, where)` the same for TOML text.
- `atomic_open(path)`: the one atomic writer, a binary file on a temporary name in the same
  folder, flushed to disk (fsync) and renamed into place when done, so a reader sees the old
  file or the new one, never a part; `atomic_write(path, data)` writes text (UTF-8) or bytes
  through it.
- `sha256_file(path)`: hex sha256 of a file's bytes.
- `write_parquet(path, columns, units, ...)`: one table, each column's unit and description in
  its field metadata, JSON-encoded schema metadata; compression options passed through.
- `writable_dir(path, what)`: a folder that exists (created if need be) and takes files.

Every file written here is opened by `create(path)`; a file-system fault (permissions, a full
or read-only disk, a file where a folder should be) is a one-line `FileFault` (exit code 2)
naming the file as the user knows it (without the temporary prefix) and the errno's meaning.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO

from ..errors import FileFault, TsidError, fault

TMP_PREFIX = ".tmp-"


def read_toml(path: Path | str, what: str = "file", *, raw: bool = False):
    """The decoded TOML document of `path` (and with `raw` the pair (document, file bytes)).

    `what` names the kind of file in the messages ("pipeline file", "channel map", ...)."""
    path = Path(path)
    if path.is_dir():
        raise FileFault(f"{path}: is a folder, not a {what}")
    if not path.is_file():
        raise TsidError(f"{path}: {what} not found")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise TsidError(f"{path}: cannot read the {what} ({err.strerror or err})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise TsidError(f"{path}: {what} is not UTF-8 text") from None
    doc = loads_toml(text, str(path))
    return (doc, data) if raw else doc


def loads_toml(text: str, where: str) -> dict[str, Any]:
    """The decoded TOML document of `text`; invalid TOML is a `TsidError` prefixed by `where`."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise TsidError(f"{where}: not valid TOML ({err})") from None


def temporary(path: Path) -> Path:
    """A temporary name beside `path` (same folder, so the final rename is atomic)."""
    return path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}")


def final_name(path: Path | str) -> Path:
    """The file a temporary name stands for (`.tmp-x.parquet.123` and `.tmp-x.parquet`: x.parquet)."""
    path = Path(path)
    if not path.name.startswith(TMP_PREFIX):
        return path
    name = path.name[len(TMP_PREFIX):]
    stem, dot, pid = name.rpartition(".")
    return path.with_name(stem if dot and pid.isdigit() else name)


def create(path: Path | str) -> BinaryIO:
    """A new binary file at `path` (replacing one there): the one opener of written files."""
    return open(path, "wb")


def write_fault(err: OSError, path: Path | str) -> FileFault:
    """`err`, raised while writing `path`, as a FileFault naming the file meant (another file's
    fault, read meanwhile, names that file)."""
    named = err.filename
    if named is not None and final_name(named) != final_name(path):
        return fault(err)
    return fault(err, final_name(path), "write")


@contextlib.contextmanager
def atomic_open(path: Path | str) -> Iterator[BinaryIO]:
    """A binary file to write `path` through: a temporary file beside it, flushed to disk and
    renamed into place when the block ends; removed, and `path` untouched, when it raises."""
    path = Path(path)
    tmp = temporary(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with create(tmp) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        raise write_fault(err, path) from err
    finally:
        with contextlib.suppress(OSError):
            if tmp.exists():
                tmp.unlink()


def atomic_write(path: Path | str, data: str | bytes) -> None:
    """Write text (UTF-8) or bytes to `path` atomically (`atomic_open`)."""
    with atomic_open(path) as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)


def sha256_file(path: Path | str, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while block := f.read(chunk):
                h.update(block)
    except OSError as err:
        raise fault(err, path, "read") from err
    return h.hexdigest()


def sha256_files(paths: list[Path] | list[str]) -> str:
    """Hex sha256 of one file's bytes, or of several files (a model and its includes): the sha256
    of their hex digests, one per line, in order; any file's edit changes it."""
    if len(paths) == 1:
        return sha256_file(paths[0])
    return hashlib.sha256("".join(f"{sha256_file(p)}\n" for p in paths).encode()).hexdigest()


def writable_dir(path: Path | str, what: str = "folder") -> list[Path]:
    """Make sure `path` is a folder that takes new files (created with its parents if need be,
    then a probe file written and removed); the folders it created, outermost first. A file in
    its place, or a folder that cannot be created or written, is a FileFault naming `what`."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FileFault(f"{path}: the {what} is a file, not a folder")
    made = [p for p in [*reversed(path.parents), path] if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise fault(err, err.filename or path, f"create the {what}") from err
    probe = path / f"{TMP_PREFIX}probe.{os.getpid()}"
    try:
        create(probe).close()
        probe.unlink()
    except OSError as err:
        for p in reversed(made):
            with contextlib.suppress(OSError):
                p.rmdir()
        raise fault(err, path, f"write in the {what}") from err
    return made


def write_parquet(path: Path | str, columns, units: Mapping[str, str] | None = None, *,
                  fields: Mapping[str, Mapping[str, str]] | None = None, metadata: Mapping[str, Any] | None = None,
                  types: Mapping[str, Any] | None = None, encode: bool = True, atomic: bool = False,
                  **options) -> None:
    """Write `columns` (name -> array or list, or a pandas DataFrame) as one Parquet table.

    units: name -> SI unit, stored as the field metadata `unit` (no entry or "" stores none);
    fields: name -> field metadata (unit, description, source, ...; a `unit` here wins);
    types: name -> pyarrow type (default: inferred, float64 for float arrays); metadata: schema
    metadata, each value JSON-encoded unless `encode` is False (a DataFrame's pandas metadata is
    kept); atomic: write a temporary file beside `path` and rename it into place; options: passed
    to `pyarrow.parquet.write_table` (compression, use_dictionary, ...)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    units, fields, types = units or {}, fields or {}, types or {}
    if hasattr(columns, "columns") and hasattr(columns, "iloc"):
        table = pa.Table.from_pandas(columns, preserve_index=False)
        names, arrays, meta = table.column_names, table.columns, dict(table.schema.metadata or {})
    else:
        names = list(columns)
        arrays = [pa.array(columns[n], type=types.get(n)) for n in names]
        meta = {}
    if metadata is not None:
        meta.update({k: (json.dumps(v) if encode else v) for k, v in metadata.items()})
    pa_fields = []
    for name, array in zip(names, arrays, strict=True):
        md = dict(fields.get(name, {}))
        if units.get(name) and "unit" not in md:
            md = {"unit": units[name], **md}
        pa_fields.append(pa.field(name, array.type, metadata={k: str(v) for k, v in md.items()} or None))
    table = pa.Table.from_arrays(arrays, schema=pa.schema(pa_fields, metadata=meta or None))
    if atomic:
        with atomic_open(path) as f:
            pq.write_table(table, f, **options)
        return
    try:
        with create(path) as f:
            pq.write_table(table, f, **options)
    except OSError as err:
        raise write_fault(err, path) from err
