"""Gain design by linear matrix inequalities (lab section 7).

Two designs, both solved as semidefinite programs through cvxpy:

- :func:`lmi_gain` is the lab's LMI, the LQR problem of the dual system ``(A', C')`` written as
  an LMI in ``Y = P^-1``. Its minimizer is the steady-state Kalman gain; the interior-point
  answer is then polished by Newton (Kleinman-Hewer) iterations on the filter Riccati equation,
  so that the gain is exact to machine precision rather than to the square root of the solver's
  tolerance.
- :func:`robust_gain` is what a Riccati equation cannot do: one gain for several models at once
  (the vertices of a polytope), with a guaranteed bound on the error covariance for every model
  in the polytope and, optionally, all estimator poles inside a disk.

Sign convention: the estimator matrix is ``A - L C`` throughout, as in :mod:`xhat.steady`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from ._validate import check_model, describe
from .exceptions import InfeasibleError, NumericalError, ShapeError, SolverError
from .model import LinearModel
from .riccati import (
    RESIDUAL_RTOL,
    UNIT_CIRCLE_TOL,
    balance,
    check_detectable,
    newton_polish,
    rescale,
)
from .varying import refuse_time_varying

__all__ = ["LMIDesign", "lmi_gain", "robust_gain"]

# Eigenvalues of a covariance below this fraction of its largest one are treated as zero when
# the covariance is factored (rank-revealing square roots of Q and of [[Q, S], [S', R]]).
RANK_RTOL = 1e-12
# The robust LMIs are solved for the process noise inflated by this fraction of the noise scale,
# so that the solver's own feasibility tolerance (about 1e-8) cannot turn the bound into one that
# is violated by round-off; the certificate step below then makes the bound exact.
ROBUST_MARGIN = 1e-7
# The certificate may enlarge the solver's P by at most this fraction before the solution is
# deemed too inaccurate (it is 0 when the margin above does its job).
CERTIFY_MAX = 1e-4
# A pole may exceed the requested radius by this (relative) before the design is refused; the
# LMI itself is solved for a radius smaller by ROBUST_MARGIN.
RADIUS_RTOL = 1e-6


@dataclass(frozen=True, eq=False)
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


# --------------------------------------------------------------------------------------------
# helpers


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


# --------------------------------------------------------------------------------------------
# the lab's LMI


def lmi_gain(model: LinearModel, *, solver: str = "CLARABEL") -> LMIDesign:
    """The steady-state observer gain from the lab's LMI (the dual LQR problem), refined.

    With ``A_d = A'``, ``B_d = C'``, ``Q = H' H``, ``Y = P^-1`` and ``W = K Y``, every feasible
    point of ::

        [ Y              Y A_d' + W' B_d'   Y H'   W'   ]
        [ A_d Y + B_d W  Y                  0      0    ]  >= 0
        [ H Y            0                  I      0    ]
        [ W              0                  0      R^-1 ]

    gives a ``P = Y^-1`` with ``P >= (A - L C) P (A - L C)' + Q + L R L'`` for ``L = -K'``: an
    upper bound on the error covariance of the observer ``A - L C``. Minimizing ``trace(X)``
    subject to ``[[X, I], [I, Y]] >= 0`` (that is ``X >= P``) picks the smallest bound, the
    Riccati solution ``P_ss``, and its gain ``L = -K' = -(W Y^-1)'``, the Kalman gain. (The
    lab's ``gamma I`` version bounds only the largest eigenvalue of P and is exact only for one
    state; the lab's printed formula also drops the minus sign of ``L``.)

    ``H`` is a rank-revealing square root of Q (from its eigendecomposition), so a singular Q is
    fine. A cross-covariance S is removed first: with ``A_s = A - S R^-1 C`` and
    ``Q_s = Q - S R^-1 S'`` the noises are uncorrelated, and ``L = L_s + S R^-1``.

    **Refinement.** At the optimum the cost is flat in the gain, so an interior-point solver
    returns the gain only to about the square root of its tolerance (``1e-5`` for ``1e-8``),
    even though P itself is accurate to about ``1e-7`` (relative). The raw LMI gain is
    therefore polished by Newton's method on the Riccati equation (Kleinman-Hewer: solve the
    Lyapunov equation of the current gain with ``scipy.linalg.solve_discrete_lyapunov``, take
    the Kalman gain of that covariance, repeat). Started from the LMI gain this converges
    quadratically in two or three steps; its fixed point is the stabilizing Riccati solution,
    so ``L`` and ``P`` are the LMI design to machine precision. The raw solution and the size of
    the correction are kept in ``report``. (A stable mode that the noise never drives makes
    ``P_ss`` singular, so the LMI's optimum lies at ``Y -> inf``; the solver stops short of it
    with a stabilizing gain, and the refinement still lands on ``P_ss``.)

    Parameters
    ----------
    model : LinearModel
        Must be detectable, with no undriven mode on the unit circle.
    solver : str
        An installed cvxpy solver that handles semidefinite programs.

    Returns
    -------
    LMIDesign
        ``L`` and ``P`` refined. ``report`` holds the solver statistics and ``optimal_value``
        (``trace(raw_P)``, the LMI's optimum in the model's units), ``raw_L`` and ``raw_P``
        (the LMI's own answer; ``raw_gain_source`` says ``"W Y^-1"``, or ``"Kalman gain of
        Y^-1"`` in the rare case that the solver's gain did not stabilize),
        ``raw_riccati_slack`` (smallest
        eigenvalue of ``P - Ric(P)`` at the raw P, relative to ``|P|``: the Riccati inequality
        holds up to the solver's tolerance),
        ``refinement_iterations``, ``refinement_gain_change`` (``|L - raw_L|``) and
        ``refinement_covariance_change`` (``|P - raw_P| / |P|``, 2-norms).

    Raises
    ------
    NotDetectableError
        When the model has no stabilizing steady-state estimator.
    InfeasibleError
        When the solvers report the LMI infeasible.
    SolverError
        When every installed LMI solver breaks down.

    Examples
    --------
    >>> import xhat
    >>> from xhat.lmi import lmi_gain
    >>> design = lmi_gain(xhat.tank())
    >>> round(float(design.L[0, 0]), 4), round(float(design.P[0, 0]), 4)
    (0.3981, 0.4602)
    >>> design.status, bool(design.report["refinement_gain_change"] < 1e-3)
    ('optimal', True)
    """
    import cvxpy as cp

    check_model(model)
    refuse_time_varying(model, "lmi_gain (a steady-state gain)")
    solver = _as_solver(solver)
    check_detectable(model)
    # Solve in the model's own units (states balanced, outputs at unit noise, by powers of
    # two), where the solver's tolerance means the same for every state; P and L are moved
    # back exactly at the end.
    tx, ty = balance(model.A, model.C, model.Qx, model.Ry)
    A, C, Q, R, S = rescale(model.A, model.C, model.Qx, model.Ry, model.Sxy, tx, ty)
    n, p = model.n, model.p
    # Decorrelate: w - S R^-1 v is uncorrelated with v.
    SRinv = np.linalg.solve(R, S.T).T
    A_s = A - SRinv @ C
    Q_s = Q - SRinv @ S.T
    Q_s = 0.5 * (Q_s + Q_s.T)
    # Scale the covariances to order one; P scales with them, the gain does not.
    scale = max(float(np.linalg.norm(Q_s, 2)), float(np.linalg.norm(R, 2)))
    H = _sqrt_factor(Q_s / scale).T
    r = H.shape[0]
    Rinv = np.linalg.inv(R / scale)
    Rinv = 0.5 * (Rinv + Rinv.T)

    Ad, Bd = A_s.T, C.T
    Y = cp.Variable((n, n), symmetric=True, name="Y")
    W = cp.Variable((p, n), name="W")
    X = cp.Variable((n, n), symmetric=True, name="X")
    AY = Ad @ Y + Bd @ W
    rows = [[Y, AY.T, W.T], [AY, Y, np.zeros((n, p))], [W, np.zeros((p, n)), Rinv]]
    if r:  # the H rows and columns; absent when Q_s = 0
        rows[0].insert(2, Y @ H.T)
        rows[1].insert(2, np.zeros((n, r)))
        rows[2].insert(2, np.zeros((p, r)))
        rows.insert(2, [H @ Y, np.zeros((r, n)), np.eye(r), np.zeros((r, p))])
    lmi = cp.bmat(rows)
    bound = cp.bmat([[X, np.eye(n)], [np.eye(n), Y]])
    problem = cp.Problem(cp.Minimize(cp.trace(X)), [_psd(lmi), _psd(bound)])
    report = _solve(problem, solver, "Riccati LMI")
    chol = _definite_solution(Y, W, "Y", solver, problem.status)
    Yinv = scipy.linalg.cho_solve((chol, True), np.eye(n))
    raw_P = scale * 0.5 * (Yinv + Yinv.T)
    K = W.value @ Yinv  # u = K x for the dual system
    raw_L_s = -K.T
    source = "W Y^-1"
    if _spectral_radius(A_s - raw_L_s @ C) >= 1.0 - UNIT_CIRCLE_TOL:
        source = "Kalman gain of Y^-1"
        # Fall back on the Kalman gain of the LMI's P, which the solver returns more accurately.
        raw_L_s = np.linalg.solve(C @ raw_P @ C.T + R, C @ raw_P @ A_s.T).T
    raw_L = raw_L_s + SRinv

    ric = A_s @ raw_P @ A_s.T + Q_s - A_s @ raw_P @ C.T @ np.linalg.solve(
        C @ raw_P @ C.T + R, C @ raw_P @ A_s.T)
    slack = float(np.linalg.eigvalsh(0.5 * ((raw_P - ric) + (raw_P - ric).T))[0])

    P, L_s, iterations = _refine(A_s, C, Q_s, R, raw_L_s)
    L = L_s + SRinv
    slack /= max(float(np.linalg.norm(raw_P, 2)), np.finfo(float).tiny)
    # back to the user's units: P -> Tx^-1 P Tx^-1, L -> Tx^-1 L Ty
    P, raw_P = (X_ / tx[:, None] / tx[None, :] for X_ in (P, raw_P))
    L, raw_L = (G_ / tx[:, None] * ty[None, :] for G_ in (L, raw_L))
    norm_P = max(float(np.linalg.norm(P, 2)), np.finfo(float).tiny)
    for arr in (P, L, raw_P, raw_L):
        arr.setflags(write=False)
    report.update(
        optimal_value=float(np.trace(raw_P)),
        raw_L=raw_L,
        raw_gain_source=source,
        raw_P=raw_P,
        raw_riccati_slack=slack,
        refinement_iterations=iterations,
        refinement_gain_change=float(np.linalg.norm(L - raw_L, 2)),
        refinement_covariance_change=float(np.linalg.norm(P - raw_P, 2)) / norm_P,
    )
    return LMIDesign(L=L, P=P, status=str(problem.status), report=report)


# --------------------------------------------------------------------------------------------
# one gain for a polytope of models


def _as_vertices(models: Any) -> list[LinearModel]:
    if isinstance(models, LinearModel) or not isinstance(models, Sequence) or isinstance(
        models, str
    ):
        raise ShapeError(f"models: expected a list of xhat.LinearModel (the vertices), got "
                         f"{type(models).__name__}")
    models = list(models)
    if not models:
        raise ShapeError("models: expected at least one xhat.LinearModel, got an empty list")
    for i, m in enumerate(models):
        if not isinstance(m, LinearModel):
            raise ShapeError(f"models[{i}]: expected an xhat.LinearModel, got "
                             f"{type(m).__name__}")
        refuse_time_varying(m, "robust_gain (a steady-state gain)", f"models[{i}]")
    n, p = models[0].n, models[0].p
    for i, m in enumerate(models[1:], start=1):
        if (m.n, m.p) != (n, p):
            raise ShapeError(f"models[{i}]: expected n = {n} states and p = {p} outputs like "
                             f"models[0], got n = {m.n} and p = {m.p}")
    for i, m in enumerate(models):
        check_detectable(m, f"models[{i}]", noise=False)
    return models


def _as_radius(radius: Any) -> float | None:
    if radius is None:
        return None
    if isinstance(radius, bool) or not isinstance(radius, int | float | np.integer | np.floating):
        raise ShapeError(f"radius: expected a number in (0, 1] or None, got {describe(radius)}")
    value = float(radius)
    if not 0.0 < value <= 1.0:
        raise ShapeError(f"radius: expected a number in (0, 1], got {value}")
    return value


def robust_gain(
    models: Sequence[LinearModel], *, radius: float | None = None, solver: str = "CLARABEL"
) -> LMIDesign:
    """One observer gain for a polytope of models, with a guaranteed error-covariance bound.

    For a gain L the error of the predictor ``xhat[k+1] = A xhat[k] + B u[k] + L (y[k] - ...)``
    obeys ``e[k+1] = (A - L C) e[k] + w[k] - L v[k]``, so its covariance is bounded by any P with

        ``P >= (A_i - L C_i) P (A_i - L C_i)' + [I, -L] Theta_i [I, -L]'``,
        ``Theta_i = [[Q_i, S_i], [S_i', R_i]]``,

    for the model i. With ``X = P^-1`` and ``G = X L`` (multiply by X on both sides, then take the
    Schur complement twice) this is the LMI in ``(X, G)`` ::

        [ X                X A_i - G C_i   [X, -G] F_i ]
        [ (X A_i - G C_i)'  X              0           ]  >= 0,     F_i F_i' = Theta_i,
        [ F_i' [X, -G]'     0              I           ]

    and one ``(X, G)`` is sought for all vertices at once, minimizing ``trace(P)`` through
    ``[[T, I], [I, X]] >= 0`` (``T >= P``). ``L = X^-1 G``. With one model this is the Kalman
    filter again (the same LMI as :func:`lmi_gain`, in other variables).

    **The guarantee.** The left-hand side above is linear in ``Theta`` and concave in
    ``(A, C)`` (``-M X^-1 M'`` is matrix-concave in ``M = X A - G C``), so the inequality holds
    for every model ``sum_i t_i (A_i, C_i, Q_i, R_i, S_i)`` with ``t_i >= 0, sum t_i = 1``:
    for any model in the convex hull of the vertices, the steady-state error covariance of the
    filter with gain L is at most P, and so is the covariance at every step of a model that
    wanders inside the hull over time (started from a covariance below P). A physical
    parameter family is covered only where its matrices lie in the hull: the tank's
    ``A = exp(-kv)`` is curved in ``kv``, so cover it by enough vertices (or check it, as the
    tests do).

    **Certificate.** The solver meets the LMIs only to its own tolerance, so the LMIs are solved
    with a margin (the process noise of each vertex inflated by ``1e-7`` of the noise scale, the
    radius shrunk by the same fraction), and the returned P is then checked in floating point:
    it is scaled by the smallest factor ``c >= 1`` (the largest generalized eigenvalue of
    ``(N_i, P - A_cl,i P A_cl,i')``, ``N_i = [I, -L] Theta_i [I, -L]'``) for which every vertex
    inequality holds exactly. ``c - 1`` is reported; it is normally 0. A solution that cannot be
    certified this way (the solver's "optimal" on an LMI that is in fact infeasible, where X
    drifts to 0) raises InfeasibleError.

    **Pole region.** With ``radius = r``, the LMIs ``[[r X, X A_i - G C_i], [*, r X]] >= 0``
    (with the same X) put every eigenvalue of ``A_i - L C_i`` in the disk ``|z| <= r``, for
    every vertex; they make ``X^-1`` a common Lyapunov matrix of ``(A_i - L C_i) / r``, so the
    decay rate ``r`` also holds throughout the hull. The common X makes the design
    conservative: the bound is the best one provable with a single Lyapunov matrix.

    Parameters
    ----------
    models : sequence of LinearModel
        The vertices, all with the same numbers of states and outputs, each detectable.
    radius : float in (0, 1], optional
        Largest allowed modulus of the estimator poles at every vertex.
    solver : str
        An installed cvxpy solver that handles semidefinite programs.

    Returns
    -------
    LMIDesign
        ``report`` holds the solver statistics, ``optimal_value`` (``trace(T)``),
        ``certificate_scale`` (``c - 1``), ``vertex_slack`` (per vertex, the smallest eigenvalue
        of ``P - A_cl P A_cl' - N`` relative to ``|P|``, nonnegative up to round-off) and
        ``spectral_radii`` (per vertex, the largest ``|eig(A_i - L C_i)|``).

    Raises
    ------
    NotDetectableError
        When some vertex is not detectable.
    InfeasibleError
        When the LMIs are infeasible (no common gain exists, or not with these poles).
    SolverError
        When every installed LMI solver breaks down.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.lmi import robust_gain
    >>> design = robust_gain([xhat.tank(kv=0.08), xhat.tank(kv=0.12)])
    >>> A, C = xhat.tank(kv=0.08).A, xhat.tank(kv=0.08).C
    >>> bool(np.max(np.abs(np.linalg.eigvals(A - design.L @ C))) < 1)
    True
    >>> design.status
    'optimal'
    """
    import cvxpy as cp

    models = _as_vertices(models)
    radius = _as_radius(radius)
    solver = _as_solver(solver)
    # Solve in the units of the polytope's centre (balanced states, unit output noise, powers
    # of two), so that the solver's tolerance means the same for every state; moved back
    # exactly at the end.
    tx, ty = balance(*(np.mean([getattr(m, k) for m in models], axis=0) for k in "ACQR"))
    models = [_in_units(m, tx, ty) for m in models]
    n, p = models[0].n, models[0].p
    thetas = [np.block([[m.Qx, m.Sxy], [m.Sxy.T, m.Ry]]) for m in models]
    scale = max(float(np.linalg.norm(t, 2)) for t in thetas)
    inflate = np.zeros((n + p, n + p))
    inflate[:n, :n] = ROBUST_MARGIN * np.eye(n)

    X = cp.Variable((n, n), symmetric=True, name="X")
    G = cp.Variable((n, p), name="G")
    T = cp.Variable((n, n), symmetric=True, name="T")
    XG = cp.hstack([X, -G])
    constraints = [_psd(cp.bmat([[T, np.eye(n)], [np.eye(n), X]]))]
    for m, theta in zip(models, thetas, strict=True):
        F = _sqrt_factor(theta / scale + inflate)
        r = F.shape[1]
        M = X @ m.A - G @ m.C
        constraints.append(_psd(cp.bmat([
            [X, M, XG @ F],
            [M.T, X, np.zeros((n, r))],
            [(XG @ F).T, np.zeros((r, n)), np.eye(r)],
        ])))
        if radius is not None:
            r_in = radius * (1.0 - ROBUST_MARGIN)
            constraints.append(_psd(cp.bmat([[r_in * X, M], [M.T, r_in * X]])))
    problem = cp.Problem(cp.Minimize(cp.trace(T)), constraints)
    report = _solve(problem, solver, "robust LMI")
    chol = _definite_solution(X, G, "X", solver, problem.status)
    L = scipy.linalg.cho_solve((chol, True), G.value)
    Pn = scipy.linalg.cho_solve((chol, True), np.eye(n))
    Pn = 0.5 * (Pn + Pn.T)  # the bound for the scaled covariances
    if len(models) == 1 and radius is None:
        # One model: the LMI is the Riccati LMI, whose optimum is the Kalman gain; polish it
        # to round-off (the covariance of that gain is then its own exact bound).
        m = models[0]
        SRinv = np.linalg.solve(m.Ry, m.Sxy.T).T
        Q_s = m.Qx - SRinv @ m.Sxy.T
        Pn, L_s, _ = _refine(m.A - SRinv @ m.C, m.C, 0.5 * (Q_s + Q_s.T), m.Ry, L - SRinv)
        L, Pn = L_s + SRinv, Pn / scale
    P, c, slacks, radii = _certify(models, thetas, scale, Pn, L, solver, str(problem.status),
                                   exact=len(models) == 1 and radius is None)
    if radius is not None and np.max(radii) > radius * (1.0 + RADIUS_RTOL):
        i = int(np.argmax(radii))
        raise InfeasibleError(
            f"solver: {solver} returned status {problem.status!r}, but the gain puts a pole of "
            f"models[{i}] at |z| = {radii[i]:.9g} > radius = {radius}: the pole-region LMIs are "
            "infeasible or nearly so")
    P = P / tx[:, None] / tx[None, :]
    L = L / tx[:, None] * ty[None, :]
    for arr in (P, L, slacks, radii):
        arr.setflags(write=False)
    report.update(
        optimal_value=float(np.trace(P)),
        certificate_scale=c - 1.0,
        vertex_slack=slacks,
        spectral_radii=radii,
    )
    return LMIDesign(L=L, P=P, status=str(problem.status), report=report)


def _certify(
    models: list[LinearModel],
    thetas: list[np.ndarray],
    scale: float,
    Pn: np.ndarray,
    L: np.ndarray,
    solver: str,
    status: str,
    *,
    exact: bool = False,
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Scale the solver's P by the least ``c >= 1`` that makes every vertex inequality exact.

    With ``exact`` (one model, P the polished Riccati solution of its Kalman gain) P is the
    covariance itself and is kept: the inequality holds with equality, to round-off, and a
    scaling would only add the round-off of ``P - A_cl P A_cl'`` to an exact answer.
    """
    n = Pn.shape[0]
    IL = np.hstack([np.eye(n), -L])
    c = 1.0
    for i, (m, theta) in enumerate(zip([] if exact else models, thetas, strict=False)):
        Acl = m.A - L @ m.C
        E = Pn - Acl @ Pn @ Acl.T
        E = 0.5 * (E + E.T)
        N = IL @ (theta / scale) @ IL.T
        N = 0.5 * (N + N.T)
        try:
            # c E >= N  <=>  c >= the largest eigenvalue of the pencil (N, E), E > 0.
            top = float(scipy.linalg.eigh(N, E, eigvals_only=True)[-1])
        except np.linalg.LinAlgError:
            raise InfeasibleError(
                f"solver: {solver} returned status {status!r}, but its solution is no "
                f"covariance bound for models[{i}] (P - A_cl P A_cl' is not positive definite): "
                "the LMIs are infeasible, no common gain exists (with these poles)") from None
        c = max(c, top * (1.0 + 8 * np.finfo(float).eps))
    if c - 1.0 > CERTIFY_MAX:
        raise InfeasibleError(
            f"solver: {solver} returned status {status!r}, but its solution meets the covariance "
            f"inequalities only after scaling P by {c:.6g}: too inaccurate (the LMIs are "
            "infeasible or nearly so)")
    P = scale * c * Pn
    P = 0.5 * (P + P.T)
    norm_P = float(np.linalg.norm(P, 2))
    slacks = np.empty(len(models))
    radii = np.empty(len(models))
    for i, (m, theta) in enumerate(zip(models, thetas, strict=True)):
        Acl = m.A - L @ m.C
        D = P - Acl @ P @ Acl.T - IL @ theta @ IL.T
        slacks[i] = float(np.linalg.eigvalsh(0.5 * (D + D.T))[0]) / norm_P
        radii[i] = _spectral_radius(Acl)
    return P, c, slacks, radii
