"""Models as data: TOML model files compiled into batched numpy simulations (docs/models.md).

Public API: `load_model(path) -> Model` (also `model_from_text`), `Model` (kind, parameters,
param_names, theta0, states, inputs, outputs, signals, options, prepare, simulate, trim),
`Parameter`, `Prepared`, `SimResult`.
"""

from .core import Model, Prepared, load_model, model_from_text
from .spec import Parameter
from .system import SimResult

__all__ = ["Model", "Parameter", "Prepared", "SimResult", "load_model", "model_from_text"]
