"""xhat: optimal state estimation for discrete-time linear systems."""

from .exceptions import (
    DataError,
    NotDetectableError,
    NumericalError,
    ShapeError,
    SolverError,
    XhatError,
)
from .kalman import KalmanResult, kalman_filter
from .model import LinearModel, tank
from .simulate import Trajectory, simulate
from .steady import Estimator, SteadyState, kalman, steady_state, steady_state_filter

__version__ = "0.1.0"

__all__ = [
    "DataError",
    "Estimator",
    "KalmanResult",
    "LinearModel",
    "NotDetectableError",
    "NumericalError",
    "ShapeError",
    "SolverError",
    "SteadyState",
    "Trajectory",
    "XhatError",
    "kalman",
    "kalman_filter",
    "simulate",
    "steady_state",
    "steady_state_filter",
    "tank",
]
