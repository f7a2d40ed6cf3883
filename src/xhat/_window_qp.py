"""The window QP of the moving horizon estimator: scaled, then solved by DAQP, OSQP and
Clarabel in turn.

Every window QP is solved in scaled variables (the Hessian about unit-diagonal, every constraint
row of about unit norm, by powers of two so that scaling is exact), so that the solvers'
tolerances mean the same in any units. A QP that DAQP (dense, dual active set: the small windows
of a streaming estimator) does not solve goes to OSQP (polished to its exact active-set solution)
and then Clarabel before anything is reported: an infeasible window raises
:class:`~xhat.InfeasibleError`, and only a feasible one that every solver fails on a
:class:`~xhat.SolverError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import _filter_kernels
from ._units import power_of_two
from .exceptions import InfeasibleError, NumericalError, SolverError

BIG = 1e30  # DAQP's stand-in for an absent bound
PRIMAL_TOL = 1e-9  # DAQP's feasibility tolerance, in the scaled variables (standard deviations)
QP_TOL = 1e-10  # Clarabel's and OSQP's tolerances, also in the scaled variables
ACTIVE = np.ones(1)  # multipliers that say "a constraint is active"
EQUALITY = 5  # DAQP's sense of an equality row: active (1) and immutable (4)
_daqp = None  # imported on the first constrained solve


@dataclass(frozen=True, eq=False)
class ScaledQP:
    """``min 1/2 z'Hz + f'z  s.t.  lo <= A z <= hi`` in the scaled variables ``z = D X``.

    ``D ~ sqrt(diag H)`` makes the Hessian's diagonal about one and every constraint row is
    scaled to about unit norm (the state box to the identity, which DAQP takes as simple
    bounds), so DAQP's absolute tolerances mean the same whatever the units of the states. The
    scales are powers of two: scaling is exact, and a bound met in ``z`` is met in ``X``.
    The last ``eq`` rows are equalities (``lo == hi``: a singular noise covariance confines
    each step's noise to its range); they are not part of the feasibility test ``rows``.
    """

    H: np.ndarray        # (Kn, Kn), diagonal in [1/4, 1)
    D: np.ndarray        # (Kn,)
    scale: np.ndarray    # (r + eq,) row scales: scaled bounds are scale * bounds
    rows: np.ndarray     # (r, Kn) scale * A of the inequalities, in the unscaled X
    rest: np.ndarray     # the rows past the state box, equalities last, in z (DAQP's A)
    sense: np.ndarray    # (r + eq,) int32: zeros, then EQUALITY
    box: bool            # the first Kn rows are the state box
    inv_last: np.ndarray  # (n,) 1 / D of the last state
    eq: int = 0          # equality rows at the end

    def bounds(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Original bounds (absent: +-inf or +-BIG) of the first ``len(lo)`` rows, scaled."""
        scale = self.scale[:len(lo)]
        return (np.where(lo > -BIG, lo * scale, -BIG), np.where(hi < BIG, hi * scale, BIG))

    def sparse_rows(self) -> sp.csr_matrix:
        """All rows in the scaled variables, for the sparse fallback solvers."""
        Kn = len(self.D)
        rest = sp.csr_matrix(self.rest)
        return sp.vstack([sp.identity(Kn, format="csr"), rest], format="csr") if self.box \
            else rest


def scaling(H_diag: np.ndarray, sample: int) -> np.ndarray:
    """The variables' scales ``D ~ sqrt(diag H)`` of a window QP, powers of two."""
    if not np.all(H_diag > 0.0) or not np.all(np.isfinite(H_diag)):
        raise NumericalError(f"the MHE window Hessian at sample {sample} is not positive "
                             "definite; the model's Q (or the arrival covariance) is too "
                             "ill-conditioned")
    return power_of_two(np.sqrt(H_diag))


def scaled_qp(H: np.ndarray, A: np.ndarray, n: int, box: bool, sample: int,
              eq: int = 0) -> ScaledQP:
    """Scale a dense window QP ``H``, rows ``A`` whose last ``eq`` are equalities (see
    :class:`ScaledQP`)."""
    D = scaling(np.diag(H), sample)
    Hs = H / D[:, None] / D[None, :]
    AD = A / D[None, :]
    scale = 1.0 / power_of_two(np.sqrt(np.einsum("ij,ij->i", AD, AD)))
    Kn = len(D)
    if box:
        scale[:Kn] = D  # z = D x: the box rows stay the identity
    r = len(A) - eq
    rows = np.ascontiguousarray(A[:r] * scale[:r, None])
    rest = np.ascontiguousarray((AD * scale[:, None])[Kn:] if box else AD * scale[:, None])
    sense = np.zeros(len(A), dtype=np.int32)
    sense[r:] = EQUALITY
    return ScaledQP(np.ascontiguousarray(Hs), D, scale, rows, rest, sense, box,
                    1.0 / D[Kn - n:], eq)

def daqp_solve(H: np.ndarray, f: np.ndarray, A: np.ndarray, hi: np.ndarray, lo: np.ndarray,
                sense: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
    """DAQP on ``min 1/2 z'Hz + f'z, lo <= [z; A z] <= hi``: ``(z, exit flag, multipliers)``."""
    global _daqp
    if _daqp is None:
        import daqp

        _daqp = daqp
    x, _, flag, info = _daqp.solve(H, f, A, hi, lo, sense, primal_tol=PRIMAL_TOL)
    return x, flag, info["lam"]


DAQP_FLAGS = {-1: "primal infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit",
               -5: "nonconvex", -6: "initial working set overdetermined"}


def clarabel_solve(H: sp.spmatrix, f: np.ndarray, A: sp.csr_matrix, lo: np.ndarray,
                    hi: np.ndarray) -> tuple[np.ndarray | None, str]:
    """Clarabel on the same problem (|bound| >= BIG absent): ``(z or None, verdict)`` with
    verdict "solved", "infeasible" or the solver's status."""
    try:
        import clarabel

        # equalities (lo == hi) as a zero cone: as two inequalities they leave no interior
        same = lo == hi
        up, dn = (hi < BIG) & ~same, (lo > -BIG) & ~same
        Ac = sp.vstack([A[same], A[up], -A[dn]], format="csc")
        b = np.concatenate([hi[same], hi[up], -lo[dn]])
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = QP_TOL
        cones = [clarabel.ZeroConeT(int(same.sum()))] if same.any() else []
        if Ac.shape[0] > same.sum():
            cones.append(clarabel.NonnegativeConeT(Ac.shape[0] - int(same.sum())))
        sol = clarabel.DefaultSolver(sp.triu(H, format="csc"), np.asarray(f, dtype=float), Ac,
                                     b, cones, settings).solve()
        status = str(sol.status)
    except Exception as exc:  # a breakdown inside the solver is reported, not raised
        return None, f"an error ({type(exc).__name__}: {exc})"
    if status in ("Solved", "AlmostSolved"):
        return np.asarray(sol.x), "solved"
    if status in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
        return None, "infeasible"
    return None, status


def osqp_solve(H: sp.spmatrix, f: np.ndarray, A: sp.csr_matrix, lo: np.ndarray,
                hi: np.ndarray) -> tuple[np.ndarray | None, str]:
    """OSQP (ADMM, polished) on the same problem: ``(z or None, verdict)``."""
    try:
        import osqp

        solver = osqp.OSQP()
        solver.setup(sp.triu(H, format="csc"), np.asarray(f, dtype=float), A.tocsc(),
                     np.where(lo > -BIG, lo, -np.inf), np.where(hi < BIG, hi, np.inf),
                     verbose=False, eps_abs=QP_TOL, eps_rel=QP_TOL, polishing=True,
                     max_iter=100000)
        res = solver.solve(raise_error=False)  # a failure is a status, read below
        status = str(res.info.status)
    except Exception as exc:  # a breakdown inside the solver is reported, not raised
        return None, f"an error ({type(exc).__name__}: {exc})"
    if status == "solved":
        return np.asarray(res.x), "solved"
    if "primal infeasible" in status:
        return None, "infeasible"
    return None, status

def dense_hessian(Hd: np.ndarray, Hs: np.ndarray) -> np.ndarray:
    """The dense symmetric matrix with diagonal blocks ``Hd`` and sub-diagonal blocks ``Hs``."""
    K, n, _ = Hd.shape
    H = np.zeros((K, n, K, n))
    k = np.arange(K)
    H[k, :, k, :] = Hd
    H[k[1:], :, k[:-1], :] = Hs
    H[k[:-1], :, k[1:], :] = Hs.transpose(0, 2, 1)
    return H.reshape(K * n, K * n)

def solve_dense(qp: ScaledQP, f: np.ndarray, lo: np.ndarray, hi: np.ndarray, t: int,
                n: int) -> tuple[np.ndarray, bool]:
    """A scaled dense window QP by DAQP, by the sparse solvers if DAQP fails: the window's
    last state and whether a constraint (not an equality) is active."""
    z, flag, lam = daqp_solve(qp.H, f, qp.rest, hi, lo, qp.sense)
    if flag < 1:
        reason = DAQP_FLAGS.get(flag, f"exit flag {flag}")
        z = solve_sparse(sp.csc_matrix(qp.H), f, qp.sparse_rows(), lo, hi, t, reason)
        lam = ACTIVE
    elif qp.eq:
        lam = lam[:len(lam) - qp.eq]  # an equality's multiplier says nothing about bounds
    within_stand_ins(z, t)
    # the solvers meet bounds to their tolerance; on the state box, projecting is exact
    last = np.empty(n)
    active = _filter_kernels.qp_finish(z, lam, lo, hi, qp.box, last)
    last *= qp.inv_last  # powers of two: exact
    return last, bool(active)


def within_stand_ins(z: np.ndarray, t: int) -> None:
    """Refuse a window solution that reached the stand-in ``BIG`` for an absent bound (its
    variables are in standard deviations, so only data far beyond the model's scale get
    there): the stand-in would have bound it, and the estimate would be wrong."""
    if not np.all(np.abs(z) < 0.5 * BIG):
        raise NumericalError(f"the MHE window at sample {t}: an estimate reached {BIG:g} "
                             "standard deviations, where the solvers' stand-in for an absent "
                             "bound lies; the data are too large for this model (rescale the "
                             "units)")


def solve_sparse(H: sp.spmatrix, f: np.ndarray, A: sp.csr_matrix, lo: np.ndarray,
                 hi: np.ndarray, t: int, first: str | None) -> np.ndarray:
    """A scaled window QP by OSQP (polished: the exact minimizer of its active set), then
    by Clarabel, after DAQP failed (``first``: how) or instead of it. Raises
    InfeasibleError when a solver finds it infeasible and none solves it, else
    SolverError."""
    reports = [] if first is None else [f"DAQP: {first}"]
    infeasible = first == "primal infeasible"
    for name, solve in (("OSQP", osqp_solve), ("Clarabel", clarabel_solve)):
        z, verdict = solve(H, f, A, lo, hi)
        if verdict == "solved" and np.all(np.isfinite(z)):
            return z
        reports.append(f"{name}: {verdict}")
        infeasible = infeasible or verdict == "infeasible"
    if infeasible:
        raise InfeasibleError(f"constraints: the MHE window at sample {t} is infeasible: no "
                              "trajectory of the window meets the constraints with this "
                              f"sample ({'; '.join(reports)}); the estimator is unchanged, "
                              "so the sample can be skipped or corrected")
    raise SolverError(f"constraints: the MHE window QP at sample {t} was not solved "
                      f"({'; '.join(reports)})")

def dense_solve(H: np.ndarray, rhs: np.ndarray, sample: int) -> np.ndarray:
    """``H^-1 rhs`` for a dense window Hessian, or a NumericalError naming the sample."""
    try:
        out = np.linalg.solve(H, rhs)
    except np.linalg.LinAlgError:
        out = None
    if out is None or not np.all(np.isfinite(out)):
        raise NumericalError(f"the MHE window Hessian at sample {sample} is singular; the "
                             "model's Q (or the arrival covariance) is too ill-conditioned")
    return out


def equality_solve(H: sp.spmatrix, Ae: sp.spmatrix, b: np.ndarray, sample: int) -> np.ndarray:
    """The solution of the KKT system ``[[H, Ae'], [Ae, 0]] [X; lam] = b`` (b (Kn + e,) or
    (Kn + e, k)): the minimizer of ``X'HX - 2 b_X'X`` subject to ``Ae X = b_e``, exactly.

    Solved sparse (the window's KKT matrix is banded), in scaled variables (``H``'s diagonal
    about one, every row of ``Ae`` about unit norm, powers of two: exact), with one step of
    iterative refinement; a singular or non-finite system is a NumericalError naming the
    sample.
    """
    from scipy.sparse.linalg import splu

    Kn = H.shape[0]
    D = scaling(H.diagonal(), sample)
    Dinv = sp.diags(1.0 / D)
    AD = (sp.csr_matrix(Ae) @ Dinv).tocsr()
    norms = np.sqrt(np.asarray(AD.multiply(AD).sum(axis=1)).reshape(-1))
    if not np.all(norms > 0.0):
        raise NumericalError(f"the MHE window at sample {sample}: an equality on the noise "
                             "has no coefficients; the model's noise covariance is degenerate")
    S = 1.0 / power_of_two(norms)
    T = np.concatenate([1.0 / D, S])  # KKT = T^-1 K_s T^-1 with K_s the scaled system
    As = (sp.diags(S) @ AD).tocsr()
    Ks = sp.bmat([[Dinv @ H @ Dinv, As.T], [As, None]], format="csc")
    rhs = (b.T * T).T
    try:
        with np.errstate(all="ignore"):
            lu = splu(Ks)
            z = lu.solve(rhs)
            z += lu.solve(rhs - Ks @ z)  # one refinement step: round-off of the pivoting
    except RuntimeError:  # scipy's "Factor is exactly singular"
        z = None
    if z is None or not np.all(np.isfinite(z)):
        raise NumericalError(f"the MHE window at sample {sample}: its equality-constrained "
                             "normal equations are singular; the model's Q (or the arrival "
                             f"covariance) is too ill-conditioned (window of {Kn} unknowns)")
    return (z.T * T).T


@dataclass(frozen=True, eq=False)
class ActiveSet:
    """A full window's precomputed data for the compiled active-set solve
    (:func:`xhat._mhe_kernels.active_window`): the unconstrained minimizer's map (``stage``,
    the block Cholesky factor of a definite window's Hessian, linear in the horizon; else the
    dense ``GxT``), the scaled rows and bounds, ``S = A M A'`` and ``T = A M`` on the last
    state, with ``M`` the inverse of the window Hessian (on the equalities' null space), and
    the row shift from one window to the next (``src``, -1 where a row has no predecessor)."""

    GxT: np.ndarray    # (n + q, Kn) the unconstrained minimizer's map, transposed (or empty)
    stage: tuple       # (Li, W, Pinv, Sk, Sn), see _mhe_kernels._stage_minimizer (or empty)
    rest: tuple        # the rows past the box, scaled, in X: CSR (pointers, columns, values)
    box: bool
    D: np.ndarray      # (Kn,)
    slo0: np.ndarray   # (r,) scaled bounds without the data
    shi0: np.ndarray
    dep: np.ndarray    # (k,) int64: the rows whose bounds depend on the data
    sLo: np.ndarray    # (k, q)
    sHi: np.ndarray
    S: np.ndarray      # (r, r)
    T: np.ndarray      # (r, n)
    src: np.ndarray    # (r,) int64
    args: tuple = ()   # the kernel's arguments, in its order

    def __post_init__(self) -> None:
        object.__setattr__(self, "args", (
            self.GxT, self.stage, self.rest, self.box, self.D, self.slo0, self.shi0, self.dep,
            self.sLo, self.sHi, self.S, self.T, self.src))


def stage_factor(Hd: np.ndarray, Hs: np.ndarray, Pinv: np.ndarray, step_k: np.ndarray,
                 step_next: np.ndarray, sample: int) -> tuple:
    """The block Cholesky factor ``H = L L'`` of a block-tridiagonal window Hessian (diagonal
    blocks ``Hd`` (K, n, n), sub-diagonal ``Hs`` (K - 1, n, n)) as the kernel's ``stage``:
    the inverses of the diagonal factors, the sub-diagonal factors, and the data's blocks."""
    K, n, _ = Hd.shape
    Li = np.empty((K, n, n))
    W = np.empty((max(K - 1, 0), n, n))
    Dk = Hd[0]
    try:
        for k in range(K):
            Lk = np.linalg.cholesky(Dk)
            Li[k] = np.linalg.inv(Lk)
            if k < K - 1:
                W[k] = Hs[k] @ Li[k].T
                Dk = Hd[k + 1] - W[k] @ W[k].T
    except np.linalg.LinAlgError:
        raise NumericalError(f"the MHE window Hessian at sample {sample} is not positive "
                             "definite; the model's Q (or the arrival covariance) is too "
                             "ill-conditioned") from None
    return (Li.reshape(K, n * n), W.reshape(-1, n * n), np.ascontiguousarray(Pinv),
            np.ascontiguousarray(step_k), np.ascontiguousarray(step_next))


def active_set(qp: ScaledQP, M: np.ndarray, G: np.ndarray, g0: np.ndarray, n: int,
               src: np.ndarray, stage: tuple | None = None) -> ActiveSet:
    """The :class:`ActiveSet` of a full window from its scaled QP ``qp``, the inverse ``M``
    (Kn, Kn) of its Hessian in the unscaled X, the affine map ``g0 + G [xbar; d]`` of
    ``_QPMap`` (the unconstrained minimizer first, the scaled bounds after the linear term)
    and, for a definite window, its ``stage`` factor (:func:`stage_factor`)."""
    Kn = len(qp.D)
    r = len(qp.scale) - qp.eq
    rows = qp.rows
    AM = rows @ M
    S = AM @ rows.T
    S = 0.5 * (S + S.T)  # symmetric to the last bit, as its Cholesky factor assumes
    lo_rows, hi_rows = G[2 * Kn:2 * Kn + r, n:], G[2 * Kn + r:2 * Kn + 2 * r, n:]
    dep = np.flatnonzero(np.any(lo_rows != 0.0, axis=1) | np.any(hi_rows != 0.0, axis=1))
    rest = sp.csr_matrix(rows[Kn:] if qp.box else rows)
    empty = np.zeros((0, 0))
    if stage is None:
        GxT, stage = np.ascontiguousarray(G[:Kn].T), (empty, empty, empty, empty, empty)
    else:
        GxT = np.zeros((0, Kn))
    return ActiveSet(GxT, stage, (rest.indptr.astype(np.int64), rest.indices.astype(np.int64),
                                  rest.data.astype(float)), qp.box,
                     np.ascontiguousarray(qp.D), g0[2 * Kn:2 * Kn + r].copy(),
                     g0[2 * Kn + r:2 * Kn + 2 * r].copy(), dep.astype(np.int64),
                     np.ascontiguousarray(lo_rows[dep]), np.ascontiguousarray(hi_rows[dep]),
                     np.ascontiguousarray(S), np.ascontiguousarray(AM[:, Kn - n:]),
                     np.ascontiguousarray(src, dtype=np.int64))


def row_shift(constraints, n: int, p: int, K: int, r: int) -> np.ndarray:
    """For each of the ``r`` constraint rows of a full window of K states, the row of the
    window before that constrains the same thing one sample later (-1: none): the blocks of
    :meth:`xhat.Constraints.rows` (box, w, v, G) hold one group of rows per sample."""
    c = constraints
    blocks = []  # (rows per sample, samples)
    if c.x_min is not None or c.x_max is not None:
        blocks.append((n, K))
    if c.w_min is not None or c.w_max is not None:
        blocks.append((n, K - 1))
    if c.v_min is not None or c.v_max is not None:
        blocks.append((p, K - 1))
    if c.G is not None:
        blocks.append((c.G.shape[0], K))
    src = np.full(r, -1, dtype=np.int64)
    first = 0
    for per, count in blocks:
        size = per * count
        src[first:first + size - per] = np.arange(first + per, first + size)
        first += size
    if first != r:  # rows of another shape: no warm start
        src[:] = -1
    return src
