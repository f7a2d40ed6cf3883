"""The exceptions xhat raises.

Every error caused by bad input is an :class:`XhatError`; each subclass is also the builtin
exception a Python user would expect (``ValueError`` for wrong arguments, ``LinAlgError`` for a
problem that has no solution), so ``except ValueError`` keeps working.
"""

from __future__ import annotations

from numpy.linalg import LinAlgError

__all__ = [
    "DataError",
    "NotDetectableError",
    "NumericalError",
    "ShapeError",
    "SolverError",
    "XhatError",
]


class XhatError(Exception):
    """Base class of every error xhat raises on purpose."""


class ShapeError(XhatError, ValueError):
    """An argument has the wrong shape, type or value."""


class DataError(XhatError, ValueError):
    """A data set or a data file is unusable (non-finite values, bad rows, unreadable file)."""


class NotDetectableError(XhatError, LinAlgError):
    """The model admits no stabilizing steady-state estimator."""


class NumericalError(XhatError, LinAlgError):
    """A computation broke down numerically (singular innovation covariance, lost definiteness)."""


class SolverError(XhatError, RuntimeError):
    """An optimization solver failed or reported the problem infeasible."""
