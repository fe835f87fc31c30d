"""FAA 14 CFR Part 60 Table A2A checks where a segment is such a test (part60.toml).

`load_tests()` reads the shipped table; `check(run, s, test, t_input1)` compares the model's time
history of a run (its outputs, or its states where the model has no such output) with the
flight's over segment s and returns each check's flight and model values, the error, the
allowed deviation and pass/fail. Quantities in the table's units (kt, ft, deg, deg/s, g, s);
the data are SI. A period or a time to half amplitude comes from a least-squares damped sinusoid
x = c0 + c1 t + exp(sigma t) (a cos(omega t) + b sin(omega t)) over the free response after the
input (`damped`); a response shorter than one period, or one the fit explains less than half of,
is not evaluable (None), as is a quantity neither the data nor the model has.
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources

import numpy as np

G0 = 9.80665
TO_UNIT = {"kt": 1.0 / 0.514444, "ft": 1.0 / 0.3048, "deg": 180.0 / math.pi, "deg/s": 180.0 / math.pi,
           "g": 1.0, "s": 1.0, "": 1.0}
MIN_EXPLAINED = 0.5


def load_tests() -> dict:
    text = resources.files(__package__).joinpath("part60.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)["tests"]


def tests_for(kind: str, tests: dict) -> list[tuple[str, dict]]:
    return [(k, t) for k, t in tests.items() if kind in t.get("kinds", [])]


def series(run, s: int, quantity: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(t, flight, model) of a quantity over segment s (SI; nz in g), or None."""
    seg, m = run.segments[s], run.data.mask[s]
    n = int(m.sum())
    t = run.data.t[s, :n]
    model = run.model

    def flight(name):
        return np.asarray(seg[name], float)[:n] if name in seg else None

    def predicted(name):
        if name in model.outputs:
            return run.y[s, :n, model.outputs.index(name)]
        if name in model.states:
            return run.x[s, :n, model.states.index(name)]
        return None

    if quantity == "nz":
        for ch in ("az_cg", "az"):
            f, p = flight(ch), predicted(ch)
            if f is not None and p is not None:
                return t, -f / G0, -p / G0
        return None
    f, p = flight(quantity), predicted(quantity)
    if p is None and quantity == "v_tas" and all(k in model.states for k in ("u", "v", "w")):
        x = run.x[s, :n]
        p = np.sqrt(sum(x[:, model.states.index(k)] ** 2 for k in ("u", "v", "w")))
    if f is None or p is None:
        return None
    return t, f, p


def damped(t: np.ndarray, x: np.ndarray) -> tuple[float, float] | None:
    """(period s, time to half amplitude s; inf when not decaying) of the damped oscillation in
    x(t), or None when it is not evaluable (see the module doc)."""
    from scipy.optimize import least_squares

    if len(t) < 20:
        return None
    tt = t - t[0]
    x = x - np.mean(x)
    dt = float(np.median(np.diff(tt)))
    nfft = 1 << int(np.ceil(np.log2(8 * len(x))))
    spec = np.abs(np.fft.rfft(x - np.polyval(np.polyfit(tt, x, 1), tt), n=nfft))
    freq = np.fft.rfftfreq(nfft, dt) * 2 * np.pi
    k = int(np.argmax(spec[1:]) + 1)
    w0 = float(freq[k])
    if w0 <= 0 or tt[-1] < 2 * np.pi / w0:
        return None

    def basis(p):
        sig, w = p
        e = np.exp(np.clip(sig * tt, -50, 50))
        return np.stack([np.ones_like(tt), tt, e * np.cos(w * tt), e * np.sin(w * tt)], axis=1)

    def resid(p):
        a = basis(p)
        c = np.linalg.lstsq(a, x, rcond=None)[0]
        return a @ c - x

    best = None
    for sig0 in (-0.5 * w0, -0.1 * w0, 0.0):
        try:
            r = least_squares(resid, [sig0, w0], bounds=([-5 * w0, 0.3 * w0], [2 * w0, 3 * w0]))
        except ValueError:
            continue
        if best is None or r.cost < best.cost:
            best = r
    if best is None:
        return None
    sig, w = best.x
    explained = 1.0 - 2 * best.cost / max(float(x @ x), 1e-300)
    if explained < MIN_EXPLAINED or tt[-1] < 2 * np.pi / w:
        return None
    return float(2 * np.pi / w), float(math.log(2.0) / -sig) if sig < 0 else math.inf


def check(run, s: int, test: dict, t_input1: float | None = None) -> dict:
    """One Part 60 test on segment s of a run: {'checks': [...], 'pass': True/False/None}."""
    out = []
    for c in test["checks"]:
        unit = c.get("unit", "s" if c.get("measure", "trace") != "trace" else "")
        row = {"quantity": c["quantity"], "measure": c.get("measure", "trace"), "unit": unit,
               "flight": None, "model": None, "error": None, "allowed": None, "pass": None, "any": c.get("any", "")}
        got = series(run, s, c["quantity"])
        if got is not None:
            t, f, p = got
            if row["measure"] == "trace":
                k = TO_UNIT.get(unit, 1.0)
                err = float(np.max(np.abs(p - f))) * k
                ref = float(np.max(f) - np.min(f)) * k
                allowed = max(c.get("tolerance", 0.0), c.get("relative", 0.0) * ref)
                row.update(flight=ref, model=float(np.max(p) - np.min(p)) * k, error=err, allowed=allowed,
                           **{"pass": bool(err <= allowed)})
            else:
                keep = t >= (t_input1 if t_input1 is not None and np.isfinite(t_input1) else t[0])
                fd, md = damped(t[keep], f[keep]), damped(t[keep], p[keep])
                if fd is not None and md is not None:
                    j = 0 if row["measure"] == "period" else 1
                    fv, mv = fd[j], md[j]
                    if math.isfinite(fv) and math.isfinite(mv):
                        err = abs(mv - fv)
                        allowed = max(c.get("tolerance", 0.0), c.get("relative", 0.0) * fv)
                        row.update(flight=fv, model=mv, error=err, allowed=allowed, **{"pass": bool(err <= allowed)})
        out.append(row)
    verdict: bool | None = True
    groups: dict[str, list] = {}
    for row in out:
        if row["any"]:
            groups.setdefault(row["any"], []).append(row["pass"])
        elif row["pass"] is None:
            verdict = None
        elif verdict is not None:
            verdict = verdict and row["pass"]
    for passes in groups.values():
        known = [p for p in passes if p is not None]
        if not known:
            verdict = None
        elif verdict is not None:
            verdict = verdict and any(known)
    return {"checks": out, "pass": verdict}
