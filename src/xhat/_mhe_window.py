"""One window of the moving horizon estimator, assembled and solved afresh (see :mod:`xhat.mhe`).

A window of L samples is the full-information problem over them, its first state weighed by the
arrival cost: block normal equations (L + 1 diagonal blocks of n x n), solved in O(L n^3) by the
block-tridiagonal solve, or, with equalities (a singular noise or arrival covariance), as the
banded KKT system by a sparse LU. With constraints, the unconstrained minimizer is the answer
when it meets them; else the window QP goes, scaled, to DAQP while it is small (up to
``_DENSE_VARS`` variables) and to the sparse solvers past that (:mod:`xhat._window_qp`).

The windows that grow from the first sample, hold a missing measurement or have an arrival
weight that still moves come here; the full, gap-free ones with a fixed weight go through a
precomputed map (:mod:`xhat._mhe_maps`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse as sp

from . import _kernels, _memory, _window_qp
from ._units import power_of_two
from .batch import (
    InformationForm,
    _weights,
    block_tridiagonal_matrix,
    information_form,
    noise_equalities,
    prior_equalities,
)
from .constraints import Constraints
from .exceptions import NumericalError
from .model import LinearModel

if TYPE_CHECKING:
    from ._mhe_maps import FullWindow

# Dense window QPs (DAQP, a precomputed map) up to this many variables and bytes; past that an
# active-set step costs more than a sparse solve of the whole window (OSQP, polished)
_DENSE_VARS = 200
_DENSE_CAP = 64 * 2**20
_EMPTY3 = np.empty((0, 0, 0))


@dataclass(frozen=True, eq=False)
class WindowProblem:
    """What every window of one estimator shares: the model, its step blocks, the constraints.

    ``blocks`` are the normal-equation blocks of a fully observed step
    (:func:`xhat.batch._weights`), ``stack`` the same with a leading axis of one for the
    compiled assembly. ``singular``: the joint noise covariance is singular (noise through G,
    q < n), so that every window carries the equalities ``E z_k = 0`` that keep its noise in
    its own space. ``rows_per_sample``: the constraint rows of one sample; ``dense_budget``:
    the bytes a dense window QP may take.
    """

    model: LinearModel
    n: int
    p: int
    m: int
    blocks: dict
    stack: dict
    singular: bool
    constraints: Constraints | None
    state_box: bool
    rows_per_sample: int
    dense_budget: int


def window_problem(model: LinearModel, constraints: Constraints | None) -> WindowProblem:
    """The :class:`WindowProblem` of ``model`` and validated ``constraints`` (None, or not
    empty), whose own shape checks run here, once for all, before any sample arrives.

    Examples
    --------
    >>> import xhat
    >>> w = window_problem(xhat.tank(), xhat.Constraints(x_min=0.0))
    >>> w.rows_per_sample, w.singular
    (1, False)
    """
    n, p, m = model.n, model.p, model.m
    blocks = _weights(model, np.ones(p, bool))
    # decided once, here, so that a definite model's hot paths do no new work
    singular = bool(blocks["E"].shape[0])
    stack = {k: np.ascontiguousarray(v[None]) for k, v in blocks.items() if k != "E"}
    state_box, rows_per_sample = constraint_layout(model, constraints, p, m)
    return WindowProblem(model, n, p, m, blocks, stack, singular, constraints, state_box,
                         rows_per_sample, min(_DENSE_CAP, _memory.available_bytes() // 16))


def constraint_layout(model: Any, constraints: Constraints | None, p: int, m: int
                      ) -> tuple[bool, int]:
    """Whether ``constraints`` box the states, and their rows per sample; their shape checks
    run here, on one sample of ``model`` (a model, or one step's matrices of a time-varying
    one, :func:`xhat._mhe_varying.steps`).

    Examples
    --------
    >>> import xhat
    >>> constraint_layout(xhat.tank(), xhat.Constraints(x_min=0.0, v_max=1.0), 1, 1)
    (True, 2)
    """
    c = constraints
    if c is None:
        return False, 0
    n = model.n
    c.rows(model, np.zeros((1, p)), np.zeros((1, m)))
    state_box = c.x_min is not None or c.x_max is not None
    rows_per_sample = (n * state_box
                       + n * (c.w_min is not None or c.w_max is not None)
                       + p * (c.v_min is not None or c.v_max is not None)
                       + (0 if c.G is None else c.G.shape[0]))
    return state_box, rows_per_sample


def dense_bytes(Kn: int, r: int, q: int, n: int) -> int:
    """Bytes of a dense window QP with ``Kn`` variables and ``r`` rows and its precomputed
    map: the Hessian, its scaled copy and inverse, the rows three times, the map ``G``,
    ``[Rx, Rd]``, the active-set solve's ``S = A M A'`` and ``T``."""
    return 8 * (3 * Kn * Kn + 3 * r * Kn + (3 * Kn + 2 * r) * (n + q) + 2 * r * q
                + r * r + r * n)


def dense_ok(w: WindowProblem, Kn: int, r: int, q: int, most: int | None = None) -> bool:
    """Whether a window QP of Kn variables, r rows and q data is solved densely (the
    full window's map: held densely, up to ``most`` variables)."""
    most = _DENSE_VARS if most is None else most
    return Kn <= most and dense_bytes(Kn, r, q, w.n) <= w.dense_budget


def window_minimizer(Hd: np.ndarray, Hs: np.ndarray, rhs: np.ndarray, eqs: Any,
                     Ea: np.ndarray, xbar: np.ndarray, t: int,
                     check_finite: bool = False) -> tuple[np.ndarray, Any]:
    """The unconstrained minimizer (L+1, n) of a window's normal equations (block-tridiagonal
    ``Hd``, ``Hs``, right side ``rhs``), on the noise equalities ``eqs`` (or None) and, for a
    singular arrival covariance (``Ea`` rows), ``x_s - xbar`` in its range; with the
    equalities it kept (the constrained window keeps them too). ``t`` names the sample in
    errors; ``check_finite`` also refuses a solve that overflowed."""
    L = rhs.shape[0] - 1
    if Ea.shape[0]:  # a singular arrival covariance: x_s - xbar stays in its range
        rows, right = prior_equalities(Ea, xbar, L + 1)
        eqs = (rows, right) if eqs is None else (
            sp.vstack([eqs[0], rows], format="csr"), np.concatenate([eqs[1], right]))
    if eqs is None:
        X = np.empty_like(rhs)
        failed = _kernels.information_solve(Hd.copy(), Hs.copy(), rhs, X, _EMPTY3, False)
        if failed >= 0 or (check_finite and not np.all(np.isfinite(X))):
            raise NumericalError(f"the MHE window Hessian at sample {t} is not positive "
                                 "definite; the model's Q (or the arrival covariance) is "
                                 "too ill-conditioned")
        return X, eqs
    # the exact minimizer on the equalities
    Z = _window_qp.equality_solve(block_tridiagonal_matrix(Hd, Hs), eqs[0],
                                  np.concatenate([rhs.reshape(-1), eqs[1]]), t)
    return Z[:rhs.size].reshape(rhs.shape), eqs


def solve_window(w: WindowProblem, window: np.ndarray, xbar: np.ndarray,
                 weight: tuple[np.ndarray, np.ndarray], t: int, missing: bool,
                 full: FullWindow) -> tuple[np.ndarray, bool]:
    """Assemble and solve one window (L, p + m) from scratch, in block-tridiagonal form: its
    last state and whether a constraint is active. ``weight``: the arrival weight and its
    equalities (:meth:`xhat._arrival_cost.ArrivalCost.weight`); ``missing``: whether the
    window holds a missing measurement; ``full``: the full window, whose constraint rows a
    full gap-free one reuses."""
    model = w.model
    n, p = w.n, w.p
    L = len(window)
    y_w = np.ascontiguousarray(window[:, :p])
    u_w = np.ascontiguousarray(window[:, p:])
    Pinv, Ea = weight
    eqs = None
    if w.singular:
        form = information_form(model, y_w, u_w, xbar, Pinv)
        Hd, Hs, rhs = form.Hd, form.Hs, form.rhs
        eqs = _noise_equalities(model, form, y_w, u_w)
    elif missing:
        form = information_form(model, y_w, u_w, xbar, Pinv)
        Hd, Hs, rhs = form.Hd, form.Hs, form.rhs
    else:
        st = w.stack
        Hd, Hs, rhs = np.empty((L + 1, n, n)), np.empty((L, n, n)), np.empty((L + 1, n))
        _kernels.information_assemble(np.zeros(L, dtype=np.int64), st["Hkk"], st["Hnn"],
                                      st["Hoff"], st["Ju_next"], st["Jy_next"], st["Ju_k"],
                                      st["Jy_k"], y_w, u_w, Pinv, Pinv @ xbar, Hd, Hs, rhs)
    X, eqs = window_minimizer(Hd, Hs, rhs, eqs, Ea, xbar, t)
    if w.constraints is None:
        return X[-1].copy(), False
    bounds = None if missing or L < full.horizon else full.bounds()
    if bounds is None:
        A, lo, hi = w.constraints.rows(model, y_w, u_w)
        AX = A @ X.reshape(-1)
    else:
        A, lo0, hi0, Lo, Hi = bounds
        d = window.reshape(-1)
        lo, hi = lo0 + Lo @ d, hi0 + Hi @ d
        AX = A @ X.reshape(-1)
    if np.all(lo <= AX) and np.all(AX <= hi):
        return X[-1].copy(), False  # the unconstrained minimizer is feasible
    return _solve_qp(w, Hd, Hs, rhs, A, lo, hi, eqs, X.size, t)


def _solve_qp(w: WindowProblem, Hd: np.ndarray, Hs: np.ndarray, rhs: np.ndarray, A: Any,
              lo: np.ndarray, hi: np.ndarray, eqs: tuple | None, Kn: int, t: int
              ) -> tuple[np.ndarray, bool]:
    """The window QP whose unconstrained minimizer is infeasible: normal equations ``Hd``,
    ``Hs``, ``rhs``, rows ``lo <= A X <= hi`` and the equalities ``eqs``; dense while small."""
    n = w.n
    lo = np.where(lo > -_window_qp.BIG, lo, -_window_qp.BIG)
    hi = np.where(hi < _window_qp.BIG, hi, _window_qp.BIG)
    eq = 0
    if eqs is not None:  # the equalities join the rows, last, with lo == hi
        eq = len(eqs[1])
        A = sp.vstack([sp.csr_matrix(A), eqs[0]], format="csr")
        lo, hi = np.concatenate([lo, eqs[1]]), np.concatenate([hi, eqs[1]])
    if dense_ok(w, Kn, len(lo), 0):
        A = A if isinstance(A, np.ndarray) else A.toarray()
        qp = _window_qp.scaled_qp(_window_qp.dense_hessian(Hd, Hs), A, n, w.state_box, t,
                                  eq=eq)
        slo, shi = qp.bounds(lo, hi)
        return _window_qp.solve_dense(qp, -rhs.reshape(-1) / qp.D, slo, shi, t, n)
    # too large for a dense active-set solver: the same scaled problem, sparse
    H = block_tridiagonal_matrix(Hd, Hs)
    D = _window_qp.scaling(H.diagonal(), t)
    Dinv = sp.diags(1.0 / D)
    AD = (sp.csr_matrix(A) @ Dinv).tocsr()
    scale = 1.0 / power_of_two(np.sqrt(np.asarray(AD.multiply(AD).sum(axis=1))
                                        .reshape(-1)))
    slo = np.where(lo > -_window_qp.BIG, lo * scale, -_window_qp.BIG)
    shi = np.where(hi < _window_qp.BIG, hi * scale, _window_qp.BIG)
    z = _window_qp.solve_sparse((Dinv @ H @ Dinv).tocsc(), -rhs.reshape(-1) / D,
                                (sp.diags(scale) @ AD).tocsr(), slo, shi, t, None)
    _window_qp.within_stand_ins(z, t)
    last = z[-n:] / D[-n:]
    if w.state_box:  # the solver meets bounds to its tolerance; projecting is exact
        np.clip(last, lo[Kn - n:Kn], hi[Kn - n:Kn], out=last)
    return last, True


def _noise_equalities(model: LinearModel, form: InformationForm, y_w: np.ndarray,
                      u_w: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray] | None:
    """A window's equalities ``Ae X = be`` (every step's noise in the range of its
    covariance); None when none of its observation patterns has any."""
    if not any(_weights(model, obs)["E"].shape[0] for obs in form.observed):
        return None
    return noise_equalities(model, form, y_w, u_w)
