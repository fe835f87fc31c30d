"""Configuration increments on a fixed basic model: the seed's speed brakes, downwash lag, ramp
door, landing gear and load drop, each estimated with the basic model held fixed.

An increments file (TOML, docs/increments.md) holds `[[group]]` tables and optionally its own
`[candidates.<name>]` (the candidate format of docs/diagnose.md; they add to or replace the
shipped library). A group: `name` (letters, digits, '_'), `description`, `where` (filter over the
segment table: the segments flown in that configuration), `effects` (candidate names, estimated in
this order, each step refitting every increment so far: "then the downwash term"), `base_fit`
(optional: the point-identify fit whose model is the group's basic model instead of the base
database, e.g. a lateral model identified at the same condition with the door closed),
`estimate` (optional: the parameters the group estimates, `param` or `effect.param`; the others
stay at their start values; default every free parameter the data can see, see `inert`).

`load_increments(path) -> (groups, library)`; `identify(group, base, data, names, library,
settings) -> Result`: the basic model flown on the group's segments with only the nuisance
parameters (initial states, output biases) fitted ("neglecting" the effect), then with each
effect's parameters estimated in turn ("accounting for" it); per step the corrected
likelihood-ratio and Wald evidence of that effect, and the share of the excess over the noise
floor that closed. Sigmas: `std_corrected` (colored residuals, the data's share), `std_base`
(the basic model's own uncertainty carried over: its std and [identified.correlation],
estimation.calibration.propagate_parameters), `std_calibration` (calibrate's sensor errors and
the stated accuracy of uncalibrated channels) and `std_total` (the three in quadrature; what the
database's `std` holds). An error the basic model was identified under as well (the same name
in its [identified.calibration]) moves the group's channels and the basic model's parameters
together, in `std_calibration`, and its share leaves `std_base`: the two effects partly cancel
(a thrust-channel scale error moves the basic drag and the drag a configuration adds alike).
Without that table the shares add as independent: std_total is then an upper bound.
Parameter names in the model are `<group>_<effect>_<parameter>`
(`<group>_<parameter>` in a group of one effect).
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import TsidError
from ..estimation.calibration import propagate_calibration, propagate_parameters
from . import build as B
from . import fit as F
from .library import Candidate, candidates_of, load_library
from .search import VARY_NOISE, smoothed, varies

NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
GROUP_KEYS = {"name", "description", "where", "effects", "base_fit", "estimate"}


@dataclass
class Group:
    """One increment group of an increments file (module doc)."""

    name: str
    where: str
    effects: list[str]
    description: str = ""
    base_fit: str | None = None
    estimate: list[str] | None = None

    def estimated(self, effect: str, local: str) -> bool:
        """Whether the group estimates an effect's parameter (`estimate` lists `param` or
        `effect.param`; without it, every free parameter)."""
        return self.estimate is None or local in self.estimate or f"{effect}.{local}" in self.estimate


@dataclass
class Step:
    """One effect added: the built candidate, the refit, its evidence and the share closed."""

    effect: str
    built: B.Built
    run: F.Run
    evidence: dict
    share: float
    share_outputs: list[float | None]


@dataclass
class Result:
    """A group's fits: `neglecting` (basic model, nuisance only), the steps, and `accounting`
    (the last step's run: every effect of the group)."""

    group: Group
    data: B.Data
    neglecting: F.Run
    steps: list[Step]
    notes: list[str] = field(default_factory=list)
    base: object = None          # estimation.calibration.Calibration: the basic model's share
    calibration: object = None   # the same for the calibration's sensor errors

    @property
    def accounting(self) -> F.Run:
        return self.steps[-1].run if self.steps else self.neglecting

    @property
    def free(self) -> list[str]:
        return [n for st in self.steps for n in st.built.free]

    def estimates(self) -> list[dict]:
        """One row per increment parameter: effect, local name, name in the model, value, the
        Cramer-Rao and colored-residual sigmas, unit, description."""
        r = self.accounting.fit.result
        rows = []
        for st in self.steps:
            b = st.built
            for n in b.params:
                i = r.names.index(n)
                p = b.model.parameters[b.model.param_names.index(n)]
                free = bool(r.free[i])
                base, cal = (_share(x, i) if free else None for x in (self.base, self.calibration))
                total = float(np.sqrt(r.std_corrected[i] ** 2 + base**2 + cal**2)) if free else None
                rows.append({"group": self.group.name, "effect": st.effect, "parameter": b.local[n], "name": n,
                             "value": float(r.value[i]), "std": float(r.std[i]) if free else None,
                             "std_corrected": float(r.std_corrected[i]) if free else None,
                             "std_base": base, "std_calibration": cal, "std_total": total,
                             "unit": p.unit, "description": p.description, "free": free})
        return rows


def _share(term, i: int) -> float:
    """A propagated term's sigma of parameter i (0 without the term)."""
    return float(term.std[i]) if term is not None and np.isfinite(term.std[i]) else 0.0


def load_increments(path: str | Path) -> tuple[list[Group], dict[str, Candidate]]:
    """The groups of an increments file and the candidate library they draw on (the shipped
    one with the file's own candidates added); every error names the file and the key."""
    path = Path(path)
    label = str(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise TsidError(f"{label}: cannot read increments file ({err.strerror or err})") from None
    except tomllib.TOMLDecodeError as err:
        raise TsidError(f"{label}: TOML syntax error: {err}") from None
    extra = set(doc) - {"group", "candidates", "description"}
    if extra:
        raise TsidError(f"{label}: unknown top-level key '{sorted(extra)[0]}' (expected [[group]] and "
                        f"[candidates.<name>])")
    library = load_library()
    if "candidates" in doc:
        library.update(candidates_of(doc["candidates"], label))
    raw = doc.get("group")
    if not isinstance(raw, list) or not raw:
        raise TsidError(f"{label}: no [[group]] table")
    groups, seen = [], set()
    for i, g in enumerate(raw, 1):
        where = f"{label}: [[group]] {i}"
        if not isinstance(g, dict):
            raise TsidError(f"{where}: must be a table")
        unknown = set(g) - GROUP_KEYS
        if unknown:
            raise TsidError(f"{where}: unknown key '{sorted(unknown)[0]}' (keys: {', '.join(sorted(GROUP_KEYS))})")
        name = g.get("name")
        if not isinstance(name, str) or not NAME.match(name):
            raise TsidError(f"{where}: name: letters, digits and '_', starting with a letter")
        where = f"{label}: [[group]] '{name}'"
        if name in seen:
            raise TsidError(f"{where}: the name is used twice")
        seen.add(name)
        if not isinstance(g.get("where"), str) or not g["where"].strip():
            raise TsidError(f"{where}: where: expected a filter over the segment table")
        effects = g.get("effects")
        if not (isinstance(effects, list) and effects and all(isinstance(e, str) for e in effects)):
            raise TsidError(f"{where}: effects: expected a list of candidate names")
        for e in effects:
            if e not in library:
                raise TsidError(f"{where}: effects: unknown candidate '{e}' (candidates: {', '.join(library)})")
        if len(set(effects)) < len(effects):
            raise TsidError(f"{where}: effects: a candidate is named twice")
        base_fit = g.get("base_fit")
        if base_fit is not None and not (isinstance(base_fit, str) and base_fit):
            raise TsidError(f"{where}: base_fit: expected the name of a point-identify fit")
        if not isinstance(g.get("description", ""), str):
            raise TsidError(f"{where}: description: expected a string")
        est = g.get("estimate")
        if est is not None:
            if not (isinstance(est, list) and est and all(isinstance(e, str) for e in est)):
                raise TsidError(f"{where}: estimate: expected a list of parameter names (param or effect.param)")
            known = {n for e in effects for n in library[e].parameters} | \
                {f"{e}.{n}" for e in effects for n in library[e].parameters}
            for e in est:
                if e not in known:
                    raise TsidError(f"{where}: estimate: '{e}' is not a parameter of its effects "
                                    f"({', '.join(sorted(n for n in known if '.' in n))})")
        groups.append(Group(name, g["where"], list(effects), g.get("description", ""), base_fit, est))
    return groups, library


def scoped(group: Group, cand: Candidate) -> Candidate:
    """The candidate named `<group>_<candidate>` (`<group>` in a group of one effect), so each
    group's parameters have names of their own."""
    name = group.name if len(group.effects) == 1 else f"{group.name}_{cand.name}"
    return dataclasses.replace(cand, name=name)


def identify(group: Group, base, data: B.Data, names: list[str], library: dict[str, Candidate],
             settings: F.Settings, calibration: tuple | None = None, say=None) -> Result:
    """The group's increments on the fixed basic model `base` (module doc); `calibration`: the
    sensor errors the flights were corrected with, their covariance and the moves per segment
    (stages.point_identify.calibration_moves), carried into `std_calibration`."""
    say = say or (lambda msg: None)
    say(f"{group.name}: the basic model on {len(names)} segments")
    before = F.run(base, data.segments, names, settings, dt=data.dt, label=f"{group.name}: neglecting")
    floor = F.floor_of(before.data)
    gap0 = F.gap(before, floor)
    current, steps, notes = before, [], []
    free: list[str] = []
    for effect in group.effects:
        cand = scoped(group, library[effect])
        now = B.Data(current.segments, data.flight_of, data.flights, data.dt)
        try:
            b = B.build(cand, current.model, now)
        except B.NotApplicable as err:
            notes.append(f"{effect}: not applicable ({err})")
            continue
        notes += [f"{effect}: {n}" for n in b.notes]
        why = [r for ok, r in (engaged(current.segments, s, data.dt) for s in cand.signals) if not ok]
        if why:
            notes.append(f"{effect}: not identifiable here ({'; '.join(why)})")
            continue
        b.free = [n for n in b.free if group.estimated(effect, b.local[n])]
        b.gains = [n for n in b.gains if n in b.free]
        segs = b.segments(current.segments)
        dead = inert(b, current, segs, names, data.dt) if b.free else []
        if dead:
            notes.append(f"{effect}: {', '.join(b.local[n] for n in dead)} held at "
                         f"{', '.join(f'{b.model.theta0[b.model.param_names.index(n)]:g}' for n in dead)}: "
                         f"over its whole range it moves none of the outputs {', '.join(b.model.outputs)} "
                         f"by its noise floor")
            b.free = [n for n in b.free if n not in dead]
            b.gains = [n for n in b.gains if n not in dead]
        if not b.free:
            notes.append(f"{effect}: nothing to estimate")
            continue
        say(f"{group.name}: estimating {effect}")
        values = {n: current.value(n) for n in free}
        r = F.run(b.model, segs, names, settings, free=free + b.free, values=values,
                  dt=data.dt, label=f"{group.name}: {effect}", x0=current.fit.x0)
        ev = F.evidence(current, r, b.gains, settings.alpha)
        per, tot = F.closed(gap0, F.gap(r, floor))
        steps.append(Step(effect, b, r, ev, tot, [None if x != x else float(x) for x in per]))
        free += b.free
        current = r
    if not steps:
        raise TsidError(f"increment group '{group.name}': no effect could be estimated ({'; '.join(notes)})")
    base_names, base_cov = base.covariance()
    theta_moves = None
    if calibration is not None:
        theta_moves, base_cov = _shared_errors(base, current.model, base_names, base_cov, *calibration[:2])
    share = None
    if base_names:
        share = propagate_parameters(current.model, current.data, current.fit, base_names, base_cov)
        notes += share.warnings
    else:
        notes.append("the basic model has no sigmas (std): its uncertainty is not in the increments' sigmas")
    cal = None
    if calibration is not None:
        errors, cov_e, moves = calibration
        cal = propagate_calibration(current.model, current.data, current.fit, current.segments, moves, cov_e,
                                    errors, theta_moves)
        notes += cal.warnings
    return Result(group, data, before, steps, notes, share, cal)


def _shared_errors(base, model, names: list[str], cov: np.ndarray, errors: list[str], cov_e: np.ndarray):
    """The errors the basic model was identified under and the group's data carry too (the same
    name and sigma in its [identified.calibration] and in `errors`, `cov_e`: another
    calibration's error of the same name is another error): d(base parameter)/d(error) per error
    as moves of `model`'s parameters [n_e, P] (None without any), and the base covariance over
    `names` without that share, which then travels with the errors instead of beside them."""
    tab = base.calibration_jacobian()
    if tab is None:
        return None, cov
    pars, errs, jac, sig = tab
    at_e = {e: k for k, e in enumerate(errs)}
    own = np.sqrt(np.maximum(np.diag(np.asarray(cov_e, float)), 0.0))
    shared = [i for i, e in enumerate(errors)
              if e in at_e and np.isclose(own[i], sig[at_e[e]], rtol=1e-4, atol=0.0)]
    if not shared:
        return None, cov
    at_p = {n: a for a, n in enumerate(pars)}
    moves = np.zeros((len(errors), len(model.param_names)))
    for i in shared:
        for c, n in enumerate(model.param_names):
            if n in at_p:
                moves[i, c] = jac[at_p[n], at_e[errors[i]]]
    rows = np.zeros((len(names), len(shared)))
    for a, n in enumerate(names):
        if n in at_p:
            rows[a] = [jac[at_p[n], at_e[errors[i]]] for i in shared]
    rest = np.asarray(cov, float) - rows @ np.asarray(cov_e, float)[np.ix_(shared, shared)] @ rows.T
    w, v = np.linalg.eigh(0.5 * (rest + rest.T))
    return moves, (v * np.maximum(w, 0.0)) @ v.T


def with_group(model, result: Result):
    """`model` with the group's effects added (their estimates as values, `std_total` as std);
    builds each effect again on `model` with the group's data."""
    r = result.accounting
    values, std = {}, {}
    res = r.fit.result
    total = {e["name"]: e["std_total"] for e in result.estimates()}
    for st in result.steps:
        b = B.build(st.built.candidate, model, result.data)
        model = b.model
        for n in b.params:
            i = res.names.index(n)
            values[n] = float(res.value[i])
            if res.free[i]:
                std[n] = float(total[n])
    return model.with_values(values, std)


def inert(b: B.Built, current: F.Run, segments: list[dict], names: list[str], dt: float) -> list[str]:
    """The built effect's free parameters the data cannot see: moved over their whole range
    [lower, upper] (2 max(|value|, 1) when unbounded), linearly from one small step in one batch
    simulation at the current estimate, they move no output by as much as its noise floor (RMS
    over the samples): a drag term in a model that holds the airspeed to its measurement."""
    data = b.model.prepare(segments, names=names, dt=dt)
    n = len(current.theta)
    theta = np.concatenate([current.theta, b.model.theta0[n:]])
    cols = [b.model.param_names.index(p) for p in b.free]
    steps = np.array([1e-3 * max(abs(theta[j]), 1.0) for j in cols])
    batch = np.repeat(theta[None], 1 + len(cols), axis=0)
    for k, j in enumerate(cols):
        batch[1 + k, j] += steps[k]
    with np.errstate(all="ignore"):
        y = np.asarray(b.model.simulate(batch, data, x0=np.repeat(current.fit.x0[None], len(batch), axis=0),
                                        detail=False).y)
    m = data.mask[None, ..., None]
    d = np.nan_to_num(np.where(m, y[1:] - y[:1], 0.0))
    rms = np.sqrt((d**2).sum(axis=(1, 2)) / max(int(data.mask.sum()), 1))         # [k, ny] per step
    spans = []
    for j in cols:
        p = b.model.parameters[j]
        span = p.upper - p.lower
        spans.append(span if np.isfinite(span) else 2.0 * max(abs(theta[j]), 1.0))
    whole = rms * (np.array(spans) / steps)[:, None]
    floor = F.floor_of(current.data)
    return [p for p, w in zip(b.free, whole, strict=True) if not np.any(w >= floor)]


def engaged(segments: list[dict], signal: str, dt: float) -> tuple[bool, str]:
    """Whether the configuration a signal stands for is flown in the segments: the signal varies
    (search.varies), or holds a level beyond VARY_NOISE noise sigmas (gear down throughout)."""
    ok, why = varies(segments, signal, dt)
    if ok or signal not in segments[0]:
        return ok, why
    smooth, noise = smoothed(segments, signal, dt)
    level = float(np.median(np.abs(smooth)))
    if level > 0 and level > VARY_NOISE * noise:
        return True, ""
    return False, f"'{signal}' is neither set nor varies in the group's data (level {level:.3g}, noise {noise:.2g})"
