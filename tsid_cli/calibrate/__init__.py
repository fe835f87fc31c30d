"""Calibration and data compatibility: `levers` (sensors off the c.g.), `airdata` (static-source
position error and the air-data computer), `compat` (flight-path reconstruction fitted by output
error: sensor biases, scale factors, time skews with their sigmas) and `apply` (corrected flight
channels).
"""
