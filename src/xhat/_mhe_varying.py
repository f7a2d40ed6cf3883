"""Moving horizon windows of a time-varying model (see :mod:`xhat.mhe`): each one its own QP.

Sample k of a stream, counted from the estimator's start, uses the model's step k: ``x[k+1] =
A[k] x[k] + B[k] u[k] + w[k]``, ``y[k] = C[k] x[k] + D[k] u[k] + v[k]``, the joint noise of step
k weighed by the (generalized) inverse of its own covariance. No two windows share their normal
equations, so there is no precomputed map and no fast path: every window is assembled from its
own steps' blocks and solved afresh, as a time-invariant window outside the fast path is
(:func:`xhat._mhe_window.solve_window`): the block-tridiagonal solve, the banded KKT system when
a step's noise covariance or the arrival covariance is singular, and with constraints the same
scaled window QP (DAQP while small, the sparse solvers past that). That is O(L n^3) for a window
of L samples, linear in the horizon. The blocks of one step and observation pattern are
computed once and kept while the window holds that step (each step serves up to ``horizon``
windows): memory stays linear in the horizon, not in the model's steps.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from . import _kernels, _memory
from ._mhe_window import _DENSE_CAP, _solve_qp, constraint_layout, window_minimizer
from .batch import _step_weights
from .constraints import Constraints
from .exceptions import ShapeError
from .model import LinearModel

_KEYS = ("Hkk", "Hnn", "Hoff", "Ju_next", "Jy_next", "Ju_k", "Jy_k")


@dataclass(frozen=True, eq=False)
class Steps:
    """Model matrices of a run of steps, as :meth:`xhat.Constraints.rows` and
    :func:`xhat.batch._step_weights` read them: each either constant (2-D) or one per step
    of the run (3-D, a leading axis of its length); of one step, all 2-D."""

    n: int
    p: int
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Qx: np.ndarray
    Ry: np.ndarray
    Sxy: np.ndarray


def steps(model: LinearModel, first: int, count: int | None = None) -> Steps:
    """The matrices of ``model``'s steps ``first .. first + count - 1`` (constants stay 2-D);
    ``count`` None: step ``first`` alone, every matrix 2-D.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> m = xhat.LinearModel(0.9, 1.9, np.linspace(0.1, 0.2, 5).reshape(5, 1, 1), Q=0.1, R=0.1)
    >>> steps(m, 1, 3).C.shape, steps(m, 1, 3).A.shape, float(steps(m, 4).C[0, 0])
    ((3, 1, 1), (1, 1), 0.2)
    """
    def at(M: np.ndarray) -> np.ndarray:
        if M.ndim == 2:
            return M
        return M[first] if count is None else M[first:first + count]

    return Steps(model.n, model.p, *(at(M) for M in (model.A, model.B, model.C, model.D,
                                                     model.Qx, model.Ry, model.Sxy)))


@dataclass(frozen=True, eq=False)
class VaryingProblem:
    """What every window of one estimator of a time-varying model shares: the model, the
    constraints (None, or not empty), their layout (:func:`xhat._mhe_window.constraint_layout`),
    the bytes a dense window QP may take, and the step blocks of the current window, by step
    and observation pattern, oldest first. ``singular`` is False: whether a window carries
    equalities is decided per step (a time-varying noise covariance may be singular at some
    steps only)."""

    model: LinearModel
    n: int
    p: int
    m: int
    constraints: Constraints | None
    state_box: bool
    rows_per_sample: int
    dense_budget: int
    singular: bool = False
    blocks: OrderedDict = field(default_factory=OrderedDict, repr=False)

    def step_blocks(self, k: int, observed: np.ndarray) -> dict[str, np.ndarray]:
        """The normal-equation blocks of step k with outputs ``observed`` (p,) bool, and its
        weight W and equalities E (:func:`xhat.batch._step_weights` of that step)."""
        key = (k, observed.tobytes())
        got = self.blocks.get(key)
        if got is None:
            got = self.blocks[key] = _step_weights(steps(self.model, k), observed)
        return got

    def forget(self, first: int, last: int) -> None:
        """Drop the oldest blocks outside steps ``first .. last`` (the window's): those of
        steps no later window reads, or of an earlier series of the same run, so that what is
        kept stays within the horizon however long the model."""
        blocks = self.blocks
        while blocks and not first <= next(iter(blocks))[0] <= last:
            blocks.popitem(last=False)


def varying_problem(model: LinearModel, constraints: Constraints | None) -> VaryingProblem:
    """The :class:`VaryingProblem` of a time-varying ``model`` and validated ``constraints``;
    the constraints' own shape checks run here, before any sample arrives.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> m = xhat.LinearModel(0.9, 1.9, np.linspace(0.1, 0.2, 5).reshape(5, 1, 1), Q=0.1, R=0.1)
    >>> varying_problem(m, xhat.Constraints(x_min=0.0)).rows_per_sample
    1
    """
    state_box, rows = constraint_layout(steps(model, 0, 1), constraints, model.p, model.m)
    return VaryingProblem(model, model.n, model.p, model.m, constraints, state_box, rows,
                          min(_DENSE_CAP, _memory.available_bytes() // 16))


def check_arrival(model: LinearModel, arrival: str) -> None:
    """Refuse ``arrival="steady"`` for a time-varying model, which has no steady state.

    Examples
    --------
    >>> import xhat
    >>> check_arrival(xhat.tank(), "steady")   # time-invariant: nothing
    """
    if model.time_varying and arrival == "steady":
        raise ShapeError(f"arrival: 'steady' weighs the arrival state by the steady-state "
                         f"(Riccati) covariance, which a time-varying model ({model.steps} steps "
                         "of per-step matrices) does not have; use arrival='kalman' (the "
                         "time-varying filter's covariance) or 'fixed' (P0)")


def past_the_steps(model: LinearModel, t: int) -> ShapeError:
    """The error of sample ``t`` of a stream that ran past a time-varying model's steps."""
    return ShapeError(f"y_k: sample {t} is past the time-varying model's {model.steps} steps "
                      f"(its per-step matrices cover samples 0 .. {model.steps - 1}); this "
                      "estimator cannot take more samples (build one with a longer model)")


def solve_varying_window(w: VaryingProblem, window: np.ndarray, s: int, xbar: np.ndarray,
                         weight: tuple[np.ndarray, np.ndarray], t: int
                         ) -> tuple[np.ndarray, bool]:
    """Assemble and solve the window (L, p + m) of samples ``s .. s + L - 1`` (the model's steps
    of those numbers), its first state weighed by ``weight`` (the arrival's inverse covariance
    and equalities) about ``xbar``: its last state and whether a constraint is active.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> m = xhat.LinearModel(0.9, 1.9, np.linspace(0.1, 0.2, 5).reshape(5, 1, 1), Q=0.1, R=0.1)
    >>> win = np.array([[2.0, 1.0], [2.1, 1.0]])
    >>> est, active = solve_varying_window(varying_problem(m, None), win, 0, np.array([10.0]),
    ...                                    (np.array([[5.0]]), np.empty((0, 1))), 1)
    >>> est.shape, active
    ((1,), False)
    """
    n, p = w.n, w.p
    L = len(window)
    y_w = np.ascontiguousarray(window[:, :p])
    u_w = np.ascontiguousarray(window[:, p:])
    observed = ~np.isnan(y_w)
    w.forget(s, s + L - 1)
    blocks = [w.step_blocks(s + j, observed[j]) for j in range(L)]
    stack = {key: np.ascontiguousarray(np.array([b[key] for b in blocks])) for key in _KEYS}
    Pinv, Ea = weight
    Hd, Hs, rhs = np.empty((L + 1, n, n)), np.empty((L, n, n)), np.empty((L + 1, n))
    _kernels.information_assemble(np.arange(L, dtype=np.int64), stack["Hkk"], stack["Hnn"],
                                  stack["Hoff"], stack["Ju_next"], stack["Jy_next"],
                                  stack["Ju_k"], stack["Jy_k"], np.where(observed, y_w, 0.0),
                                  u_w, Pinv, Pinv @ xbar, Hd, Hs, rhs)
    eqs = _noise_equalities(w.model, s, blocks, observed, y_w, u_w)
    X, eqs = window_minimizer(Hd, Hs, rhs, eqs, Ea, xbar, t, check_finite=True)
    if w.constraints is None:
        return X[-1].copy(), False
    A, lo, hi = w.constraints.rows(steps(w.model, s, L), y_w, u_w)
    AX = A @ X.reshape(-1)
    if np.all(lo <= AX) and np.all(AX <= hi):
        return X[-1].copy(), False  # the unconstrained minimizer is feasible
    return _solve_qp(w, Hd, Hs, rhs, A, lo, hi, eqs, X.size, t)


def _noise_equalities(model: LinearModel, s: int, blocks: list[dict], observed: np.ndarray,
                      y_w: np.ndarray, u_w: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray] | None:
    """The window's rows ``E z_j = 0`` of the steps whose noise covariance is singular, on its
    stacked states: ``Ew x[j+1] - (Ew A + Ev C_o) x[j] = Ew B u[j] - Ev (y_o[j] - D_o u[j])``
    with step ``s + j``'s matrices (:func:`xhat.batch.noise_equalities`, per step); None when
    no step has any."""
    n, L = model.n, len(blocks)
    rows, cols, vals, right = [], [], [], []
    count = 0
    for j, b in enumerate(blocks):
        E = b["E"]
        if not E.shape[0]:
            continue
        o = np.flatnonzero(observed[j])
        at = steps(model, s + j)
        Ew, Ev = E[:, :n], E[:, n:]
        r = count + np.arange(E.shape[0])
        for coef, first in ((-(Ew @ at.A + Ev @ at.C[o]), j * n), (Ew, (j + 1) * n)):
            rr, cc = np.meshgrid(r, first + np.arange(n), indexing="ij")
            rows.append(rr.ravel())
            cols.append(cc.ravel())
            vals.append(coef.ravel())
        right.append(Ew @ at.B @ u_w[j] - Ev @ (y_w[j, o] - at.D[o] @ u_w[j]))
        count += E.shape[0]
    if not count:
        return None
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(count, (L + 1) * n))
    return A, np.concatenate(right)
