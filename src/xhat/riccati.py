"""The filter Riccati equation in the model's own units: scaling, detectability, solution.

``P = A P A' + Q - (A P C' + S)(C P C' + R)^-1 (A P C' + S)'`` has the same answer in any units
(``P -> Tx P Tx`` when the states are rescaled by ``Tx``), but a solver working in the user's
units does not: a state of variance 1e-12 next to one of 1, or a clock counted in seconds with
Q = 1e-18 s^2, falls below absolute floors and tolerances. xhat therefore decides and solves in
scaled coordinates:

1. outputs are divided by their noise levels (``sqrt(diag R)``) and the states balanced
   against how they are driven (by Q and A) and seen (through C), by an Osborne iteration (as
   LAPACK's ``gebal``) on ``[[A, sqrt(diag Q)], [C, 0]]``;
2. every decision (detectability, an undriven mode on the unit circle) is a rank test on an
   equilibrated matrix, relative to its own largest singular value, so that no verdict depends
   on the units of the rows and columns;
3. scipy's solver solves in the balanced units, the states are rescaled once more by the
   standard deviations of that first solution, and Newton's method on the residual (Kleinman's
   iteration, written as a correction so that it converges to round-off) polishes the answer.

Every scale factor is a power of two, so moving between units is exact in floating point.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from ._units import power_of_two
from .exceptions import NotDetectableError, NumericalError

__all__ = ["balance", "check_detectable", "solve_filter_riccati"]

# A pole this close to the unit circle is treated as on it: a filter that slow is not
# converging in any useful sense, and the Riccati solution is ill-posed there. Pole moduli do
# not depend on units, so this tolerance is scale-free.
UNIT_CIRCLE_TOL = 1e-9
# Relative size (against the largest singular value of the scaled PBH matrix) below which the
# smallest one counts as zero: the mode is invisible.
RANK_RTOL = 1e-10
# Entries of a first solution's diagonal this small against its largest are taken as exactly
# zero (a state known exactly) and not used to rescale.
ZERO_VARIANCE_RTOL = 1e-13
NEWTON_MAXITER = 12
# The polished solution must satisfy the equation to this relative accuracy, else it is refused.
RESIDUAL_RTOL = 1e-8

_EPS = float(np.finfo(float).eps)


def rescale(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray, S: np.ndarray,
            tx: np.ndarray, ty: np.ndarray) -> tuple[np.ndarray, ...]:
    """The model in the units ``x' = tx * x``, ``y' = ty * y``."""
    return (tx[:, None] * A / tx[None, :], ty[:, None] * C / tx[None, :],
            tx[:, None] * Q * tx[None, :], ty[:, None] * R * ty[None, :],
            tx[:, None] * S * ty[None, :])


def balance(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal factors ``(tx, ty)``, powers of two, that bring a model to its own units.

    Outputs are scaled to unit noise (``ty = 1 / sqrt(diag R)``). Each state is then balanced
    (Osborne's iteration, as in LAPACK's ``gebal``, on the states of
    ``[[A, diag(sqrt(diag Q))], [C, 0]]``) so that the size of what drives it (its row of A, its
    noise ``sqrt(Q_ii)``) equals the size of what it drives (its column of A and of the scaled
    C), in 2-norms. The balanced model is unique, so rescaling a model by diagonal factors
    rescales these factors inversely and the scaled model does not depend on the units it came
    in (up to the rounding to powers of two).

    Examples
    --------
    >>> import numpy as np
    >>> tx, ty = balance(np.eye(1), np.eye(1), np.array([[1e-12]]), np.eye(1))
    >>> float(tx[0])
    1024.0
    """
    n = A.shape[0]
    ty = power_of_two(1.0 / np.sqrt(np.diag(R)))
    with np.errstate(over="ignore", invalid="ignore"):
        M = A * A
        np.fill_diagonal(M, 0.0)
        seen = np.sum((ty[:, None] * C) ** 2, axis=0)
        driven = np.clip(np.diag(Q), 0.0, None)
    if not (np.isfinite(M).all() and np.isfinite(seen).all() and np.isfinite(driven).all()):
        return np.ones(n), ty
    # With s = t^2 the balance of state i is s_i^2 = (sum_j M_ji s_j + seen_i) /
    # (sum_j M_ij / s_j + driven_i): solved for one state at a time (Gauss-Seidel, as
    # Osborne's iteration does), sweeping until no factor moves.
    s = np.ones(n)
    for _ in range(200):
        moved = 0.0
        for i in range(n):
            out = float(M[:, i] @ s) + seen[i]
            into = float(M[i] @ (1.0 / s)) + driven[i]
            if out > 0 and into > 0:
                new = math.sqrt(out / into)
                moved = max(moved, abs(math.log(new / s[i])))
                s[i] = new
        if moved < 1e-12:  # converged: the balance is unique
            break
    return power_of_two(np.sqrt(s)), ty


def _equilibrate(M: np.ndarray, sweeps: int = 20) -> np.ndarray:
    """``M`` with rows and columns scaled by powers of two to unit largest entries (Ruiz's
    iteration): the rank of ``M`` does not change, and its singular values no longer depend on
    the units of its rows and columns."""
    M = M.copy()
    for _ in range(sweeps):
        absM = np.abs(M)
        with np.errstate(divide="ignore"):  # a zero row or column keeps its factor 1
            rows = power_of_two(1.0 / np.sqrt(np.max(absM, axis=1)))
            cols = power_of_two(1.0 / np.sqrt(np.max(absM, axis=0)))
        if (rows == 1).all() and (cols == 1).all():
            break
        M = rows[:, None] * M * cols[None, :]
    return M


def _rank_deficient(M: np.ndarray) -> bool:
    """True when ``M`` (tall) loses column rank, judged after equilibration (so not by the
    units of its rows and columns) relative to its own largest singular value."""
    s = np.linalg.svd(_equilibrate(M), compute_uv=False)
    return bool(s[-1] <= RANK_RTOL * s[0])


def _noise_factor(Q: np.ndarray) -> np.ndarray:
    """``G`` with ``G G' = Q`` over the directions Q really drives: the rank is decided on the
    correlation matrix ``D^-1 Q D^-1`` (``D = sqrt(diag Q)``), which does not depend on the
    units of the states, so a variance of 1e-20 next to one of 1e18 is not mistaken for none."""
    d = np.sqrt(np.clip(np.diag(Q), 0.0, None))
    live = d > 0
    G = np.zeros((len(Q), 0))
    if live.any():
        corr = Q[np.ix_(live, live)] / d[live][:, None] / d[live][None, :]
        w, V = np.linalg.eigh(0.5 * (corr + corr.T))
        keep = w > RANK_RTOL * w[-1]
        G = np.zeros((len(Q), int(keep.sum())))
        G[live] = d[live][:, None] * V[:, keep] * np.sqrt(w[keep])
    return G


def check_detectable(model, name: str = "model", *, noise: bool = True) -> None:
    """Refuse a model with no stabilizing steady-state estimator, naming the offending mode.

    (A, C) must be detectable and, when ``noise``, no mode on the unit circle may be left
    undriven by the (decorrelated) process noise. The rank tests are made on equilibrated
    matrices, so the verdict does not depend on the units of states and outputs.

    Examples
    --------
    >>> import xhat
    >>> check_detectable(xhat.LinearModel(1.0, None, 1.0, Q=1e-12, R=1.0))  # accepted
    """
    A, C, Q, R, S = model.A, model.C, model.Qx, model.Ry, model.Sxy
    eye = np.eye(A.shape[0])
    for lam in np.linalg.eigvals(A):
        if abs(lam) >= 1.0 - UNIT_CIRCLE_TOL and _rank_deficient(
                np.vstack([lam * eye - A, C.astype(complex)])):
            raise NotDetectableError(
                f"{name}: (A, C) is not detectable: the mode {lam:.6g} of A (|.| = {abs(lam):.6g}"
                ") is not seen by C, so no steady-state estimator can track it"
            )
    if not noise:
        return
    # Decorrelate the noises so that the unit-circle test applies to (A_s, Q_s).
    A_s = A - S @ np.linalg.solve(R, C)
    Q_s = Q - S @ np.linalg.solve(R, S.T)
    G = _noise_factor(0.5 * (Q_s + Q_s.T))
    for lam in np.linalg.eigvals(A_s):
        if abs(abs(lam) - 1.0) <= UNIT_CIRCLE_TOL and (G.shape[1] == 0 or _rank_deficient(
                np.vstack([np.conj(lam) * eye - A_s.T, G.T.astype(complex)]))):
            raise NotDetectableError(
                f"{name}: the mode {lam:.6g} of A lies on the unit circle and is not driven by "
                "the process noise Q, so the Riccati equation has no stabilizing solution"
            )


def relative_error(D: np.ndarray, P: np.ndarray) -> float:
    """``max_ij |D_ij| / sqrt(P_ii P_jj)``: a change or residual ``D`` in the units of the
    variances of ``P``, entry by entry. Used in balanced coordinates, where a state of zero
    variance (known exactly) has no scale of its own: it is measured against the others."""
    d = np.sqrt(np.abs(np.diag(P)))
    d = np.maximum(d, np.sqrt(ZERO_VARIANCE_RTOL) * np.max(d, initial=0.0))
    if not d.any():
        return float(np.max(np.abs(D), initial=0.0))
    return float(np.max(np.abs(D) / np.outer(d, d), initial=0.0))


def _gain(A, C, R, S, P):
    Re = C @ P @ C.T + R
    return np.linalg.solve(Re.T, (A @ P @ C.T + S).T).T


def _residual(A, C, Q, R, S, P):
    """The Riccati residual in Joseph form, ``F P F' - P + Q - S L' - L S' + L R L'`` with
    ``F = A - L C``, evaluated as ``E P + P E' + E P E' + ...`` with ``E = F - I``: a slow filter
    (F near I) would otherwise lose the residual to the cancellation of ``F P F'`` against P."""
    L = _gain(A, C, R, S, P)
    E = (A - np.eye(len(A))) - L @ C
    EP = E @ P
    res = EP + EP.T + EP @ E.T + Q - S @ L.T - L @ S.T + L @ R @ L.T
    return 0.5 * (res + res.T), E + np.eye(len(A))


def newton_polish(A, C, Q, R, S, P):
    """Newton's method on the filter Riccati equation from a stabilizing ``P``, written as a
    correction (``dP = F dP F' + residual(P)``, ``F = A - L(P) C``), which is Kleinman's
    iteration but converges to round-off rather than to the accuracy of the Stein solver.

    It stops on the size of the correction, not of the residual: for a slow filter (poles near
    1) a residual of one ulp still moves P by ``1 / (1 - |pole|^2)`` ulps. Returns the polished
    ``P``, its relative residual and the number of corrections applied.
    """
    previous = np.inf
    steps = 0
    for _ in range(NEWTON_MAXITER):
        res, F = _residual(A, C, Q, R, S, P)
        # (a start that is not stabilizing makes the steps grow, which stops the loop below)
        dP = scipy.linalg.solve_discrete_lyapunov(F, res)
        dP = 0.5 * (dP + dP.T)
        step = relative_error(dP, P)
        if not step < 0.5 * previous:
            break  # stalled at round-off: this correction is noise
        P = P + dP
        previous = step
        steps += 1
        if step <= 4 * _EPS:
            break
    return P, relative_error(_residual(A, C, Q, R, S, P)[0], P), steps


def solve_filter_riccati(A: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray,
                         S: np.ndarray) -> np.ndarray:
    """The stabilizing solution P of the filter Riccati equation, accurate to round-off in any
    units. The model must have been checked by :func:`check_detectable`.

    Examples
    --------
    >>> import numpy as np
    >>> P = solve_filter_riccati(np.eye(1), np.eye(1), np.array([[1e-12]]), np.eye(1),
    ...                          np.zeros((1, 1)))
    >>> round(float(P[0, 0]) * 1e6, 6)
    1.000001
    """
    tx, ty = balance(A, C, Q, R)
    As, Cs, Qs, Rs, Ss = rescale(A, C, Q, R, S, tx, ty)
    try:
        P1 = scipy.linalg.solve_discrete_are(As.T, Cs.T, Qs, Rs, s=Ss)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise NotDetectableError(f"model: the filter Riccati equation has no stabilizing "
                                 f"solution ({exc})") from None
    # Second scaling: the first solution's own standard deviations.
    d = np.abs(np.diag(P1))
    live = d > ZERO_VARIANCE_RTOL * np.max(d, initial=0.0)
    t2 = np.ones_like(d)
    t2[live] = power_of_two(1.0 / np.sqrt(d[live]))
    As, Cs, Qs, Rs, Ss = rescale(As, Cs, Qs, Rs, Ss, t2, np.ones_like(ty))
    Ps = t2[:, None] * (0.5 * (P1 + P1.T)) * t2[None, :]
    Ps, err, _ = newton_polish(As, Cs, Qs, Rs, Ss, Ps)
    if not err <= RESIDUAL_RTOL:
        raise NumericalError(f"model: the Riccati solution is inaccurate (relative residual "
                             f"{err:.3g})")
    t = tx * t2
    return Ps / t[:, None] / t[None, :]
