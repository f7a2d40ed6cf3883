"""xhat: optimal state estimation for discrete-time linear systems.

The public names are loaded on first use (PEP 562), so that ``import xhat`` costs nothing until
something is used, and the command line can answer an interrupt that arrives while numpy, scipy
and the compiled kernels are still loading with one line instead of a traceback.
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> the module that defines it
_WHERE = {
    "BatchResult": "batch", "batch_estimate": "batch", "batch_problem": "batch",
    "Constraints": "constraints",
    "DataError": "exceptions", "InfeasibleError": "exceptions",
    "NotDetectableError": "exceptions", "NumericalError": "exceptions",
    "ShapeError": "exceptions", "SolverError": "exceptions", "XhatError": "exceptions",
    "XhatWarning": "exceptions",
    "NoiseFit": "fit", "fit_noise": "fit",
    "KalmanResult": "kalman", "kalman_filter": "kalman",
    "LMIDesign": "lmi", "lmi_gain": "lmi", "robust_gain": "lmi",
    "MHEResult": "mhe", "MovingHorizonEstimator": "mhe",
    "LinearModel": "model", "tank": "model",
    "Trajectory": "simulate", "simulate": "simulate",
    "SmootherResult": "smoother", "rts_smoother": "smoother",
    "KalmanFilter": "streaming",
    "Forecast": "forecast", "forecast": "forecast",
    "on_grid": "frames", "to_pandas": "frames",
    "get_workers": "parallel", "set_workers": "parallel", "workers": "parallel",
    "Estimator": "steady", "SteadyState": "steady", "kalman": "steady",
    "steady_state": "steady", "steady_state_filter": "steady",
}
_MODULES = {"als", "diagnostics", "priors"}

__all__ = [
    "BatchResult",
    "Constraints",
    "DataError",
    "Estimator",
    "Forecast",
    "InfeasibleError",
    "KalmanFilter",
    "KalmanResult",
    "LMIDesign",
    "LinearModel",
    "MHEResult",
    "MovingHorizonEstimator",
    "NoiseFit",
    "NotDetectableError",
    "NumericalError",
    "ShapeError",
    "SmootherResult",
    "SolverError",
    "SteadyState",
    "Trajectory",
    "XhatError",
    "XhatWarning",
    "batch_estimate",
    "batch_problem",
    "diagnostics",
    "fit_noise",
    "forecast",
    "get_workers",
    "kalman",
    "kalman_filter",
    "lmi_gain",
    "on_grid",
    "robust_gain",
    "rts_smoother",
    "set_workers",
    "simulate",
    "steady_state",
    "steady_state_filter",
    "tank",
    "to_pandas",
    "workers",
]


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    elif name in _MODULES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module 'xhat' has no attribute {name!r}")
    globals()[name] = value  # later lookups are plain attribute reads
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})


class _Package(types.ModuleType):
    """The package, where a public function keeps its name when the submodule of the same
    name is imported (``xhat.simulate`` is the function, ``xhat.kalman`` the estimator system,
    as with eager imports; the modules stay in ``sys.modules``)."""

    def __setattr__(self, name: str, value: Any) -> None:
        if isinstance(value, types.ModuleType) and name in _WHERE:
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


if TYPE_CHECKING:  # what the names are, for type checkers and editors
    from . import diagnostics
    from .batch import BatchResult, batch_estimate, batch_problem
    from .constraints import Constraints
    from .exceptions import (
        DataError,
        InfeasibleError,
        NotDetectableError,
        NumericalError,
        ShapeError,
        SolverError,
        XhatError,
        XhatWarning,
    )
    from .fit import NoiseFit, fit_noise
    from .forecast import Forecast, forecast
    from .frames import on_grid, to_pandas
    from .kalman import KalmanResult, kalman_filter
    from .lmi import LMIDesign, lmi_gain, robust_gain
    from .mhe import MHEResult, MovingHorizonEstimator
    from .model import LinearModel, tank
    from .parallel import get_workers, set_workers, workers
    from .simulate import Trajectory, simulate
    from .smoother import SmootherResult, rts_smoother
    from .steady import Estimator, SteadyState, kalman, steady_state, steady_state_filter
    from .streaming import KalmanFilter
