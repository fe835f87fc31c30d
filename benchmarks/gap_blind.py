"""Blind benchmark of `tsid diagnose`: cases with one effect present in the truth and missing
from the model, and null twins with the effect withheld from the truth as well.

Each case is an effect the candidate library covers (speed-brake increments, speed-brake
downwash lag, landing gear, ramp door, load drop) at one of its test conditions of the
Transall campaign (pipelines/transall/campaign.toml), flown with a random noise seed, with or
without light turbulence. `tsid simulate` (simulate_campaign with only, withhold, seed) makes the
logs; ingest, calibrate (pooled over an identification flight flown with them) and trim make
the workspace; the model is pipelines/transall/simulator.toml with the effect's parameters set as
campaign.toml [effects] withholds it (for a load drop its load mass set from the loading sheet).
The diagnosis runs with the shipped library and default settings; holdout is the stage's
default split (every other segment of each kind).

Scores (targets of issue [diagnose]):
- top-1: the first effect added is the case's candidate (>= 95 %);
- false positives: a null twin in which a configuration candidate (speedbrake, speedbrake_lag,
  gear, ramp, load_drop) is added (<= 5 %); any effect added is shown too;
- IoU: samples where the added effect acts (its contribution to the equations above 10 % of its
  largest) against those where the truth's effect acts (the sidecar's contribution of the
  withheld terms above 10 % of their largest; for the load drop the change of the true mass and
  c.g.), over the fit segments (>= 0.7);
- shrinkage: the share of the excess over the noise floor closed on the holdout segments by the
  diagnosed model, against the share the truth's own model (the simulator model with the effect)
  closes (within 10 points).

    python benchmarks/gap_blind.py [--cases 22] [--seed 7] [--out DIR] [--only-case K ...]
                                   [--workers N | --scheduler ADDRESS]

Results are cached per case in DIR/results/ (rerunning resumes); the table is printed at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CAMPAIGN = ROOT / "pipelines" / "transall" / "campaign.toml"
SIMULATOR = ROOT / "pipelines" / "transall" / "simulator.toml"
PIPELINE = ROOT / "pipelines" / "transall" / "pipeline.toml"
CALIBRATION = "sysid_h08_v190_f00_cg28"
OUTPUTS = ["v_tas", "alpha", "beta", "phi", "theta", "psi", "h"]
CONFIG_CANDIDATES = {"speedbrake", "speedbrake_lag", "gear", "ramp", "load_drop"}
EFFECT_SHARE = 0.1

# effect -> (expected candidate, truth sidecar terms, kinds diagnosed (None: all), conditions)
EFFECTS = {
    "speedbrake": ("speedbrake", ["CL.speedbrake", "CD.speedbrake", "Cm.speedbrake"], None, {
        "h16_v195_f00": ["sb040_h16_v195_f00", "sb100_h16_v195_f00"],
        "h08_v110_f30": ["sb040_h08_v110_f30", "sb100_h08_v110_f30"],
        "h08_v100_f60": ["sb040_h08_v100_f60", "sb100_h08_v100_f60"]}),
    "speedbrake_downwash": ("speedbrake_lag", ["CL.speedbrake_downwash", "Cm.speedbrake_downwash"], None, {
        "h08_v110_f30": ["sb040_h08_v110_f30", "sb100_h08_v110_f30"],
        "h08_v100_f60": ["sb040_h08_v100_f60", "sb100_h08_v100_f60"]}),
    "gear": ("gear", ["CL.gear", "CD.gear", "Cm.gear", "CY.gear", "Cn.gear"],
             ["elevator_3211", "bank_to_bank", "rudder_doublet"], {
                 "h16_v120": ["geardn_h16_v120_f00", "gearup_h16_v120_f00"],
                 "h16_v140": ["geardn_h16_v140_f00", "gearup_h16_v140_f00"],
                 "h16_v160": ["geardn_h16_v160_f00", "gearup_h16_v160_f00"]}),
    "ramp": ("ramp", ["CY.ramp", "Cn.ramp"], ["ramp_door", "bank_to_bank", "rudder_doublet"], {
        "h08_v130": ["ramp_h08_v130_f00", "rampclosed_h08_v130_f00"]}),
    "load_drop": ("load_drop", ["mass", "xcg"], None, {
        "4600": ["drop4600_h02_v130_f20"], "4000": ["drop4000_h02_v130_f20"]}),
}
GROUPS = [(101, "none"), (202, "light"), (303, "none"), (404, "light")]
# calibrate settings of the turbulent groups: a wind varying along each flight, estimated with the
# INS ground velocities (the air-data errors come from the smooth-air calibration flight)
GROUND = ["v_north", "v_east", "v_down"]


def combos() -> list[tuple[str, str]]:
    return [(e, c) for e, (_, _, _, conds) in EFFECTS.items() for c in conds]


def case_list(n: int, seed: int) -> list[dict]:
    """n cases: the effect-condition pairs in a random order, each once in a calm group and once
    in a turbulent one (groups drawn at random), then repeated with the other groups."""
    rng = np.random.default_rng(seed)
    pairs = combos()
    calm = [g for g, (_, turb) in enumerate(GROUPS) if turb == "none"]
    rough = [g for g, (_, turb) in enumerate(GROUPS) if turb != "none"]
    drawn = []
    for p in pairs:
        a, b = rng.permutation(calm), rng.permutation(rough)
        drawn += [(p, [int(a[0]), int(b[0]), int(a[1]), int(b[1])])]
    out = []
    for rnd in range(4):
        for i in rng.permutation(len(pairs)):
            if len(out) == n:
                return out
            (effect, cond), groups = drawn[i]
            g = groups[rnd]
            out.append({"case": f"{len(out):02d}_{effect}_{cond}_g{g}", "effect": effect, "condition": cond,
                        "group": g})
    return out


# -- logs and workspaces ---------------------------------------------------------------------------
def campaign_file(out: Path, turbulence: str) -> Path:
    """campaign.toml with the group's turbulence and absolute truth and channel paths."""
    path = out / f"campaign-{turbulence}.toml"
    if not path.exists():
        text = CAMPAIGN.read_text(encoding="utf-8")
        text = text.replace('truth = "truth.toml"', f'truth = "{(CAMPAIGN.parent / "truth.toml").as_posix()}"')
        text = text.replace('channels = "channels.toml"',
                            f'channels = "{(CAMPAIGN.parent / "channels.toml").as_posix()}"')
        text = text.replace('turbulence = "none"', f'turbulence = "{turbulence}"')
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return path


def twin_name(test: str, effect: str) -> str:
    return f"{test}__no_{effect}"


def workspace(out: Path, group: int, plan: dict, say=print) -> Path:
    """The group's workspace: its tests flown with the full truth (and the calibration flight),
    each null twin flown with its effect withheld (flight `<test>__no_<effect>`), ingested,
    calibrated once (pooled over the calibration flight) and trimmed; returns the workspace."""
    import hashlib
    import shutil

    from tsid_cli.model import toml_text
    from tsid_cli.pipeline import load_pipeline, run_pipeline
    from tsid_cli.simulate.run import simulate_campaign
    from tsid_cli.workspace import Workspace

    seed, turb = GROUPS[group]
    mine = {k: v for k, v in plan.items() if k[0] == group}
    digest = hashlib.sha256(json.dumps(sorted((str(k), v) for k, v in mine.items())).encode()).hexdigest()[:8]
    folder = out / "sim" / f"g{group}-{digest}"
    work = folder / "work"
    if (work / "trim" / "manifest.json").exists():
        return work
    logs = folder / "logs"
    flown = [(withhold, sorted(set(tests) | ({CALIBRATION} if withhold is None and turb == "none" else set())), turb)
             for (_, withhold), tests in sorted(mine.items(), key=lambda kv: str(kv[0][1]))]
    if turb != "none":
        flown.append((None, [CALIBRATION], "none"))     # the air-data calibration flight: in smooth air, as in practice
    for withhold, names, turbulence in flown:
        where = folder / (withhold or "full") / ("" if turbulence == turb else "calm")
        if all((logs / f"{n if withhold is None else twin_name(n, withhold)}.csv").is_file() for n in names):
            continue                                   # flown by an earlier run that stopped later
        say(f"simulating {', '.join(names)} (seed {seed}, turbulence {turbulence}, withheld {withhold or 'nothing'})")
        simulate_campaign(campaign_file(out, turbulence), where, seed=seed, only=names,
                          withhold=[withhold] if withhold else None)
        logs.mkdir(parents=True, exist_ok=True)
        (logs / "truth").mkdir(exist_ok=True)
        for n in names:
            flight = n if withhold is None else twin_name(n, withhold)
            shutil.copy(where / f"{n}.csv", logs / f"{flight}.csv")
            for ext in (".parquet", ".json"):
                shutil.copy(where / "truth" / f"{n}{ext}", logs / "truth" / f"{flight}{ext}")
    base = tomllib.loads(PIPELINE.read_text(encoding="utf-8"))
    rough = {"wind": "varying", "outputs": [*base["calibrate"].get("outputs", OUTPUTS), *GROUND],
             "skews": [*base["calibrate"]["skews"], *GROUND],
             "estimate": [*base["calibrate"]["estimate"], *(f"skew_{c}" for c in GROUND)],
             "max_rms": {"alpha": 0.6, "beta": 0.6}}    # the gusts faster than the wind's knots stay in them
    names = sorted(p.stem for p in logs.glob("*.csv"))
    cal = dict(base["calibrate"])
    cal["fit_flights"] = [CALIBRATION]
    if turb != "none":
        cal.update(rough)
    geo = base["trim"]["geometry"]
    doc = {"name": f"blind-g{group}", "stages": ["ingest", "calibrate", "trim"],
           "logs": [f"logs/{n}.csv" for n in names],
           "ingest": {"channels": (PIPELINE.parent / "channels.toml").as_posix()}, "calibrate": cal,
           "trim": {"detents_deg": base["trim"]["detents_deg"],
                    "geometry": {"x_mac_le": geo["x_mac_le"], "c": geo["c"]}}}
    (folder / "pipeline.toml").write_text(toml_text(doc), encoding="utf-8")
    say(f"ingest, calibrate, trim: {folder}")
    run_pipeline(load_pipeline(folder / "pipeline.toml"), Workspace(work))
    return work


def models(out: Path, effect: str, load_kg: float) -> tuple[Path, Path]:
    """(model with the effect withheld, the simulator model with it) for a case."""
    from tsid_cli.model import load_model

    camp = tomllib.loads(CAMPAIGN.read_text(encoding="utf-8"))
    sim = load_model(SIMULATOR)
    base = {"m_load": load_kg} if load_kg else {}
    withheld = sim.with_values({**base, **camp["effects"][effect]["set"]})
    truth = sim.with_values(base) if base else sim
    folder = out / "models"
    folder.mkdir(parents=True, exist_ok=True)
    tag = f"{effect}{'-' + str(int(load_kg)) if load_kg else ''}"
    paths = folder / f"withheld-{tag}.toml", folder / f"truth-{tag}.toml"
    paths[0].write_text(withheld.spec.source, encoding="utf-8")
    paths[1].write_text(truth.spec.source, encoding="utf-8")
    return paths


def selection(work: Path, flights: list[str], kinds: list[str] | None):
    """(fit, holdout) Selections of the flights' segments (the stage's default split)."""
    import pandas as pd

    from tsid_cli.diagnose.build import Data
    from tsid_cli.diagnose.search import Selection
    from tsid_cli.stages import Found
    from tsid_cli.stages.diagnose import configurations, split
    from tsid_cli.stages.point_identify import load_segments, segment_table

    cal = work / "calibrate"
    table = segment_table(Found("calibrate", {"tables": sorted(cal.glob("*.parquet")),
                                              "index": [cal / "flights.json"]}),
                          Found("trim", {"table": [work / "trim" / "segments.parquet"]}), [])
    keep = table["flight"].isin(flights) & (table["kind"].isin(kinds) if kinds else True)
    table = table[keep].reset_index(drop=True)
    segs = load_segments(table)
    dt = float(np.median(np.diff(segs[0]["t"])))
    flags = split(table, None, configurations(segs, dt))
    recs = {}
    for f, p in dict(zip(table["flight"], table["parquet"], strict=True)).items():
        df = pd.read_parquet(p)
        recs[f] = {c: df[c].to_numpy(float) for c in df.columns}
    rows = table.drop(columns=["parquet"]).to_dict("records")

    def sel(mask):
        idx = [i for i in range(len(rows)) if mask[i]]
        return Selection(Data([segs[i] for i in idx], [rows[i]["flight"] for i in idx], recs, dt),
                         [rows[i]["segment"] for i in idx], [rows[i] for i in idx])

    return sel(~flags), sel(flags)


def truth_flag(sim: Path, effect: str, terms: list[str], fit) -> np.ndarray:
    """[S, N] samples of the fit segments where the truth's effect acts."""
    from tsid_cli.simulate.truth import read_truth

    segs = fit.data.segments
    width = max(len(s["t"]) for s in segs)
    vals = {}
    for f in set(fit.data.flight_of):
        cols, _ = read_truth(sim / "logs" / "truth" / f)
        if effect == "load_drop":
            t = cols["t"]
            before = t < cols["t"][0] + 9.0
            contrib = {k: np.abs(cols[k] - np.median(cols[k][before])) for k in terms}
        else:
            contrib = {k: np.abs(cols[k]) for k in terms if k in cols}
        vals[f] = (cols["t"], contrib)
    tops = {k: max(float(np.max(v[1][k])) for v in vals.values()) for k in terms}
    flag = np.zeros((len(segs), width), bool)
    for s, seg in enumerate(segs):
        t, contrib = vals[fit.data.flight_of[s]]
        idx = np.clip(np.searchsorted(t, seg["t"] - 1e-6), 0, len(t) - 1)
        on = np.zeros(len(seg["t"]), bool)
        for k, c in contrib.items():
            if tops[k] > 0:
                on |= c[idx] > EFFECT_SHARE * tops[k]
        flag[s, :len(on)] = on
    return flag


def needs(cases: list[dict]) -> dict[tuple[int, str | None], list[str]]:
    """The tests each (group, withheld effect) campaign must fly for these cases and twins."""
    out: dict[tuple[int, str | None], set[str]] = {}
    for c in cases:
        tests = EFFECTS[c["effect"]][3][c["condition"]]
        out.setdefault((c["group"], None), set()).update(tests)
        out.setdefault((c["group"], c["effect"]), set()).update(tests)
    return {k: sorted(v) for k, v in out.items()}


def run_case(case: dict, out: Path, twin: bool, say=print, plan: dict | None = None) -> dict:
    """Diagnose one case (twin: its null twin) and score it; `plan` (from `needs`) lets cases of
    a group share their campaigns."""
    from tsid_cli.diagnose import fit as F
    from tsid_cli.diagnose import where as W
    from tsid_cli.diagnose.library import load_library
    from tsid_cli.diagnose.search import diagnose
    from tsid_cli.estimation.inputnoise import noise_std
    from tsid_cli.model import load_model

    effect, cond, group = case["effect"], case["condition"], case["group"]
    expected, terms, kinds, conds = EFFECTS[effect]
    flights = conds[cond]
    load = float(cond) if effect == "load_drop" else 0.0
    t_start = time.perf_counter()
    work = workspace(out, group, plan or needs([case]), say)
    sim = work.parent
    if twin:
        flights = [twin_name(f, effect) for f in flights]
    withheld_path, truth_path = models(out, effect, load)
    fit, hold = selection(work, flights, kinds)
    settings = F.Settings()
    t_diag = time.perf_counter()
    diag = diagnose(load_model(withheld_path), fit, hold, load_library(), settings)
    seconds_diag = time.perf_counter() - t_diag
    found = [a.candidate for a in diag.accepted]
    res = {**case, "twin": twin, "expected": expected, "found": found,
           "top1": found[0] if found else None, "fit": list(fit.names), "holdout": list(hold.names)}
    gb = F.gap(diag.base)
    res["closed_fit"] = F.closed(gb, F.gap(diag.final, gb.floor))[1]
    if diag.hold_before is not None and diag.hold_after is not None:
        hb = F.gap(diag.hold_before)
        res["closed_holdout"] = F.closed(hb, F.gap(diag.hold_after, hb.floor))[1]
        if not twin:
            truth = F.run(load_model(truth_path), hold.data.segments, hold.names, settings, dt=hold.data.dt,
                          label="truth model, holdout")
            res["closed_truth"] = F.closed(hb, F.gap(truth, hb.floor))[1]
    if not twin and found:
        a = diag.accepted[0]
        noise = noise_std(diag.equations_after.residual, diag.final.data.mask)
        _, dflag = W.effect_windows(diag.contributions[a.candidate], noise, diag.final.data.t,
                                    diag.final.data.mask, fit.names)
        tflag = truth_flag(sim, effect, terms, fit)[:, :dflag.shape[1]]
        m = diag.final.data.mask
        union = ((tflag | dflag) & m).sum()
        res["iou"] = float(((tflag & dflag) & m).sum() / union) if union else float("nan")
    res["estimates"] = {a.candidate: {e["parameter"]: e["value"] for e in a.estimates} for a in diag.accepted}
    res["steps"] = [{"step": st.index, "accepted": st.accepted.candidate if st.accepted else None,
                     "refit": {t.candidate: {"status": t.status, "reason": t.reason, "share": t.share}
                               for t in st.tested if t.evidence is not None}} for st in diag.steps]
    res["seconds"] = time.perf_counter() - t_start
    res["seconds_diagnose"] = seconds_diag
    return res


def cached(case: dict, out: Path, twin: bool, say=print, plan: dict | None = None) -> dict:
    path = out / "results" / f"{case['case']}{'-twin' if twin else ''}.json"
    if path.exists():
        return json.loads(path.read_text(encoding="utf-8"))
    res = run_case(case, out, twin, say, plan)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=1, default=float) + "\n", encoding="utf-8")
    return res


def run_group(cases: list[dict], out: Path, plan: dict) -> list[dict]:
    """The cases of one group and their twins, in order (a work unit: the group's cases share its
    workspace, so a group runs in one process)."""
    results = []
    for c in cases:
        for twin in (False, True):
            t0 = time.perf_counter()
            r = cached(c, out, twin, say=lambda s: print(f"  {s}", flush=True), plan=plan)
            print(f"{c['case']}{' twin' if twin else ''}: found {r['found'] or '-'} ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
            results.append(r)
    return results


def scores(results: list[dict]) -> dict:
    cases = [r for r in results if not r["twin"]]
    twins = [r for r in results if r["twin"]]
    top1 = [r["top1"] == r["expected"] for r in cases]
    fp = [bool(set(r["found"]) & CONFIG_CANDIDATES) for r in twins]
    any_fp = [bool(r["found"]) for r in twins]
    iou = [r.get("iou", 0.0) if r["top1"] == r["expected"] else 0.0 for r in cases]
    diffs = [abs(r["closed_holdout"] - r["closed_truth"]) for r in cases
             if r.get("closed_truth") is not None and r.get("closed_holdout") is not None]
    return {"cases": len(cases), "twins": len(twins),
            "top1": float(np.mean(top1)) if top1 else math.nan,
            "false_positives": float(np.mean(fp)) if fp else math.nan,
            "any_effect_in_twins": float(np.mean(any_fp)) if any_fp else math.nan,
            "iou_mean": float(np.mean(iou)) if iou else math.nan,
            "iou_min": float(np.min(iou)) if iou else math.nan,
            "shrinkage_within_10": float(np.mean([d <= 0.10 for d in diffs])) if diffs else math.nan,
            "shrinkage_diff_mean": float(np.mean(diffs)) if diffs else math.nan,
            "shrinkage_diff_max": float(np.max(diffs)) if diffs else math.nan}


def table(results: list[dict]) -> str:
    head = (f"{'case':34s} {'seed':>4s} {'turb':5s} {'found':26s} {'ok':3s} {'IoU':>5s} {'fit':>5s} {'hold':>5s} "
            f"{'truth':>5s} {'twin found':20s} {'s':>5s}")
    lines = [head, "-" * len(head)]
    twins = {r["case"]: r for r in results if r["twin"]}

    def pct(v):
        return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.0f}"

    for r in (r for r in results if not r["twin"]):
        seed, turb = GROUPS[r["group"]]
        tw = twins.get(r["case"])
        secs = r["seconds"] + (tw["seconds"] if tw else 0)
        lines.append(f"{r['case']:34s} {seed:4d} {turb:5s} {','.join(r['found']) or '-':26s} "
                     f"{'yes' if r['top1'] == r['expected'] else 'NO':3s} {r.get('iou', float('nan')):5.2f} "
                     f"{pct(r.get('closed_fit')):>5s} {pct(r.get('closed_holdout')):>5s} "
                     f"{pct(r.get('closed_truth')):>5s} {(','.join(tw['found']) or '-') if tw else '':20s} {secs:5.0f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=22)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=Path, default=Path("/tmp/tsid-gap-blind"))
    ap.add_argument("--only-case", type=int, nargs="*")
    ap.add_argument("--workers", type=int, default=1, help="local processes, one group of cases each")
    ap.add_argument("--scheduler", help="run the groups on the dask.distributed cluster at this address (OUT on "
                    "storage its workers reach)")
    args = ap.parse_args(argv)
    from tsid_cli.common.executor import Executor

    cases = case_list(args.cases, args.seed)
    if args.only_case:
        cases = [cases[i] for i in args.only_case]
    plan = needs(case_list(args.cases, args.seed))
    groups: dict[int, list[dict]] = {}
    for c in cases:
        groups.setdefault(c["group"], []).append(c)
    ex = Executor(args.scheduler, args.workers)
    try:
        done = ex.map(run_group, [(g, args.out, plan) for g in groups.values()])
    finally:
        ex.close()
    results = [r for rs in done for r in rs]
    print(table(results))
    s = scores(results)
    print(json.dumps(s, indent=1))
    (args.out / "scores.json").write_text(json.dumps({"scores": s, "results": results}, indent=1, default=float),
                                          encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
