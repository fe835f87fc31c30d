"""Data compatibility by flight-path reconstruction: the public names of the calibrate numerics.

The kinematics driven by measured accelerations and rates, fitted by output-error ML to the
measured air data and attitudes, in modules by concept:
- `reconstruction`: the model (states, inputs, outputs, `FprData`, `Reconstruction`, `concat`);
- `sensor_errors`: the catalogue of estimable sensor errors (`Param`, `catalog`, bounds);
- `fitting`: the fit (`fit` -> `Compatibility`, `sensitivities`; `current_keys` reads an older
  compatibility.json);
- `noise`: the measured-input noise and its share of the covariance;
- `segments`: per-segment errors and whether each segment resolves them.
"""

from ..common.signals import shift
from .fitting import Compatibility, current_keys, fit, sensitivities, wind_history, wind_summary
from .names import AIR, GROUND, INPUTS, OUTPUTS, STATES
from .noise import input_noise, input_noise_info
from .reconstruction import (
    FprData,
    Reconstruction,
    concat,
    initial_states,
    kinematics,
    wind_basis,
)
from .segments import WEAK_RATIO, even_share, segment_errors
from .sensor_errors import BOUNDS, DEFAULT_FREE, STATE_UNITS, Param, catalog

__all__ = [
    "AIR", "BOUNDS", "DEFAULT_FREE", "GROUND", "INPUTS", "OUTPUTS", "STATES", "STATE_UNITS", "WEAK_RATIO",
    "Compatibility", "FprData", "Param", "Reconstruction", "catalog", "concat", "current_keys", "even_share", "fit",
    "initial_states", "input_noise", "input_noise_info", "kinematics", "segment_errors", "sensitivities", "shift",
    "wind_basis", "wind_history", "wind_summary",
]
