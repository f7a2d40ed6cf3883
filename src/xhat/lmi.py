"""Gain design by linear matrix inequalities (lab section 7): the lab's LMI.

:func:`lmi_gain` is the lab's LMI, the LQR problem of the dual system ``(A', C')`` written as an
LMI in ``Y = P^-1``. Its minimizer is the steady-state Kalman gain; the interior-point answer is
then polished by Newton (Kleinman-Hewer) iterations on the filter Riccati equation, so that the
gain is exact to machine precision rather than to the square root of the solver's tolerance.

What a Riccati equation cannot do, one gain for several models at once with a guaranteed
error-covariance bound, is :func:`xhat.robust.robust_gain`, importable from here too; both are
semidefinite programs solved through cvxpy by ``xhat._sdp``, and both return an
:class:`LMIDesign`.

Sign convention: the estimator matrix is ``A - L C`` throughout, as in :mod:`xhat.steady`.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from ._sdp import RANK_RTOL as RANK_RTOL
from ._sdp import (
    LMIDesign,
    _as_solver,
    _definite_solution,
    _psd,
    _refine,
    _solve,
    _spectral_radius,
    _sqrt_factor,
)
from ._validate import check_model
from .model import LinearModel
from .riccati import UNIT_CIRCLE_TOL, balance, check_detectable, rescale

# One gain for a polytope of models, and its tolerances, are xhat.robust; imported "as"
# themselves so that they stay importable from here.
from .robust import CERTIFY_MAX as CERTIFY_MAX
from .robust import RADIUS_RTOL as RADIUS_RTOL
from .robust import ROBUST_MARGIN as ROBUST_MARGIN
from .robust import robust_gain
from .varying import refuse_time_varying

__all__ = ["LMIDesign", "lmi_gain", "robust_gain"]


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

