"""One observer gain for a polytope of models (lab section 7, past the lab), by linear matrix
inequalities: :func:`robust_gain`.

What a Riccati equation cannot do: one gain for several models at once (the vertices of a
polytope), with a guaranteed bound on the error covariance for every model in the polytope and,
optionally, all estimator poles inside a disk. The single-model design is :func:`xhat.lmi_gain`;
both share the semidefinite machinery of ``xhat._sdp``. Sign convention: the estimator matrix is
``A - L C`` throughout, as in :mod:`xhat.steady`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg

from ._sdp import (
    LMIDesign,
    _as_solver,
    _definite_solution,
    _in_units,
    _psd,
    _refine,
    _solve,
    _spectral_radius,
    _sqrt_factor,
)
from ._validate import describe
from .exceptions import InfeasibleError, ShapeError
from .model import LinearModel
from .riccati import balance, check_detectable
from .varying import refuse_time_varying

__all__ = ["robust_gain"]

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
