"""The diagnosis: where the model departs, which candidate effect explains it, how far the gap
shrinks once it is added, on the fit segments and on holdout segments the estimates never saw.

`diagnose(model, fit, hold, library, settings) -> Diagnosis`. `fit` and `hold` are `Selection`s
(the segments as `build.Data`, their names and manoeuvre-table rows); `hold` may be empty.
1. The nuisance fit of the model on the fit segments (`fit.run`): its residuals and noise floor
   give the gap per output, the equation residuals along the measured trajectory say in which
   coefficient (`equations`).
2. Every candidate of the library is built on the model (`build`; not applicable: why), checked
   to be testable (each of its signals varies in the fit data: the spread of its 0.5 s moving
   median exceeds VARY_NOISE times its white-noise std) and screened (`screen.regress`) on the
   equation residuals, or, when it acts on the output equations only, on the fit's output
   residuals. A parameter whose regressor the fit data cannot tell from the model's own term
   (`confounded`: the configuration at one setting wherever the term is excited) is held at its
   start value and noted. Survivors (p < alpha_screen; the `max_refits` smallest p) are re-estimated by
   output error, their parameters and those of effects already added free, the rest fixed, the
   nuisance parameters free; `fit.evidence` decides (p < alpha, an effect of at least
   `min_effect` noise floors, closing at least `min_share` of the excess); `ranked` orders the
   significant ones (AIC on one scale of independent samples for all). A candidate whose refit
   leaves a larger excess over the noise floor, or puts a tested parameter on a bound, is not
   accepted.
3. The winner is added and the search repeats on the new model until nothing is significant or
   `max_steps` effects are in.
4. The final model, with the added parameters fixed at their fit-segment estimates, and the
   model as given are fitted (nuisance parameters only) to the holdout segments: the gap before
   and after there is the shrinkage on withheld data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.ndimage import median_filter

from ..errors import TsidError
from ..estimation.inputnoise import noise_std
from . import build as B
from . import equations as EQ
from . import fit as F
from . import screen as SC

VARY_NOISE = 10.0
VARY_MEDIAN_S = 0.5
STEP_REL = 1e-4
VIF_MAX = 10.0


@dataclass
class Selection:
    """Segments to diagnose: data (build.Data), names and their manoeuvre-table rows."""

    data: B.Data
    names: list[str]
    rows: list[dict]

    def __len__(self) -> int:
        return len(self.names)


@dataclass
class Tested:
    """One candidate at one step of the search."""

    candidate: str
    step: int
    status: str      # not applicable, not testable, screened out, not significant, refit failed, significant, accepted
    reason: str = ""
    method: str = ""                 # equations | outputs
    screen: dict | None = None
    evidence: dict | None = None
    estimates: list[dict] = field(default_factory=list)
    share: float = float("nan")
    share_outputs: list[float] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    built: B.Built | None = None
    run: F.Run | None = None


@dataclass
class Step:
    index: int
    base: F.Run
    gap: F.Gap
    tested: list[Tested]
    accepted: Tested | None = None


@dataclass
class Diagnosis:
    model: object
    fit: Selection
    hold: Selection
    base: F.Run
    final: F.Run
    steps: list[Step]
    accepted: list[Tested]
    equations_before: EQ.Equations
    equations_after: EQ.Equations
    contributions: dict[str, np.ndarray]
    hold_before: F.Run | None = None
    hold_after: F.Run | None = None
    settings: F.Settings = field(default_factory=F.Settings)
    notes: list[str] = field(default_factory=list)


def varies(segments: list[dict], signal: str, dt: float) -> tuple[bool, str]:
    """Whether a signal varies in the segments (module doc), with the reason when not."""
    if any(signal not in s for s in segments):
        return False, f"no channel '{signal}' in the data"
    smooth, noise = smoothed(segments, signal, dt)
    spread = float(smooth.max() - smooth.min())
    if spread > 0 and spread > VARY_NOISE * noise:
        return True, ""
    return False, f"'{signal}' does not vary in the fit data (spread {spread:.3g}, noise {noise:.2g})"


def smoothed(segments: list[dict], signal: str, dt: float) -> tuple[np.ndarray, float]:
    """The signal over the segments after a moving median of VARY_MEDIAN_S (concatenated), and
    its white-noise sigma."""
    cols = [np.asarray(s[signal], float) for s in segments]
    n = max(int(round(VARY_MEDIAN_S / dt)) | 1, 1)
    smooth = np.concatenate([median_filter(c, size=min(n, len(c)), mode="nearest") for c in cols])
    width = max(len(c) for c in cols)
    x = np.zeros((len(cols), width))
    m = np.zeros((len(cols), width), bool)
    for i, c in enumerate(cols):
        x[i, :len(c)] = c
        m[i, :len(c)] = True
    return smooth, float(noise_std(x[..., None], m)[0])


def equations_of(r: F.Run, scale: dict | None = None) -> EQ.Equations:
    states = EQ.trajectory(r.model, r.data, r.segments, r.x)
    return EQ.equations(r.model, r.theta, r.data, r.segments, states, scale)


def _theta_for(b: B.Built, current: F.Run) -> np.ndarray:
    n = len(current.theta)
    return np.concatenate([current.theta, b.model.theta0[n:]])


def screen_candidate(b: B.Built, current: F.Run, eq: EQ.Equations, settings: F.Settings,
                     kept: list[str]) -> tuple[str, SC.Screen, dict[str, float]]:
    """Screen one built candidate on the current run, the parameters `kept` of effects already
    added fitted alongside: ('equations' | 'outputs', Screen, {parameter: variance inflation} of
    the parameters left out as confounded with the model's own terms, see `confounded`). The
    Screen's columns are b.free without those."""
    segs = b.segments(current.segments) if b.signals else current.segments
    prep = b.model.prepare(segs, names=current.names, dt=current.data.dt)
    theta = _theta_for(b, current)
    names = b.free + [n for n in kept if n not in b.free]
    cols = [b.model.param_names.index(n) for n in names]
    steps = STEP_REL * np.maximum(np.abs(theta[cols]), 1.0)
    c = len(b.free)
    states = EQ.trajectory(b.model, prep, segs, current.x)
    X = EQ.regressors(b.model, theta, cols, steps, prep, segs, states, eq.scale)
    if np.any(X[..., :c] != 0.0):
        method, residual = "equations", eq.residual

        def regress_on(p, s):
            return EQ.regressors(b.model, theta, cols[:c], steps[:c], p, s, states, eq.scale)
    else:
        method, residual = "outputs", current.residual
        X = EQ.output_regressors(b.model, theta, cols, steps, prep, current.x)

        def regress_on(p, s):
            return EQ.output_regressors(b.model, theta, cols[:c], steps[:c], p, current.x)
    bad = confounded(b, segs, current, residual, X[..., :c], prep.mask, regress_on)
    tested = [j for j, n in enumerate(b.free) if n not in bad]
    sc = SC.regress(residual, X[..., tested], prep.mask, settings.colored, X[..., c:])
    return method, sc, bad


def ungated(b: B.Built, segments: list[dict]) -> list[dict] | None:
    """The segments with the candidate's signals that the model reads as data (configuration
    channels: gear, dsb, ramp, ...) set to one everywhere; None when it has none."""
    gates = [s for s in b.candidate.signals if s in b.model.signals and all(s in seg for seg in segments)]
    if not gates:
        return None
    return [{**seg, **{s: np.ones(len(np.asarray(seg[s]))) for s in gates}} for seg in segments]


def confounded(b: B.Built, segs: list[dict], current: F.Run, residual: np.ndarray, X: np.ndarray,
               mask: np.ndarray, regress_on) -> dict[str, float]:
    """The candidate's free parameters whose regressor the fit data cannot tell from that of the
    model's own term: variance inflation against the ungated regressor (screen.inflation) above
    VIF_MAX, i.e. the configuration is at one setting wherever the term is excited (a gear
    increment of Cn_beta when sideslip is flown only with the gear down). {name: inflation}."""
    segs_u = ungated(b, segs)
    if segs_u is None:
        return {}
    prep_u = b.model.prepare(segs_u, names=current.names, dt=current.data.dt)
    Xu = regress_on(prep_u, segs_u)
    out = {}
    for j, n in enumerate(b.free):
        x, xu = X[..., j], Xu[..., j]
        if not np.any(x != 0.0) or np.array_equal(x, xu):
            continue
        vif = SC.inflation(residual, x, xu, mask)
        if vif > VIF_MAX:
            out[n] = vif
    return out


def held(b: B.Built, bad: dict[str, float], notes: list[str]) -> B.Built:
    """The candidate with the confounded parameters `bad` held at their start values (noted)."""
    signals = ", ".join(s for s in b.candidate.signals if s in b.model.signals)
    notes.append(", ".join(f"{b.local[n]} (variance inflation {v:.3g})" for n, v in bad.items())
                 + f" held at the start value: in the fit data {signals} is at one setting wherever "
                 f"{'this term is' if len(bad) == 1 else 'these terms are'} excited, so it cannot be "
                 f"told from the model's own term")
    return replace(b, free=[n for n in b.free if n not in bad], gains=[n for n in b.gains if n not in bad])


def refit(b: B.Built, current: F.Run, accepted_free: list[str], start: dict[str, float],
          settings: F.Settings) -> F.Run:
    segs = b.segments(current.segments) if b.signals else current.segments
    values = {n: current.value(n) for n in accepted_free}
    values.update(start)
    return F.run(b.model, segs, current.names, settings, free=accepted_free + b.free, values=values,
                 dt=current.data.dt, label=f"candidate {b.candidate.name}")


def _refit_job(args):
    """One refit; from the screening's estimates, or, when the model diverges there, from the
    library's start values."""
    b_model, segs, names, settings, free, values, dt, label, fallback, x0 = args
    try:
        return F.run(b_model, segs, names, settings, free=free, values=values, dt=dt, label=label, x0=x0)
    except TsidError:
        if fallback == values:
            raise
        return F.run(b_model, segs, names, settings, free=free, values=fallback, dt=dt, label=label, x0=x0)


def _on_bound(b: B.Built, e: dict) -> bool:
    p = b.model.parameters[b.model.param_names.index(e["name"])]
    span = max(abs(p.upper - p.lower), 1.0) if np.isfinite(p.upper - p.lower) else 1.0
    return bool(min(abs(e["value"] - p.lower), abs(e["value"] - p.upper)) <= 1e-9 * span)


def estimates_of(b: B.Built, r: F.Run) -> list[dict]:
    res = r.fit.result
    out = []
    for n in b.params:
        i = res.names.index(n)
        p = b.model.parameters[b.model.param_names.index(n)]
        out.append({"parameter": b.local[n], "name": n, "value": float(res.value[i]),
                    "std": float(res.std[i]) if res.free[i] else None,
                    "std_corrected": float(res.std_corrected[i]) if res.free[i] else None,
                    "unit": p.unit, "description": p.description, "free": bool(res.free[i]),
                    "tested": n in b.gains})
    return out


def diagnose(model, fit: Selection, hold: Selection, library: dict, settings: F.Settings,
             progress=None) -> Diagnosis:
    say = progress or (lambda msg: None)
    if not len(fit):
        raise TsidError("diagnose: no fit segment")
    say(f"fitting the nuisance parameters of {model.name} on {len(fit)} segments")
    base = F.run(model, fit.data.segments, fit.names, settings, dt=fit.data.dt, label="model as given")
    eq0 = equations_of(base)
    floor = F.floor_of(base.data)
    current, eq = base, eq0
    accepted: list[Tested] = []
    accepted_free: list[str] = []
    signals: dict[str, list[np.ndarray]] = {}
    steps: list[Step] = []
    for k in range(1, settings.max_steps + 1):
        gap_now = F.gap(current, floor)
        tested: list[Tested] = []
        survivors: list[tuple[Tested, B.Built, SC.Screen]] = []
        data_now = B.Data(current.segments, fit.data.flight_of, fit.data.flights, fit.data.dt)
        done = {a.candidate for a in accepted}
        for name, cand in library.items():
            if name in done:
                continue
            t = Tested(name, k, "")
            tested.append(t)
            try:
                b = B.build(cand, current.model, data_now)
            except B.NotApplicable as err:
                t.status, t.reason = "not applicable", str(err)
                continue
            t.notes = list(b.notes)
            why = [r for ok, r in (varies(current.segments, s, fit.data.dt) for s in cand.signals) if not ok]
            if why:
                t.status, t.reason = "not testable", "; ".join(why)
                continue
            try:
                t.method, sc, bad = screen_candidate(b, current, eq, settings, accepted_free)
            except (TsidError, ValueError, np.linalg.LinAlgError) as err:
                t.status, t.reason = "not testable", f"screening failed: {err}"
                continue
            if bad:
                b = held(b, bad, t.notes)
                if not b.gains:
                    t.status, t.reason = "not testable", t.notes[-1]
                    continue
            t.screen = {"wald": sc.wald, "df": sc.df, "p": sc.p_value, "t_plain": sc.t_plain,
                        "explained": sc.explained,
                        "values": {b.local[n]: (None if not np.isfinite(v) else float(v))
                                   for n, v in zip(b.free, sc.value, strict=True)},
                        "std_corrected": {b.local[n]: (None if not np.isfinite(v) else float(v))
                                          for n, v in zip(b.free, sc.std_colored, strict=True)}}
            if sc.df == 0 or not sc.p_value < settings.alpha_screen:
                t.status = "screened out"
                t.reason = f"regression p {sc.p_value:.2g} >= {settings.alpha_screen:g}" if sc.df else \
                    "no regressor at the start values"
                continue
            survivors.append((t, b, sc))
        survivors.sort(key=lambda x: (x[2].p_value, -x[2].wald))
        chosen = survivors[: settings.max_refits]
        for t, _, _ in survivors[settings.max_refits:]:
            t.status, t.reason = "screened out", f"p {t.screen['p']:.2g}: not among the {settings.max_refits} smallest"
        jobs = []
        for _, b, sc in chosen:
            start = {}
            for n, v in zip(b.free, sc.value, strict=True):
                if np.isfinite(v):
                    p = b.model.parameters[b.model.param_names.index(n)]
                    start[n] = float(np.clip(v, p.lower, p.upper))
            segs = b.segments(current.segments) if b.signals else current.segments
            kept = {n: current.value(n) for n in accepted_free}
            jobs.append((b.model, segs, current.names, settings, accepted_free + b.free, {**kept, **start},
                         fit.data.dt, f"candidate {b.candidate.name}", kept, current.fit.x0))
        if jobs:
            say(f"step {k}: re-estimating {', '.join(t.candidate for t, _, _ in chosen)}")
        runs = _map(jobs, settings.workers)
        significant: list[tuple[Tested, B.Built, F.Run]] = []
        for (t, b, _), r in zip(chosen, runs, strict=True):
            if isinstance(r, Exception):
                t.status, t.reason = "refit failed", str(r)
                continue
            t.run, t.built = r, b
            t.evidence = F.evidence(current, r, b.gains, settings.alpha)
            if t.evidence["significant"]:
                t.evidence.update(F.effect(r, b.gains, floor, settings.min_effect))
                t.evidence["significant"] = bool(t.evidence["large"])
            t.estimates = estimates_of(b, r)
            per, tot = F.closed(gap_now, F.gap(r, floor))
            t.share, t.share_outputs = tot, [None if not np.isfinite(x) else float(x) for x in per]
            on_bound = [e["parameter"] for e in t.estimates if e["tested"] and _on_bound(b, e)]
            if t.evidence["significant"] and not tot > 0:
                t.evidence["significant"] = False
                t.evidence["reason"] = f"the excess over the noise floor grows ({tot:.0%} closed)"
            elif t.evidence["significant"] and tot < settings.min_share:
                t.evidence["significant"] = False
                t.evidence["reason"] = (f"closes {tot:.1%} of the excess over the noise floor "
                                        f"< {settings.min_share:.0%}")
            elif t.evidence["significant"] and on_bound:
                t.evidence["significant"] = False
                t.evidence["reason"] = f"{', '.join(on_bound)} on a bound"
            if t.evidence["significant"]:
                t.status = "significant"
                significant.append((t, b, r))
            else:
                t.status = "not significant"
                e = t.evidence
                if "reason" in e:
                    t.reason = e["reason"]
                elif "effect" in e:
                    t.reason = (f"effect {e['effect']:.2g} noise floors on {e['effect_output']} "
                                f"< {settings.min_effect:g}")
                else:
                    t.reason = f"LR p {e['p_lr']:.2g}, Wald p {e['p_wald']:.2g}: not both < {settings.alpha:g}"
        best = ranked(significant)
        step = Step(k, current, gap_now, tested)
        steps.append(step)
        if best is None:
            break
        t, b, r = best
        t.status = "accepted"
        step.accepted = t
        accepted.append(t)
        accepted_free += b.free
        signals.update(b.signals)
        current = r
        eq = equations_of(current, eq0.scale)
        say(f"step {k}: added {t.candidate} (share of the excess closed {t.share:.0%})")
    final = current
    eq1 = equations_of(final, eq0.scale)
    contributions = {a.candidate: _contribution(a, final, eq0.scale, eq1) for a in accepted}
    diag = Diagnosis(model, fit, hold, base, final, steps, accepted, eq0, eq1, contributions, settings=settings)
    if len(hold):
        say(f"holdout: {len(hold)} segments")
        try:
            diag.hold_before = F.run(model, hold.data.segments, hold.names, settings, dt=hold.data.dt,
                                     label="model as given, holdout")
            segs = hold.data.segments
            for a in accepted:
                segs = B.add_signals(segs, a.built.signals_for(hold.data))
            diag.hold_after = F.run(final.model, segs, hold.names, settings, dt=hold.data.dt,
                                    values={n: final.value(n) for n in accepted_free}, label="final model, holdout")
        except TsidError as err:
            diag.notes.append(f"holdout not evaluated: {err}")
    return diag


def ranked(significant: list[tuple]) -> tuple | None:
    """The significant candidate to add: the lowest AIC on a common scale of independent samples,
    -kappa_0 LR + 2 len(g) with kappa_0 the median of their kappas (`aic_ranked` in the evidence).
    Each candidate's own kappa says how far its own test may trust the samples; comparing two
    candidates on the same residuals needs one kappa for both, or a candidate whose regressors
    happen to be slower (a lag) loses to one that fits the data worse."""
    if not significant:
        return None
    kappa = float(np.median([t.evidence["kappa"] for t, _, _ in significant]))
    for t, _, _ in significant:
        t.evidence["aic_ranked"] = -kappa * t.evidence["lr"] + 2 * t.evidence["df"]
    return min(significant, key=lambda x: x[0].evidence["aic_ranked"])


def _contribution(a: Tested, final: F.Run, scale: dict, eq1: EQ.Equations) -> np.ndarray:
    """The accepted candidate's part of the model's equations along the trajectory [S, N, ne]."""
    theta = final.theta.copy()
    for n in a.built.gains:
        theta[final.model.param_names.index(n)] = 0.0
    states = EQ.trajectory(final.model, final.data, final.segments, final.x)
    null = EQ.equations(final.model, theta, final.data, final.segments, states, scale)
    return eq1.model - null.model


def _map(jobs: list, workers: int | None) -> list:
    """Run refit jobs where the run's executor runs work units (`workers`: the local processes
    when the run sets none); a failure is returned, not raised."""
    from ..common import executor, progress

    return executor.current().map(_refit_job, [(j,) for j in jobs], progress.Progress(), cap=workers,
                                  returned=(TsidError,))


def share_of(before: F.Gap | None, after: F.Gap | None) -> float:
    if before is None or after is None:
        return math.nan
    return F.closed(before, after)[1]
