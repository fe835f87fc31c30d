"""The `tsid` command line: one thin typer command per stage; parse, call the library, print.

Exit codes (README's table): 0 success, 1 internal error (a bug: rerun with --debug for the
traceback), 2 bad input (one line on stderr naming the file, line or channel; a usage error, an
unreadable input, an unusable or read-only workspace and a full disk too), 3 workspace locked,
4 an estimation failed, 130 interrupted (Ctrl-C), 143 terminated (SIGTERM). Heavy libraries are
imported inside the commands so `tsid --help` starts fast.

BLAS runs on one thread unless the user chose (`TSID_BLAS_THREADS`, or the libraries' own
OPENBLAS_NUM_THREADS / OMP_NUM_THREADS / MKL_NUM_THREADS): tsid's products are small (a
sensitivity block of 12,254 x 40) and its parallelism is per work unit (worker processes,
compiled-kernel threads), so BLAS threads only contend; on a 2-core machine with one other job a
12,254 x 40 product took 1.9 ms on one thread and 14.5 ms on two, and the seed-scale multipoint
fit 26 s against 348 s (benchmarks/multipoint.py).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from . import __version__
from .console import console
from .errors import BAD_INPUT, BUG, INTERRUPTED, STALE, TsidError, WorkspaceLocked, fault

BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
for _name in BLAS_THREADS:              # before numpy is first imported (the commands import it)
    os.environ.setdefault(_name, os.environ.get("TSID_BLAS_THREADS", "1"))

app = typer.Typer(
    name="tsid",
    help="Flight-test logs to a flight-validated aerodynamic database, stage by stage.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
out = console()
err_console = console(stderr=True)

WorkOpt = Annotated[Path, typer.Option("--work", "-w", help="Workspace folder.")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Rerun even when up to date.")]
DetachOpt = Annotated[bool, typer.Option(
    "--detach", help="In a workspace made by `tsid run`, leave its pipeline: use this command's settings.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print a machine-readable summary on stdout.")]
SchedulerOpt = Annotated[str | None, typer.Option(
    "--scheduler", envvar="TSID_SCHEDULER", show_envvar=False,
    help="Run the work units on the dask.distributed cluster at this address, e.g. tcp://head:8786; 'local': this "
         "machine (default: TSID_SCHEDULER, a pipeline's \\[run] scheduler, else this machine); docs/scale.md.")]
WorkersOpt = Annotated[int | None, typer.Option(
    "--workers", min=1, help="Local worker processes (default: the usable cores, or a pipeline's \\[run] workers).")]
DEFAULT_WORK = Path("tsid-work")


def _version(value: bool) -> None:
    if value:
        out.print(f"tsid {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version.")
    ] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks for errors.")] = False,
) -> None:
    if debug:
        os.environ["TSID_DEBUG"] = "1"


def run_one(name: str, work: Path, config: dict | None = None, force: bool = False, base: Path | None = None,
            told: str = "the command line", overrides: dict | None = None, detach: bool = False,
            scheduler: str | None = None, workers: int | None = None):
    """Run one stage alone under the workspace lock (pipeline.run_alone: the settings of the
    pipeline that made the workspace, or these): (workspace, stage module, outcome). Relative
    file names in `config` are taken from `base` (default: the current folder); its work units
    run on `scheduler`'s cluster or `workers` local processes (common/executor.py)."""
    from . import stages
    from .common.executor import Executor, using
    from .pipeline import run_alone
    from .workspace import Workspace

    ws = Workspace(work)
    try:
        with progress_shown(), using(Executor(scheduler, workers)):
            outcome = run_alone(ws, name, config, base, told, overrides, detach=detach, force=force)
    finally:
        print_notes(ws)
    return ws, stages.get(name), outcome


@contextlib.contextmanager
def progress_shown(quiet: bool = False):
    """Progress of the stages run inside the block on stderr (tsid_cli/console.py): rich bars on
    a terminal, timestamped lines on a pipe or in CI; nothing when `quiet`."""
    from .common.progress import Progress, using
    from .console import reporter

    shown = Progress() if quiet else reporter(err_console)
    try:
        with using(shown):
            yield shown
    finally:
        shown.close()


def print_notes(ws) -> None:
    """What the lock and the clean-up noted (a lock taken over, temporary files removed)."""
    for note in ws.notes:
        warn("workspace", note)
    ws.notes.clear()


def warn(who: str, text: str) -> None:
    """A warning on stderr as one line, never wrapped: `warning WHO: TEXT`."""
    err_console.print(f"[yellow]warning[/] {escape(who)}: {escape(text)}", soft_wrap=True)


def outcome_row(o) -> dict:
    """A stage outcome as the JSON object of `--json` summaries."""
    return {"stage": o.stage, "status": o.status, "seconds": round(o.seconds, 4),
            "outputs": o.outputs, "message": o.message, "warnings": o.warnings}


def print_outcomes(outcomes, as_json: bool) -> None:
    """A rich table (or JSON) of stage outcomes: stage, status, seconds, outputs."""
    if as_json:
        sys.stdout.write(json.dumps({"stages": [outcome_row(o) for o in outcomes]}, indent=2) + "\n")
        return
    table = Table(title=None)
    table.add_column("stage")
    table.add_column("status")
    table.add_column("seconds", justify="right")
    table.add_column("outputs")
    style = {"ran": "green", "up to date": "cyan", "failed": "red", "interrupted": "yellow"}
    for o in outcomes:
        shown = ", ".join(o.outputs[:4]) + (f" (+{len(o.outputs) - 4})" if len(o.outputs) > 4 else "")
        table.add_row(o.stage, f"[{style.get(o.status, '')}]{o.status}[/]", f"{o.seconds:.2f}", shown)
    out.print(table)
    for o in outcomes:
        for w in o.warnings:
            warn(o.stage, w)


@app.command()
def ingest(
    logs: Annotated[list[Path] | None, typer.Argument(
        help="Raw logs: .csv, .csv.gz, .asc, .mat (v4/v5), .parquet (default: the workspace pipeline's).")] = None,
    channels: Annotated[Path | None, typer.Option(
        "--channels", "-c", help="Channel map (TOML), see docs/channel-maps.md.")] = None,
    work: WorkOpt = DEFAULT_WORK,
    repair: Annotated[bool, typer.Option(
        "--repair", help="Fill NaN runs and time gaps up to the map's repair_max_gap_s by interpolation.")] = False,
    name: Annotated[list[str] | None, typer.Option(
        "--name", help="Flight name of each log, in order (repeat once per log; default: file names).")] = None,
    force: ForceOpt = False,
    detach: DetachOpt = False,
    as_json: JsonOpt = False,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Raw flight logs to canonical SI Parquet in WORK/ingest/, with a quality report.

    Example: tsid ingest sample_logs/flight/fAttasElv1.mat --channels pipelines/attas/channels.toml --work ws

    Example: tsid ingest --work tsid-work (in a workspace made by tsid run: the pipeline's logs and map)
    """
    given = {"logs": [os.path.abspath(p) for p in logs] if logs else None,
             "channels": str(channels.resolve()) if channels else None, "repair": repair or None,
             "names": list(name) if name else None}
    given = {k: v for k, v in given.items() if v is not None}
    if not _made_by_pipeline(work, detach) and ("logs" not in given or "channels" not in given):
        raise TsidError("ingest: give the logs and --channels MAP.toml (a workspace made by `tsid run` has them)")
    ws, stage, outcome = run_one("ingest", work, None, force, overrides=given, detach=detach,
                                 scheduler=scheduler, workers=workers)
    if as_json:
        sys.stdout.write(json.dumps({"stages": [outcome_row(outcome)], **ingest_summary(ws)}, indent=2) + "\n")
        return
    print_outcomes([outcome], False)
    show_ingest(ws)


def ingest_summary(ws) -> dict:
    """The ingested flights with their quality findings (flights.json and quality.json)."""
    folder = ws.stage_dir("ingest")
    flights = json.loads((folder / "flights.json").read_text(encoding="utf-8"))
    quality = json.loads((folder / "quality.json").read_text(encoding="utf-8"))["flights"]
    for f in flights:
        f["findings"] = quality[f["flight"]]["findings"]
    return {"flights": flights}


def show_ingest(ws) -> None:
    """The ingested flights: rows, duration, sample rate, quality findings."""
    flights = ingest_summary(ws)["flights"]
    table = Table(title="ingested flights")
    for col, just in (("flight", "left"), ("rows", "right"), ("duration s", "right"), ("rate Hz", "right"),
                      ("findings", "left")):
        table.add_column(col, justify=just)
    for f in flights:
        found = f["findings"]
        checks = sorted({x["check"] for x in found})
        table.add_row(f["flight"], str(f["rows"]), f"{f['t1'] - f['t0']:.2f}", f"{f['sample_rate_hz']:.4g}",
                      f"{len(found)} ({', '.join(checks)})" if found else "none")
    out.print(table)


@app.command()
def simulate(
    campaign: Annotated[Path, typer.Argument(help="Campaign file (campaign.toml) or the folder holding it.")],
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Folder for the logs and truth sidecars.")],
    seed: Annotated[int | None, typer.Option("--seed", help="Random seed (default: the campaign's).")] = None,
    only: Annotated[list[str] | None, typer.Option("--only", help="Test name or pattern (repeatable).")] = None,
    withhold: Annotated[list[str] | None, typer.Option(
        "--withhold", help="Effect switched off in the truth (repeatable), e.g. speedbrake_downwash.")] = None,
    gzip: Annotated[bool, typer.Option("--gzip", help="Write .csv.gz logs.")] = False,
    full: Annotated[bool, typer.Option("--full", help="The full basic grid instead of the default subset.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """Fly a synthetic flight-test campaign with the truth model: raw 91-channel logs + truth sidecars.

    Example: tsid simulate pipelines/transall/campaign.toml --out logs --seed 7

    Example: tsid simulate pipelines/transall --out twins --only 'sb*' --withhold speedbrake_downwash
    """
    from .common.files import writable_dir
    from .simulate.run import simulate_campaign

    made = writable_dir(out_dir, "output folder (--out)")  # before minutes of simulation
    with _removed_if_empty(made), progress_shown() as shown:
        shown.start("simulate")
        try:
            summary = simulate_campaign(campaign, out_dir, seed=seed, only=only, withhold=withhold,
                                        compress=gzip, full=full, progress=shown)
        except BaseException as err:
            from .workspace import stopped_status

            shown.finish("simulate", stopped_status(err))
            raise
        shown.finish("simulate", "done")
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
        return
    table = Table()
    for col, just in (("test", "left"), ("kind", "left"), ("rows", "right"), ("seconds", "right"), ("log", "left")):
        table.add_column(col, justify=just)
    for t in summary["tests"]:
        table.add_row(t["name"], t["kind"], str(t["rows"]), f"{t['duration_s']:.1f}", t["log"])
    out.print(table)
    for skip in summary["skipped"]:
        warn("simulate", f"skipped {skip['name']}: {skip['reason']}")
    withheld = ", ".join(summary["withheld"]) or "none"
    out.print(f"{len(summary['tests'])} logs in {out_dir} (truth sidecars in {out_dir / 'truth'}); "
              f"seed {summary['seed']}; withheld: {withheld}; {summary['simulated_s']:.0f} s simulated in "
              f"{summary['wall_s']:.1f} s ({summary['sim_s_per_wall_s']} x real time)")


@contextlib.contextmanager
def _removed_if_empty(folders: list[Path]):
    """Remove the folders a command created (innermost first) if it fails leaving them empty."""
    try:
        yield
    except BaseException:
        for p in reversed(folders):
            with contextlib.suppress(OSError):
                p.rmdir()
        raise


def config_opt(stage: str):
    """The --config option of a stage command, naming the stage's own table."""
    return Annotated[Path | None, typer.Option(
        "--config", help=f"TOML file with the stage's settings: its \\[{stage}] table (a pipeline.toml works), or "
                         "top-level keys; files relative to it.")]


ConfigOpt = Annotated[Path | None, typer.Option(
    "--config", help="TOML file with the stage's settings: its table named after the stage, or top-level keys.")]


def _stage_config(path: Path | None, stage: str) -> dict | None:
    """Settings of `stage` from a TOML file (its [stage] table when it has one), checked with
    messages naming the file; None without a file."""
    from . import stages
    from .common.files import read_toml

    if path is None:
        return None
    doc = read_toml(path, "config file")
    table = doc.get(stage, doc)
    if not isinstance(table, dict):
        raise TsidError(f"{path}: [{stage}] must be a table")
    if table is doc:
        table = {k: v for k, v in doc.items() if k not in ("name", "logs", "stages") and k not in stages.names()}
    stages.check(stage, table, f"{path}: [{stage}]", path.resolve().parent)
    return table


def _made_by_pipeline(work: Path, detach: bool) -> bool:
    from .workspace import Workspace

    return not detach and Workspace(work).pipeline_file() is not None


@app.command()
def calibrate(
    work: WorkOpt = DEFAULT_WORK,
    config: config_opt("calibrate") = None,
    force: ForceOpt = False,
    detach: DetachOpt = False,
    as_json: JsonOpt = False,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Data compatibility (flight-path reconstruction) and corrected channels in WORK/calibrate/.

    Example: tsid calibrate --work ws --config pipelines/transall/pipeline.toml

    Example: tsid calibrate --work tsid-work --force (rerun with the workspace pipeline's settings)
    """
    ws, stage, outcome = run_one("calibrate", work, _stage_config(config, "calibrate"), force,
                                 config.resolve().parent if config else None, f"--config {config}", detach=detach,
                                 scheduler=scheduler, workers=workers)
    report = stage.summary(ws)
    if as_json:
        row = outcome_row(outcome)
        sys.stdout.write(json.dumps({"stages": [row], "compatibility": report}, indent=2) + "\n")
        return
    print_outcomes([outcome], False)
    show_calibrate(ws)


def _g2(v: float | None) -> str:
    return "" if v is None else f"{v:.2g}"


def show_calibrate(ws) -> None:
    """The sensor errors with their sigmas, per-segment errors, and the residual RMS per flight."""
    from .common.channels import display
    from .stages import calibrate as stage

    report = stage.summary(ws)
    first = next(iter(report.get("flights", {}).values()), {})
    errors = report.get("errors") or first.get("errors", [])
    table = Table(title=f"sensor errors ({report.get('mode', '')}; std_total: with the input noise)")
    for col, just in (("error", "left"), ("value", "right"), ("std", "right"), ("std_total", "right"),
                      ("unit", "left")):
        table.add_column(col, justify=just)
    for e in errors:
        if e["estimated"]:
            table.add_row(e["name"], f"{e['value']:.5g}", _g2(e["std"]), _g2(e["std_total"]), e["unit"])
    out.print(table)
    if report.get("per_segment"):
        table = Table(title="per-segment sensor errors")
        for col in ("flight", "error", "segment", "t (s)", "value", "std_total", "unit", "identifiable"):
            table.add_column(col, justify="right" if col in ("value", "std_total") else "left")
        for flight, f in report["flights"].items():
            for e in f["segment_errors"]:
                for r in e["segments"]:
                    table.add_row(flight, e["name"], r["segment"], f"{r['t0']:.1f}-{r['t1']:.1f}",
                                  f"{r['value']:.5g}", _g2(r["std_total"]), e["unit"],
                                  "yes" if r["identifiable"] else "[red]no[/]")
        out.print(table)
    table = Table(title="compatibility per flight (residual RMS; angles in deg)")
    table.add_column("flight")
    table.add_column("result")
    names = list(first.get("residual_rms", {}))
    for n in names:
        table.add_column(n, justify="right")
    for flight, f in report.get("flights", {}).items():
        cells = [f"{v * display(n)[0]:.3g}" for n, v in f["residual_rms"].items()]
        table.add_row(flight, "[green]pass[/]" if f["pass"] else "[red]fail[/]", *cells)
    out.print(table)
    out.print(f"residual figures: {ws.stage_dir('calibrate') / 'figures'}")


@app.command()
def trim(
    work: WorkOpt = DEFAULT_WORK,
    config: config_opt("trim") = None,
    where: Annotated[str | None, typer.Option(
        "--where", help="Show only segments matching, e.g. \"kind == 'elevator_3211' and flap_deg == 0\".")] = None,
    force: ForceOpt = False,
    detach: DetachOpt = False,
    as_json: JsonOpt = False,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Trim points and manoeuvres of every flight: WORK/trim/segments.parquet.

    Example: tsid trim --work tsid-work --where "kind == 'elevator_3211' and flap_deg == 0"

    Example: tsid trim --work ws --config trim.toml --json
    """
    ws, stage, outcome = run_one("trim", work, _stage_config(config, "trim"), force,
                                 config.resolve().parent if config else None, f"--config {config}", detach=detach,
                                 scheduler=scheduler, workers=workers)
    if as_json:
        row = outcome_row(outcome)
        sys.stdout.write(json.dumps({"stages": [row], "segments": stage.summary(ws, where)}, indent=2, default=str)
                         + "\n")
        return
    print_outcomes([outcome], False)
    show_trim(ws, where)


def show_trim_counts(ws) -> None:
    """The manoeuvres found: per kind, how many and in how many flights."""
    from .stages import trim as stage

    rows = stage.summary(ws)
    out.print(f"manoeuvres found: {len(rows)} segments in {len({r['flight'] for r in rows})} flights "
              "(tsid show trim lists them)", soft_wrap=True)
    table = Table()
    for col, just in (("kind", "left"), ("segments", "right"), ("flights", "right")):
        table.add_column(col, justify=just)
    kinds: dict[str, list[str]] = {}
    for r in rows:
        kinds.setdefault(r["kind"], []).append(r["flight"])
    for kind, flights in kinds.items():
        table.add_row(kind, str(len(flights)), str(len(set(flights))))
    out.print(table)


def show_trim(ws, where: str | None = None) -> None:
    """The segments per flight: kind, times, flight condition, configuration."""
    from .common.channels import display
    from .stages import trim as stage

    rows = stage.summary(ws, where)
    out.print(f"{len(rows)} segments" + (f" where {where}" if where else ""))
    flights: dict[str, list[dict]] = {}
    for r in rows:
        flights.setdefault(r["flight"], []).append(r)
    for flight, segs in flights.items():
        first = segs[0]
        table = Table(title=f"{flight}: {first['mass']:.0f} kg, c.g. {first['xcg_mac']:.1f} % MAC",
                      caption="t s, h m, V m/s (true), alpha deg (trim), flap deg", caption_justify="left",
                      box=box.SIMPLE_HEAD, title_justify="left", pad_edge=False)
        for col in ("#", "kind", "t0", "t1", "h", "V", "alpha", "flap", "configuration"):
            table.add_column(col, justify="left" if col in ("kind", "configuration") else "right",
                             no_wrap=col != "configuration")
        for r in segs:
            table.add_row(r["segment"].rsplit(".", 1)[-1], r["kind"], f"{r['t0']:.1f}", f"{r['t1']:.1f}",
                          f"{r['h']:.0f}", f"{r['v_tas']:.1f}", f"{display('alpha')[0] * r['alpha_trim']:.2f}",
                          f"{r['flap_deg']:g}", configuration(r))
        out.print(table)


def configuration(r: dict) -> str:
    """A segment's configuration in words, only what differs from clean: speed brake, gear and
    ramp in % at the start (and the most within the segment when it moves), the load's state."""
    parts = []
    for key, label in (("dsb", "speed brake"), ("gear", "gear"), ("ramp", "ramp")):
        at, top = 100 * (r.get(key) or 0.0), 100 * max(r.get(key) or 0.0, r.get(f"{key}_max") or 0.0)
        if top >= 2.0:
            parts.append(f"{label} {at:.0f}" + (f"-{top:.0f}" if top - at >= 2.0 else "") + "%")
    if r.get("load_state") not in (None, "", "none"):
        parts.append(f"load {r['load_state']}")
    return ", ".join(parts) or "clean"


@app.command("point-identify")
def point_identify(
    model: Annotated[Path | None, typer.Option(
        "--model", "-m", help="Model file (TOML), see docs/models.md; overrides the config's.")] = None,
    work: WorkOpt = DEFAULT_WORK,
    config: Annotated[Path | None, typer.Option(
        "--config", help="TOML file with the stage's settings (its \\[point-identify] table: fits, models, "
                         "where; a pipeline.toml works); model files are relative to it.")] = None,
    where: Annotated[str | None, typer.Option(
        "--where", help="Filter over the segment table, e.g. \"flight == 'fAttasElv1'\" or \"duration > 20\".")] = None,
    dt: Annotated[float | None, typer.Option(
        "--dt", help="Sample spacing in s to assume (records that join manoeuvres with time gaps).")] = None,
    figures: Annotated[bool | None, typer.Option(
        "--figures/--no-figures", help="Draw PNG time histories (default: the config's, else yes).")] = None,
    force: ForceOpt = False,
    detach: DetachOpt = False,
    as_json: JsonOpt = False,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Output-error estimates of a model's parameters from the workspace's segments.

    Example: tsid point-identify --model pipelines/attas-tc3/model.toml --work ws --dt 0.04

    Example: tsid point-identify --work tsid-work --where "kind in ('elevator_3211', 'turn')" --no-figures
    """
    settings = _stage_config(config, "point-identify")
    if model is None and config is None and not _made_by_pipeline(work, detach):
        raise TsidError("point-identify: give --model MODEL.toml or --config FILE with a [point-identify] table")
    given = {"model": str(model.resolve()) if model else None, "where": where, "dt": dt, "figures": figures}
    given = {k: v for k, v in given.items() if v is not None}
    told = " ".join([*([f"--config {config}"] if config else []), *(f"--{k}" for k in given)]) or "the command line"
    ws, stage, outcome = run_one("point-identify", work, settings, force, config.resolve().parent if config else None,
                                 told, given, detach, scheduler, workers)
    summary = stage.summary(ws)
    if as_json:
        row = outcome_row(outcome)
        sys.stdout.write(json.dumps({"stages": [row], **summary}, indent=2, default=str) + "\n")
        return
    print_outcomes([outcome], False)
    print_estimates(summary)


def show_point_identify(ws) -> None:
    from .stages import point_identify as stage

    print_estimates(stage.summary(ws))


def print_estimates(summary: dict) -> None:
    """One table per fit: parameter, estimate, the default sigma (point_identify.DEFAULT_SIGMA) and
    it in % of the value, the Cramer-Rao sigma (std), unit, flags; with a reference file std and
    the default sigma, the reference value and the deviation in std_total; with input_bias =
    "simex" the bias removed (bias_input); columns named as estimates.parquet names them."""
    from .report.page import condition_text
    from .stages.point_identify import DEFAULT_SIGMA

    for fit in summary["fits"]:
        ref = fit.get("reference")
        flags = any(p["flags"] for p in fit["estimates"])
        title = (f"{fit['fit']}: {'converged' if fit['converged'] else 'NOT converged'} in "
                 f"{fit['iterations']} iterations, det R {fit['det_r']:.5g}")
        if fit.get("regression") is not None:
            fitted = ", ".join(f"{e['equation']} {e['r2']:.4f}" for g in fit["regression"] for e in g["equations"])
            title = f"{fit['fit']}: {fit['method']}, R^2 {fitted}"
        at = condition_text(fit["estimates"][0]) if fit["estimates"] else ""
        table = Table(title=title, caption=f"at {at} (mean over the fit's segments)" if at else None,
                      caption_justify="left", box=box.SIMPLE_HEAD if ref else box.HEAVY_HEAD, pad_edge=not ref)
        cols = [("parameter", "left"), ("estimate", "right"), ("std" if ref else DEFAULT_SIGMA, "right")]
        cols += ([(DEFAULT_SIGMA, "right"), ("reference", "right"), ("dev/std_total", "right")] if ref
                 else [(f"{DEFAULT_SIGMA} %", "right"), ("std", "right")])
        pulled = any(p.get("bias_input") is not None for p in fit["estimates"])   # input_bias = "simex"
        cols += [("bias_input", "right")] if pulled else []
        cols += [("unit", "left")] + ([("flags", "left")] if flags or not ref else [])
        for col, just in cols:
            table.add_column(col, justify=just, no_wrap=col != "flags")
        for p in fit["estimates"]:
            sigma = p.get(DEFAULT_SIGMA, p.get("std_total"))   # the default sigma (docs/estimation.md)
            rel = "" if sigma is None or not p["value"] else f"{100 * sigma / abs(p['value']):.2f}"
            crb = "" if p["std"] is None else f"{p['std']:.{2 if ref else 3}g}"
            cells = [p["parameter"], f"{p['value']:.6g}", crb if ref else ("" if sigma is None else f"{sigma:.3g}")]
            if ref:
                cells += ["" if sigma is None else f"{sigma:.2g}",
                          "" if p.get("reference") is None else f"{p['reference']:.6g}",
                          "" if p.get("deviation_sigma") is None else f"{p['deviation_sigma']:+.2g}"]
            else:
                cells += [rel, crb]
            if pulled:
                cells.append("" if p.get("bias_input") is None else f"{p['bias_input']:+.2g}")
            cells.append(p["unit"])
            if flags or not ref:
                cells.append(f"[yellow]{p['flags']}[/]" if p["flags"] else "")
            table.add_row(*cells)
        out.print(table)
        if ref and ref["max_abs_deviation_sigma"] is not None:
            out.print(f"reference: {escape(ref['source'])}; largest deviation {ref['max_abs_deviation_sigma']:.2g} "
                      f"sigma (std_total), {ref['max_rel_deviation']:.2g} relative", soft_wrap=True)


@app.command("multipoint-identify")
def multipoint_identify(
    model: Annotated[Path | None, typer.Option(
        "--model", "-m", help="The global model file (TOML, aircraft kind), docs/models.md.")] = None,
    work: WorkOpt = DEFAULT_WORK,
    config: Annotated[Path | None, typer.Option(
        "--config", help="TOML file with the stage's settings (its \\[multipoint-identify] table); files relative "
                         "to it.")] = None,
    where: Annotated[str | None, typer.Option(
        "--where", help="Segments of the fit, a filter over the segment table (default: all).")] = None,
    dt: Annotated[float | None, typer.Option("--dt", help="Sample spacing in s to assume.")] = None,
    figures: Annotated[bool | None, typer.Option("--figures/--no-figures", help="Draw the guidance figures.")] = None,
    force: ForceOpt = False,
    detach: DetachOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """One output-error fit of a global model over every selected segment: WORK/multipoint-identify/database.toml.

    Example: tsid multipoint-identify --model global.toml --work ws --where "flap_deg == 0"
    """
    settings = _stage_config(config, "multipoint-identify")
    if model is None and config is None and not _made_by_pipeline(work, detach):
        raise TsidError("multipoint-identify: give --model GLOBAL.toml or --config FILE with a [multipoint-identify] "
                        "table")
    given = {"model": str(model.resolve()) if model else None, "where": where, "dt": dt, "figures": figures}
    given = {k: v for k, v in given.items() if v is not None}
    told = " ".join([*([f"--config {config}"] if config else []), *(f"--{k}" for k in given)]) or "the command line"
    ws, _, outcome = run_one("multipoint-identify", work, settings, force,
                             config.resolve().parent if config else None, told, given, detach)
    if as_json:
        sys.stdout.write(json.dumps({"stages": [outcome_row(outcome)], **multipoint_summary(ws)}, indent=2,
                                    default=str) + "\n")
        return
    print_outcomes([outcome], False)
    show_multipoint_identify(ws)


def multipoint_summary(ws) -> dict:
    return json.loads((ws.stage_dir("multipoint-identify") / "summary.json").read_text(encoding="utf-8"))


def show_multipoint_identify(ws) -> None:
    """The global fit: the database's estimated parameters with their sigma (std_total_cal,
    the file's `std`) and flags, convergence, size, where the database is."""
    import pandas as pd

    folder = ws.stage_dir("multipoint-identify")
    doc = multipoint_summary(ws)
    est = pd.read_parquet(folder / "estimates.parquet")
    table = Table(title="basic database (one fit over every segment)", box=box.SIMPLE_HEAD)
    for col, just in [("parameter", "left"), ("estimate", "right"), ("std", "right"), ("rel. std", "right"),
                      ("unit", "left"), ("flags", "left")]:
        table.add_column(col, justify=just, no_wrap=True)
    for r in est[(est.kind == "model") & est.free].itertuples():
        sigma = r.std_total_cal
        rel = abs(sigma / r.value) if r.value and sigma == sigma else float("nan")
        table.add_row(r.parameter, f"{r.value:.5g}", "" if sigma != sigma else f"{sigma:.2g}",
                      "" if rel != rel else f"{100 * rel:.1f} %", r.unit or "1", getattr(r, "flags", "") or "")
    out.print(table)
    out.print(f"global fit: {'converged' if doc['converged'] else 'NOT converged'} in {doc['iterations']} "
              f"iterations, det R {doc['det_r']:.5g}; {len(doc['segments'])} segments, {doc['samples']} samples, "
              f"{doc['model_parameters']} model parameters")
    out.print(f"database: {folder / 'database.toml'}")


@app.command("increment-identify")
def increment_identify(
    model: Annotated[Path | None, typer.Option(
        "--model", "-m", help="The increments file (TOML): [[group]] tables, docs/increments.md.")] = None,
    base: Annotated[Path | None, typer.Option(
        "--base", help="The basic model file (default: the database of multipoint-identify).")] = None,
    work: WorkOpt = DEFAULT_WORK,
    config: Annotated[Path | None, typer.Option(
        "--config", help="TOML file with the stage's settings (its \\[increment-identify] table); files relative "
                         "to it.")] = None,
    where: Annotated[str | None, typer.Option(
        "--where", help="A filter over the segment table combined with every group's own.")] = None,
    figures: Annotated[bool | None, typer.Option("--figures/--no-figures", help="Draw the figures.")] = None,
    force: ForceOpt = False,
    detach: DetachOpt = False,
    as_json: JsonOpt = False,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """The configuration increments, each group with the basic model held fixed: WORK/increment-identify/.

    Example: tsid increment-identify --model increments.toml --base database.toml --work ws
    """
    settings = _stage_config(config, "increment-identify")
    if model is None and config is None and not _made_by_pipeline(work, detach):
        raise TsidError("increment-identify: give --model INCREMENTS.toml or --config FILE with an "
                        "[increment-identify] table")
    given = {"model": str(model.resolve()) if model else None, "base": str(base.resolve()) if base else None,
             "where": where, "figures": figures}
    given = {k: v for k, v in given.items() if v is not None}
    told = " ".join([*([f"--config {config}"] if config else []), *(f"--{k}" for k in given)]) or "the command line"
    ws, _, outcome = run_one("increment-identify", work, settings, force,
                                 config.resolve().parent if config else None, told, given, detach, scheduler, workers)
    if as_json:
        sys.stdout.write(json.dumps({"stages": [outcome_row(outcome)], **increment_summary(ws)}, indent=2,
                                    default=str) + "\n")
        return
    print_outcomes([outcome], False)
    show_increment_identify(ws)


def increment_summary(ws) -> dict:
    """summary.json of increment-identify with its increments and evidence rows."""
    import pandas as pd

    from .stages import increment_identify as stage

    folder = ws.stage_dir("increment-identify")
    inc = pd.read_parquet(folder / "increments.parquet")
    ev = pd.read_parquet(folder / "evidence.parquet")
    return {**stage.summary(ws), "increments": inc.to_dict("records"), "evidence": ev.to_dict("records")}


def show_increment_identify(ws) -> None:
    """Per group and effect the estimated increments with std_total, the evidence, where the
    database is."""
    doc = increment_summary(ws)
    table = Table(title="increments (each group on its segments, basic model fixed)", box=box.SIMPLE_HEAD)
    for col, just in [("group", "left"), ("effect", "left"), ("parameter", "left"), ("estimate", "right"),
                      ("std_total", "right"), ("unit", "left")]:
        table.add_column(col, justify=just, no_wrap=True)
    for r in (r for r in doc["increments"] if r["free"]):        # the held ones are in increments.parquet
        sigma = r["std_total"]
        shown = "" if sigma is None or sigma != sigma else f"{sigma:.2g}"
        table.add_row(r["group"], r["effect"], r["parameter"], f"{r['value']:.5g}", shown, r["unit"] or "1")
    out.print(table)
    for r in doc["evidence"]:
        out.print(f"{r['group']}: {r['effect']} {'significant' if r['significant'] else 'not significant'} (LR p "
                  f"{r['p_lr']:.2g}, Wald p {r['p_wald']:.2g}); {r['share_closed']:.0%} of the excess over the noise "
                  f"floor closed", soft_wrap=True)
    out.print(f"database with the increments: {ws.stage_dir('increment-identify') / 'database.toml'}",
              soft_wrap=True)


FAIL_ON = ("effect", "part60")


@app.command()
def diagnose(
    model: Annotated[Path | None, typer.Option(
        "--model", "-m", help="Model file (TOML): a database, a point model, a simulator model.")] = None,
    work: WorkOpt = DEFAULT_WORK,
    config: Annotated[Path | None, typer.Option(
        "--config", help="TOML file with the stage's settings (its \\[diagnose] table); files relative to it.")] = None,
    where: Annotated[str | None, typer.Option(
        "--where", help="Segments to diagnose, a filter over the segment table (default: all).")] = None,
    holdout: Annotated[str | None, typer.Option(
        "--holdout", help="Selected segments withheld from every estimate, a filter (default: every other "
                          "segment of each kind and configuration; \"none\": no holdout).")] = None,
    candidates: Annotated[Path | None, typer.Option(
        "--candidates", help="Candidate file (TOML) added to the shipped library, docs/diagnose.md.")] = None,
    only: Annotated[list[str] | None, typer.Option(
        "--only", help="Test only this candidate (repeatable).")] = None,
    figures: Annotated[bool | None, typer.Option("--figures/--no-figures", help="Draw the figures.")] = None,
    fail_on: Annotated[list[str] | None, typer.Option(
        "--fail-on", help="Exit with code 5 when: 'effect' (a significant unmodelled effect), 'part60' (a Part 60 "
                          "test fails with the effects added). Repeatable.")] = None,
    force: ForceOpt = False,
    detach: DetachOpt = False,
    as_json: JsonOpt = False,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Where a model departs from the flights, which unmodelled effect explains it, how far the gap shrinks.

    Example: tsid diagnose --model pipelines/transall/simulator.toml --work tsid-work --fail-on effect

    Example: tsid diagnose --model database.toml --work ws --holdout none --only speedbrake_downwash
    """
    bad = [f for f in fail_on or [] if f not in FAIL_ON]
    if bad:
        raise TsidError(f"--fail-on {bad[0]}: expected one of {', '.join(FAIL_ON)}")
    settings = _stage_config(config, "diagnose")
    if model is None and config is None and not _made_by_pipeline(work, detach):
        raise TsidError("diagnose: give --model MODEL.toml or --config FILE with a [diagnose] table")
    given = {"model": str(model.resolve()) if model else None, "where": where, "holdout": holdout,
             "candidates": str(candidates.resolve()) if candidates else None, "only": only or None,
             "figures": figures}
    given = {k: v for k, v in given.items() if v is not None}
    told = " ".join([*([f"--config {config}"] if config else []), *(f"--{k}" for k in given)]) or "the command line"
    ws, stage, outcome = run_one("diagnose", work, settings, force, config.resolve().parent if config else None,
                                 told, given, detach, scheduler, workers)
    doc = stage.summary(ws)
    if as_json:
        sys.stdout.write(json.dumps({"stages": [outcome_row(outcome)], "verdict": doc.get("verdict", {})},
                                    indent=2, default=str) + "\n")
    else:
        print_outcomes([outcome], False)
        show_diagnose(ws)
    verdict = doc.get("verdict", {})
    if ("effect" in (fail_on or []) and verdict.get("unmodelled_effect")) or \
            ("part60" in (fail_on or []) and verdict.get("part60_fail")):
        raise typer.Exit(5)


def _stage_names() -> list[str]:
    """The built stages for the help text, without importing their modules (every command builds
    the help texts when it starts)."""
    from . import stages

    return stages.built()


@app.command()
def run(
    pipeline: Annotated[Path, typer.Argument(help="Pipeline folder holding pipeline.toml, or the file.")],
    work: WorkOpt = DEFAULT_WORK,
    logs: Annotated[
        list[Path] | None, typer.Option("--logs", help="Logs to ingest instead of the pipeline's list (repeatable).")
    ] = None,
    only: Annotated[str | None, typer.Option(
        "--only", help=f"Run just this stage of the pipeline: {', '.join(_stage_names())}.")] = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    scheduler: SchedulerOpt = None,
    workers: WorkersOpt = None,
) -> None:
    """Run a pipeline's stages in order, skipping those that are up to date; print each stage's results.

    Example: tsid run pipelines/transall --work tsid-work

    Example: tsid run pipelines/attas-tc3 --work ws --only point-identify --force
    """
    from .common.executor import Executor, using
    from .pipeline import load_pipeline, run_pipeline
    from .workspace import Workspace

    pipe = load_pipeline(pipeline)
    log_paths = [Path(os.path.abspath(p)) for p in logs] if logs else None
    ws = Workspace(work)
    try:
        with progress_shown(), using(Executor(scheduler, workers)):
            outcomes = run_pipeline(pipe, ws, logs=log_paths, only=only, force=force)
    except BaseException as err:
        print_notes(ws)
        done = getattr(err, "outcomes", None)
        if done and not isinstance(err, WorkspaceLocked):
            print_outcomes(done, as_json)
        raise
    print_notes(ws)
    print_outcomes(outcomes, as_json)
    written = write_report(ws)
    if not as_json:
        for o in outcomes:
            if o.status in ("ran", "up to date") and o.stage in AT_END:
                AT_END[o.stage](ws)
        out.print(f"results: {ws.root} (tsid show STAGE prints a stage's again)", soft_wrap=True)
        if written:
            out.print(f"report: {written} (tsid report --open shows it)", soft_wrap=True)


def write_report(ws, path: Path | None = None) -> Path | None:
    """Write the workspace's HTML report after a run; a report that cannot be written (an
    unreadable artefact, or one of an older tsid that lacks a column) is a warning naming it:
    the stages' results stand, `tsid report` says the same with its exit code."""
    from .report import page

    try:
        return page.write(ws, path)
    except (TsidError, KeyError, ValueError, OSError) as e:
        warn("report", f"not written: {type(e).__name__ + ': ' if not isinstance(e, TsidError) else ''}{e}")
        return None


@app.command()
def report(
    work: WorkOpt = DEFAULT_WORK,
    out_file: Annotated[Path | None, typer.Option(
        "--out", "-o", help="The HTML file to write (default: WORK/report.html).")] = None,
    open_it: Annotated[bool, typer.Option("--open", help="Open the report in the default browser.")] = False,
) -> None:
    """One self-contained HTML page with every stage's results in the workspace (figures embedded).

    Example: tsid report --work tsid-work --open

    Example: tsid report --work ws --out ws-report.html
    """
    from .report import page
    from .workspace import Workspace

    ws = Workspace(work)
    ws.refuse_file()
    path = page.write(ws, out_file)
    out.print(f"report: {path}", soft_wrap=True)
    if open_it:
        import webbrowser

        if not webbrowser.open(path.resolve().as_uri()):
            warn("report", f"no browser to open {path} with; open the file by hand")


def show_diagnose(ws) -> None:
    """The diagnosis: verdict, gaps, candidates, steps; where the HTML report is."""
    from .diagnose.terminal import tables
    from .stages import diagnose as stage

    for item in tables(stage.summary(ws)):
        out.print(item)
    out.print(f"report: {ws.stage_dir('diagnose') / 'report.html'}", soft_wrap=True)


AT_END = {"ingest": show_ingest, "calibrate": show_calibrate, "trim": show_trim_counts,
          "point-identify": show_point_identify, "multipoint-identify": show_multipoint_identify,
          "increment-identify": show_increment_identify,
          "diagnose": show_diagnose}  # what `tsid run` prints of each stage at the end




def _summaries() -> dict:
    """Stage -> (its results as a JSON-able dict, the printer of `tsid show`)."""
    from .stages import calibrate as cal
    from .stages import diagnose as dia
    from .stages import point_identify as pid
    from .stages import trim as trm

    return {"ingest": (ingest_summary, show_ingest),
            "calibrate": (lambda ws: {"compatibility": cal.summary(ws)}, show_calibrate),
            "trim": (lambda ws: {"segments": trm.summary(ws)}, show_trim),
            "point-identify": (pid.summary, show_point_identify),
            "multipoint-identify": (multipoint_summary, show_multipoint_identify),
            "increment-identify": (increment_summary, show_increment_identify),
            "diagnose": (dia.summary, show_diagnose)}


@app.command()
def show(
    stage: Annotated[str, typer.Argument(help="The stage whose results to print: ingest, calibrate, trim, "
                                              "point-identify, multipoint-identify, increment-identify, "
                                              "diagnose.")],
    work: WorkOpt = DEFAULT_WORK,
    as_json: JsonOpt = False,
) -> None:
    """Print a stage's results again from the workspace, as the stage printed them (or --json).

    Example: tsid show point-identify --work tsid-work
    """
    from . import stages
    from .workspace import Workspace

    stages.get(stage)  # an unknown stage: the error names the known ones
    shown = _summaries()
    if stage not in shown:
        raise TsidError(f"tsid show: stage '{stage}' has no printed results; stages with results: {', '.join(shown)}")
    ws = Workspace(work)
    ws.refuse_file()
    if ws.read_manifest(stage) is None:
        raise TsidError(f"{work}: stage {stage} has not run in this workspace (tsid status shows what has)")
    summary, printer = shown[stage]
    if as_json:
        sys.stdout.write(json.dumps(summary(ws), indent=2, default=str) + "\n")
    else:
        printer(ws)


@app.command()
def status(
    pipeline: Annotated[Path | None, typer.Argument(
        help="Pipeline to check against (default: the one that made the workspace).")] = None,
    work: WorkOpt = DEFAULT_WORK,
    check_only: Annotated[bool, typer.Option(
        "--check", help=f"Exit with code {STALE} when a stage is stale or none has run (for CI and Makefiles).")
    ] = False,
    as_json: JsonOpt = False,
) -> None:
    """Each stage up to date or stale, and why; which pipeline made the workspace; who holds its lock.

    Examples: tsid status --work tsid-work; tsid status pipelines/transall --check || tsid run pipelines/transall
    """
    from .pipeline import status as check
    from .workspace import Workspace

    ws = Workspace(work)
    ws.refuse_file()
    doc = check(ws, pipeline)
    rows, lock = doc["stages"], doc["lock"]
    stale = not rows or any(r for _, r in rows)
    if as_json:
        sys.stdout.write(json.dumps({"pipeline": doc["pipeline"], "lock": lock, "notes": doc["notes"], "stages": [
            {"stage": s, "up_to_date": not r, "reasons": r} for s, r in rows]}, indent=2) + "\n")
    else:
        _print_status(work, ws, doc)
    if check_only and stale:
        raise typer.Exit(STALE)


def _print_status(work: Path, ws, doc: dict) -> None:
    rows, lock = doc["stages"], doc["lock"]
    for note in doc["notes"]:
        warn("status", note)
    if lock:
        out.print(f"{work}: " + locked_by(lock), soft_wrap=True)
    if not rows:
        out.print(f"{work}: no stage has run in this workspace")
        return
    made = "made by stage commands" if ws.read_record() is not None else "no pipeline recorded"
    out.print(f"{work}: " + (f"pipeline {doc['pipeline']}" if doc["pipeline"] else made + ": each stage checked "
                             "against its manifest"), soft_wrap=True)
    table = Table()
    table.add_column("stage")
    table.add_column("state")
    table.add_column("why")
    for stage, reasons in rows:
        state = "[cyan]up to date[/]" if not reasons else "[yellow]stale[/]"
        table.add_row(stage, state, escape("; ".join(reasons)))
    out.print(table)


def locked_by(lock: dict) -> str:
    """The lock holder in words (tsid status)."""
    if "unreadable" in lock:
        return f"locked by an unreadable lock file ({lock['unreadable']}); delete .lock if no tsid run uses it"
    state = {True: "running", False: "no longer running: the next run takes the lock over",
             None: "on another host"}[lock["running"]]
    return f"locked by pid {lock['pid']} on {lock['host']} since {lock['since']} ({state})"


def _generic(name: str, target: typer.Typer = app) -> None:
    """`tsid NAME`: run a stage that has no dedicated command alone (settings from --config, or
    the workspace pipeline's), printing its outcome."""

    def command(work: WorkOpt = DEFAULT_WORK, config: ConfigOpt = None, force: ForceOpt = False,
                detach: DetachOpt = False, as_json: JsonOpt = False, scheduler: SchedulerOpt = None,
                workers: WorkersOpt = None) -> None:
        _, _, outcome = run_one(name, work, _stage_config(config, name), force,
                                config.resolve().parent if config else None, f"--config {config}", detach=detach,
                                scheduler=scheduler, workers=workers)
        print_outcomes([outcome], as_json)

    command.__doc__ = (f"Run the {name} stage alone (declared in tsid_cli/stages/{name.replace('-', '_')}.py).\n\n"
                       f"    Example: tsid {name} --work tsid-work\n\n"
                       f"    Example: tsid {name} --work ws --config pipeline.toml --json\n    ")
    target.command(name)(command)


def _stage_modules() -> list[str]:
    import pkgutil

    from . import stages

    return [m.name.replace("_", "-") for m in pkgutil.iter_modules(stages.__path__) if not m.name.startswith("_")]


for _name in _stage_modules():
    if _name not in {c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands}:
        _generic(_name)


TERMINATED = 143  # 128 + SIGTERM


class Stopped(BaseException):
    """SIGINT (Ctrl-C) or SIGTERM received: unwinds the run (the lock is released, temporary
    files and worker processes go) past typer, which would turn a KeyboardInterrupt into a
    silent exit."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _on_signal(signum, frame) -> None:
    raise Stopped(signum)


def main() -> None:
    """Console entry point: maps errors to exit codes, one line on stderr, no traceback."""
    import signal

    debug = "--debug" in sys.argv[1:] or os.environ.get("TSID_DEBUG") == "1"
    if debug and "--debug" in sys.argv[2:]:
        sys.argv.remove("--debug")
        sys.argv.insert(1, "--debug")
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError):  # not the main thread (tests calling main in a thread)
            previous[sig] = signal.signal(sig, _on_signal)
    try:
        _dispatch(debug)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _dispatch(debug: bool) -> None:
    """Run the app; every exception becomes its exit code and one line (README's table)."""
    try:
        rc = app(standalone_mode=False)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        _stop("tsid: interrupted", INTERRUPTED, debug)
    except Stopped as e:
        import signal

        terminated = e.signum == signal.SIGTERM
        _stop("tsid: terminated" if terminated else "tsid: interrupted", TERMINATED if terminated else INTERRUPTED,
              debug)
    except TsidError as e:
        _fail(e, e.exit_code, debug)
    except OSError as e:  # a file-system fault no boundary named: the errno's meaning and the path
        _fail(fault(e), BAD_INPUT, debug)
    except Exception as e:
        if _is_a(e, "Exit"):
            sys.exit(e.exit_code)
        if _is_a(e, "Abort"):
            _stop("tsid: interrupted", INTERRUPTED, debug)
        if _is_a(e, "NoArgsIsHelpError"):  # bare `tsid`: the help text
            e.show()
            sys.exit(e.exit_code)
        if _is_a(e, "ClickException"):
            _fail(usage_line(e), e.exit_code, debug)
        if debug:
            raise
        print(f"tsid: internal error: {type(e).__name__}: {e} (rerun with --debug for the traceback)", file=sys.stderr)
        sys.exit(BUG)
    if rc == INTERRUPTED:  # a KeyboardInterrupt that typer turned into an exit code
        _stop("tsid: interrupted", INTERRUPTED, False)
    sys.exit(rc if isinstance(rc, int) else 0)


def _is_a(e: Exception, name: str) -> bool:
    """`e` is click's exception `name` (click's own, or the copy typer >= 0.2x ships)."""
    return any(c.__name__ == name and c.__module__.endswith("exceptions") for c in type(e).__mro__)


def usage_line(e) -> str:
    """A typer/click usage error in one line: the command, the problem and where help is."""
    ctx = getattr(e, "ctx", None)
    command = ctx.command_path if ctx is not None else "tsid"
    text = " ".join(e.format_message().split())
    return f"{command}: {text} (see '{command} --help')" if _is_a(e, "UsageError") else text


def _stop(line: str, code: int, debug: bool) -> None:
    if debug:
        import traceback

        traceback.print_exc()
    print(line, file=sys.stderr)
    sys.exit(code)


def _fail(e: Exception | str, code: int, debug: bool) -> None:
    """One line `tsid: error: ...` on stderr (after the handled exception's traceback with
    --debug), then exit with `code`."""
    _stop(f"tsid: error: {e}", code, debug)
