"""xhat: optimal state estimation for discrete-time linear systems."""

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
)
from .kalman import KalmanResult, kalman_filter
from .lmi import LMIDesign, lmi_gain, robust_gain
from .mhe import MHEResult, MovingHorizonEstimator
from .model import LinearModel, tank
from .simulate import Trajectory, simulate
from .smoother import SmootherResult, rts_smoother
from .steady import Estimator, SteadyState, kalman, steady_state, steady_state_filter

__version__ = "0.1.0"


def __getattr__(name: str):
    # xhat.diagnostics needs scipy.stats, whose import costs more than the rest of xhat
    # together: load it on first use.
    if name == "diagnostics":
        import importlib

        return importlib.import_module(".diagnostics", __name__)
    raise AttributeError(f"module 'xhat' has no attribute {name!r}")

__all__ = [
    "BatchResult",
    "Constraints",
    "DataError",
    "Estimator",
    "InfeasibleError",
    "KalmanResult",
    "LMIDesign",
    "LinearModel",
    "MHEResult",
    "MovingHorizonEstimator",
    "NotDetectableError",
    "NumericalError",
    "ShapeError",
    "SmootherResult",
    "SolverError",
    "SteadyState",
    "Trajectory",
    "XhatError",
    "batch_estimate",
    "batch_problem",
    "diagnostics",
    "kalman",
    "kalman_filter",
    "lmi_gain",
    "robust_gain",
    "rts_smoother",
    "simulate",
    "steady_state",
    "steady_state_filter",
    "tank",
]
