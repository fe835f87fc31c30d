"""Parse time of the safe expression language against input length (hostile and ordinary text).

For each parser (a model expression, `common.expr.parse`; a `--where` filter,
`segment.select.where`, which first replaces quoted strings in one scan; a channel map's `expr`
channel, `io.channelmap.parse_map`) and each pattern, texts of growing length up to the
20,000-character limit (and beyond it) are parsed; prints the best time of `--repeat` runs and
microseconds per 1,000 characters, which stays flat when the time is linear in the length.
Every hostile text must end in a TsidError (printed as "refused").

    .venv/bin/python benchmarks/expr.py [--repeat 5] [--parser model|where|map]
"""

from __future__ import annotations

import argparse
import time

PATTERNS = {
    "unary minus": lambda n: "-" * (n - 1) + "x",
    "sum of terms": lambda n: "+".join(["x"] * max(1, n // 2)),
    "nested parens": lambda n: "(" * (n // 2) + "x" + ")" * (n // 2),
    "big literal": lambda n: "1" + "0" * (n - 1),
    "not chain": lambda n: "not " * (n // 4) + "x",
    "long names": lambda n: "+".join(["alpha_long_name"] * max(1, n // 16)),
    "model-like": lambda n: " + ".join([f"C{i}*(a{i} - b{i})**2" for i in range(max(1, n // 20))]),
    "spaces, quote": lambda n: "-" + " " * (n - 2) + "'",   # quadratic in Python's tokenize (a filter's old lexer)
    "strings": lambda n: " or ".join(["x == 'a'"] * max(1, n // 12)),
}


def parsers():
    """name -> function parsing one text (raising TsidError when it refuses it)."""
    from pathlib import Path

    import numpy as np

    from tsid_cli.common.expr import parse
    from tsid_cli.io.channelmap import parse_map
    from tsid_cli.segment.select import where

    columns = {"x": np.array(["a", "b"]), "alpha_long_name": np.zeros(2), "not_x": np.zeros(2)}

    def channel(text):
        parse_map({"channels": {"t": {"source": "time", "unit": "s"}, "x": {"source": "X", "unit": "1"},
                                "y": {"expr": text, "unit": "1"}}}, Path("bench.toml"))

    return {"model": lambda text: parse(text, "bench"), "where": lambda text: where(columns, text), "map": channel}


def main() -> None:
    from tsid_cli.errors import TsidError

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--parser", choices=["model", "where", "map"], action="append")
    args = ap.parse_args()
    chosen = {k: f for k, f in parsers().items() if not args.parser or k in args.parser}
    print(f"{'parser':6s} {'pattern':15s} {'chars':>7s} {'best ms':>9s} {'us/1000 ch':>11s}  outcome")
    for kind, parse in chosen.items():
        for name, make in PATTERNS.items():
            for n in (1000, 4000, 16000, 20000, 60000):
                text = make(n)
                best, outcome = float("inf"), ""
                for _ in range(args.repeat):
                    t0 = time.perf_counter()
                    try:
                        parse(text)
                        outcome = "parsed"
                    except TsidError as err:
                        outcome = "refused: " + str(err).rsplit(": ", 1)[-1][:50]
                    best = min(best, time.perf_counter() - t0)
                print(f"{kind:6s} {name:15s} {len(text):7d} {1e3 * best:9.3f} {1e6 * best / len(text) * 1000:11.1f}  "
                      f"{outcome}")


if __name__ == "__main__":
    main()
