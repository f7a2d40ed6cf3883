"""The sparse convex QP of constrained full-information estimation, solved exactly.

``min X'HX - 2 rhs'X  s.t.  lower <= A X <= upper`` with H sparse positive definite.

An interior-point solver meets the optimality conditions only to its tolerance (about 1e-8 of
the problem's scale, and an active bound is approached, never reached). The answer returned here
is instead the solution of the equality-constrained KKT system of the optimal active set, solved
by a sparse direct factorization and accepted only after the KKT conditions were checked relative
to the problem's own scale: primal feasibility of every constraint, and multipliers of the right
sign. Active bounds are then met exactly (bitwise for bounds on single variables).

The steps, cheapest first, each one only when the one before did not give a verified point:

1. presolve: rows on a single variable become bounds on it, empty rows are checked;
2. Jacobi scaling by powers of two (exact in floating point), which makes every decision
   invariant to a diagonal rescaling of the variables and of the rows;
3. the unconstrained minimizer, returned as it is when it is feasible;
4. a primal-dual active-set iteration started from the constraints it violates;
5. Clarabel (interior point) on the problem shifted to the unconstrained minimizer and scaled by
   its largest violation, its active set polished by the same iteration;
6. OSQP (ADMM with its own polish) likewise.

A problem that has no feasible point raises :class:`InfeasibleError` (a contradiction found in
presolve, Clarabel's certificate of infeasibility checked here, or OSQP's verdict when Clarabel
gave none); :class:`SolverError` only when every route broke down.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ._units import power_of_two
from .exceptions import InfeasibleError, NumericalError, SolverError

# Relative tolerance of the KKT checks: a few thousand ulps of the problem's scale, far above the
# rounding of a backward-stable solve of a reasonably conditioned system, far below any error a
# wrong active set produces.
_TOL = 2.0**-40
# Active-set iterations from the unconstrained minimizer, and from an interior-point solution.
_ITER_COLD = 12
_ITER_WARM = 8
# Refinement steps of a KKT solve (a regularized factorization needs a few).
_REFINE = 3


@dataclass(frozen=True, eq=False)
class _Scaled:
    """The presolved problem in scaled variables ``X = D Xs``; general rows scaled by E."""

    H: sp.csr_matrix       # D H D, unit diagonal up to a factor of two
    rhs: np.ndarray        # D rhs
    D: np.ndarray          # (K,) powers of two
    xlo: np.ndarray        # bounds on Xs (+-inf where open)
    xhi: np.ndarray
    A: sp.csr_matrix       # E A D, the rows with two or more variables
    lo: np.ndarray         # E lower, E upper
    hi: np.ndarray
    norm: float            # max row sum of |D H D|: scale of gradients per unit of Xs
    upper: tuple[np.ndarray, np.ndarray, np.ndarray]  # triu(D H D) as (row, col, value)

    @property
    def fixed(self) -> np.ndarray:
        return self.xlo == self.xhi

    @property
    def equal_rows(self) -> np.ndarray:
        return self.lo == self.hi


@dataclass(frozen=True, eq=False)
class _Point:
    """A candidate: scaled states, bound multipliers ``nu`` and row multipliers ``mu`` with
    ``H Xs - rhs + A' mu + nu = 0`` (``nu`` zero on free variables); ``held`` marks the rows
    held at a side in the KKT system."""

    x: np.ndarray
    nu: np.ndarray
    mu: np.ndarray
    held: np.ndarray


def _presolve(H: sp.spmatrix, rhs: np.ndarray, A: sp.spmatrix, lower: np.ndarray,
              upper: np.ndarray, where: Callable[[int], str]) -> _Scaled:
    K = H.shape[0]
    A = sp.csr_matrix(A, copy=True)
    A.eliminate_zeros()
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    nnz = np.diff(A.indptr)
    open_ = ~(np.isfinite(lower) | np.isfinite(upper))
    empty = (nnz == 0) & ~open_
    if np.any((lower[empty] > 0) | (upper[empty] < 0)):
        i = int(np.flatnonzero(empty & ((lower > 0) | (upper < 0)))[0])
        raise InfeasibleError(f"constraints: infeasible; constraint row {i} involves no state "
                              f"and asks {lower[i]} <= 0 <= {upper[i]}")
    single = (nnz == 1) & ~open_
    xlo = np.full(K, -np.inf)
    xhi = np.full(K, np.inf)
    if single.any():
        first = A.indptr[:-1][single]
        j, a = A.indices[first], A.data[first]
        with np.errstate(invalid="ignore"):
            lo_j = np.where(a > 0, lower[single] / a, upper[single] / a)
            hi_j = np.where(a > 0, upper[single] / a, lower[single] / a)
        np.maximum.at(xlo, j, lo_j)
        np.minimum.at(xhi, j, hi_j)
    # Two rows that pin a variable to the same value can cross by the rounding of their
    # bounds (and of the divisions above): within the tolerance that is an equality.
    crossed = xlo > xhi
    tie = crossed & (xlo - xhi <= _TOL * (np.abs(xlo) + np.abs(xhi)))
    xhi[tie] = xlo[tie]
    bad = np.flatnonzero(crossed & ~tie)
    if bad.size:
        j = int(bad[0])
        raise InfeasibleError(f"constraints: infeasible; the bounds on {where(j)} admit no "
                              f"value (lower {xlo[j]} > upper {xhi[j]})")
    general = (nnz >= 2) & ~open_
    H = sp.csc_matrix(H)
    diag = H.diagonal()
    if not np.all(diag > 0):
        raise NumericalError("the full-information Hessian has a diagonal entry that is not "
                             "positive; the problem is too ill-conditioned")
    D = power_of_two(1.0 / np.sqrt(diag))
    Hs = H.tocoo()
    Hs.data = Hs.data * D[Hs.row] * D[Hs.col]
    norm = float(np.bincount(Hs.row, np.abs(Hs.data), minlength=K).max()) if K else 1.0
    tri = Hs.row <= Hs.col
    upper_part = (Hs.row[tri], Hs.col[tri], Hs.data[tri])
    Ag = A[general]
    if Ag.shape[0]:
        Ag.data = Ag.data * D[Ag.indices]
        E = power_of_two(1.0 / np.maximum.reduceat(np.abs(Ag.data), Ag.indptr[:-1]))
        Ag.data *= np.repeat(E, np.diff(Ag.indptr))
        lo, hi = E * lower[general], E * upper[general]
    else:
        lo = hi = np.empty(0)
    return _Scaled(Hs.tocsr(), D * rhs, D, xlo / D, xhi / D, Ag, lo, hi, norm, upper_part)


def _cholesky(P: _Scaled, free: np.ndarray) -> np.ndarray | None:
    """Banded Cholesky factor of the Hessian restricted to the ``free`` variables (a principal
    submatrix of a banded matrix is banded, with no wider a band); None if not definite."""
    pos = np.cumsum(free) - 1
    i, j, v = P.upper
    keep = free[i] & free[j]
    i, j, v = pos[i[keep]], pos[j[keep]], v[keep]
    u = int(np.max(j - i, initial=0))
    ab = np.zeros((u + 1, int(free.sum())))
    ab[u + i - j, j] = v
    try:
        return scipy.linalg.cholesky_banded(ab, lower=False, check_finite=False)
    except np.linalg.LinAlgError:
        return None


def _bounded_minimizer(P: _Scaled, x: np.ndarray, free: np.ndarray) -> np.ndarray | None:
    """``x`` with its free entries set to minimize the cost, the others held: the banded
    Cholesky solve of the free block, refined once."""
    if not free.any():
        return x
    factor = _cholesky(P, free)
    if factor is None:
        return None
    x = x.copy()
    for _ in range(2):
        r = P.rhs - P.H @ x
        x[free] += scipy.linalg.cho_solve_banded((factor, False), r[free], check_finite=False)
    return x if np.all(np.isfinite(x)) else None


def _factor_solve(M: sp.csc_matrix, b: np.ndarray, reg: int) -> np.ndarray | None:
    """Solve ``M z = b`` by sparse LU with refinement; the last ``reg`` diagonal entries of the
    factored matrix are regularized when M is singular (dependent active rows). None on
    failure."""
    try:
        lu = spla.splu(M, permc_spec="MMD_AT_PLUS_A")
        steps = 1
    except RuntimeError:  # exactly singular: regularize the constraint block
        if reg == 0:
            return None
        n = M.shape[0]
        eps = _TOL * np.ones(reg)
        R = sp.diags(np.concatenate([np.zeros(n - reg), -eps]), format="csc")
        try:
            lu = spla.splu(sp.csc_matrix(M + R), permc_spec="MMD_AT_PLUS_A")
        except RuntimeError:
            return None
        steps = _REFINE
    with np.errstate(all="ignore"):
        z = lu.solve(b)
        for _ in range(steps):
            z = z + lu.solve(b - M @ z)
    return z if np.all(np.isfinite(z)) else None


def _kkt(P: _Scaled, fix_lo: np.ndarray, fix_hi: np.ndarray, act_lo: np.ndarray,
         act_hi: np.ndarray) -> _Point | None:
    """The minimizer with the given bounds fixed and rows held at the given sides."""
    fixed = fix_lo | fix_hi
    free = ~fixed
    x = np.zeros(P.H.shape[0])
    x[fix_lo] = P.xlo[fix_lo]
    x[fix_hi] = P.xhi[fix_hi]
    # a row whose variables are all fixed has no say in the KKT system (and would make it
    # singular): it is left out, and checked like an inactive row
    act = (act_lo | act_hi) & (abs(P.A) @ free.astype(float) > 0)
    rows = np.flatnonzero(act)
    if not rows.size:
        got = _bounded_minimizer(P, x, free)
        if got is None:
            return None
        nu = P.rhs - P.H @ got
        nu[free] = 0.0
        return _Point(got, nu, np.zeros(P.A.shape[0]), act)
    Hf = P.H[:, free]
    b1 = P.rhs[free] - (P.H[:, fixed] @ x[fixed])[free] if fixed.any() else P.rhs[free]
    H_FF = sp.csc_matrix(Hf[free])
    Aw = P.A[rows]
    A_WF = sp.csc_matrix(Aw[:, free])
    bw = np.where(act_lo, P.lo, P.hi)[rows] - Aw[:, fixed] @ x[fixed]
    M = sp.bmat([[H_FF, A_WF.T], [A_WF, None]], format="csc")
    z = _factor_solve(M, np.concatenate([b1, bw]), rows.size)
    if z is None:
        return None
    nf = int(free.sum())
    x[free] = z[:nf]
    mu = np.zeros(P.A.shape[0])
    mu[rows] = z[nf:]
    nu = P.rhs - P.H @ x - P.A.T @ mu
    nu[free] = 0.0
    return _Point(x, nu, mu, act)


def _tolerances(P: _Scaled, x: np.ndarray, scale: float) -> tuple[float, float]:
    """Primal and dual tolerances: the problem's own scale times ``_TOL``."""
    sigma = max(scale, float(np.max(np.abs(x), initial=0.0)))
    return _TOL * sigma, _TOL * max(P.norm * sigma, float(np.max(np.abs(P.rhs), initial=0.0)))


def _violations(P: _Scaled, x: np.ndarray, tol: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which bounds and rows ``x`` violates beyond ``tol``, and the row values ``A x``."""
    r = P.A @ x
    return (x < P.xlo - tol, x > P.xhi + tol, r < P.lo - (tol + _TOL * np.abs(P.lo)),
            r > P.hi + (tol + _TOL * np.abs(P.hi)), r)


def _active_set(P: _Scaled, fix_lo: np.ndarray, fix_hi: np.ndarray, act_lo: np.ndarray,
                act_hi: np.ndarray, scale: float, iterations: int) -> _Point | None:
    """Primal-dual active-set iteration: fix the violated, release the wrong-signed, until the
    KKT conditions hold; None when it cycles, stalls or breaks down."""
    eq, eq_rows = P.fixed, P.equal_rows
    fix_lo, act_lo = fix_lo | eq, act_lo | eq_rows
    fix_hi, act_hi = fix_hi & ~eq, act_hi & ~eq_rows
    seen: set[bytes] = set()
    for _ in range(iterations):
        key = np.packbits(np.concatenate([fix_lo, fix_hi, act_lo, act_hi])).tobytes()
        if key in seen:
            return None
        seen.add(key)
        pt = _kkt(P, fix_lo, fix_hi, act_lo, act_hi)
        if pt is None:
            return None
        tol_p, tol_d = _tolerances(P, pt.x, scale)
        free = ~(fix_lo | fix_hi)
        v_lo, v_hi, r_lo, r_hi, r = _violations(P, pt.x, tol_p)
        v_lo &= free
        v_hi &= free
        act = pt.held
        held = np.where(act_lo, P.lo, P.hi)
        if np.any(act & (np.abs(r - held) > tol_p + _TOL * np.abs(held))):
            return None  # the active rows contradict each other or the fixed bounds
        r_lo &= ~act
        r_hi &= ~act
        w_lo = fix_lo & ~eq & (pt.nu > tol_d)
        w_hi = fix_hi & (pt.nu < -tol_d)
        m_lo = act_lo & ~eq_rows & (pt.mu > tol_d)
        m_hi = act_hi & (pt.mu < -tol_d)
        if not (v_lo.any() or v_hi.any() or r_lo.any() or r_hi.any() or w_lo.any()
                or w_hi.any() or m_lo.any() or m_hi.any()):
            return pt
        fix_lo = (fix_lo & ~w_lo) | v_lo
        fix_hi = (fix_hi & ~w_hi) | v_hi
        act_lo = (act_lo & ~m_lo) | r_lo
        act_hi = (act_hi & ~m_hi) | r_hi
    return None


def _equality_minimizer(P: _Scaled) -> np.ndarray | None:
    """The minimizer under the equalities alone (rows with equal sides, fixed variables): an
    equality is never inactive, so this, not the free minimizer, is where every route starts
    (the free minimizer when there are none)."""
    none = np.zeros(len(P.xlo), dtype=bool)
    if not (P.fixed.any() or P.equal_rows.any()):
        return _bounded_minimizer(P, np.zeros(len(P.xlo)), ~none)
    pt = _kkt(P, P.fixed.copy(), none, P.equal_rows.copy(), np.zeros(len(P.lo), dtype=bool))
    return None if pt is None else pt.x


def _finish(P: _Scaled, x: np.ndarray) -> np.ndarray:
    """Back to the caller's variables; bounds (exact in the scaled variables, since D holds
    powers of two) are clipped onto, which moves a variable at most by the tolerance."""
    out = P.D * x
    return np.clip(out, P.D * P.xlo, P.D * P.xhi)


def _shifted(P: _Scaled, xu: np.ndarray
             ) -> tuple[float, np.ndarray, np.ndarray, sp.csr_matrix]:
    """The problem in ``d = (Xs - xu) / s``, s the largest violation at ``xu``: the objective
    is ``d'Hd`` with no linear term and every violated constraint is O(1) away."""
    r = P.A @ xu
    gaps = np.concatenate([P.xlo - xu, xu - P.xhi, P.lo - r, r - P.hi])
    s = float(np.max(gaps[np.isfinite(gaps)], initial=0.0))
    s = s if s > 0 else 1.0
    rows = sp.vstack([sp.identity(len(xu), format="csr"), P.A], format="csr")
    lo = np.concatenate([P.xlo - xu, P.lo - r]) / s
    hi = np.concatenate([P.xhi - xu, P.hi - r]) / s
    return s, lo, hi, rows


def _identify(P: _Scaled, lo_act: np.ndarray, hi_act: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    K = len(P.xlo)
    return lo_act[:K], hi_act[:K], lo_act[K:], hi_act[K:]


def _clarabel(P: _Scaled, xu: np.ndarray):
    """Clarabel on the shifted, scaled problem: (point, flags of active lower and upper sides)
    or the string "infeasible" (certificate checked) or None."""
    import clarabel

    s, lo, hi, rows = _shifted(P, xu)
    eq = np.isfinite(lo) & (lo == hi)  # a zero cone: an equality is no pair of inequalities
    up, dn = np.isfinite(hi) & ~eq, np.isfinite(lo) & ~eq
    Ac = sp.vstack([rows[eq], rows[up], -rows[dn]], format="csc")
    b = np.concatenate([hi[eq], hi[up], -lo[dn]])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    cones = [clarabel.ZeroConeT(int(eq.sum())), clarabel.NonnegativeConeT(int(up.sum() + dn.sum()))]
    solver = clarabel.DefaultSolver(sp.triu(P.H, format="csc"), np.zeros(len(xu)), Ac, b,
                                    cones, settings)
    sol = solver.solve()
    status = str(sol.status)
    z = np.asarray(sol.z)
    k = int(eq.sum())
    if status in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
        # Farkas: z >= 0 (free on equalities), Ac' z = 0, b' z < 0, relative to the sizes
        lhs = np.abs(Ac.T @ z)
        size = abs(Ac).T @ np.abs(z)
        ok = (np.all(z[k:] >= 0) and np.all(lhs <= 1e-7 * np.max(size, initial=0.0))
              and b @ z < -1e-7 * (np.abs(b) @ np.abs(z)))
        return "infeasible" if ok else None
    if status not in ("Solved", "AlmostSolved"):
        return None
    slack = np.asarray(sol.s)
    on = (z > slack)[k:]
    hi_act = eq.copy()
    lo_act = eq.copy()
    hi_act[up] = on[:up.sum()]
    lo_act[dn] = on[up.sum():]
    return xu + s * np.asarray(sol.x), lo_act, hi_act, status


def _osqp(P: _Scaled, xu: np.ndarray):
    """OSQP on the same shifted problem, as :func:`_clarabel`."""
    import osqp

    s, lo, hi, rows = _shifted(P, xu)
    solver = osqp.OSQP()
    solver.setup(sp.triu(P.H, format="csc"), np.zeros(len(xu)), sp.csc_matrix(rows),
                 np.maximum(lo, -osqp.constant("OSQP_INFTY")),
                 np.minimum(hi, osqp.constant("OSQP_INFTY")), verbose=False, polishing=True,
                 eps_abs=1e-9, eps_rel=1e-9, max_iter=20_000)
    res = solver.solve(raise_error=False)
    status = str(res.info.status)
    if "infeasible" in status and "dual" not in status:
        return "infeasible"
    if not status.startswith("solved"):
        return None
    y = np.asarray(res.y)
    x = np.asarray(res.x)
    r = rows @ x
    # the largest violation is the unit of the shifted problem, so 1 is its own scale
    scale = max(1.0, float(np.max(np.abs(x), initial=0.0)))
    near_lo = np.abs(r - lo) <= 1e-6 * scale
    near_hi = np.abs(r - hi) <= 1e-6 * scale
    return xu + s * x, (y < 0) | (near_lo & (y <= 0)), (y > 0) | (near_hi & (y >= 0)), status


def solve(H: sp.spmatrix, rhs: np.ndarray, A: sp.spmatrix, lower: np.ndarray,
          upper: np.ndarray, where: Callable[[int], str] = lambda j: f"variable {j}"
          ) -> tuple[np.ndarray, str]:
    """``min X'HX - 2 rhs'X`` s.t. ``lower <= A X <= upper``, exactly.

    Parameters
    ----------
    H : (K, K) sparse matrix
        Symmetric positive definite and banded (block tridiagonal in full information).
    rhs : (K,) array
    A : (r, K) sparse matrix
    lower, upper : (r,) arrays
        ``-inf``/``inf`` where a side is open.
    where : callable, optional
        ``where(j)`` names variable j in error messages.

    Returns
    -------
    X : (K,) array
    status : str
        "solved" for a point whose KKT conditions were verified (the exact minimizer), else
        "<solver>: <its status>" for the approximate answer of the solver that found one.

    Raises
    ------
    InfeasibleError
        No X satisfies the constraints.
    SolverError
        Every route broke down on a feasible problem.

    Examples
    --------
    >>> import numpy as np, scipy.sparse as sp
    >>> H = sp.csc_matrix([[2.0, -1.0], [-1.0, 2.0]])
    >>> x, status = solve(H, np.array([1.0, 1.0]), sp.csr_matrix([[1.0, 0.0]]),
    ...                   np.array([-np.inf]), np.array([0.5]))
    >>> x.tolist(), status      # x0 = 0.5 exactly; x1 = (1 + 0.5) / 2
    ([0.5, 0.75], 'solved')
    """
    P = _presolve(H, np.asarray(rhs, dtype=float).ravel(), A, lower, upper, where)
    xu = _equality_minimizer(P)
    if xu is None:
        raise NumericalError("the full-information Hessian lost definiteness; the problem is "
                             "too ill-conditioned")
    scale = float(np.max(np.abs(xu), initial=0.0))
    tol_p, _ = _tolerances(P, xu, scale)
    v_lo, v_hi, r_lo, r_hi, _ = _violations(P, xu, tol_p)
    if not (v_lo.any() or v_hi.any() or r_lo.any() or r_hi.any()):
        return _finish(P, xu), "solved"
    pt = _active_set(P, v_lo, v_hi, r_lo, r_hi, scale, _ITER_COLD)
    if pt is not None:
        return _finish(P, pt.x), "solved"
    fallback = None
    infeasible = False
    for name, method in (("Clarabel", _clarabel), ("OSQP", _osqp)):
        got = method(P, xu)
        if got is None:
            continue
        if isinstance(got, str):
            # Clarabel's certificate was checked; OSQP's verdict counts when nothing solved
            infeasible = infeasible or name == "Clarabel" or fallback is None
            if name == "Clarabel":
                break
            continue
        x, lo_act, hi_act, status = got
        f_lo, f_hi, a_lo, a_hi = _identify(P, lo_act, hi_act)
        pt = _active_set(P, f_lo & np.isfinite(P.xlo), f_hi & np.isfinite(P.xhi),
                         a_lo & np.isfinite(P.lo), a_hi & np.isfinite(P.hi),
                         max(scale, float(np.max(np.abs(x), initial=0.0))), _ITER_WARM)
        if pt is not None:
            return _finish(P, pt.x), "solved"
        fallback = fallback or (x, f"{name}: {status}")
    if infeasible and fallback is None:
        raise InfeasibleError("constraints: infeasible; no trajectory satisfies every "
                              "constraint (the QP solver found a certificate of infeasibility)")
    if fallback is not None:
        return _finish(P, fallback[0]), fallback[1]
    raise SolverError("constraints: the constrained full-information QP was not solved: the "
                      "active-set iteration, Clarabel and OSQP all broke down")
