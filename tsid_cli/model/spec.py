"""Model files: TOML loading and validation into a `Spec` (format in docs/models.md).

`load_spec(path)` reads a model file once and checks everything that can be checked without data:
tables and keys, parameter values and bounds, option values, expression syntax (via the safe
compiler), names (every name must be a state, input, signal, definition, parameter, constant or a
built-in of the kind), clashes between names, cycles among definitions. Errors are one-line
`TsidError`s naming the file, the table, the key and the offending token. Units are SI (see
docs/models.md); this module does no numerics.

`include = ["aircraft.toml"]` merges the [geometry], [mass], [constants] and [tables] of other
files (paths relative to the including file) before validation; a key defined twice is an error
naming both files, and errors in included entries name the included file. `[references]` names
values bound per segment from the trim stage's segment table. The aircraft kind's reduced-order
form (`options.integrate`) integrates a chosen subset of the motion variables and holds the others
to their measurements (`[measured]`, default: the channel of the same name).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..common import channels
from ..common.expr import Node, Table, names, parse, uses, walk
from ..common.files import loads_toml, read_toml
from ..errors import TsidError

KINDS = ("state-space", "aircraft")
METHODS = ("rk4", "rk2", "euler")
HOLDS = ("average", "linear", "zoh")
INITIAL = ("first-sample", "given", "estimated")
STARTS = ("given", "equation-error")
NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")

CANONICAL = channels.CANONICAL          # data channels a model may read without declaring them
CANONICAL_RE = channels.PATTERN_RE      # and the numbered ones (thrust_1, ...)

TOP_COMMON = {
    "kind", "name", "description", "inputs", "signals", "options", "constants", "parameters",
    "tables", "definitions", "states", "outputs", "initial", "estimation", "identified", "references",
}
TOP_AIRCRAFT = {"geometry", "mass", "engines", "wind", "aero", "trim", "measured"}
OPTION_KEYS = {"method", "input_hold", "initial_state", "biases", "start", "position", "integrate",
               "air_data", "backend"}
BACKENDS = ("numpy", "compiled")
INCLUDE_TABLES = ("geometry", "mass", "constants", "tables")
INCLUDE_META = ("name", "description")
AIR_DATA = ("isa", "measured")

# aircraft kind: built-in variables, grouped by when they are known during a derivative call
AC_STATES = ["u", "v", "w", "p", "q", "r", "phi", "theta", "psi", "h"]
AC_POSITION = ["x", "y"]
AC_AIR = [
    "V", "alpha", "beta", "u_air", "v_air", "w_air", "rho", "a_sound", "T_air", "p_air", "mach",
    "qbar", "p_hat", "q_hat", "r_hat", "S", "b", "c", "g",
]
AC_MASS = ["m_ac", "x_cg", "y_cg", "z_cg", "I_xx", "I_yy", "I_zz", "I_xz", "x_cg_mac"]
AC_FORCE = ["thrust_total", "CL", "CD", "CY", "CX", "CZ", "Cl", "Cm", "Cn", "X", "Y", "Z"]
AC_DERIV = [
    "udot", "vdot", "wdot", "pdot", "qdot", "rdot", "phidot", "thetadot", "psidot", "hdot",
    "ax_cg", "ay_cg", "az_cg",
]
AC_OUTPUT_ONLY = ["alpha_dot"]
MASS_KEYS = {"mass": "m_ac", "xcg": "x_cg", "ycg": "y_cg", "zcg": "z_cg", "ixx": "I_xx",
             "iyy": "I_yy", "izz": "I_zz", "ixz": "I_xz"}
WIND_KEYS = ("north", "east", "down", "u", "v", "w")
SENSOR_QUANTITIES = ("ax", "ay", "az", "alpha", "beta", "v_tas")

# reduced-order aircraft form (options.integrate): motion variables, the channel measuring each,
# and the built-ins it adds to the full form's
MOTION = ["V", "alpha", "beta", "p", "q", "r", "phi", "theta", "psi", "h"]
MOTION_CHANNEL = {"V": "v_tas"}
RO_AIR = ["u", "v", "w", "u_air", "v_air", "w_air", "rho", "a_sound", "T_air", "p_air", "mach", "qbar",
          "p_hat", "q_hat", "r_hat", "S", "b", "c", "g"]
RO_DERIV = ["Vdot", "alpha_dot", "beta_dot", "udot", "vdot", "wdot", "pdot", "qdot", "rdot", "phidot",
            "thetadot", "psidot", "hdot", "ax_cg", "ay_cg", "az_cg"]
DERIV_OF = {"V": "Vdot", "alpha": "alpha_dot", "beta": "beta_dot", "p": "pdot", "q": "qdot", "r": "rdot",
            "phi": "phidot", "theta": "thetadot", "psi": "psidot", "h": "hdot"}
# force coefficients each integrated variable's equation needs (wind axes, body axes)
NEEDS_FORCE = {"V": (("CD", "CY"), ("CX", "CY", "CZ")), "alpha": (("CL",), ("CX", "CZ")),
               "beta": (("CD", "CY"), ("CX", "CY", "CZ"))}
NEEDS_MOMENT = {"p": ("Cl", "Cn"), "q": ("Cm",), "r": ("Cl", "Cn")}
# specific-force channels (m/s^2, at the c.g.) standing in for force coefficients the file does
# not model ([aero] measured)
MEASURED_FORCE_CHANNELS = {"CL": ("ax_cg", "az_cg"), "CD": ("ax_cg", "az_cg"), "CX": ("ax_cg",),
                           "CY": ("ay_cg",), "CZ": ("az_cg",)}


@dataclass
class Parameter:
    """One entry of theta: start value, free or fixed, bounds, unit, description, and the
    standard deviation of an identified value (`std`, in the parameter's unit; NaN when not
    given; the engine ignores it)."""

    name: str
    value: float
    free: bool = True
    lower: float = -math.inf
    upper: float = math.inf
    unit: str = ""
    description: str = ""
    std: float = math.nan


@dataclass
class Reference:
    """A value bound per segment from a column of the trim stage's segment table; `shared`: one
    value (the mean over the segments prepared together) for all of them; `value`: the shared
    value fixed (an identified model records the one it was fitted with, so that flown on other
    segments it stays the model that was identified)."""

    column: str
    shared: bool = False
    value: float | None = None


@dataclass
class Sensor:
    """An output measured off the c.g.: quantity in SENSOR_QUANTITIES at position (m, datum)."""

    quantity: str
    at: tuple[float, float, float]


@dataclass
class Engine:
    thrust: Node
    position: tuple[float, float, float]
    incline: float
    toe: float


@dataclass
class Aircraft:
    """The aircraft-kind tables: geometry (m, m^2), mass expressions, engines, wind, aero terms."""

    S: float
    b: float
    c: float
    mrp: tuple[float, float, float]
    x_mac_le: float
    mass: dict[str, Node]                 # built-in name (m_ac, x_cg, ...) -> expression
    engines: list[Engine]
    wind: dict[str, Node]                 # north east down u v w -> expression
    axes: str                             # "wind" | "body"
    aero: dict[str, dict[str, Node]]      # coefficient -> term -> expression
    trim: dict
    moments: str = "mrp"                  # "mrp": Cl Cm Cn about mrp | "cg": about the actual c.g.
    # reduced-order form: integrated motion variables (None: the full 6-DoF form), air data from
    # ISA or measurements, the engine's measured inputs (name -> expression of channels, filled
    # with the defaults by the resolver) and the force coefficients taken from the accelerometers
    integrate: list[str] | None = None
    air_data: str = "isa"
    measured: dict[str, Node] = field(default_factory=dict)
    measured_forces: list[str] = field(default_factory=list)


@dataclass
class Spec:
    """A validated model file."""

    path: str
    kind: str
    name: str
    description: str
    options: dict
    parameters: list[Parameter]
    constants: dict[str, float]
    tables: dict[str, Table]
    inputs: dict[str, Node]
    states: dict[str, Node]
    definitions: dict[str, Node]          # in dependency order
    outputs: dict[str, Node | Sensor]
    initial: dict[str, Node]
    signals: list[str]                    # every data channel read, sorted
    declared_signals: list[str]
    aircraft: Aircraft | None = None
    # [estimation]: estimator settings that belong to the model; `measured` maps a state to the
    # channel measuring it when the names differ (equation-error start), e.g. {"V": "v_tas"}
    estimation: dict = field(default_factory=dict)
    source: str = ""                      # the file's text (to rebuild the model in a worker)
    # [identified]: which stage and fit estimated the values, which sigma `std` holds, the
    # segments and their condition range (docs/models.md "Identified models"); {} otherwise
    identified: dict = field(default_factory=dict)
    references: dict[str, Reference] = field(default_factory=dict)
    includes: list[str] = field(default_factory=list)   # paths of the included files


DIMENSIONLESS = ("-", "none", "dimensionless")   # spellings of dimensionless read as "1"


def dimensionless(unit: str) -> str:
    """A parameter's unit with dimensionless spelled one way, "1" (as in every artefact)."""
    return "1" if unit.strip().lower() in DIMENSIONLESS else unit


def load_spec(path: str | Path) -> Spec:
    path = Path(path)
    label = str(path)
    doc, raw = read_toml(path, "model file", raw=True)
    return _spec(doc, raw.decode("utf-8"), label, path.parent)


def spec_from_text(text: str, label: str = "model.toml", base: str | Path | None = None) -> Spec:
    """Spec from TOML text (tests, generated models); errors are labelled `label`; `include`
    paths are relative to `base` (default: the folder of `label`)."""
    return _spec(loads_toml(text, label), text, label, Path(label).parent if base is None else Path(base))


def model_files(path: str | Path) -> list[Path]:
    """The model file and the files it includes (resolved paths; for manifests and reruns)."""
    path = Path(path)
    doc = read_toml(path, "model file")
    return [path.resolve()] + [p.resolve() for p in _include_paths(doc, str(path), path.parent)]


def _spec(doc: dict, text: str, label: str, base: Path) -> Spec:
    doc, includes, origins = _merge_includes(doc, label, base)
    spec = _Loader(label, doc, origins).spec()
    spec.includes = [str(p) for p in includes]
    if includes:
        from .extend import dumps

        spec.source = dumps(doc)              # the merged file: self-contained, for workers
    else:
        spec.source = text
    return spec


def _include_paths(doc: dict, label: str, base: Path) -> list[Path]:
    inc = doc.get("include", [])
    if isinstance(inc, str):
        inc = [inc]
    if not (isinstance(inc, list) and all(isinstance(x, str) and x for x in inc)):
        raise TsidError(f"{label}: include: expected a list of file names, e.g. include = [\"aircraft.toml\"]")
    return [base / x for x in inc]


def _merge_includes(doc: dict, label: str, base: Path) -> tuple[dict, list[Path], dict]:
    """The document with the included files' tables merged in (included entries first), the
    included paths, and the origin (included file) of every merged (table, key)."""
    paths = _include_paths(doc, label, base)
    if not paths:
        return doc, [], {}
    out = {k: v for k, v in doc.items() if k != "include"}
    merged: dict[str, dict] = {t: {} for t in INCLUDE_TABLES}
    origins: dict[tuple[str, str], str] = {}
    for path in paths:
        where = f"{path} (included by {label})"
        sub = _included(path, label, where)
        for key, val in sub.items():
            if key in INCLUDE_META:
                continue
            if key == "include":
                raise TsidError(f"{where}: an included file may not include others; include both from {label}")
            if key not in INCLUDE_TABLES:
                raise TsidError(f"{where}: '{key}' cannot be included (only "
                                f"{', '.join(f'[{t}]' for t in INCLUDE_TABLES)}); move it to {label}")
            if not isinstance(val, dict):
                raise TsidError(f"{where}: '{key}' must be a table ([{key}])")
            for k, v in val.items():
                if k in merged[key]:
                    raise TsidError(f"{label}: [{key}] {k} is defined both in {origins[(key, k)]} and in {path} "
                                    "(both included); define it once")
                merged[key][k] = v
                origins[(key, k)] = str(path)
    for key in INCLUDE_TABLES:
        own = doc.get(key, {})
        if not isinstance(own, dict):
            continue                          # the loader reports it
        for k, v in own.items():
            if k in merged[key]:
                raise TsidError(f"{label}: [{key}] {k} is defined both here and in {origins[(key, k)]} "
                                "(included); define it once")
            merged[key][k] = v
        if merged[key]:
            out[key] = merged[key]
    return out, paths, origins


def _included(path: Path, label: str, where: str) -> dict:
    if not path.is_file():
        raise TsidError(f"{label}: include '{path}': included file not found")
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        raise TsidError(f"{label}: include '{path}': cannot read the included file ({err.strerror or err})") from None
    except UnicodeDecodeError:
        raise TsidError(f"{label}: include '{path}': not UTF-8 text") from None
    return loads_toml(text, where)


class _Loader:
    def __init__(self, label: str, doc: dict, origins: dict | None = None):
        self.label = label
        self.doc = doc
        self.origins = origins or {}

    def at(self, table: str, key: str, sub: str = "") -> str:
        """'[table] key' (or '[table.key]' with sub = "."), naming the included file it came from."""
        where = f"[{table}.{key}]" if sub == "." else f"[{table}] {key}"
        return where + self.note(table, key)

    def note(self, table: str, key: str) -> str:
        origin = self.origins.get((table, key))
        return f" (from {origin})" if origin else ""

    def fail(self, msg: str):
        raise TsidError(f"{self.label}: {msg}")

    def table(self, key: str, required: bool = False) -> dict:
        val = self.doc.get(key)
        if val is None:
            if required:
                self.fail(f"missing table [{key}]")
            return {}
        if not isinstance(val, dict):
            self.fail(f"'{key}' must be a table ([{key}])")
        return val

    def check_name(self, where: str, n: str):
        if not isinstance(n, str) or not NAME_RE.match(n):
            self.fail(f"{where}: '{n}' is not a valid name (letters, digits, '_', starting with a letter)")

    def expr(self, where: str, text) -> Node:
        return parse(text, f"{self.label}: {where}")

    def number(self, where: str, val, finite: bool = True) -> float:
        if isinstance(val, bool) or not isinstance(val, int | float):
            self.fail(f"{where}: expected a number, got {val!r}")
        if finite and not math.isfinite(val):
            self.fail(f"{where}: {val!r} is not a finite number (a literal beyond the float range?)")
        return float(val)

    def vector3(self, where: str, val) -> tuple[float, float, float]:
        if not (isinstance(val, list) and len(val) == 3):
            self.fail(f"{where}: expected [x, y, z] in metres, got {val!r}")
        return tuple(self.number(where, v) for v in val)  # type: ignore[return-value]

    # ------------------------------------------------------------------------------------------
    def spec(self) -> Spec:
        doc = self.doc
        kind = doc.get("kind")
        if kind not in KINDS:
            self.fail(f"kind = {kind!r}: expected one of {', '.join(map(repr, KINDS))}")
        allowed = TOP_COMMON | (TOP_AIRCRAFT if kind == "aircraft" else set())
        for key in doc:
            if key not in allowed:
                extra = " (aircraft kind only)" if key in TOP_AIRCRAFT else ""
                self.fail(f"unknown top-level key '{key}'{extra}")
        self.kind = kind
        options = self.options()
        constants = self.constants()
        parameters = self.parameters()
        tables = self.tables()
        inputs = self.inputs()
        declared = self.declared_signals()
        states = self.states()
        definitions = {}
        for k, v in self.table("definitions").items():
            self.check_name("[definitions]", k)
            definitions[k] = self.expr(f"[definitions] {k}", v)
        outputs = self.outputs()
        initial = {}
        for k, v in self.table("initial").items():
            initial[k] = self.expr(f"[initial] {k}", v)
        aircraft = self.aircraft() if kind == "aircraft" else None

        spec = Spec(
            path=self.label, kind=kind, name=str(doc.get("name", Path(self.label).stem)),
            description=str(doc.get("description", "")), options=options,
            parameters=parameters, constants=constants, tables=tables, inputs=inputs,
            states=states, definitions=definitions, outputs=outputs, initial=initial,
            signals=[], declared_signals=declared, aircraft=aircraft,
            estimation=self.estimation(states), identified=self.identified(), references=self.references(),
        )
        _Resolver(self, spec).run()
        return spec

    def options(self) -> dict:
        opts = self.table("options")
        for k in opts:
            if k not in OPTION_KEYS:
                self.fail(f"[options] unknown key '{k}' (known: {', '.join(sorted(OPTION_KEYS))})")
        out = {
            "method": opts.get("method", "rk4"),
            "input_hold": opts.get("input_hold", "linear"),
            "initial_state": opts.get("initial_state", "first-sample"),
            "biases": opts.get("biases", []),
            "start": opts.get("start", "given"),
            "position": opts.get("position", False),
            "integrate": opts.get("integrate"),
            "air_data": opts.get("air_data", "isa"),
            "backend": opts.get("backend"),
        }
        for key, allowed in (("method", METHODS), ("input_hold", HOLDS), ("initial_state", INITIAL),
                             ("start", STARTS)):
            if out[key] not in allowed:
                self.fail(f"[options] {key} = {out[key]!r}: expected one of {', '.join(map(repr, allowed))}")
        if out["backend"] is not None and out["backend"] not in BACKENDS:
            self.fail(f"[options] backend = {out['backend']!r}: expected one of {', '.join(map(repr, BACKENDS))}")
        if not (isinstance(out["biases"], list) and all(isinstance(b, str) for b in out["biases"])):
            self.fail("[options] biases: expected a list of output names")
        if not isinstance(out["position"], bool):
            self.fail("[options] position: expected true or false")
        integ = out["integrate"]
        if integ is not None:
            if self.kind != "aircraft":
                self.fail("[options] integrate: the reduced-order form needs kind = \"aircraft\"")
            if not (isinstance(integ, list) and integ and all(isinstance(x, str) for x in integ)):
                self.fail(f"[options] integrate: expected a list of motion variables ({', '.join(MOTION)})")
            for x in integ:
                if x not in MOTION:
                    self.fail(f"[options] integrate: '{x}' is not a motion variable ({', '.join(MOTION)})")
            if len(set(integ)) != len(integ):
                self.fail("[options] integrate: a motion variable is listed twice")
            if out["position"]:
                self.fail("[options] position = true needs the full 6-DoF form (no options.integrate)")
        if out["air_data"] not in AIR_DATA:
            self.fail(f"[options] air_data = {out['air_data']!r}: expected one of {', '.join(map(repr, AIR_DATA))}")
        if "air_data" in opts and integ is None:
            self.fail("[options] air_data: only the reduced-order form (options.integrate) reads measured air data")
        return out

    def references(self) -> dict[str, Reference]:
        out = {}
        for k, v in self.table("references").items():
            self.check_name("[references]", k)
            where = f"[references] {k}"
            if isinstance(v, str):
                v = {"column": v}
            if not isinstance(v, dict):
                self.fail(f"{where}: expected a column name of the trim stage's segment table, "
                          "e.g. alpha_ref = \"alpha_trim\", or { column = \"...\", shared = true }")
            unknown = set(v) - {"column", "shared", "value"}
            if unknown:
                self.fail(f"{where}: unknown key '{sorted(unknown)[0]}' (column, shared, value)")
            col = v.get("column")
            if not isinstance(col, str) or not NAME_RE.match(col):
                self.fail(f"{where}: column {col!r}: expected a column name of the segment table")
            shared = v.get("shared", False)
            if not isinstance(shared, bool):
                self.fail(f"{where}: shared must be true or false")
            value = v.get("value")
            if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)
                                      or not math.isfinite(value)):
                self.fail(f"{where}: value {value!r}: expected a finite number")
            if value is not None and not shared:
                self.fail(f"{where}: value fixes a shared reference: give shared = true with it")
            out[k] = Reference(col, shared, None if value is None else float(value))
        return out

    def estimation(self, states: dict) -> dict:
        tab = dict(self.table("estimation"))
        measured = tab.get("measured", {})
        if not (isinstance(measured, dict) and all(isinstance(c, str) for c in measured.values())):
            self.fail('[estimation] measured: expected a table state = "channel"')
        if self.kind != "aircraft":
            statelist = list(states)
        elif self.doc.get("options", {}).get("integrate") is not None:
            statelist = list(self.doc["options"]["integrate"]) + list(states)
        else:
            statelist = list(states) + AC_STATES + AC_POSITION
        for k in measured:
            if k not in statelist:
                self.fail(f"[estimation] measured: '{k}' is not a state")
        tab["measured"] = dict(measured)
        integ = self.doc.get("options", {}).get("integrate")
        if self.kind == "aircraft" and isinstance(integ, list) and "V" in integ:
            tab["measured"].setdefault("V", MOTION_CHANNEL["V"])     # the channel measuring the state V
        return tab

    def identified(self) -> dict:
        tab = self.table("identified")
        for k in ("stage", "fit", "std"):
            if k in tab and not isinstance(tab[k], str):
                self.fail(f"[identified] {k}: expected a string")
        if "segments" in tab and not (isinstance(tab["segments"], list)
                                      and all(isinstance(x, str) for x in tab["segments"])):
            self.fail("[identified] segments: expected a list of segment names")
        for k, v in tab.get("range", {}).items():
            if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int | float) for x in v)):
                self.fail(f"[identified.range] {k}: expected [lowest, highest]")
        if "correlation" in tab:
            corr = tab["correlation"]
            names = corr.get("parameters") if isinstance(corr, dict) else None
            matrix = corr.get("matrix") if isinstance(corr, dict) else None
            n = len(names) if isinstance(names, list) else -1
            if not (n > 0 and all(isinstance(x, str) for x in names) and isinstance(matrix, list)
                    and len(matrix) == n and all(isinstance(row, list) and len(row) == n and
                                                 all(isinstance(x, int | float) for x in row) for row in matrix)):
                self.fail("[identified.correlation]: expected parameters = [names] and matrix = [[...]] "
                          "(one row of that many numbers per parameter)")
        if "calibration" in tab:
            cal = tab["calibration"]
            names, errors, sigma, jac = (cal.get(k) if isinstance(cal, dict) else None
                                         for k in ("parameters", "errors", "sigma", "jacobian"))
            ok = (isinstance(names, list) and isinstance(errors, list) and isinstance(jac, list)
                  and isinstance(sigma, list) and len(sigma) == len(errors)
                  and all(isinstance(x, int | float) for x in sigma)
                  and all(isinstance(x, str) for x in names + errors) and len(jac) == len(names)
                  and all(isinstance(row, list) and len(row) == len(errors)
                          and all(isinstance(x, int | float) for x in row) for row in jac))
            if not ok:
                self.fail("[identified.calibration]: expected parameters = [names], errors = [names], sigma = "
                          "[one number per error] and jacobian = [[...]] (one row of one number per error for "
                          "each parameter)")
        return dict(tab)

    def constants(self) -> dict[str, float]:
        out = {}
        for k, v in self.table("constants").items():
            self.check_name(self.at("constants", k), k)
            out[k] = self.number(self.at("constants", k), v)
        return out

    def parameters(self) -> list[Parameter]:
        out = []
        for k, v in self.table("parameters").items():
            self.check_name("[parameters]", k)
            where = f"[parameters] {k}"
            if isinstance(v, dict):
                unknown = set(v) - {"value", "free", "lower", "upper", "unit", "description", "std"}
                if unknown:
                    self.fail(f"{where}: unknown key '{sorted(unknown)[0]}'")
                if "value" not in v:
                    self.fail(f"{where}: missing 'value'")
                p = Parameter(
                    k, self.number(f"{where} value", v["value"]), v.get("free", True),
                    self.number(f"{where} lower", v.get("lower", -math.inf), finite=False),
                    self.number(f"{where} upper", v.get("upper", math.inf), finite=False),
                    dimensionless(str(v.get("unit", ""))), str(v.get("description", "")),
                    self.number(f"{where} std", v["std"]) if "std" in v else math.nan,
                )
                if not isinstance(p.free, bool):
                    self.fail(f"{where}: free must be true or false")
            else:
                p = Parameter(k, self.number(where, v))
            if not math.isfinite(p.value):
                self.fail(f"{where}: value must be finite")
            if not (math.isnan(p.std) or p.std >= 0.0):
                self.fail(f"{where}: std must be a standard deviation >= 0")
            if not p.lower <= p.value <= p.upper:
                self.fail(f"{where}: value {p.value} outside bounds [{p.lower}, {p.upper}]")
            out.append(p)
        return out

    def tables(self) -> dict[str, Table]:
        out = {}
        for k, v in self.table("tables").items():
            self.check_name(self.at("tables", k), k)
            where = self.at("tables", k, ".")
            if not isinstance(v, dict):
                self.fail(f"{where}: expected a table with x, y (and z for 2-D)")
            keys = set(v)
            if keys not in ({"x", "y"}, {"x", "y", "z"}):
                self.fail(f"{where}: expected keys x, y (1-D) or x, y, z (2-D), got {', '.join(sorted(keys))}")
            x = self.grid(f"{where} x", v["x"])
            if "z" not in v:
                if not isinstance(v["y"], list):
                    self.fail(f"{where} y: expected a list")
                y = [self.number(f"{where} y", e) for e in v["y"]]
                if len(y) != len(x):
                    self.fail(f"{where}: x has {len(x)} values, y has {len(y)}")
                out[k] = Table(k, x, y)
            else:
                y = self.grid(f"{where} y", v["y"])
                z = v["z"]
                rows_ok = isinstance(z, list) and len(z) == len(x)
                if not (rows_ok and all(isinstance(r, list) and len(r) == len(y) for r in z)):
                    self.fail(f"{where} z: expected {len(x)} rows (one per x) of {len(y)} values (one per y)")
                zz = [[self.number(f"{where} z", e) for e in row] for row in z]
                out[k] = Table(k, x, y, zz)
        return out

    def grid(self, where: str, val) -> list[float]:
        if not isinstance(val, list) or len(val) < 2:
            self.fail(f"{where}: expected a list of at least 2 increasing numbers")
        g = [self.number(where, e) for e in val]
        if any(b <= a for a, b in zip(g, g[1:], strict=False)):
            self.fail(f"{where}: values must be strictly increasing")
        return g

    def inputs(self) -> dict[str, Node]:
        raw = self.doc.get("inputs", {})
        if isinstance(raw, list):
            raw = {n: n for n in raw}
        if not isinstance(raw, dict):
            self.fail("inputs: expected a list of channel names or an [inputs] table")
        out = {}
        for k, v in raw.items():
            self.check_name("[inputs]", k)
            out[k] = self.expr(f"[inputs] {k}", v)
        return out

    def declared_signals(self) -> list[str]:
        raw = self.doc.get("signals", [])
        if not (isinstance(raw, list) and all(isinstance(s, str) for s in raw)):
            self.fail("signals: expected a list of channel names")
        for s in raw:
            self.check_name("signals", s)
        return list(raw)

    def states(self) -> dict[str, Node]:
        tab = self.table("states", required=self.kind == "state-space")
        if self.kind == "state-space" and not tab:
            self.fail("[states]: at least one state is needed")
        out = {}
        for k, v in tab.items():
            self.check_name("[states]", k)
            out[k] = self.expr(f"[states] {k}", v)
        return out

    def outputs(self) -> dict[str, Node | Sensor]:
        tab = self.table("outputs")
        out: dict[str, Node | Sensor] = {}
        for k, v in tab.items():
            self.check_name("[outputs]", k)
            where = f"[outputs] {k}"
            if isinstance(v, dict):
                if self.kind != "aircraft":
                    self.fail(f"{where}: sensor tables need kind = \"aircraft\"; use an expression")
                if set(v) != {"quantity", "at"}:
                    self.fail(f"{where}: a sensor output needs exactly the keys quantity and at")
                if v["quantity"] not in SENSOR_QUANTITIES:
                    self.fail(f"{where}: quantity {v['quantity']!r}: expected one of {', '.join(SENSOR_QUANTITIES)}")
                out[k] = Sensor(v["quantity"], self.vector3(f"{where} at", v["at"]))
            else:
                out[k] = self.expr(where, v)
        return out

    def aircraft(self) -> Aircraft:
        geo = self.table("geometry", required=True)
        for k in geo:
            if k not in ("S", "b", "c", "mrp", "x_mac_le"):
                self.fail(f"[geometry] unknown key '{k}'{self.note('geometry', k)} (S, b, c, mrp, x_mac_le)")
        dims = {}
        for k in ("S", "b", "c"):
            if k not in geo:
                self.fail(f"[geometry] missing '{k}'")
            dims[k] = self.number(self.at("geometry", k), geo[k])
            if dims[k] <= 0:
                self.fail(f"{self.at('geometry', k)} must be positive")
        mrp = self.vector3(self.at("geometry", "mrp"), geo.get("mrp", [0.0, 0.0, 0.0]))
        x_mac_le = self.number(self.at("geometry", "x_mac_le"), geo.get("x_mac_le", 0.0))

        mtab = self.table("mass", required=True)
        mass = {}
        for k, v in mtab.items():
            if k not in MASS_KEYS:
                self.fail(f"[mass] unknown key '{k}'{self.note('mass', k)} (keys: {', '.join(MASS_KEYS)})")
            mass[MASS_KEYS[k]] = self.expr(self.at("mass", k), v)
        for k in ("mass", "ixx", "iyy", "izz"):
            if k not in mtab:
                self.fail(f"[mass] missing '{k}'")
        for k, default in (("x_cg", 0.0), ("y_cg", 0.0), ("z_cg", 0.0), ("I_xz", 0.0)):
            mass.setdefault(k, parse(default, ""))

        engines = []
        raw = self.doc.get("engines", [])
        if not isinstance(raw, list):
            self.fail("engines: expected [[engines]] tables")
        for i, e in enumerate(raw):
            where = f"[[engines]] #{i + 1}"
            if not isinstance(e, dict) or "thrust" not in e:
                self.fail(f"{where}: needs 'thrust'")
            for k in e:
                if k not in ("thrust", "position", "incline", "toe"):
                    self.fail(f"{where}: unknown key '{k}' (thrust, position, incline, toe)")
            engines.append(Engine(
                self.expr(f"{where} thrust", e["thrust"]),
                self.vector3(f"{where} position", e.get("position", [0.0, 0.0, 0.0])),
                self.number(f"{where} incline", e.get("incline", 0.0)),
                self.number(f"{where} toe", e.get("toe", 0.0)),
            ))

        wind = {}
        for k, v in self.table("wind").items():
            if k not in WIND_KEYS:
                self.fail(f"[wind] unknown key '{k}' (keys: {', '.join(WIND_KEYS)})")
            wind[k] = self.expr(f"[wind] {k}", v)

        integ = self.doc.get("options", {}).get("integrate")
        if integ is not None and wind:
            self.fail("[wind] needs the full 6-DoF form: the reduced-order form (options.integrate) works with "
                      "the measured air-relative motion")
        atab = self.table("aero", required=True)
        axes = atab.get("axes", "wind")
        if axes not in ("wind", "body"):
            self.fail(f"[aero] axes = {axes!r}: expected 'wind' or 'body'")
        forces = ("CL", "CD", "CY") if axes == "wind" else ("CX", "CY", "CZ")
        coefs = forces + ("Cl", "Cm", "Cn")
        moments = atab.get("moments", "mrp")
        if moments not in ("mrp", "cg"):
            self.fail(f"[aero] moments = {moments!r}: expected 'mrp' (about [geometry] mrp) or 'cg' (about the "
                      "actual c.g.)")
        measured_forces = atab.get("measured", [])
        if not (isinstance(measured_forces, list) and all(isinstance(x, str) for x in measured_forces)):
            self.fail(f"[aero] measured: expected a list of force coefficients ({', '.join(forces)})")
        for x in measured_forces:
            if x not in forces:
                self.fail(f"[aero] measured: '{x}' is not a force coefficient with axes = '{axes}' "
                          f"({', '.join(forces)})")
        if measured_forces and integ is None:
            self.fail("[aero] measured: only the reduced-order form (options.integrate) takes forces from the "
                      "accelerometers")
        aero: dict[str, dict[str, Node]] = {c: {} for c in coefs}
        for k, v in atab.items():
            if k in ("axes", "moments", "measured"):
                continue
            if k not in coefs:
                self.fail(f"[aero] unknown coefficient '{k}' (with axes = '{axes}': {', '.join(coefs)})")
            if k in measured_forces:
                self.fail(f"[aero] {k}: listed in [aero] measured (taken from the accelerometers) and given terms; "
                          "choose one")
            if isinstance(v, dict):
                for term, text in v.items():
                    self.check_name(f"[aero.{k}]", term)
                    aero[k][term] = self.expr(f"[aero.{k}] {term}", text)
            else:
                aero[k][k] = self.expr(f"[aero] {k}", v)

        measured = {}
        mt = self.table("measured")
        if mt and integ is None:
            self.fail("[measured]: only the reduced-order form (options.integrate) holds variables to measurements")
        allowed = self.measured_keys(integ or [], measured_forces, axes)
        for k, v in mt.items():
            if k not in allowed:
                self.fail(f"[measured] {k}: not a measured input of this model (here: {', '.join(allowed)})")
            measured[k] = self.expr(f"[measured] {k}", v)

        trim = self.table("trim")
        for k in trim:
            if k not in ("elevator", "thrust", "alpha", "elevator_range", "thrust_range"):
                self.fail(f"[trim] unknown key '{k}' (elevator, thrust, alpha, elevator_range, thrust_range)")
        for k in ("alpha", "elevator_range", "thrust_range"):
            if k in trim:
                r = trim[k]
                if not (isinstance(r, list) and len(r) == 2):
                    self.fail(f"[trim] {k}: expected [low, high]")
                lo, hi = (self.number(f"[trim] {k}", x) for x in r)
                if not lo < hi:
                    self.fail(f"[trim] {k}: low must be below high")
        return Aircraft(dims["S"], dims["b"], dims["c"], mrp, x_mac_le, mass, engines, wind,
                        axes, aero, trim, moments, integ, self.doc.get("options", {}).get("air_data", "isa"),
                        measured, list(measured_forces))

    def measured_keys(self, integ: list[str], measured_forces: list[str], axes: str) -> list[str]:
        """Names a [measured] entry may give: the motion variables not integrated, the
        specific forces standing in for measured force coefficients, measured air data."""
        out = [m for m in MOTION if m not in integ]
        for c in measured_forces:
            out += [ch for ch in MEASURED_FORCE_CHANNELS[c] if ch not in out]
        if self.doc.get("options", {}).get("air_data") == "measured":
            out += ["rho", "a_sound"] if "V" in integ else ["qbar", "rho", "mach"]
        return out


class _Resolver:
    """Name resolution: every name known, no clashes, definitions ordered, signals collected."""

    def __init__(self, loader: _Loader, spec: Spec):
        self.ld = loader
        self.s = spec

    def run(self) -> None:
        s = self.s
        self.signals: set[str] = set()
        owners: dict[str, str] = {}

        def own(n: str, where: str):
            if n in owners:
                self.ld.fail(f"{where}: name '{n}' is already defined in {owners[n]}")
            if n in ("t", "pi"):
                self.ld.fail(f"{where}: name '{n}' is reserved")
            owners[n] = where

        reduced = s.kind == "aircraft" and s.aircraft.integrate is not None
        if reduced:
            builtin = MOTION + RO_AIR + AC_MASS + AC_FORCE + RO_DERIV
        elif s.kind == "aircraft":
            builtin = AC_STATES + (AC_POSITION if s.options["position"] else []) + AC_AIR + AC_MASS
            builtin += AC_FORCE + AC_DERIV + AC_OUTPUT_ONLY
        if s.kind == "aircraft":
            for n in builtin:
                owners[n] = "the aircraft built-ins"
        for n in s.states:
            own(n, "[states]")
        for n in s.inputs:
            own(n, "[inputs]")
        for n in s.definitions:
            own(n, "[definitions]")
        for p in s.parameters:
            own(p.name, "[parameters]")
        for n in s.constants:
            own(n, "[constants]" + self.ld.note("constants", n))
        for n in s.references:
            own(n, "[references]")

        for n, node in s.inputs.items():
            self.check_tables(f"[inputs] {n}", node)
            if uses(node, "delay"):
                self.ld.fail(f"[inputs] {n}: delay() is not allowed in input expressions; use it in the equations")
            for m in names(node):
                if m in s.constants or m == "t":
                    continue
                self.signals.add(m)

        self.known = set(owners) | {"t"}
        self.signal_ok = set(s.declared_signals) | CANONICAL
        late = set()
        if reduced:
            late = set(AC_MASS + AC_FORCE + RO_DERIV)
        elif s.kind == "aircraft":
            late = set(AC_MASS + AC_FORCE + AC_DERIV + AC_OUTPUT_ONLY)
        for n, node in s.definitions.items():
            self.check(f"[definitions] {n}", node, forbidden=late)
        s.definitions = self.order_definitions(s.definitions)
        output_only = set() if reduced else set(AC_OUTPUT_ONLY)
        for n, node in s.states.items():
            self.check(f"[states] {n}", node, forbidden=output_only)
        for n, node in s.outputs.items():
            if isinstance(node, Node):
                self.check(f"[outputs] {n}", node)
        if reduced:
            rigid = list(s.aircraft.integrate)
        elif s.kind == "aircraft":
            rigid = AC_STATES + (AC_POSITION if s.options["position"] else [])
        else:
            rigid = []
        for n, node in s.initial.items():
            if n not in s.states and n not in rigid:
                self.ld.fail(f"[initial] {n}: not a state")
            self.check_initial(f"[initial] {n}", node)
        if s.options["initial_state"] == "given":
            statelist = list(s.states) if s.kind == "state-space" else rigid + list(s.states)
            for n in statelist:
                if n not in s.initial:
                    self.ld.fail(f"[initial] {n}: missing (options.initial_state = 'given' needs every state)")
        for b in s.options["biases"]:
            if b not in s.outputs:
                self.ld.fail(f"[options] biases: '{b}' is not an output")
        if not s.outputs:
            self.ld.fail("[outputs]: at least one output is needed")
        if s.kind == "aircraft":
            self.check_aircraft(late, output_only)
        if reduced:
            self.check_reduced()
        s.signals = sorted(self.signals)

    def check_tables(self, where: str, node: Node) -> None:
        for n in walk(node):
            if n.op == "table":
                tab = self.s.tables.get(n.value)
                if tab is None:
                    self.ld.fail(f"{where}: table '{n.value}' is not defined ([tables.{n.value}])")
                if len(n.args) != tab.dims:
                    self.ld.fail(f"{where}: table '{n.value}' is {tab.dims}-D, called with {len(n.args)} coordinate(s)")

    def check(self, where: str, node: Node, forbidden: set[str] = frozenset()) -> None:
        self.check_tables(where, node)
        for m in names(node):
            if m in forbidden:
                self.ld.fail(f"{where}: '{m}' is not available here "
                             "(computed later in the evaluation order; see docs/models.md)")
            if m in self.known:
                continue
            if m in self.signal_ok or CANONICAL_RE.match(m):
                self.signals.add(m)
                continue
            self.ld.fail(f"{where}: unknown name '{m}' (not a state, input, signal, definition, parameter or constant; "
                         f"declare extra data channels in signals = [...])")
        for n in walk(node):
            if n.op == "delay":
                tau = n.args[1]
                params = {p.name for p in self.s.parameters}
                bad = [m for m in names(tau) if m not in self.s.constants and m not in params
                       and m not in self.signals and m not in self.s.inputs]
                if bad:
                    self.ld.fail(f"{where}: delay time may use parameters, constants, inputs and signals only, "
                                 f"not '{bad[0]}'")

    def check_initial(self, where: str, node: Node) -> None:
        params = {p.name for p in self.s.parameters}
        given = self.s.options["initial_state"] == "given"
        for m in names(node):
            if m in self.s.constants or m in params:
                continue
            if given:
                self.ld.fail(f"{where}: '{m}' is not a parameter or constant (initial_state = 'given')")
            self.signals.add(m)
        if uses(node, "delay"):
            self.ld.fail(f"{where}: delay() is not allowed in initial values")
        self.check_tables(where, node)

    def order_definitions(self, defs: dict[str, Node]) -> dict[str, Node]:
        deps = {n: names(e) & set(defs) for n, e in defs.items()}
        done: dict[str, Node] = {}
        state: dict[str, int] = {}

        def visit(n: str, path: list[str]):
            if state.get(n) == 2:
                return
            if state.get(n) == 1:
                cyc = path[path.index(n):] + [n]
                self.ld.fail(f"[definitions]: circular definitions {' -> '.join(cyc)}")
            state[n] = 1
            for m in sorted(deps[n]):
                visit(m, path + [n])
            state[n] = 2
            done[n] = defs[n]

        for n in defs:
            visit(n, [])
        return done

    def check_aircraft(self, late: set[str], output_only: set[str]) -> None:
        ac = self.s.aircraft
        after_mass = late - set(AC_MASS)
        key_of = {v: k for k, v in MASS_KEYS.items()}
        for k, node in ac.mass.items():
            self.check(self.ld.at("mass", key_of[k]), node, forbidden=late)
        for i, e in enumerate(ac.engines):
            self.check(f"[[engines]] #{i + 1} thrust", e.thrust, forbidden=after_mass)
        for k, node in ac.wind.items():
            self.check(f"[wind] {k}", node,
                       forbidden=late | set(AC_AIR) - {"S", "b", "c", "g"} | {"u", "v", "w", "p", "q", "r"})
        for coef, terms in ac.aero.items():
            for term, node in terms.items():
                self.check(f"[aero.{coef}] {term}", node, forbidden=after_mass - {"thrust_total"})
        trim = ac.trim
        for key in ("elevator", "thrust"):
            if key in trim:
                n = trim[key]
                if not isinstance(n, str) or (n not in self.s.inputs and n not in self.signals):
                    self.ld.fail(f"[trim] {key} = {n!r}: not an input or signal the model reads")

    def check_reduced(self) -> None:
        """Reduced-order form: every integrated variable's equation has the coefficients it
        needs; the engine's measured inputs completed with their default channels (only those
        the equations use: h for ISA air data, psi, Mach when an expression reads them)."""
        s = self.s
        ac = s.aircraft
        integ = ac.integrate
        wind = ac.axes == "wind"
        have = {c for c, terms in ac.aero.items() if terms} | set(ac.measured_forces)
        xz = ac.mass.get("I_xz")
        xz_zero = xz is None or (xz.op == "num" and xz.value == 0.0)
        for var in integ:
            need = list(NEEDS_FORCE[var][0 if wind else 1]) if var in NEEDS_FORCE else []
            need += [c for c in NEEDS_MOMENT.get(var, ()) if not (xz_zero and c == ("Cn" if var == "p" else "Cl"))]
            for c in need:
                if c not in have:
                    how = f"give [aero.{c}] terms" + (" or list it in [aero] measured" if c in MEASURED_FORCE_CHANNELS
                                                      else "")
                    self.ld.fail(f"[options] integrate: the equation of '{var}' needs {c}; {how}")
        used: set[str] = set()
        for node in [*s.definitions.values(), *s.states.values(), *ac.mass.values(),
                     *(e.thrust for e in ac.engines), *(n for t in ac.aero.values() for n in t.values()),
                     *(o for o in s.outputs.values() if isinstance(o, Node))]:
            used |= names(node)
        keys = [m for m in MOTION if m not in integ and m not in ("h", "psi")]
        if "h" not in integ and (ac.air_data == "isa" or used & {"h", "T_air", "p_air"}):
            keys.append("h")
        if "psi" not in integ and "psi" in used:
            keys.append("psi")
        for c in ac.measured_forces:
            keys += [ch for ch in MEASURED_FORCE_CHANNELS[c] if ch not in keys]
        if ac.air_data == "measured":
            if "V" in integ:
                keys += ["rho"] + (["a_sound"] if used & {"mach", "a_sound"} else [])
            else:
                keys += ["qbar"] + (["rho"] if "rho" in used else []) + (["mach"] if used & {"mach", "a_sound"} else [])
        keys += [k for k in ac.measured if k not in keys]
        params = {p.name for p in s.parameters}
        taken = set(s.states) | set(s.inputs) | set(s.definitions) | set(s.references)
        out: dict[str, Node] = {}
        for k in keys:
            if k in ac.measured:
                node = ac.measured[k]
                where = f"[measured] {k}"
                self.check_tables(where, node)
                if uses(node, "delay"):
                    self.ld.fail(f"{where}: delay() is not allowed in measured values")
                for m in names(node):
                    if m in taken:
                        self.ld.fail(f"{where}: '{m}' is not a channel, parameter or constant "
                                     "([measured] expressions read data channels by name)")
            elif k == "a_sound":
                node = parse("v_tas / mach", "")
            else:
                node = parse(MOTION_CHANNEL.get(k, k), "")
            for m in names(node):
                if m not in params and m not in s.constants and m != "t":
                    if m in s.inputs:
                        self.ld.fail(f"[inputs] {m}: the reduced-order form reads the channel '{m}' for {k}; "
                                     "give the input another name")
                    self.signals.add(m)
            out[k] = node
        ac.measured = out

