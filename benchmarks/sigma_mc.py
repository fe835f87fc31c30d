"""Monte Carlo study of the reported sigmas: do std, std_corrected (both colored-residual
definitions), std_input, std_calibration and the totals match the scatter of the estimates over
repeated flights? (issue [uncertainty]; docs/estimation.md, section "Which sigma to read").

Cases (`--cases`, comma separated):
- `transall`: the sample pipeline's point fits (pipelines/transall/pipeline.toml: short-period on
  the 3-2-1-1 of sysid_h08_v190_f00_cg28 and the turns of turn_h08_v190_f00, lateral on the
  bank-to-banks and the rudder doublet) through ingest, calibrate (pooled over the two flights),
  trim and point-identify; each seed (`tsid simulate --seed`) changes the sensor noise and the
  pilot's scatter, not the truth. Truth: the sidecars' local derivatives (as the truth tests
  compare them: tests/test_point_identify_truth.py, test_point_identify_lateral_truth.py).
- `turbulence`: the same flights in Dryden turbulence (`--turbulence`: a sigma in m/s or a name,
  default 0.5 m/s), with the air-data sensor errors from the identification sequence flown in
  smooth air (as in practice: docs/calibrate.md, "Wind and turbulence") and the turbulent flights
  checked and corrected with calibrate's varying wind (`wind = "varying"`, the INS velocities).
- `linear`: ATTAS test case 3 (pipelines/attas-tc3/model.toml) simulated with its published
  parameters on the recorded inputs, plus white and first-order colored noise on p and r, fitted
  with estimated initial states: the truth is exact.
Every fit runs once per colored-residual definition (`colored` = bartlett, all-lags; `--colored`
to choose).

Output: per case, fit, parameter and sigma column the scatter / mean sigma, the bias (mean -
truth) / scatter and the 95 % coverage, printed as a table; the per-seed values in
`OUT/sigma_mc.parquet` (case, seed, fit, colored, parameter, value, truth, std columns) and the
table in `OUT/sigma_mc_table.csv`. Seeds run in parallel processes (`--workers`), or on a
dask.distributed cluster (`--scheduler ADDRESS`, common/executor.py).
Usage: python benchmarks/sigma_mc.py [--seeds 30] [--first-seed 1] [--cases transall,turbulence,linear]
       [--colored bartlett,all-lags] [--workers 2 | --scheduler ADDRESS] [--out sigma-mc] [--keep] [--markdown]
Cost (2 cores, `--workers 2`): 30 seeds of transall, turbulence and linear took 1 h 44 min (a
transall seed 1.9-5.2 min of one worker, a turbulence seed 2.9-6.1 min, linear 1-2 s).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
PIPE = ROOT / "pipelines" / "transall"
FLIGHT = "sysid_h08_v190_f00_cg28"
TURNS = "turn_h08_v190_f00"
SIGMAS = ["std", "std_corrected", "std_input", "std_calibration", "std_total", "std_total_cal"]
COLORED = ("bartlett", "all-lags")
TRUTH_OF = ("short-period", "lateral")    # the pipeline's fits of these two flights, with their truths below


# --- transall and turbulence -------------------------------------------------------------------

def _campaign(folder: Path, turbulence: str | None) -> Path:
    """The campaign file, or a copy in `folder` with the default turbulence replaced."""
    if turbulence is None:
        return PIPE / "campaign.toml"
    text = (PIPE / "campaign.toml").read_text()
    cfg = tomllib.loads(text)
    value = turbulence if turbulence.replace(".", "", 1).isdigit() else f'"{turbulence}"'   # sigma m/s or a name
    text = text.replace(f'turbulence = "{cfg["defaults"]["turbulence"]}"', f"turbulence = {value}", 1)
    for key in ("truth", "channels"):
        text = text.replace(f'{key} = "{cfg["campaign"][key]}"', f'{key} = "{PIPE / cfg["campaign"][key]}"', 1)
    path = folder / "campaign.toml"
    path.write_text(text)
    return path


def _stage(work, module, config: dict) -> None:
    from tsid_cli.workspace import run_stage

    with work.lock():
        run_stage(work, module.plan(work, config, PIPE), module.run)


def transall_seed(seed: int, folder: Path, turbulence: str | None = None, colored=COLORED) -> pd.DataFrame:
    """One seed of the sample pipeline's point fits: rows per fit, colored definition and parameter."""
    from tsid_cli.pipeline import load_pipeline
    from tsid_cli.simulate.run import simulate_campaign
    from tsid_cli.stages import calibrate, ingest, point_identify, trim
    from tsid_cli.workspace import Workspace

    folder.mkdir(parents=True, exist_ok=True)
    logs = folder / "logs"
    if not (logs / "campaign.json").is_file():
        simulate_campaign(_campaign(folder, turbulence), logs, seed=seed, only=[FLIGHT, TURNS])
    cfg = load_pipeline(PIPE).config
    work = Workspace(folder / "work")
    flights = [str(logs / f"{FLIGHT}.csv"), str(logs / f"{TURNS}.csv")]
    cal_cfg = {**cfg["calibrate"], "figures": False}
    if turbulence is not None:
        # as in practice, the air-data errors come from the identification sequence flown in smooth
        # air (the same seed); the turbulent flights are checked and corrected with a varying wind
        calm = folder / "calm"
        if not (calm / "campaign.json").is_file():
            simulate_campaign(_campaign(folder, None), calm, seed=seed, only=[FLIGHT])
        shutil.copy(calm / f"{FLIGHT}.csv", logs / f"calm_{FLIGHT}.csv")
        flights.append(str(logs / f"calm_{FLIGHT}.csv"))
        ground = ["v_north", "v_east", "v_down"]
        cal_cfg.update(fit_flights=[f"calm_{FLIGHT}"], wind="varying",
                       outputs=[*cal_cfg.get("outputs", calibrate.DEFAULTS["outputs"]), *ground],
                       skews=[*cal_cfg["skews"], *ground],
                       estimate=[*cal_cfg["estimate"], *(f"skew_{c}" for c in ground)])
    _stage(work, ingest, {**cfg["ingest"], "logs": flights})
    _stage(work, calibrate, cal_cfg)
    _stage(work, trim, cfg["trim"])
    fits = [{**f, "name": f"{f['name']}.{c}", "colored": c} for c in colored for f in cfg["point-identify"]["fits"]
            if f["name"] in TRUTH_OF]
    _stage(work, point_identify, {**cfg["point-identify"], "fits": fits, "figures": False, "workers": 1})
    out = work.stage_dir("point-identify")
    est = pd.read_parquet(out / "estimates.parquet")
    segments = pd.read_parquet(out / "segments.parquet")
    truth = {"short-period": short_period_truth(logs), "lateral": lateral_truth(logs, segments)}
    est = est[est.kind == "model"].copy()
    est[["fit", "colored"]] = est.fit.str.split(".", n=1, expand=True).to_numpy()
    est["truth"] = [truth[f].get(p, np.nan) for f, p in zip(est.fit, est.parameter, strict=True)]
    est["seed"] = seed
    comp = json.loads((work.stage_dir("calibrate") / "compatibility.json").read_text())
    cal = pd.DataFrame([{"fit": "calibrate", "colored": "bartlett", "parameter": e["name"], "value": e["value"],
                         "std": e["std"], "std_corrected": e["std_corrected"], "std_total": e["std_total"],
                         "truth": np.nan, "seed": seed, "free": True} for e in comp["errors"] if e["estimated"]])
    return pd.concat([est, cal], ignore_index=True)


def short_period_truth(logs: Path) -> dict[str, float]:
    """The truth's local derivatives in the short-period model's terms at the 3-2-1-1's start
    (the comparison of tests/test_point_identify_truth.py)."""
    meta = json.loads((logs / "truth" / f"{FLIGHT}.json").read_text())
    d, par = meta["local_derivatives"], meta["parameters"]
    km = tomllib.loads((PIPE / "truth.toml").read_text())["constants"]["km"]
    t0 = next(e["t"] for e in meta["events"] if e["event"] == "elevator_3211") - 1.0
    tr = pd.read_parquet(logs / "truth" / f"{FLIGHT}.parquet")
    at = tr.iloc[int(np.searchsorted(tr.t.to_numpy(), t0))]
    a = at.alpha
    deps = par["deps_a0"] + 2 * par["deps_a1"] * a + 3 * par["deps_a2"] * a**2
    tail = at.eta_H * km * par["a_H"]
    skew = {s["channel"]: s["skew_s"] for s in meta["sensors"]}
    return {"CN_alpha": d["CL_alpha"] + at.CD, "CN_q": d["CL_q"], "CN_de": d["CL_de"],
            "Cm_alpha": d["Cm_alpha"], "Cm_q": d["Cm_q"], "Cm_de": d["Cm_de"], "Cm_dw": tail * deps,
            "Cm_dd": -tail * par["tau_e"] * par["k_de_de"] * (1 - par["k_de_alpha"] * a),
            "tau_u": 0.5 * (skew["de_l"] + skew["de_r"])}


def lateral_truth(logs: Path, segments: pd.DataFrame) -> dict[str, float]:
    """The sidecar's lateral derivatives, Cl_beta at the model's alpha_ref (the fitted segments'
    mean alpha_trim) with the dihedral's alpha slope Clb1, and the control channels' skew."""
    meta = json.loads((logs / "truth" / f"{FLIGHT}.json").read_text())
    d, par = meta["local_derivatives"], meta["parameters"]
    from tsid_cli.model import load_model

    tab = tomllib.loads(load_model(PIPE / "truth.toml").spec.source)["tables"]["Clb1"]   # truth.toml includes it
    clb1 = par["k_clb_alpha"] * float(np.interp(meta["condition"]["flap"], tab["x"], tab["y"]))
    lat = segments[segments.kind.isin(["bank_to_bank", "rudder_doublet"]) & (segments.flight == FLIGHT)]
    names = [f"{c}_{x}" for c in ("CY", "Cl", "Cn") for x in ("beta", "p", "r", "da", "dr", "sp_l", "sp_r")]
    out = {n: d[n] for n in names if n in d}
    out["Cl_beta"] = d["Cl_beta"] + clb1 * (float(lat.alpha_trim.mean()) - meta["trim"]["alpha"])
    out["Cl_beta_alpha"] = clb1
    skew = {s["channel"]: s["skew_s"] for s in meta["sensors"]}
    out["tau_u"] = skew["da_l"]
    return out


# --- linear: ATTAS test case 3 with exact truth -----------------------------------------------

_TC3: dict = {}


def _tc3():
    """The TC3 model, its published values and the recorded records (ingested once per process)."""
    if not _TC3:
        from tsid_cli.pipeline import load_pipeline, run_pipeline
        from tsid_cli.stages.point_identify import read_reference
        from tsid_cli.workspace import Workspace

        pipe = ROOT / "pipelines" / "attas-tc3"
        tmp = Path(tempfile.mkdtemp(prefix="sigma-mc-tc3-"))
        run_pipeline(load_pipeline(pipe), Workspace(tmp), only="ingest")
        flights = ["fAttasAilRud1", "fAttasAilRud2"]
        segs = [{c: v.to_numpy(float) for c, v in pd.read_parquet(tmp / "ingest" / f"{f}.parquet").items()}
                for f in flights]
        shutil.rmtree(tmp, ignore_errors=True)
        _TC3.update(pipe=pipe, segments=segs, names=flights,
                    truth=read_reference(pipe / "reference.toml")["fit"]["values"])
    return _TC3


def linear_seed(seed: int, white: float = 0.002, colored: float = 0.004, a: float = 0.95,
                definitions=COLORED) -> pd.DataFrame:
    """One seed of the TC3-like linear case: p, r simulated at the published values from the
    records' inputs and first samples, plus white noise (std `white`, rad/s) and AR(1) noise
    (stationary std `colored`, pole `a` per 0.04 s sample); fitted with estimated initial states
    under each colored-residual definition of `definitions`."""
    from tsid_cli.estimation.problem import fit_options, run_fit
    from tsid_cli.model import load_model

    tc3 = _tc3()
    model = load_model(tc3["pipe"] / "model.toml")
    data = model.prepare(tc3["segments"], names=tc3["names"], dt=0.04)
    theta = np.array([tc3["truth"].get(p.name, p.value) for p in model.parameters])
    x0 = np.stack([data.first[s] for s in ("p", "r")], axis=-1)[None]
    y = np.asarray(model.simulate(theta[None], data, x0=x0, detail=False).y)[0]
    rng = np.random.default_rng(seed)
    rows = []
    segs = []
    for s, seg in enumerate(tc3["segments"]):
        n = int(data.n[s])
        e = rng.standard_normal((n, 2))
        ar = np.zeros((n, 2))
        ar[0] = e[0]
        for k in range(1, n):
            ar[k] = a * ar[k - 1] + np.sqrt(1 - a * a) * e[k]
        noisy = y[s, :n] + white * rng.standard_normal((n, 2)) + colored * ar
        segs.append({**seg, "p": noisy[:, 0], "r": noisy[:, 1]})
    for c in definitions:
        data_k = model.prepare(segs, names=tc3["names"], dt=0.04)
        opt = fit_options({"initial_state": "estimated", "colored": c, "input_noise": False, "tol_sigma": 1e-3},
                          "linear")
        fit = run_fit(model, data_k, opt, tc3["names"])
        r = fit.result
        for j, name in enumerate(r.names):
            if fit.kinds[j] != "model" or not r.free[j]:
                continue
            rows.append({"fit": "tc3", "colored": c, "parameter": name, "value": r.value[j], "std": r.std[j],
                         "std_corrected": r.std_corrected[j], "std_total": r.std_corrected[j],
                         "truth": tc3["truth"][name], "seed": seed, "free": True})
    return pd.DataFrame(rows)


# --- the study ---------------------------------------------------------------------------------

def run_case(case: str, seed: int, base: Path, turbulence: str, colored=COLORED) -> pd.DataFrame:
    t0 = time.perf_counter()
    if case == "linear":
        df = linear_seed(seed, definitions=colored)
    else:
        folder = base / f"{case}-{seed}"
        df = transall_seed(seed, folder, turbulence if case == "turbulence" else None, colored)
    df["case"] = case
    df["seconds"] = time.perf_counter() - t0
    return df


def table(per_seed: pd.DataFrame) -> pd.DataFrame:
    """scatter / mean sigma, bias in scatter units and coverage per case, fit, colored,
    parameter and sigma column."""
    from tsid_cli.estimation.montecarlo import sigma_check

    rows = []
    for (case, fit, colored), g in per_seed.groupby(["case", "fit", "colored"], sort=False):
        params = list(dict.fromkeys(g.parameter))
        wide = {c: g.pivot_table(index="seed", columns="parameter", values=c, dropna=False)
                .reindex(columns=params) for c in ["value", *[s for s in SIGMAS if s in g]]}
        # a seed's own truth: a derivative given at a reference the seed's data set (Cl_beta at the
        # fitted segments' mean alpha_trim) moves with it, so the errors are what scatter
        truth_k = g.pivot_table(index="seed", columns="parameter", values="truth", dropna=False) \
            .reindex(index=wide["value"].index, columns=params).to_numpy()
        known = np.isfinite(truth_k).sum(axis=0)
        truth = np.where(known > 0, np.nansum(truth_k, axis=0) / np.maximum(known, 1), np.nan)
        errors = wide["value"].to_numpy() - np.where(np.isfinite(truth_k), truth_k - truth, 0.0)
        flagged = (g.assign(st=g.get("flags", pd.Series("", index=g.index)).fillna("").str.contains("structure"))
                   .groupby("parameter").st.mean().reindex(params).to_numpy())
        for col in SIGMAS:
            if col not in wide or not np.isfinite(wide[col].to_numpy()).any():
                continue
            chk = sigma_check(errors, wide[col].to_numpy(), truth)
            for j, p in enumerate(params):
                rows.append({"case": case, "fit": fit, "colored": colored, "parameter": p, "sigma_column": col,
                             "seeds": int(np.isfinite(wide["value"][p]).sum()), "truth": truth[j],
                             "mean": chk["mean"][j], "scatter": chk["scatter"][j], "sigma": chk["sigma"][j],
                             "ratio": chk["ratio"][j], "bias": chk["bias"][j], "coverage": chk["coverage"][j],
                             "structure": flagged[j]})
    return pd.DataFrame(rows)


def verdict(tab: pd.DataFrame, column: str = "std_total_cal", colored: str = "bartlett",
            rel_max: float = 0.10, ratio: tuple[float, float] = (0.8, 1.25), coverage: float = 0.9,
            flag_share: float = 0.5) -> pd.DataFrame:
    """The study's acceptance rule (docs/estimation.md) per well-excited derivative (a truth,
    relative `std_corrected` below `rel_max`): the default sigma's ratio within `ratio` and
    coverage at least `coverage`, or the structure flag in at least `flag_share` of the seeds.
    Rows: case, fit, parameter, ratio, coverage, structure share, 'honest' | 'flagged' | 'fails'."""
    sel = tab[(tab.colored == colored) & tab.truth.notna()]
    rel = sel[sel.sigma_column == "std_corrected"].set_index(["case", "fit", "parameter"])
    rel = (rel.sigma / rel["mean"].abs()).rename("rel")
    d = sel[sel.sigma_column == column].join(rel, on=["case", "fit", "parameter"])
    d = d[d.rel < rel_max].copy()
    honest = d.ratio.between(*ratio) & (d.coverage >= coverage)
    d["verdict"] = np.where(honest, "honest", np.where(d.structure >= flag_share, "flagged", "fails"))
    return d[["case", "fit", "parameter", "ratio", "coverage", "structure", "verdict"]]


def show(tab: pd.DataFrame) -> None:
    """Print per case and fit: rows parameters, columns the sigma columns' ratio (coverage %),
    and the bias in scatter units."""
    for (case, fit), g in tab.groupby(["case", "fit"], sort=False):
        cols = [(c, s) for c in COLORED for s in SIGMAS if ((g.colored == c) & (g.sigma_column == s)).any()
                and not (c != "bartlett" and s in ("std", "std_input", "std_calibration"))]
        seeds = int(g.seeds.max())
        print(f"\n{case} / {fit}: {seeds} seeds; scatter / mean sigma (95 % coverage %); bias = (mean - truth) / "
              "scatter")
        head = "".join(f"{(s if c == 'bartlett' else s + '@' + c):>26s}" for c, s in cols)
        print(f"{'parameter':16s}{'bias':>7s}{head}")
        for p in dict.fromkeys(g.parameter):
            r = g[g.parameter == p]
            bias = r.bias.iloc[0]
            cells = []
            for c, s in cols:
                x = r[(r.colored == c) & (r.sigma_column == s)]
                cells.append(f"{x.ratio.iloc[0]:18.2f} ({100 * x.coverage.iloc[0]:3.0f})" if len(x) else " " * 26)
            print(f"{p:16s}{bias:7.1f}" + "".join(cells) if np.isfinite(bias) else f"{p:16s}{'-':>7s}" + "".join(cells))


def markdown(tab: pd.DataFrame) -> str:
    """The table as Markdown per case and fit (docs/estimation.md): ratio (coverage %) per column."""
    cols = [("bartlett", "std"), *(("bartlett", s) for s in ("std_corrected", "std_total", "std_total_cal")),
            *((c, s) for c in COLORED[1:] for s in ("std_corrected", "std_total", "std_total_cal"))]
    lines = []
    for (case, fit), g in tab.groupby(["case", "fit"], sort=False):
        have = [(c, s) for c, s in cols if ((g.colored == c) & (g.sigma_column == s)).any()]
        lines += ["", f"{case} / {fit}, {int(g.seeds.max())} seeds: scatter / mean sigma (95 % coverage)", "",
                  "| parameter | bias | " + " | ".join(s if c == "bartlett" else f"{s} ({c})" for c, s in have)
                  + " | structure flag |", "|---|---|" + "---|" * (len(have) + 1)]
        for p in dict.fromkeys(g.parameter):
            r = g[g.parameter == p]
            b = r.bias.iloc[0]
            cells = []
            for c, s in have:
                x = r[(r.colored == c) & (r.sigma_column == s)]
                cells.append(f"{x.ratio.iloc[0]:.2f} ({100 * x.coverage.iloc[0]:.0f} %)" if len(x) else "")
            share = r.structure.iloc[0] if "structure" in r else np.nan
            cells.append(f"{100 * share:.0f} %" if np.isfinite(share) else "")
            lines.append(f"| {p} | {b:+.1f} | " + " | ".join(cells) + " |" if np.isfinite(b)
                         else f"| {p} | - | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--cases", default="transall,turbulence,linear")
    ap.add_argument("--turbulence", default="0.5")
    ap.add_argument("--colored", default=",".join(COLORED), help="colored-residual definitions, comma separated")
    ap.add_argument("--workers", type=int, default=2, help="local processes for the seeds")
    ap.add_argument("--scheduler", help="run the seeds on the dask.distributed cluster at this address instead "
                    "(OUT on storage its workers reach)")
    ap.add_argument("--out", type=Path, default=Path("sigma-mc"))
    ap.add_argument("--keep", action="store_true", help="keep each seed's logs and workspace under OUT/ (a rerun "
                    "reuses what is there)")
    ap.add_argument("--markdown", action="store_true", help="also print the table as Markdown")
    ap.add_argument("--collect", action="store_true", help="with --keep: only the seeds already finished under "
                    "OUT/seeds (nothing is simulated or fitted)")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from tsid_cli.common.executor import Executor
    from tsid_cli.common.progress import Progress

    class Said(Progress):
        def advance(self, step: int = 1, item: str = "") -> None:
            print(f"{item}: done", flush=True)

    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    colored = tuple(c.strip() for c in args.colored.split(",") if c.strip())
    args.out.mkdir(parents=True, exist_ok=True)
    base = args.out / "seeds" if args.keep else Path(tempfile.mkdtemp(prefix="sigma-mc-"))
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    t0 = time.perf_counter()
    frames = []
    jobs = [(c, s) for c in cases for s in seeds]
    if args.collect:
        jobs = [(c, s) for c, s in jobs if c == "linear"
                or (base / f"{c}-{s}" / "work" / "point-identify" / "estimates.parquet").is_file()]
    ex = Executor(args.scheduler, max(1, args.workers))
    try:
        done = ex.map(run_case, [(c, s, base, args.turbulence, colored) for c, s in jobs], Said(),
                      items=[f"{c} seed {s}" for c, s in jobs], returned=(Exception,))
    finally:
        ex.close()
    for (c, s), got in zip(jobs, done, strict=True):
        if isinstance(got, Exception):  # a failed seed is reported and left out, not hidden
            print(f"{c} seed {s}: FAILED {type(got).__name__}: {got}", flush=True)
        else:
            frames.append(got)
            print(f"{c} seed {s}: {got.seconds.iloc[0]:.0f} s", flush=True)
    if not args.keep:
        shutil.rmtree(base, ignore_errors=True)
    per_seed = pd.concat(frames, ignore_index=True)
    per_seed.to_parquet(args.out / "sigma_mc.parquet")
    tab = table(per_seed)
    tab.to_csv(args.out / "sigma_mc_table.csv", index=False)
    show(tab)
    if args.markdown:
        print(markdown(tab))
    v = verdict(tab)
    if len(v):
        print("\nAcceptance check (std_total_cal, bartlett; well-excited derivatives with a truth): ratio in "
              "0.8-1.25 with 95 % coverage >= 90 %, or the structure flag in >= half the seeds")
        for (case, fit), g in v.groupby(["case", "fit"], sort=False):
            fails = g[g.verdict == "fails"]
            bad = ", ".join(f"{r.parameter} {r.ratio:.2f} ({100 * r.coverage:.0f} %)" for r in fails.itertuples())
            print(f"  {case} / {fit}: {(g.verdict == 'honest').sum()} honest, {(g.verdict == 'flagged').sum()} "
                  f"flagged, {len(fails)} fail" + (f": {bad}" if bad else ""))
    where = f"on {args.scheduler}" if args.scheduler else f"{args.workers} workers"
    print(f"\n{len(frames)} of {len(jobs)} seed runs in {time.perf_counter() - t0:.0f} s ({where}); "
          f"per-seed values: {args.out / 'sigma_mc.parquet'}")


if __name__ == "__main__":
    main()
