"""tsid: flight-test logs to a flight-validated aerodynamic database.

Staged pipeline (ingest, calibrate, trim, point-identify, ...) over a workspace folder; see
README.md and docs/. Numerics live in pure modules; `tsid_cli.cli` is the thin command layer.
"""

__version__ = "0.8.0"
