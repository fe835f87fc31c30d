"""Models as data: TOML model files compiled into batched numpy simulations (docs/models.md).

Public API: `load_model(path) -> Model` (also `model_from_text`; `model_files(path)`: the file and
the files it includes; `TRIM_ROW`: the segment key holding its trim-table row); `Model` (kind, parameters,
param_names, theta0, free, lower, upper, states, inputs, exo, outputs, signals, variables, terms,
options, spec; prepare, simulate, initial_state, evaluate -> `Point`, trim -> `TrimResult`,
local_derivatives, with_terms -> Model, with_values -> Model, covariance, shared_references;
backend, use_backend(name) -> Model, compile() -> Model and sensitivities(theta, data, cols) for
the compiled backend, docs/models.md); `Parameter`, `Prepared`,
`SimResult` (with `terms`), `Point`, `Spec`, `TrimResult`; `toml_text(doc)` writes a model file's
tables as TOML text; `correlation_table(names, cov)` the [identified.correlation] of a fit and
`calibration_table(names, errors, jacobian, sigma)` its [identified.calibration];
for compiled code outside model files, `compiled_by_default()` (TSID_BACKEND and numba say the
compiled backend) and `kernel_threads()` (the threads a kernel run may use).
Everything else in the package is internal.
"""

from .compiled import compiled_by_default
from .compiled import threads as kernel_threads
from .core import TRIM_ROW, Model, Prepared, load_model, model_files, model_from_text
from .extend import calibration_table, correlation_table
from .extend import dumps as toml_text
from .spec import Parameter, Spec
from .system import Point, SimResult
from .trim import TrimResult

__all__ = ["TRIM_ROW", "Model", "Parameter", "Point", "Prepared", "SimResult", "Spec", "TrimResult",
           "calibration_table", "compiled_by_default", "correlation_table", "kernel_threads", "load_model",
           "model_files", "model_from_text", "toml_text"]
