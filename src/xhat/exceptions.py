"""The exceptions xhat raises.

Every error caused by the caller's input is an :class:`XhatError` and a ``ValueError``
(``LinAlgError``, itself a ``ValueError``, for a problem that has no solution or breaks down
numerically), so ``except ValueError`` catches every one of them: wrong arguments, unusable data,
an undetectable model, infeasible constraints, an LMI with no solution. Only
:class:`SolverError` is not a ``ValueError``: it is kept for a genuine breakdown of a solver on a
well-posed problem, which no change of the input would have avoided.
"""

from __future__ import annotations

from numpy.linalg import LinAlgError

__all__ = [
    "DataError",
    "InfeasibleError",
    "NotDetectableError",
    "NumericalError",
    "ShapeError",
    "SolverError",
    "XhatError",
    "XhatWarning",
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


class InfeasibleError(XhatError, ValueError):
    """The constraints, or the LMIs of a design, admit no solution for the given model and data."""


class SolverError(XhatError, RuntimeError):
    """A solver broke down on a well-posed problem (not caused by the input: every fallback
    failed too). Infeasible problems raise :class:`InfeasibleError` instead."""


class XhatWarning(UserWarning):
    """A result that is returned but should not be trusted as it stands (a fit that did not
    converge within its iterations, standard errors that do not exist)."""
