"""`--where` filters over a table of segments, parsed by the model engine's safe expression
compiler (tsid_cli.common.expr), never evaluated as Python.

    where(columns, "kind == 'elevator_3211' and flap_deg == 0 and h > 2000")

`columns` maps column name -> 1-D array (numbers, or text for columns such as `kind` and
`flight`). Text values may be compared with `==` and `!=` against a quoted string, or listed
with `in` / `not in`: `kind in ('turn', 'elevator_3211')`; each string literal is replaced,
before parsing, by a code number that the text columns are encoded with, so the compiled
expression only ever sees numbers. `x between a and b` (a column, then two numbers or columns)
means `(x >= a and x <= b)`. Errors name the filter and the bad token: unknown column, string
against a number column, a string no text column contains, ordering comparison of text, or
anything the expression compiler refuses; a column in a message counts in the filter as given.
"""

from __future__ import annotations

import re

import numpy as np

from ..common import expr as E
from ..errors import TsidError

CODE0 = 7.0e15           # text codes: CODE0 + i, far from any number a segment table holds
_OPERAND = r"(?:[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[A-Za-z_]\w*|\(\d+\.\d\))"
_BETWEEN = re.compile(rf"(?<![\w.])([A-Za-z_]\w*)\s+between\s+({_OPERAND})\s+and\s+({_OPERAND})"
                      r"(?=\s*(?:$|\)|#|and\b|or\b))")
_COLUMN = re.compile(r"at column (\d+)")
_C_OPERATORS = [("&&", "and", re.compile(r"&&")), ("||", "or", re.compile(r"\|\|")),
                ("!", "not", re.compile(r"!(?!=)"))]  # C's operators, named in a syntax error's hint


class Spans:
    """Where the pieces of a rewritten filter came from: (start, end) in the rewritten text ->
    (start, end) in the text before, for mapping an error column back to the user's text."""

    def __init__(self):
        self.pieces: list[tuple[int, int, int, int]] = []  # rewritten start, end, original start, end

    def add(self, new0: int, new1: int, old0: int, old1: int) -> None:
        self.pieces.append((new0, new1, old0, old1))

    def back(self, pos: int) -> int:
        """The position in the original text of position `pos` (0-based) of the rewritten one."""
        for n0, n1, o0, o1 in self.pieces:
            if n0 <= pos < n1:
                return o0 + (pos - n0) if n1 - n0 == o1 - o0 else o0
        return self.pieces[-1][3] if self.pieces else pos


def where(columns: dict[str, np.ndarray], text: str, label: str = "--where") -> np.ndarray:
    """Boolean mask of the rows for which the filter `text` is true."""
    n = len(next(iter(columns.values()))) if columns else 0
    shown = f'{label} "{_short(text)}"'
    if len(text) > E.MAX_LENGTH:
        raise TsidError(f"{shown}: filter longer than {E.MAX_LENGTH} characters")
    texts = {k: np.asarray(v).astype(str) for k, v in columns.items() if _is_text(v)}
    vocab = sorted({s for v in texts.values() for s in v.tolist()})
    code = {s: CODE0 + i for i, s in enumerate(vocab)}
    literals: dict[float, str] = {}
    quoted = Spans()
    coded = _replace_strings(text, code, literals, shown, quoted)
    ranged = Spans()
    clean = _between(coded, ranged)
    try:
        node = E.parse(clean, label)
    except TsidError as err:
        problem = str(err).split('": ', 1)[-1]
        lead = len(clean) - len(clean.lstrip())  # the compiler counts columns in the stripped text
        problem = _COLUMN.sub(lambda m: f"at column {quoted.back(ranged.back(int(m.group(1)) - 1 + lead)) + 1}",
                              problem)
        for c, value in literals.items():
            problem = problem.replace(f"({c:.1f})", f"'{value}'").replace(f"{c:.1f}", f"'{value}'")
        problem = problem.replace("''", "'")
        bare = _replace_strings(text, dict(code), {}, shown, Spans())
        hint = next((f" (write '{w}' for '{s}')" for s, w, p in _C_OPERATORS if p.search(bare) and "syntax" in problem),
                    "")
        if not hint and re.search(r"\bbetween\b", clean) and "syntax" in problem:  # one left unrewritten
            hint = " ('x between a and b' takes a column and two numbers or columns, then and, or or ')')"
        raise TsidError(f"{shown}: {problem}{hint}") from None
    unknown = sorted(E.names(node) - set(columns))
    if unknown:
        raise TsidError(f"{shown}: unknown column '{unknown[0]}' (columns: {', '.join(sorted(columns))})")
    for bad in ("table", "delay"):
        if E.uses(node, bad):
            raise TsidError(f"{shown}: {bad}() is not available in a filter")
    partner = _check_text_use(node, set(texts), literals, shown)
    absent = [v for v in literals.values() if v not in vocab]
    if absent:
        col = partner.get(absent[0])
        values = sorted(set(texts[col].tolist())) if col else []
        held = f" ({col} holds: {', '.join(values[:15])}{', ...' if len(values) > 15 else ''})" if col else ""
        raise TsidError(f"{shown}: no text column holds '{absent[0]}'{held}")
    names = sorted(E.names(node))
    slot = {k: i for i, k in enumerate(names)}
    values = []
    for k in names:
        if k in texts:
            values.append(np.array([code[s] for s in texts[k].tolist()], dtype=float))
        else:
            values.append(np.asarray(columns[k], dtype=float))
    with np.errstate(all="ignore"):
        out = np.asarray(E.build(node, slot, {})(values), dtype=float)
    return np.broadcast_to(np.nan_to_num(out, nan=0.0) != 0, (n,)).copy()


def _is_text(v) -> bool:
    a = np.asarray(v)
    return a.dtype.kind in ("U", "S", "O")


def _short(text: str, n: int = 120) -> str:
    """`text` on one line, cut to `n` characters, for messages."""
    text = " ".join(text.splitlines())
    return text if len(text) <= n else text[: n - 3] + "..."


def _between(text: str, spans: Spans) -> str:
    """`x between a and b` rewritten as `(x >= a and x <= b)`; `spans` records the pieces."""
    out, pos, at = [], 0, 0
    for m in _BETWEEN.finditer(text):
        out.append(text[pos:m.start()])
        spans.add(at, at + m.start() - pos, pos, m.start())
        at += m.start() - pos
        x, a, b = m.groups()
        piece = f"({x} >= {a} and {x} <= {b})"
        out.append(piece)
        spans.add(at, at + len(piece), m.start(), m.end())
        at += len(piece)
        pos = m.end()
    out.append(text[pos:])
    spans.add(at, at + len(text) - pos, pos, len(text))
    return "".join(out)


def _replace_strings(text: str, code: dict[str, float], literals: dict[float, str], shown: str,
                     spans: Spans) -> str:
    """`text` with every string literal replaced by a code number (one linear scan, no parsing;
    a `#` comment is skipped to the end of its line); strings no text column holds get fresh
    codes (reported after the structure is checked). `spans` records the pieces."""
    out, pos, i, n, at = [], 0, 0, len(text), 0
    while i < n:
        c = text[i]
        if c == "#":
            end = text.find("\n", i)
            i = n if end < 0 else end
            continue
        if c not in "'\"":
            i += 1
            continue
        start = i
        while start > 0 and (text[start - 1].isalnum() or text[start - 1] == "_"):
            start -= 1
        end = text.find(c, i + 1)
        if end < 0 or "\n" in text[i:end]:
            raise TsidError(f"{shown}: cannot read the filter (unterminated string at column {i + 1})")
        raw = text[start:end + 1]
        if start < i or text.startswith(c * 3, i) or "\\" in raw:
            raise TsidError(f"{shown}: string {_short(raw, 40)} is not allowed (plain quoted text only, e.g. "
                            "'elevator_3211')")
        value = raw[1:-1]
        if value not in code:
            code[value] = CODE0 + len(code)
        out.append(text[pos:i])
        spans.add(at, at + i - pos, pos, i)
        at += i - pos
        out.append(f"({code[value]:.1f})")
        spans.add(at, at + len(out[-1]), i, end + 1)
        at += len(out[-1])
        literals[code[value]] = value
        pos = i = end + 1
    out.append(text[pos:])
    spans.add(at, at + n - pos, pos, n)
    return "".join(out)


def _check_text_use(node: E.Node, texts: set[str], literals: dict[float, str], shown: str) -> dict[str, str]:
    """Text columns and string codes only meet each other, in == or != comparisons; returns
    string -> the text column it is compared with."""
    allowed: set[int] = set()
    partner: dict[str, str] = {}
    for n in E.walk(node):
        if n.op in E.COMPARE.values() and len(n.args) == 2:
            a, b = n.args
            is_code = [x.op == "num" and x.value in literals for x in (a, b)]
            is_text = [x.op == "name" and x.value in texts for x in (a, b)]
            if any(is_code) or any(is_text):
                if not ((is_code[0] and is_text[1]) or (is_text[0] and is_code[1])):
                    side = a if (is_code[0] or is_text[0]) else b
                    what = f"'{literals[side.value]}'" if side.op == "num" else f"column '{side.value}'"
                    raise TsidError(f"{shown}: text {what} can only be compared with == or != to "
                                    "a quoted string or a text column")
                if n.op not in ("eq", "ne"):
                    raise TsidError(f"{shown}: text can only be compared with == or !=")
                allowed.update((id(a), id(b)))
                lit, col = (a, b) if a.op == "num" else (b, a)
                if lit.op == "num" and col.op == "name":
                    partner[literals[lit.value]] = col.value
    for n in E.walk(node):
        if id(n) in allowed:
            continue
        if n.op == "num" and n.value in literals:
            raise TsidError(f"{shown}: string '{literals[n.value]}' must be compared with a text column (== or !=)")
        if n.op == "name" and n.value in texts:
            raise TsidError(f"{shown}: text column '{n.value}' must be compared with a quoted string (== or !=)")
    return partner
