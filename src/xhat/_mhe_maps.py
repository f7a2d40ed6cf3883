"""The moving horizon estimator's full window and its precomputed maps (see :mod:`xhat.mhe`).

Once the window is full, gap-free and its arrival weight has stopped changing, every window has
the same normal equations; only the data ``(xbar, y_w, u_w)`` change. Unconstrained, the
estimate is then a fixed linear map of them (:class:`LinearMap`), from block-tridiagonal solves
(one ``n x L (p + m)`` matrix is kept). Constrained, the QP's matrices are fixed and its linear
term, bounds and unconstrained minimizer are affine maps of the data (:class:`QPMap`), with
the Hessian's inverse and the data of the compiled active-set solve precomputed; it is held
densely up to ``_MAP_VARS`` variables. :class:`FullWindow` keeps the newest map, for one
arrival weight, and the window's constraint rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from . import _kernels, _window_qp
from ._mhe_window import _EMPTY3, WindowProblem, dense_ok
from .batch import block_tridiagonal_matrix, prior_equalities
from .exceptions import NumericalError

# The full window's precomputed map and active-set data, up to this many variables: its
# update costs O(Kn (n + q) + r a) (a active rows), far below a sparse solve of the window
_MAP_VARS = 640


@dataclass(frozen=True, eq=False)
class LinearMap:
    """The unconstrained full window: its last state is ``Kx xbar + Kd vec(window data)``."""

    Kx: np.ndarray  # (n, n)
    Kd: np.ndarray  # (n, L (p + m)), data ordered [y_0, u_0, y_1, u_1, ...]


@dataclass(frozen=True, eq=False)
class QPMap:
    """The constrained full window: ``[X; f; lo; hi] = g0 + G [xbar; vec(window data)]``.

    X is the unconstrained minimizer (unscaled), ``f``, ``lo`` and ``hi`` the QP's linear term
    and bounds in the scaled problem ``qp``.
    """

    qp: _window_qp.ScaledQP
    G: np.ndarray
    g0: np.ndarray
    active: _window_qp.ActiveSet  # the compiled active-set solve's data


class FullWindow:
    """The full gap-free window of ``horizon`` samples, and what it reuses: its map for one
    arrival weight (``key``; only the newest is kept) and its constraint rows. Shared by the
    series of one :meth:`~xhat.MovingHorizonEstimator.run`."""

    __slots__ = ("_bounds", "horizon", "key", "map", "problem")

    def __init__(self, problem: WindowProblem, horizon: int) -> None:
        self.problem = problem
        self.horizon = horizon
        self.key: Any = None
        self.map: LinearMap | QPMap | None = None
        self._bounds: tuple | None = None

    def build(self, key: Any, weight: tuple[np.ndarray, np.ndarray], t: int) -> None:
        """The map for the arrival weight ``weight`` (its inverse covariance and equalities),
        known by ``key``; None: a constrained window too large to hold densely."""
        self.map = linear_map(self, *weight, t) if self.problem.constraints is None \
            else qp_map(self, *weight, t)
        self.key = key

    def bounds(self) -> tuple[np.ndarray, ...] | None:
        """The window's constraint rows, dense, with bounds affine in its data d: ``A``,
        ``lo0``, ``hi0``, ``Lo``, ``Hi`` with bounds ``lo0 + Lo d``, ``hi0 + Hi d`` (absent
        ones +-_window_qp.BIG); None when the window is too large to hold densely."""
        if self._bounds is not None:
            return self._bounds or None
        w = self.problem
        model = w.model
        n, p, m, L = w.n, w.p, w.m, self.horizon
        q = L * (p + m)
        eq = L * w.blocks["E"].shape[0]
        if not dense_ok(w, (L + 1) * n, w.rows_per_sample * (L + 1) + eq, q, _MAP_VARS):
            self._bounds = ()
            return None

        def rows_for(vec: np.ndarray):
            win = vec.reshape(L, p + m)
            return w.constraints.rows(model, win[:, :p], win[:, p:])

        A, lo0, hi0 = rows_for(np.zeros(q))
        Lo = np.zeros((len(lo0), q))
        Hi = np.zeros((len(hi0), q))
        for c in range(q):  # column by column: the bounds are affine in the data
            e = np.zeros(q)
            e[c] = 1.0
            _, lo_c, hi_c = rows_for(e)
            np.subtract(lo_c, lo0, out=Lo[:, c], where=np.isfinite(lo0))
            np.subtract(hi_c, hi0, out=Hi[:, c], where=np.isfinite(hi0))
        lo0 = np.where(np.isfinite(lo0), lo0, -_window_qp.BIG)
        hi0 = np.where(np.isfinite(hi0), hi0, _window_qp.BIG)
        self._bounds = (np.ascontiguousarray(A.toarray()), lo0, hi0, Lo, Hi)
        return self._bounds

    def hessian(self, Pinv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The window's block normal equations: diagonal and sub-diagonal."""
        n, L = self.problem.n, self.horizon
        b = self.problem.blocks
        Hd = np.empty((L + 1, n, n))
        Hd[:] = b["Hkk"] + b["Hnn"]
        Hd[0] = b["Hkk"] + Pinv
        Hd[-1] = b["Hnn"]
        return Hd, np.ascontiguousarray(np.broadcast_to(b["Hoff"], (L, n, n)))

    def equalities(self, Ea: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
        """The window's equalities: those of the noise (:meth:`noise_equalities`, if any),
        then the arrival's ``Ea x_s = Ea xbar`` (if any); and, per step, the noise rows'
        ``Be`` (s, p + m)."""
        w = self.problem
        n, L = w.n, self.horizon
        if w.singular:
            Ae, Be = self.noise_equalities()
        else:
            Ae, Be = sp.csr_matrix((0, (L + 1) * n)), np.zeros((0, w.p + w.m))
        if Ea.shape[0]:
            Ae = sp.vstack([Ae, prior_equalities(Ea, np.zeros(n), L + 1)[0]], format="csr")
        return Ae, Be

    def noise_equalities(self) -> tuple[sp.csr_matrix, np.ndarray]:
        """The equalities ``E z_k = 0`` on the window's states, step by step: ``Ae X = Be d``
        with ``Ae`` (L s, (L + 1) n) and, per step, ``Be`` (s, p + m) on that step's data
        ``[y_j, u_j]`` (see :func:`xhat.batch.noise_equalities`)."""
        model = self.problem.model
        n, L = self.problem.n, self.horizon
        E = self.problem.blocks["E"]
        Ew, Ev = E[:, :n], E[:, n:]
        left = -(Ew @ model.A + Ev @ model.C)
        Ae = (sp.kron(sp.eye(L, L + 1), left) + sp.kron(sp.eye(L, L + 1, k=1), Ew)).tocsr()
        return Ae, np.hstack([-Ev, Ew @ model.B + Ev @ model.D])


def _data_steps(b: dict) -> tuple[np.ndarray, np.ndarray]:
    """How sample j's data ``[y_j, u_j]`` enter the normal equations' blocks j and j + 1."""
    return np.hstack([b["Jy_k"], b["Ju_k"]]), np.hstack([b["Jy_next"], b["Ju_next"]])


def linear_map(full: FullWindow, Pinv: np.ndarray, Ea: np.ndarray, t: int) -> LinearMap:
    """``Kx``, ``Kd`` from the last block column of ``H^-1`` (n block-tridiagonal solves):
    O(L n^3) time and O(L n (n + p + m)) memory, no dense window matrix; ``Ea``: the
    arrival's equalities (a singular arrival covariance)."""
    if full.problem.singular or Ea.shape[0]:
        return _linear_map_constrained(full, Pinv, Ea, t)
    n, L = full.problem.n, full.horizon
    K = L + 1
    Hd, Hs = full.hessian(Pinv)
    Z = np.empty((n, K, n))
    for c in range(n):
        rhs = np.zeros((K, n))
        rhs[-1, c] = 1.0
        failed = _kernels.information_solve(Hd.copy(), Hs.copy(), rhs, Z[c], _EMPTY3, False)
        if failed >= 0 or not np.all(np.isfinite(Z[c])):
            raise NumericalError(f"the MHE window Hessian at sample {t} is not positive "
                                 "definite; the model's Q (or the arrival covariance) is "
                                 "too ill-conditioned")
    # the window's last state is Z' (Rx xbar + Rd d), Rx = [Pinv; 0], and sample j's data
    # enter blocks j (step_k) and j + 1 (step_next) of Rd
    step_k, step_next = _data_steps(full.problem.blocks)
    Kd = Z[:, :-1] @ step_k + Z[:, 1:] @ step_next
    return LinearMap(np.ascontiguousarray(Z[:, 0] @ Pinv),
                     np.ascontiguousarray(Kd.reshape(n, -1)))


def _linear_map_constrained(full: FullWindow, Pinv: np.ndarray, Ea: np.ndarray, t: int
                            ) -> LinearMap:
    """:func:`linear_map` with the window's equalities: the last state of the exact
    equality-constrained least-squares solution, ``[X; lam] = KKT^-1 [R v; Be d; Ea
    xbar]``, is read from the last block column of ``KKT^-1`` (n solves of the banded KKT
    system: still O(L) time and memory)."""
    n, L = full.problem.n, full.horizon
    K = L + 1
    Hd, Hs = full.hessian(Pinv)
    Ae, Be = full.equalities(Ea)
    s = Be.shape[0]
    e_last = np.zeros((Ae.shape[1] + Ae.shape[0], n))
    e_last[L * n:K * n] = np.eye(n)
    Z = _window_qp.equality_solve(block_tridiagonal_matrix(Hd, Hs), Ae, e_last, t)
    ZX = Z[:K * n].reshape(K, n, n)  # ZX[k, i, c]: state k, component i; column c
    Zl = Z[K * n:K * n + L * s].reshape(L, s, n)
    Za = Z[K * n + L * s:]  # the arrival's rows, whose right side is Ea xbar
    step_k, step_next = _data_steps(full.problem.blocks)
    Kd = (np.einsum("kic,ij->ckj", ZX[:-1], step_k)
          + np.einsum("kic,ij->ckj", ZX[1:], step_next)
          + np.einsum("kic,ij->ckj", Zl, Be))
    return LinearMap(np.ascontiguousarray(ZX[0].T @ Pinv + Za.T @ Ea),
                     np.ascontiguousarray(Kd.reshape(n, -1)))


def qp_map(full: FullWindow, Pinv: np.ndarray, Ea: np.ndarray, t: int) -> QPMap | None:
    """The constrained full window's dense QP data as affine maps of ``[xbar; d]``."""
    w = full.problem
    n, p, m, L = w.n, w.p, w.m, full.horizon
    q = L * (p + m)
    K = L + 1
    Kn = K * n
    bounds = full.bounds()
    if bounds is None:
        return None
    A, lo0, hi0, Lo, Hi = bounds
    Hd, Hs = full.hessian(Pinv)
    H = _window_qp.dense_hessian(Hd, Hs)
    R = np.zeros((Kn, n + q))  # [Rx, Rd]: H X = R [xbar; d]
    R[:n, :n] = Pinv
    step_k, step_next = _data_steps(w.blocks)
    for j in range(L):
        cols = slice(n + j * (p + m), n + (j + 1) * (p + m))
        R[j * n:(j + 1) * n, cols] = step_k
        R[(j + 1) * n:(j + 2) * n, cols] = step_next
    if not w.singular and not Ea.shape[0]:
        X = _window_qp.dense_solve(H, R, t)
        qp = _window_qp.scaled_qp(H, A, n, w.state_box, t)
        eq_rows = np.zeros((0, n + q))
        # H^-1 from the scaled Hessian (unit diagonal), scaled back by powers of two
        M = _window_qp.dense_solve(qp.H, np.eye(Kn), t) / qp.D[:, None] / qp.D[None, :]
        # each update's unconstrained minimizer by the stage structure, not by X's map
        stage = _window_qp.stage_factor(Hd, Hs, Pinv, step_k, step_next, t)
    else:
        # X: the equality-constrained minimizer; the equalities Ae X = Be [xbar; d] (the
        # noise's on d, the arrival's on xbar) go to DAQP as equality rows, their right
        # side appended to the map's bounds
        Ae, Be1 = full.equalities(Ea)
        Be = np.vstack([np.hstack([np.zeros((L * len(Be1), n)), np.kron(np.eye(L), Be1)]),
                        np.hstack([Ea, np.zeros((len(Ea), q))])])
        e = Be.shape[0]
        # with the identity beside the data: M, the inverse on the equalities' null space
        Z = _window_qp.equality_solve(sp.csc_matrix(H), Ae,
                                      np.vstack([np.hstack([R, np.eye(Kn)]),
                                                 np.hstack([Be, np.zeros((e, Kn))])]), t)
        X, M = Z[:Kn, :n + q], Z[:Kn, n + q:]
        M = 0.5 * (M + M.T)
        stage = None  # the equalities' minimizer by its dense map
        qp = _window_qp.scaled_qp(H, np.vstack([A, Ae.toarray()]), n, w.state_box, t, eq=e)
        eq_rows = Be * qp.scale[len(lo0):, None]
    slo, shi = qp.bounds(lo0, hi0)
    pad = np.zeros((len(lo0), n))
    r = len(lo0)
    G = np.vstack([X, -R / qp.D[:, None], np.hstack([pad, Lo * qp.scale[:r, None]]),
                   np.hstack([pad, Hi * qp.scale[:r, None]]), eq_rows])
    g0 = np.concatenate([np.zeros(2 * Kn), slo, shi, np.zeros(len(eq_rows))])
    G = np.ascontiguousarray(G)
    src = _window_qp.row_shift(w.constraints, n, p, L + 1, r)
    return QPMap(qp, G, g0, _window_qp.active_set(qp, M, G, g0, n, src, stage))


def map_estimate(wm: QPMap, buf: np.ndarray, solve: bool, t: int, n: int
                 ) -> tuple[np.ndarray, bool]:
    """The estimate from the QP data a map put in ``buf``: the unconstrained window's last
    state when it is feasible (then it is the constrained minimizer too), else the QP's."""
    qp = wm.qp
    Kn = len(qp.D)
    if not solve:
        return buf[Kn - n:Kn].copy(), False
    r = len(qp.scale) - qp.eq
    lo, hi = buf[2 * Kn:2 * Kn + r], buf[2 * Kn + r:2 * Kn + 2 * r]
    if qp.eq:
        lo = np.concatenate([lo, buf[2 * Kn + 2 * r:]])
        hi = np.concatenate([hi, buf[2 * Kn + 2 * r:]])
    return _window_qp.solve_dense(qp, buf[Kn:2 * Kn], lo, hi, t, n)
