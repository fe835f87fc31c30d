"""Gap diagnosis (docs/diagnose.md): where a model departs from flight data (`where`,
`equations`), which unmodelled effect of the candidate library explains it (`library`,
`build`, `screen`, `fit`), how far the gap shrinks on fit and holdout segments (`search`), the
Part 60 checks (`part60`), and the report (`report`, `terminal`). The stage is
`stages/diagnose.py`.
"""
