"""A candidate on a model: its values from the model and the data, its names scoped, its terms
added (`Model.with_terms`; substitutions rewrite the model's equations first).

`build(candidate, model, data) -> Built` or raises `NotApplicable` with the reason in one line
(a model constant it needs is missing, the model does not read a signal it substitutes, no term
target exists, the extended model does not compile). `data` is a `Data`: the segments (dicts of
channel -> array, SI), the flight of each segment and the flights' whole records (for event
times), the sample time. Values become per-segment constant signals named
`<candidate>_<value>`; every local name is prefixed `<candidate>_` in the model.
"""

from __future__ import annotations

import ast
import tomllib
from dataclasses import dataclass, field

import numpy as np

from ..common.expr import build as compile_expr
from ..common.expr import names, parse
from ..errors import TsidError
from ..model import model_from_text, toml_text
from .equations import EXPRESSION_TABLES
from .library import Candidate

EVENT_WINDOW_S = 1.0      # s, drop(): means over this long before and after the event's rise
MASS_DEFAULTS = {"ycg": 0.0, "zcg": 0.0, "ixz": 0.0, "xcg": 0.0}


class NotApplicable(Exception):
    """A candidate that cannot be tested on this model or data (the message says why)."""


@dataclass
class Data:
    """The selected data: segments (channel -> array), their flights, whole flights, dt (s)."""

    segments: list[dict]
    flight_of: list[str]
    flights: dict[str, dict]
    dt: float


@dataclass
class Built:
    """A candidate on a model: the extended model, the candidate's parameters by their names in
    the model (and their local names), the free ones, the signals to add to each segment, the
    terms it added (`CL.speedbrake_sb`, `mass.xcg`) and notes (targets left out)."""

    candidate: Candidate
    model: object
    params: list[str]
    local: dict[str, str]
    free: list[str]
    signals: dict[str, list[np.ndarray]]
    terms: list[str]
    values: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    gains: list[str] = field(default_factory=list)

    def segments(self, segments: list[dict]) -> list[dict]:
        """The segments (of the data it was built on) with the candidate's value signals added."""
        return add_signals(segments, self.signals)

    def signals_for(self, data: Data) -> dict[str, list[np.ndarray]]:
        """The value signals for other segments (holdout): per-flight values (rise, drop) of
        their flights, the others (constant, mean, dt) as estimated on."""
        cand = self.candidate
        scope = scoped(cand)
        out = {}
        for k, (fn, _, _) in cand.values.items():
            if fn in ("rise", "drop"):
                per = value_of(cand, k, None, data)
            else:
                per = [self.values[k]] * len(data.segments)
            out[scope[k]] = [np.full(len(seg["t"]), per[i]) for i, seg in enumerate(data.segments)]
        return out


def add_signals(segments: list[dict], signals: dict[str, list[np.ndarray]]) -> list[dict]:
    """Segments with extra constant signals (name -> one array per segment) added."""
    out = []
    for i, seg in enumerate(segments):
        extra = {k: v[i] for k, v in signals.items()}
        out.append({**seg, **extra} if extra else seg)
    return out


def scoped(cand: Candidate) -> dict[str, str]:
    """Local name -> name in the model."""
    return {n: f"{cand.name}_{n}" for n in cand.local}


def rename(text: str, mapping: dict[str, str]) -> str:
    """An expression with the names of `mapping` renamed (string arguments kept)."""
    tree = ast.parse(text.strip(), mode="eval")

    class Rename(ast.NodeTransformer):
        def visit_Name(self, node):
            if node.id in mapping:
                return ast.copy_location(ast.Name(id=mapping[node.id], ctx=node.ctx), node)
            return node

    return ast.unparse(Rename().visit(tree))


def value_of(cand: Candidate, key: str, model, data: Data) -> list[float]:
    """The value `key` of a candidate per segment (constant(), mean(), dt() are one number)."""
    fn, arg, event = cand.values[key]
    n = len(data.segments)
    if fn == "dt":
        return [float(data.dt)] * n
    if fn == "constant":
        consts = dict(model.spec.constants)
        if model.kind == "aircraft":
            ac = model.spec.aircraft
            consts.setdefault("S", ac.S)
            consts.setdefault("b", ac.b)
            consts.setdefault("c", ac.c)
        if arg not in consts:
            raise NotApplicable(f"needs the model constant '{arg}' ({cand.name}: values.{key})")
        return [float(consts[arg])] * n
    if fn == "mean":
        cols = [np.asarray(s[arg], float) for s in data.segments if arg in s]
        if len(cols) < n:
            raise NotApplicable(f"needs the channel '{arg}' in every segment ({cand.name}: values.{key})")
        return [float(np.mean(np.concatenate(cols)))] * n
    per_flight = {}
    for f in dict.fromkeys(data.flight_of):
        rec = data.flights.get(f)
        if rec is None or arg not in rec or (event and event not in rec):
            missing = arg if rec is None or arg not in rec else event
            raise NotApplicable(f"needs the channel '{missing}' in flight {f} ({cand.name}: values.{key})")
        t = np.asarray(rec["t"], float)
        if fn == "rise":
            per_flight[f] = rise(t, np.asarray(rec[arg], float))
        else:
            per_flight[f] = drop(t, np.asarray(rec[arg], float), np.asarray(rec[event], float))
    return [per_flight[f] for f in data.flight_of]


def rise(t: np.ndarray, x: np.ndarray) -> float:
    """Time (s) where x first rises above the middle of its range; 1 s after the record's end
    when it never changes."""
    lo, hi = float(np.min(x)), float(np.max(x))
    if not hi > lo:
        return float(t[-1] + 1.0)
    above = np.flatnonzero(x > 0.5 * (lo + hi))
    k = int(above[0])
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (t[k] - t[k - 1]) * (0.5 * (lo + hi) - x[k - 1]) / (x[k] - x[k - 1]))


def drop(t: np.ndarray, x: np.ndarray, event: np.ndarray) -> float:
    """How much x falls across the rise of `event`: mean over EVENT_WINDOW_S before it minus
    mean over EVENT_WINDOW_S after it (0 when the event never happens)."""
    te = rise(t, event)
    if te > t[-1]:
        return 0.0
    before = (t < te) & (t >= te - EVENT_WINDOW_S)
    after = (t > te) & (t <= te + EVENT_WINDOW_S)
    if not before.any() or not after.any():
        return 0.0
    return float(np.mean(x[before]) - np.mean(x[after]))


def _number(v, values: dict[str, float]) -> float:
    if isinstance(v, int | float):
        return float(v)
    node = parse(v, "candidate value")
    used = sorted(names(node))
    fn = compile_expr(node, {n: i for i, n in enumerate(used)}, {})
    with np.errstate(all="ignore"):
        return float(fn([np.asarray(values[n]) for n in used]))


def build(cand: Candidate, model, data: Data) -> Built:
    """The candidate on the model (see the module doc); raises NotApplicable."""
    scope = scoped(cand)
    doc = tomllib.loads(model.spec.source)
    per_seg: dict[str, list[float]] = {k: value_of(cand, k, model, data) for k in cand.values}
    means = {k: float(np.mean(v)) for k, v in per_seg.items()}
    signals = {scope[k]: [np.full(len(seg["t"]), v[i]) for i, seg in enumerate(data.segments)]
               for k, v in per_seg.items()}
    defs: dict[str, str] = {}
    for k, entry in cand.model.items():
        table, key = entry.split(".")
        if model.kind != "aircraft":
            raise NotApplicable(f"needs the model's [{table}] {key} (aircraft kind)")
        val = doc.get(table, {}).get(key, MASS_DEFAULTS.get(key))
        if val is None:
            raise NotApplicable(f"needs the model's [{table}] {key}")
        defs[scope[k]] = str(val) if isinstance(val, int | float) else f"({val})"
    for k, e in cand.definitions.items():
        defs[scope[k]] = rename(e, scope)
    params = {}
    for k, p in cand.parameters.items():
        entry = {"value": _number(p["value"], means), "free": bool(p.get("free", True))}
        for key in ("lower", "upper"):
            if key in p:
                entry[key] = _number(p[key], means)
        if "lower" in entry and "upper" in entry and entry["lower"] > entry["upper"]:
            entry["lower"], entry["upper"] = entry["upper"], entry["lower"]
        entry["value"] = float(np.clip(entry["value"], entry.get("lower", -np.inf), entry.get("upper", np.inf)))
        for key in ("unit", "description"):
            if key in p:
                entry[key] = str(p[key])
        params[scope[k]] = entry
    base = model
    if cand.substitute:
        base = _substituted(cand, model, doc, scope, params)
        params = {}
    terms, added, notes = {}, [], []
    for target, tt in cand.terms.items():
        chosen = _target(base, doc, target)
        if chosen is None:
            notes.append(f"no target {' or '.join(target.split('|'))} in the model: its terms are left out")
            continue
        for term, e in tt.items():
            gname = f"{cand.name}_{term}" if chosen in base.terms else f"{cand.name}_{term}_{chosen.split('.')[-1]}"
            terms.setdefault(chosen, {})[gname] = rename(e, scope)
            added.append(f"{chosen}.{gname}" if chosen in base.terms else chosen)
    if not terms and not cand.substitute:
        raise NotApplicable("none of its term targets is in the model (" + "; ".join(notes) + ")")
    try:
        ext = base.with_terms(terms or {}, params or None, defs or None,
                              sorted(signals) if signals else None, candidate=cand.name) \
            if (terms or params or defs or signals) else base
    except TsidError as err:
        raise NotApplicable(str(err)) from None
    pnames = [scope[k] for k in cand.parameters]
    free = [scope[k] for k, p in cand.parameters.items() if p.get("free", True)]
    gains = [scope[k] for k, p in cand.parameters.items()
             if p.get("free", True) and isinstance(p["value"], int | float) and p["value"] == 0]
    return Built(cand, ext, pnames, {scope[k]: k for k in cand.parameters}, free, signals, added,
                 {k: v for k, v in means.items()}, notes, gains or free)


def _target(model, doc: dict, target: str) -> str | None:
    """The first alternative of `A|B` the model has: an aircraft coefficient (not one listed in
    [aero] measured), `table.name`, or a definition, state or output of that name."""
    measured = set(model.spec.aircraft.measured_forces) if model.kind == "aircraft" else set()
    for alt in target.split("|"):
        if alt in measured:              # taken from the accelerometers: the model has no terms for it
            continue
        if model.kind == "aircraft" and alt in model.terms:
            return alt
        if "." in alt:
            table, key = alt.split(".", 1)
            if key in (doc.get(table) or {}) or (table == "mass" and model.kind == "aircraft" and key in MASS_DEFAULTS):
                return alt
            continue
        hits = [t for t in ("definitions", "states", "outputs") if alt in (doc.get(t) or {})]
        if len(hits) == 1:
            return alt
        if hits:
            return f"{hits[0]}.{alt}"
    return None


def _substituted(cand: Candidate, model, doc: dict, scope: dict[str, str], params: dict):
    """The model reading each substituted signal's expression instead of the signal (in every
    equation, not in [inputs] or [initial]), with the candidate's parameters appended."""
    reads = set(model.signals) | set(model.inputs)
    for sig in cand.substitute:
        if sig not in reads:
            raise NotApplicable(f"the model does not read '{sig}'")
    mapping = {sig: f"{cand.name}_{sig}" for sig in cand.substitute}

    def fix(v):
        return rename(v, mapping) if isinstance(v, str) else v

    for table in EXPRESSION_TABLES:
        tab = doc.get(table)
        if isinstance(tab, dict):
            for k in list(tab):
                tab[k] = fix(tab[k])
    for coef, tt in list((doc.get("aero") or {}).items()):
        if isinstance(tt, dict):
            for k in list(tt):
                tt[k] = fix(tt[k])
        elif coef != "axes":
            doc["aero"][coef] = fix(tt)
    for eng in doc.get("engines", []) or []:
        eng["thrust"] = fix(eng.get("thrust"))
    defs = doc.setdefault("definitions", {})
    for sig, e in cand.substitute.items():
        defs[mapping[sig]] = rename(e, scope)
    doc.setdefault("parameters", {}).update(params)
    try:
        return model_from_text(toml_text(doc), f"{model.spec.path} + candidate '{cand.name}'")
    except TsidError as err:
        raise NotApplicable(str(err)) from None
