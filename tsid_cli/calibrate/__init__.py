"""Calibration and data compatibility: `levers` (sensors off the c.g.), `airdata` (static-source
position error and the air-data computer), the flight-path reconstruction (`reconstruction` the
model, `sensor_errors` the catalogue of estimable errors, `fitting` the output-error fit,
`noise` the measured-input noise, `segments` per-segment errors, `names` the channel names,
`kernel` the compiled code; `compat` holds their public names) and `apply` (corrected flight
channels); the residual figures are drawn by report/figures.py.
"""
