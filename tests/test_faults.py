"""Fault injection: every bad input and file-system fault gets its exit code and one line.

A small pipeline (one 10 s log, a channel map, a one-state pitch model; ingest ->
point-identify) is run once; each case copies it together with its workspace (a copied
workspace with its pipeline is up to date), breaks one thing (a log, the channel map, the model
file, the pipeline file, a `where` filter, the workspace, the command line) and runs
`tsid run` in-process. Every case asserts the exit code (README's table), exactly one line on
stderr (`tsid: error: ...`) holding the named file and a word saying what is wrong, no
traceback, and that the workspace is byte-for-byte as before (every file's sha256).

Beyond the table: unreadable files and a read-only workspace for real (as the user `nobody`
through setpriv, since root reads mode-000 files; skipped with the reason elsewhere), a full
disk during ingest and during point-identify (a simulated ENOSPC from common.files.create
always; a small tmpfs where mounting is permitted), a read-only file system (a tmpfs remounted
read-only), Ctrl-C and SIGTERM in the middle of a fit.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from conftest import TRANSALL, TSID

from tsid_cli.cli import main
from tsid_cli.common import files

RATE_HZ = 20.0
MAP = """[map]
aircraft = "TEST"
sample_rate_hz = 20.0

[channels.t]
source = "time"
unit = "s"

[channels.q]
source = "Q"
unit = "deg/s"

[channels.de]
source = "DE"
unit = "deg"

[channels.alpha]
source = "ALPHA"
unit = "deg"
"""
MODEL = """kind = "state-space"
inputs = ["de"]

[states]
q = "Mq*q + Mde*de"

[outputs]
q = "q"

[parameters]
Mq = -1.5
Mde = -4.0
"""
PIPELINE = """name = "tiny"
stages = ["ingest", "point-identify"]
logs = ["log.csv"]

[ingest]
channels = "channels.toml"

[point-identify]
model = "model.toml"
figures = false
input_noise = false
workers = 1
"""


def log_text(n: int = 200) -> str:
    """A 20 Hz log of q (deg/s) answering elevator doublets (deg) through q' = -2 q - 5 de."""
    t = np.arange(n) / RATE_HZ
    de = sum(a * ((t >= t0) & (t < t0 + 1)) for t0, a in ((1, 2.0), (2, -2.0), (6, 1.5), (7, -1.5)))
    de = de + 0.2 * np.sin(2 * np.pi * 0.7 * t)  # never constant (a stuck-sensor warning)
    q = np.zeros(n)
    for k in range(n - 1):
        q[k + 1] = q[k] + (-2.0 * q[k] - 5.0 * np.radians(de[k])) / RATE_HZ
    q = np.degrees(q) + np.random.default_rng(1).normal(0, 0.05, n)
    rows = [f"{a:.2f},{b:.5f},{c:.4f},{3 + 0.1 * b:.4f}" for a, b, c in zip(t, q, de, strict=True)]
    return "time,Q,DE,ALPHA\ns,deg/s,deg,deg\n" + "\n".join(rows) + "\n"


def make_pipeline(folder: Path) -> Path:
    folder.mkdir(parents=True)
    (folder / "log.csv").write_text(log_text())
    (folder / "channels.toml").write_text(MAP)
    (folder / "model.toml").write_text(MODEL)
    (folder / "pipeline.toml").write_text(PIPELINE)
    return folder


def snapshot(root: Path) -> dict[str, str]:
    """Every file under `root` (its path inside) -> sha256."""
    if not root.exists():
        return {}
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def run_cli(argv: list[str], capsys, monkeypatch) -> tuple[int, str]:
    monkeypatch.setattr(sys, "argv", ["tsid", *map(str, argv)])
    with pytest.raises(SystemExit) as done:
        main()
    return done.value.code, capsys.readouterr().err


def assert_one_line(code: int, err: str, expected: int, words: list[str]) -> str:
    lines = err.splitlines()
    assert code == expected, err
    assert len(lines) == 1, err
    assert lines[0].startswith("tsid: error: ") and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The pipeline and a workspace after a good run: (root holding pipe/ and work/)."""
    root = tmp_path_factory.mktemp("faults")
    make_pipeline(root / "pipe")
    rc = subprocess.run([str(TSID), "run", str(root / "pipe"), "--work", str(root / "work")], capture_output=True,
                        text=True)
    assert rc.returncode == 0, rc.stderr
    assert (root / "work" / "point-identify" / "manifest.json").is_file()
    return root


@pytest.fixture
def case_dir(made, tmp_path):
    """A copy of the pipeline and its workspace (up to date): tmp/pipe, tmp/work."""
    for name in ("pipe", "work"):
        shutil.copytree(made / name, tmp_path / name, symlinks=True)
    return tmp_path


# ------------------------------------------------------------------------------------------------
# the table: (id, what is broken, how, exit code, words the one line holds)

Break = Callable[[Path, Path], "list[str] | None"]  # (pipe, work) -> argv instead of `run pipe --work work`


def write(name: str, text: str | bytes) -> Break:
    def go(pipe: Path, work: Path):
        p = pipe / name
        p.write_bytes(text) if isinstance(text, bytes) else p.write_text(text)
    return go


def edit(name: str, change: Callable[[str], str]) -> Break:
    def go(pipe: Path, work: Path):
        p = pipe / name
        p.write_text(change(p.read_text()))
    return go


def delete(name: str) -> Break:
    return lambda pipe, work: (pipe / name).unlink()


def folder(name: str) -> Break:
    def go(pipe: Path, work: Path):
        (pipe / name).unlink()
        (pipe / name).mkdir()
    return go


def rows(change: Callable[[list[str]], list[str]]) -> Break:
    """Change the log's lines (0: header, 1: units, 2..: data)."""
    return edit("log.csv", lambda text: "\n".join(change(text.splitlines())) + "\n")


def cell(line: int, col: int, value: str) -> Break:
    def change(lines):
        parts = lines[line].split(",")
        parts[col] = value
        lines[line] = ",".join(parts)
        return lines
    return rows(change)


def map_expr(expr: str) -> Break:
    """Add a derived channel with `expr` to the channel map."""
    return edit("channels.toml", lambda t: t + f'\n[channels.alpha_dot]\nexpr = {json.dumps(expr)}\nunit = "rad/s"\n')


def model_state(expr: str) -> Break:
    return edit("model.toml", lambda t: t.replace('q = "Mq*q + Mde*de"', f"q = {json.dumps(expr)}"))


def stage_key(stage: str, line: str) -> Break:
    return edit("pipeline.toml", lambda t: t.replace(f"[{stage}]\n", f"[{stage}]\n{line}\n"))


def where(expr: str) -> Break:
    return stage_key("point-identify", f"where = {json.dumps(expr)}")


def argv(*args: str) -> Break:
    """Another command line; PIPE and WORK stand for the case's folders."""
    return lambda pipe, work: [str(pipe) if a == "PIPE" else str(work) if a == "WORK" else a for a in args]


def lock(text: str) -> Break:
    return work_file(".lock", text)


def work_file(name: str, text: str) -> Break:
    def go(pipe: Path, work: Path):
        (work / name).write_text(text)
    return go


def _and(*steps: Break) -> Break:
    def go(pipe: Path, work: Path):
        out = None
        for s in steps:
            out = s(pipe, work) or out
        return out
    return go


@dataclass(frozen=True)
class Case:
    id: str
    what: str        # log, map, model, pipeline, where, workspace, usage
    how: Break
    exit: int
    words: tuple[str, ...]
    names: str = ""  # the file the line must name (relative to the case folder); "" for none
    changes: str = ""  # what a stage before the failing one may rewrite: "record" (WORK/pipeline.json, written
    #                    once a stage is done) or a stage's folder and the record


LOG, MAPF, MODELF, PIPEF = "pipe/log.csv", "pipe/channels.toml", "pipe/model.toml", "pipe/pipeline.toml"
SUM_2000 = "+".join(["q"] * 2000)
SUM_9000 = "+".join(["q"] * 9000)

CASES = [
    # logs
    Case("log-missing", "log", delete("log.csv"), 2, ("log file not found",), LOG),
    Case("log-folder", "log", folder("log.csv"), 2, ("is a folder, not a file",), LOG),
    Case("log-empty", "log", write("log.csv", ""), 2, ("empty file",), LOG),
    Case("log-header-only", "log", rows(lambda r: r[:1]), 2, ("header only",), LOG),
    Case("log-non-numeric", "log", cell(10, 1, "abc"), 2, ("line 11", "non-numeric value 'abc'"), LOG),
    Case("log-truncated-line", "log", rows(lambda r: [*r[:-1], r[-1][:6]]), 2, ("expected 4 columns",), LOG),
    Case("log-extra-column", "log", rows(lambda r: [*r[:20], r[20] + ",1", *r[21:]]), 2,
         ("line 21", "expected 4 columns, got 5"), LOG),
    Case("log-time-backward", "log", cell(30, 0, "0.5"), 2, ("line 31", "time goes backward"), LOG),
    Case("log-time-repeats", "log", cell(30, 0, "1.35"), 2, ("line 31", "repeats the previous one"), LOG),
    Case("log-time-empty", "log", cell(30, 0, ""), 2, ("line 31", "channel 't'"), LOG),
    Case("log-binary", "log", write("log.csv", b"\x00\x01\x02\xff" * 64), 2, ("binary data",), LOG),
    Case("log-latin1", "log", write("log.csv", log_text().replace("ALPHA", "ALPHA\xe9").encode("latin-1")), 2,
         ("not UTF-8",), LOG),
    Case("log-column-gone", "log", rows(lambda r: [r[0].replace("Q", "Q2"), *r[1:]]), 2,
         ("channel 'q'", "'Q' not found"), LOG),
    Case("log-units-row", "log", rows(lambda r: [r[0], r[1].replace("deg/s", "rad/s"), *r[2:]]), 2,
         ("channel 'q'", "units row says 'rad/s'"), LOG),
    Case("log-all-nan", "log", rows(lambda r: r[:2] + [",".join(x.split(",")[:1] + ["nan"] + x.split(",")[2:])
                                                      for x in r[2:]]), 2, ("channel 'q'", "every value is NaN"), LOG),
    Case("log-one-row", "log", rows(lambda r: r[:3]), 2, ("only 1 sample",), LOG),
    Case("log-huge-value", "log", cell(40, 1, "1e300"), 2, ("channel 'q'",), LOG),
    Case("log-3-samples", "log", rows(lambda r: r[:5]), 2,
         ("fit 'fit'", "3 samples per output for 2 free parameters", "at least 5 samples per free parameter"),
         changes="ingest"),
    Case("log-8-samples", "log", rows(lambda r: r[:10]), 2, ("8 samples per output for 2 free parameters",),
         changes="ingest"),
    Case("log-gzip-garbage", "log", _and(write("log.csv.gz", b"\x1f\x8b\x08garbage"),
                                         edit("pipeline.toml", lambda t: t.replace('"log.csv"', '"log.csv.gz"'))),
         2, ("cannot read the file",), "pipe/log.csv.gz"),
    Case("log-extension", "log", _and(write("log.xlsx", "x"),
                                      edit("pipeline.toml", lambda t: t.replace('"log.csv"', '"log.xlsx"'))),
         2, ("extension '.xlsx'",), "pipe/log.xlsx"),
    # channel maps
    Case("map-missing", "map", delete("channels.toml"), 2, ("channel map not found",), MAPF),
    Case("map-folder", "map", folder("channels.toml"), 2, ("is a folder, not a file",), MAPF),
    Case("map-bad-toml", "map", edit("channels.toml", lambda t: t.replace('aircraft = "TEST"', "aircraft = ")), 2,
         ("not valid TOML",), MAPF),
    Case("map-not-utf8", "map", write("channels.toml", MAP.replace("TEST", "T\xe9ST").encode("latin-1")), 2,
         ("not UTF-8",), MAPF),
    Case("map-unknown-key", "map", edit("channels.toml", lambda t: t.replace("[map]\n", "[map]\nsample_rate = 1\n")),
         2, ("unknown key 'sample_rate'",), MAPF),
    Case("map-unknown-unit", "map", edit("channels.toml", lambda t: t.replace('unit = "deg/s"', 'unit = "furlong"')),
         2, ("[channels.q]", "unknown unit 'furlong'"), MAPF),
    Case("map-inf-range", "map", edit("channels.toml", lambda t: t.replace('unit = "deg/s"',
                                                                            'unit = "deg/s"\nrange = [-1e400, 1]')),
         2, ("[channels.q]",), MAPF),
    Case("map-expr-big-literal", "map", map_expr("1" + "0" * 400), 2, ("is too large",), MAPF),
    Case("map-expr-1e400", "map", map_expr("q * 1e400"), 2, ("number '1e400' is too large",), MAPF),
    Case("map-expr-power-tower", "map", map_expr("10**10**10 * 0"), 2, ("not finite",), MAPF),
    Case("map-expr-unary-minus", "map", map_expr("-" * 19000 + "q"), 2, ("more than 1000 operators",), MAPF),
    Case("map-expr-sum-2000", "map", map_expr(SUM_2000), 2, ("more than 1000 operators (1999)",), MAPF),
    Case("map-expr-sum-9000", "map", map_expr(SUM_9000), 2, ("more than 1000 operators (8999)",), MAPF),
    Case("map-expr-nesting", "map", map_expr("(" * 500 + "q" + ")" * 500), 2, ("nested",), MAPF),
    Case("map-expr-attribute", "map", map_expr("q.__class__"), 2, ("attribute access",), MAPF),
    Case("map-expr-import", "map", map_expr("__import__('os').system('true')"), 2, ("not allowed",), MAPF),
    Case("map-expr-unknown-channel", "map", map_expr("q + nope"), 2, ("unknown channel 'nope'",), MAPF),
    Case("map-expr-syntax", "map", map_expr("q +* 2"), 2, ("syntax error",), MAPF),
    Case("map-source-and-expr", "map", edit("channels.toml", lambda t: t.replace('source = "ALPHA"',
                                                                                  'source = "ALPHA"\nexpr = "q"')),
         2, ("exactly one of 'source'",), MAPF),
    # model files
    Case("model-missing", "model", delete("model.toml"), 2, ("model file not found",), MODELF),
    Case("model-folder", "model", folder("model.toml"), 2, ("is a folder, not a file",), MODELF),
    Case("model-bad-toml", "model", edit("model.toml", lambda t: t.replace("Mq = -1.5", "Mq = ")), 2,
         ("not valid TOML",), MODELF),
    Case("model-not-utf8", "model",
         write("model.toml", MODEL.replace("[states]", "# \xe9\n[states]").encode("latin-1")), 2, ("not UTF-8",),
         MODELF),
    Case("model-inf-parameter", "model", edit("model.toml", lambda t: t.replace("Mq = -1.5", "Mq = 1e400")), 2,
         ("Mq",), MODELF),
    Case("model-power-tower", "model", model_state("Mq*q + Mde*de + 10**10**10 * 0"), 2, ("not finite",), MODELF),
    Case("model-big-literal", "model", model_state("Mq*q + 1" + "0" * 400), 2, ("is too large",), MODELF),
    Case("model-attribute", "model", model_state("Mq*q.__class__"), 2, ("attribute access '.__class__'",), MODELF),
    Case("model-import", "model", model_state("__import__('os')"), 2, ("not allowed",), MODELF),
    Case("model-syntax", "model", model_state("Mq*q +"), 2, ("syntax error",), MODELF),
    Case("model-sum-9000", "model", model_state(SUM_9000), 2, ("more than 1000 operators",), MODELF),
    Case("model-unknown-name", "model", model_state("Mq*q + Mde*de + Mx"), 2, ("Mx",), MODELF),
    Case("model-unknown-kind", "model", edit("model.toml", lambda t: t.replace("state-space", "quantum")), 2,
         ("kind",), MODELF),
    Case("model-parameter-text", "model", edit("model.toml", lambda t: t.replace("Mq = -1.5", 'Mq = "x"')), 2,
         ("Mq",), MODELF),
    Case("model-no-outputs", "model", edit("model.toml", lambda t: t.replace('[outputs]\nq = "q"\n', "")), 2,
         ("outputs",), MODELF),
    Case("model-diverges", "model", edit("model.toml", lambda t: t.replace("Mq = -1.5", "Mq = 400.0")), 4,
         ("model.toml", "diverge")),
    # pipeline files
    Case("pipeline-missing", "pipeline", delete("pipeline.toml"), 2, ("pipeline file not found",), PIPEF),
    Case("pipeline-bad-toml", "pipeline", edit("pipeline.toml", lambda t: t.replace('name = "tiny"', "name = ")), 2,
         ("not valid TOML",), PIPEF),
    Case("pipeline-unknown-top", "pipeline", edit("pipeline.toml", lambda t: "stagez = 1\n" + t), 2,
         ("unknown key 'stagez'",), PIPEF),
    Case("pipeline-unknown-key", "pipeline", stage_key("point-identify", 'modle = "model.toml"'), 2,
         ("[point-identify] unknown key 'modle'",), PIPEF),
    Case("pipeline-unknown-table", "pipeline", edit("pipeline.toml", lambda t: t + "[point-identfy]\n"), 2,
         ("unknown key 'point-identfy'",), PIPEF),
    Case("pipeline-order", "pipeline", edit("pipeline.toml", lambda t: t.replace('["ingest", "point-identify"]',
                                                                                 '["point-identify", "ingest"]')),
         2, ("list ingest before point-identify",), PIPEF),
    Case("pipeline-unknown-stage", "pipeline", edit("pipeline.toml", lambda t: t.replace('"point-identify"]',
                                                                                         '"point-identify", "x"]')),
         2, ("unknown stage 'x'",), PIPEF),
    Case("pipeline-stages-text", "pipeline", edit("pipeline.toml", lambda t: t.replace('["ingest", "point-identify"]',
                                                                                       '"ingest"')),
         2, ("'stages'",), PIPEF),
    Case("pipeline-log-missing", "pipeline", edit("pipeline.toml", lambda t: t.replace('"log.csv"', '"nope.csv"')), 2,
         ("log file not found",), "pipe/nope.csv"),
    Case("pipeline-negative-tol", "pipeline", stage_key("point-identify", "tol = -1.0"), 2, ("'tol'",), PIPEF),
    Case("pipeline-max-iter-zero", "pipeline", stage_key("point-identify", "max_iter = 0"), 2, ("'max_iter'",), PIPEF),
    Case("pipeline-workers-zero", "pipeline", edit("pipeline.toml", lambda t: t.replace("workers = 1", "workers = 0")),
         2, ("'workers'",), PIPEF),
    Case("pipeline-figures-text", "pipeline", edit("pipeline.toml", lambda t: t.replace("figures = false",
                                                                                        'figures = "yes"')),
         2, ("'figures'",), PIPEF),
    Case("pipeline-dt-inf", "pipeline", stage_key("point-identify", "dt = 1e400"), 2, ("'dt'",), PIPEF),
    Case("pipeline-fit-names", "pipeline", stage_key("point-identify", 'fits = [{name = "a"}, {name = "a"}]'), 2,
         ("fit names must be unique",), PIPEF),
    Case("pipeline-fix-unknown", "pipeline", stage_key("point-identify", 'fix = ["Mz"]'), 2,
         ("unknown parameter 'Mz'",), changes="record"),
    Case("pipeline-no-channels", "pipeline", edit("pipeline.toml", lambda t: t.replace('channels = "channels.toml"\n',
                                                                                       "")), 2, ("'channels'",), PIPEF),
    Case("pipeline-source", "pipeline", stage_key("point-identify", 'source = "calibrate"'), 2,
         ("source = 'calibrate'",), changes="record"),
    # --where filters (the pipeline's [point-identify] where; ingest is done, so the record is rewritten)
    *(Case(f"where-{name}", "where", where(expr), 2, ("--where", *words), changes="record")
      for name, expr, words in (
        ("no-such-text", "flight == 'nope'", ("no text column holds 'nope'",)),
        ("unknown-column", "nope > 1", ("unknown column 'nope'",)),
        ("import", "__import__('os')", ("not allowed",)),
        ("selects-none", "duration > 1e9", ("selects no segment",)),
        ("text-order", "flight > 'log'", ("text can only be compared",)),
        ("big-literal", "t0 > 1" + "0" * 400, ("is too large",)),
        ("sum-2000", "+".join(["t0"] * 2000) + " > 0", ("more than 1000 operators",)),
        ("syntax", "t0 ==", ("syntax error",)),
        ("triple-quote", "flight == '''log'''", ("is not allowed",)),
        ("bare-text", "flight", ("must be compared",)),
        ("attribute", "t0.real > 0", ("attribute access",)),
        ("delay", "delay(t0, 1) > 0", ("delay() is not available in a filter",)),
    )),
    Case("where-cli-differs", "where", argv("point-identify", "--work", "WORK", "--where", "t0 > 0"), 2,
         ("--where", "uses the pipeline's settings")),
    # workspaces
    Case("work-is-a-file", "workspace", lambda pipe, work: [
        "run", str(pipe), "--work", str(_file(pipe.parent / "afile"))], 2, ("names a file, not a workspace folder",),
        "afile"),
    Case("status-work-is-a-file", "workspace", lambda pipe, work: [
        "status", "--work", str(_file(pipe.parent / "afile"))], 2, ("names a file, not a workspace folder",), "afile"),
    Case("work-under-a-file", "workspace", lambda pipe, work: [
        "run", str(pipe), "--work", str(_file(pipe.parent / "afile") / "w")], 2,
        ("cannot create the workspace folder", "ENOTDIR"), "afile/w"),
    Case("work-name-too-long", "workspace",
         lambda pipe, work: ["run", str(pipe), "--work", str(pipe.parent / ("w" * 300))], 2, ("ENAMETOOLONG",)),
    Case("lock-empty", "workspace", lock(""), 3, ("unreadable lock file", "empty"), "work/.lock"),
    Case("lock-garbage", "workspace", lock("{garbage"), 3, ("unreadable lock file", "not a tsid lock"), "work/.lock"),
    Case("lock-live", "workspace", lock(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": "now"})),
         3, ("in use by pid", "wait for it"), "work"),
    Case("lock-other-host", "workspace", lock(json.dumps({"pid": 1, "host": "elsewhere.invalid", "since": "now"})), 3,
         ("on elsewhere.invalid",), "work"),
    Case("manifest-garbage", "workspace", work_file("point-identify/manifest.json", "{"), 2, ("unreadable manifest",),
         "work/point-identify/manifest.json"),
    Case("record-garbage", "workspace", work_file("pipeline.json", "[1, 2"), 2, ("unreadable workspace record",),
         "work/pipeline.json"),
    Case("record-not-a-record", "workspace", work_file("pipeline.json", "[1, 2]"), 2,
         ("not a tsid workspace record",), "work/pipeline.json"),
    # the command line
    Case("usage-missing-argument", "usage", argv("run"), 2, ("tsid run", "Missing argument", "--help")),
    Case("usage-unknown-option", "usage", argv("run", "PIPE", "--nope"), 2, ("No such option: --nope",)),
    Case("usage-unknown-command", "usage", argv("frobnicate"), 2, ("No such command 'frobnicate'",)),
    Case("usage-bad-number", "usage", argv("point-identify", "--work", "WORK", "--dt", "abc"), 2,
         ("Invalid value for '--dt'",)),
    Case("usage-model-is-a-folder", "usage", argv("point-identify", "--work", "WORK", "--model", "PIPE"), 2,
         ("model file is a folder",)),
]


def _file(path: Path) -> Path:
    path.write_text("not a folder\n")
    return path


def test_the_table_is_big_and_covers_every_kind():
    kinds = {c.what for c in CASES}
    assert kinds == {"log", "map", "model", "pipeline", "where", "workspace", "usage"}
    assert len(CASES) >= 60 and len({c.id for c in CASES}) == len(CASES)
    assert {c.exit for c in CASES} == {2, 3, 4}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_fault(case, case_dir, capsys, monkeypatch):
    pipe, work = case_dir / "pipe", case_dir / "work"
    args = case.how(pipe, work) or ["run", pipe, "--work", work]
    before = snapshot(work)  # with what a case put there (a lock, a broken record): its input
    code, err = run_cli(args, capsys, monkeypatch)
    line = assert_one_line(code, err, case.exit, list(case.words))
    if case.names:
        assert str(case_dir / case.names) in line, line
    after = snapshot(work)
    assert not any(Path(k).name.startswith(".tmp-") for k in after)
    if case.changes:
        def keep(snap):
            return {k: v for k, v in snap.items() if not k.startswith(f"{case.changes}/") and k != "pipeline.json"}

        after, before = keep(after), keep(before)
    assert after == before


# ------------------------------------------------------------------------------------------------
# unreadable inputs and a read-only workspace, for real: as another user (root reads mode 000)

def _as_user() -> list[str] | None:
    """The command prefix that runs as an unprivileged user, or None (then mode 000 works as is)."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    return [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"]


@pytest.fixture
def shared(made):
    """A copy of the pipeline and workspace in a folder every user can enter and write."""
    prefix = _as_user()
    if prefix is None:
        pytest.skip("running as root without setpriv: mode 000 does not stop root's reads")
    root = Path(tempfile.mkdtemp(prefix="tsid-faults-"))
    try:
        for name in ("pipe", "work"):
            shutil.copytree(made / name, root / name)
        for p in [root, *root.rglob("*")]:
            p.chmod(0o777 if p.is_dir() else 0o666)
        yield root, prefix
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.parametrize("name, words", [
    ("log.csv", ["cannot read", "Permission denied"]),
    ("channels.toml", ["cannot read the channel map", "Permission denied"]),
    ("model.toml", ["cannot read", "Permission denied"]),
    ("pipeline.toml", ["cannot read the pipeline file", "Permission denied"]),
])
def test_unreadable_input_is_one_line(shared, name, words):
    root, prefix = shared
    before = snapshot(root / "work")
    (root / "pipe" / name).chmod(0o000)
    rc = subprocess.run([*prefix, str(TSID), "run", str(root / "pipe"), "--work", str(root / "work")],
                        capture_output=True, text=True)
    assert_one_line(rc.returncode, rc.stderr, 2, [str(root / "pipe" / name), *words])
    assert snapshot(root / "work") == before


@pytest.mark.parametrize("how, words", [
    ("read-only", ["cannot write in the workspace folder", "Permission denied"]),
    ("new-in-read-only", ["cannot create the workspace folder", "Permission denied"]),
])
def test_workspace_without_write_permission(shared, how, words):
    root, prefix = shared
    before = snapshot(root / "work")
    work = root / "work" if how == "read-only" else root / "work" / "inner"
    for p in [root / "work", *(root / "work").rglob("*")]:
        if p.is_dir():
            p.chmod(0o555)
    try:
        rc = subprocess.run([*prefix, str(TSID), "run", str(root / "pipe"), "--work", str(work), "--force"],
                            capture_output=True, text=True)
    finally:
        for p in [root / "work", *(root / "work").rglob("*")]:
            if p.is_dir():
                p.chmod(0o777)
    assert_one_line(rc.returncode, rc.stderr, 2, [str(work), *words])
    assert snapshot(root / "work") == before


def test_simulate_out_folder_that_cannot_be_written(shared):
    root, prefix = shared
    out = root / "out"
    out.mkdir(mode=0o555)
    out.chmod(0o555)
    for target, words in ((out, ["cannot write in the output folder (--out)"]),
                          (out / "new", ["cannot create the output folder (--out)"])):
        rc = subprocess.run([*prefix, str(TSID), "simulate", str(TRANSALL / "campaign.toml"), "--out", str(target)],
                            capture_output=True, text=True)
        assert_one_line(rc.returncode, rc.stderr, 2, [str(target), "Permission denied", *words])
    assert list(out.iterdir()) == []


def test_simulate_out_is_a_file(tmp_path, capsys, monkeypatch):
    for target, words in ((_file(tmp_path / "f"), ["is a file, not a folder"]),
                          (tmp_path / "f" / "x", ["cannot create the output folder (--out)", "ENOTDIR"])):
        code, err = run_cli(["simulate", TRANSALL / "campaign.toml", "--out", target], capsys, monkeypatch)
        assert_one_line(code, err, 2, [str(target), *words])


# ------------------------------------------------------------------------------------------------
# a full disk: simulated ENOSPC from the writer (always), a small tmpfs (where mounting works)

class FullDisk:
    """common.files.create whose files take `room` bytes in all, then raise ENOSPC."""

    def __init__(self, room: int):
        self.room = room
        self.real = files.create

    def __call__(self, path):
        f = self.real(path)
        disk = self

        class Limited:
            def __getattr__(self, name):
                return getattr(f, name)

            def write(self, data):
                n = len(memoryview(data).cast("B"))
                if n > disk.room:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                disk.room -= n
                return f.write(data)

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                f.close()

        return Limited()


@pytest.mark.parametrize("stage, room", [("ingest", 1000), ("point-identify", 2000)])
def test_simulated_full_disk(case_dir, capsys, monkeypatch, stage, room):
    pipe, work = case_dir / "pipe", case_dir / "work"
    if stage == "ingest":  # a new log: ingest reruns and its Parquet file does not fit
        (pipe / "log.csv").write_text(log_text(220))
    else:
        (pipe / "model.toml").write_text(MODEL.replace("Mq = -1.5", "Mq = -1.6"))
    before = snapshot(work)
    monkeypatch.setattr(files, "create", FullDisk(room))
    code, err = run_cli(["run", pipe, "--work", work], capsys, monkeypatch)
    assert_one_line(code, err, 2, [str(work / stage), "No space left on device", "ENOSPC", "disk is full"])
    assert snapshot(work) == before


def test_simulated_full_disk_while_the_manifest_is_written(case_dir, capsys, monkeypatch):
    """The manifest is written to a temporary name before any output is renamed into place."""
    pipe, work = case_dir / "pipe", case_dir / "work"
    (pipe / "model.toml").write_text(MODEL.replace("Mq = -1.5", "Mq = -1.6"))
    before = snapshot(work)
    real = files.create
    import tsid_cli.workspace as ws

    def create(path):
        if Path(path).name.startswith(".tmp-manifest.json"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(path)

    monkeypatch.setattr(ws, "create", create)
    code, err = run_cli(["run", pipe, "--work", work], capsys, monkeypatch)
    assert_one_line(code, err, 2, [str(work / "point-identify"), "ENOSPC", "previous outputs and manifest are "
                                   "unchanged"])
    assert snapshot(work) == before


@pytest.fixture
def tmpfs():
    """A mount point for small tmpfs file systems (mounted by the test); skipped where not permitted."""
    point = Path(tempfile.mkdtemp(prefix="tsid-tmpfs-"))
    mounted = []

    def mount(size: str, *options: str) -> Path:
        rc = subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join([f"size={size}", *options]), "tmpfs", str(point)],
                            capture_output=True, text=True)
        if rc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({rc.stderr.strip() or rc.returncode}): only the simulated "
                        "full disk runs")
        mounted.append(point)
        return point

    def remount(*options: str) -> None:
        subprocess.run(["mount", "-o", ",".join(["remount", *options]), str(point)], check=True)

    mount.remount = remount
    if shutil.which("mount") is None:
        pytest.skip("no mount command: only the simulated full disk runs")
    try:
        yield mount
    finally:
        for p in mounted:
            subprocess.run(["umount", str(p)], capture_output=True)
        shutil.rmtree(point, ignore_errors=True)


def test_full_tmpfs_during_ingest_and_point_identify(made, tmpfs, capsys, monkeypatch):
    """The pipeline and its workspace on a tmpfs filled up to a few kB: a changed log makes
    ingest fail writing its Parquet file, a changed model point-identify its outputs; each
    leaves the workspace as it was."""
    disk = tmpfs("2m")
    for name in ("pipe", "work"):
        shutil.copytree(made / name, disk / name)
    pipe, work = disk / "pipe", disk / "work"

    def full(stage: str) -> None:
        (disk / "filler").unlink(missing_ok=True)
        before = snapshot(work)
        with open(disk / "filler", "wb") as f:  # the lock and the record fit, the outputs do not
            f.write(b"\0" * max(shutil.disk_usage(disk).free - 8192, 0))
        code, err = run_cli(["run", pipe, "--work", work], capsys, monkeypatch)
        assert_one_line(code, err, 2, [str(work / stage), "No space left on device", "ENOSPC"])
        assert snapshot(work) == before

    (pipe / "log.csv").write_text(log_text(220))
    full("ingest")
    (pipe / "log.csv").write_text(log_text())  # ingest up to date again
    (pipe / "model.toml").write_text(MODEL.replace("Mq = -1.5", "Mq = -1.6"))
    full("point-identify")


def test_read_only_file_system(made, tmpfs, capsys, monkeypatch):
    disk = tmpfs("2m")
    for name in ("pipe", "work"):
        shutil.copytree(made / name, disk / name)
    pipe, work = disk / "pipe", disk / "work"
    before = snapshot(work)
    tmpfs.remount("ro")
    code, err = run_cli(["run", pipe, "--work", work, "--force"], capsys, monkeypatch)
    assert_one_line(code, err, 2, [str(work), "cannot write in the workspace folder", "Read-only file system",
                                   "EROFS"])
    code, err = run_cli(["run", pipe, "--work", disk / "new"], capsys, monkeypatch)
    assert_one_line(code, err, 2, [str(disk / "new"), "cannot create the workspace folder", "EROFS"])
    assert snapshot(work) == before


# ------------------------------------------------------------------------------------------------
# Ctrl-C and SIGTERM in the middle of a fit: one line, 130 / 143, the lock and temporary files gone

@pytest.mark.parametrize("sig, code, line, group", [
    (signal.SIGINT, 130, "tsid: interrupted", True),     # Ctrl-C: the terminal signals the whole group
    (signal.SIGTERM, 143, "tsid: terminated", False),
])
def test_interrupted_mid_fit(tmp_path, sig, code, line, group):
    from conftest import PIPELINES
    from test_workers import alive, children, wait_for

    work = tmp_path / "w"
    proc = subprocess.Popen([str(TSID), "run", str(PIPELINES / "hfb320"), "--work", str(work), "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert wait_for(lambda: len(children(proc.pid)) >= 2, 120)
        workers = children(proc.pid)
        time.sleep(0.3)
        (os.killpg if group else os.kill)(proc.pid, sig)
        assert proc.wait(60) == code
    finally:
        proc.kill()
    out, err = proc.communicate()
    assert err.splitlines() == [line]
    stopped = next(row for row in out.splitlines() if "point-identify" in row)
    assert "interrupted" in stopped and "failed" not in out, out
    assert wait_for(lambda: not any(alive(w) for w in workers), 5)
    assert not (work / ".lock").exists() and not list(work.rglob(".tmp-*"))
    assert not (work / "point-identify").exists() and (work / "ingest" / "manifest.json").is_file()
