"""Semidefinite programs through cvxpy, as the LMI designs (:mod:`xhat.lmi`,
:mod:`xhat.robust`) solve them: the design they return, the choice of an installed solver and
the fallback to the others, rank-revealing factors, and the Newton polish of a gain on the
filter Riccati equation.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from . import _display
from ._validate import describe
from .exceptions import InfeasibleError, NumericalError, ShapeError, SolverError
from .model import LinearModel
from .riccati import (
    RESIDUAL_RTOL,
    UNIT_CIRCLE_TOL,
    newton_polish,
    rescale,
)

# Eigenvalues of a covariance below this fraction of its largest one are treated as zero when
# the covariance is factored (rank-revealing square roots of Q and of [[Q, S], [S', R]]).
RANK_RTOL = 1e-12


@dataclass(frozen=True, eq=False, repr=False)
class LMIDesign:
    """An observer gain designed by a semidefinite program.

    Attributes
    ----------
    L : (n, p) array
        Predictor gain; the estimator matrix is ``A - L C``.
    P : (n, n) array
        Error covariance: for :func:`lmi_gain` the stabilizing Riccati solution, for
        :func:`robust_gain` the guaranteed bound on every model of the polytope.
    status : str
        cvxpy's status of the solve (``"optimal"`` or ``"optimal_inaccurate"``).
    report : dict
        The solver's statistics (``solver``, ``solve_time``, ``setup_time``, ``iterations``,
        ``optimal_value``) and the design's own diagnostics; see each function.
    """

    L: np.ndarray
    P: np.ndarray
    status: str
    report: dict[str, Any]

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)



def _as_solver(solver: Any) -> str:
    """The name of an installed cvxpy solver that handles semidefinite constraints."""
    import cvxpy as cp

    if not isinstance(solver, str):
        raise ShapeError(f"solver: expected the name of a cvxpy solver such as 'CLARABEL', got "
                         f"{describe(solver)}")
    name = solver.upper()
    installed = cp.installed_solvers()
    sdp = [s for s in installed if _handles_sdp(s)]
    if name not in installed:
        raise ShapeError(f"solver: {solver!r} is not an installed cvxpy solver; installed "
                         f"solvers that handle LMIs: {', '.join(sdp)}")
    if name not in sdp:
        raise ShapeError(f"solver: {solver!r} cannot solve semidefinite programs; use one of "
                         f"{', '.join(sdp)}")
    return name


def _handles_sdp(name: str) -> bool:
    try:
        from cvxpy.reductions.solvers.defines import SOLVER_MAP_CONIC
    except ImportError:  # pragma: no cover - cvxpy moved its tables; let the solve decide
        return True
    cls = SOLVER_MAP_CONIC.get(name)
    return cls is not None and any("PSD" in c.__name__ for c in cls.SUPPORTED_CONSTRAINTS)


def _sqrt_factor(M: np.ndarray) -> np.ndarray:
    """``F`` with ``F F' = M`` and as few columns as the numerical rank of the PSD matrix ``M``."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    keep = w > RANK_RTOL * max(float(np.max(w, initial=0.0)), np.finfo(float).tiny)
    return V[:, keep] * np.sqrt(w[keep])


def _psd(M: Any) -> Any:
    """``M >> 0`` on the symmetric part, written out so that the LMI is symmetric by form."""
    return 0.5 * (M + M.T) >> 0


def _solve(problem: Any, solver: str, what: str) -> dict[str, Any]:
    """Solve and return the solver statistics.

    A solver that breaks down (or stops short of optimal) is followed by the other installed
    LMI solvers before anything is reported: a status of infeasible from any of them is an
    :class:`~xhat.InfeasibleError` (the LMIs have no solution for these models), and only a
    breakdown of every one is a :class:`~xhat.SolverError`.
    """
    import cvxpy as cp

    tried = []
    for name in [solver] + [s for s in cp.installed_solvers() if s != solver and _handles_sdp(s)]:
        try:
            with warnings.catch_warnings():  # an inaccurate status is judged below
                warnings.filterwarnings("ignore", message="Solution may be inaccurate")
                problem.solve(solver=name)
        except cp.error.SolverError as exc:
            tried.append(f"{name} failed ({exc})")
            continue
        if problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            break
        if problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE, cp.UNBOUNDED,
                              cp.UNBOUNDED_INACCURATE):
            raise InfeasibleError(f"solver: {name} returned status {problem.status!r} for the "
                                  f"{what}; the LMI has no solution")
        tried.append(f"{name} returned status {problem.status!r}")
    else:
        raise SolverError(f"solver: no solver solved the {what}: " + "; ".join(tried))
    stats = problem.solver_stats
    return {
        "solver": stats.solver_name,
        "solve_time": stats.solve_time,
        "setup_time": stats.setup_time,
        "iterations": stats.num_iters,
        "extra_stats": stats.extra_stats,
    }


def _definite_solution(V: Any, other: Any, name: str, solver: str, status: str) -> np.ndarray:
    """The Cholesky factor of the solver's value of the matrix variable V (which must be
    positive definite), or a SolverError naming the status."""
    if V.value is None or other.value is None:
        raise SolverError(f"solver: {solver} returned status {status!r} but no solution")
    try:
        return np.linalg.cholesky(0.5 * (V.value + V.value.T))
    except np.linalg.LinAlgError:
        raise InfeasibleError(f"solver: {solver} returned a {name} that is not positive "
                              f"definite (status {status!r})") from None


def _refine(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray, L: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, int]:
    """Newton's method on the filter DARE (noises uncorrelated) from a stabilizing gain ``L``:
    one Kleinman step (the covariance of ``L``), then the Newton corrections of
    :func:`xhat.riccati.newton_polish`, which converge to round-off."""
    Acl = A - L @ C
    if _spectral_radius(Acl) >= 1.0 - UNIT_CIRCLE_TOL:
        raise NumericalError("model: the LMI gain does not stabilize A - L C, so it cannot "
                             "be refined; the LMI solution is too inaccurate")
    P = scipy.linalg.solve_discrete_lyapunov(Acl, Q + L @ R @ L.T)
    P, err, steps = newton_polish(A, C, Q, R, np.zeros_like(L), 0.5 * (P + P.T))
    if not err <= RESIDUAL_RTOL:
        raise NumericalError(f"model: the Newton refinement of the LMI gain did not converge "
                             f"(relative residual {err:.3g})")
    L = np.linalg.solve(C @ P @ C.T + R, C @ P @ A.T).T
    return P, L, steps + 1


def _in_units(m: LinearModel, tx: np.ndarray, ty: np.ndarray) -> LinearModel:
    """The model (without inputs, which no LMI needs) in the units ``tx x``, ``ty y``."""
    A, C, Q, R, S = rescale(m.A, m.C, m.Qx, m.Ry, m.Sxy, tx, ty)
    return LinearModel(A, None, C, Q=Q, R=R, S=S)


def _spectral_radius(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M))))

