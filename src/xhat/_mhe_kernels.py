"""Compiled kernels of the moving horizon estimator's full constrained window.

Once the window is full, gap-free and its arrival weight fixed, its QP has a fixed Hessian: the
unconstrained (or equality-constrained) minimizer is a precomputed affine map ``X_u = Gx v`` of
``v = [xbar; vec(window data)]``, and with the inverse ``M`` of the Hessian (on the equalities'
null space when there are any) every constrained minimizer is ``X = X_u - M A_a' mu`` for the
active rows ``A_a``. In the rows' own values ``c = A X`` (rows scaled to unit norm in standard
deviations), ``c = c_u - S[:, a] mu`` with the precomputed ``S = A M A'``: a primal-dual
active-set iteration on the few active rows costs O(r a + a^3) a step (r rows, a active), its
Schur complement ``S[a, a]`` factored afresh. The iteration starts from the previous window's
active set shifted by one sample and is accepted only once its point is verified: every row
within its bounds and every multiplier of the right sign, both relative to the problem's own
scale. Otherwise the caller solves the window QP by DAQP (and the sparse solvers after it).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._filter_kernels import mhe_store
from ._window_qp import BIG

_jit = nb.njit(cache=True, nogil=True, error_model="numpy")

# Relative tolerance of the KKT checks (as in :mod:`xhat._qp`): a few thousand ulps of the
# problem's scale, far above the rounding of the solve, far below any wrong active set's error.
TOL = 2.0**-40
ITERATIONS = 8  # active-set steps per start (warm, then cold) before DAQP takes over

FEASIBLE = 0  # the unconstrained minimizer meets every row: it is the estimate
SOLVED = 7  # the active-set iteration verified a point with active rows
FALLBACK = 4  # not verified: the caller solves the QP by DAQP


@_jit
def _cholesky_solve(S, idx, na, rhs, L, out):
    """``S[idx, idx]^-1 rhs`` (first ``na`` entries) by Cholesky into ``out``; False when a
    pivot is not positive relative to its diagonal (dependent active rows)."""
    for i in range(na):
        for j in range(i + 1):
            s = S[idx[i], idx[j]]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > TOL * S[idx[i], idx[i]]:
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    for i in range(na):
        s = rhs[i]
        for k in range(i):
            s -= L[i, k] * out[k]
        out[i] = s / L[i, i]
    for i in range(na - 1, -1, -1):
        s = out[i]
        for k in range(i + 1, na):
            s -= L[k, i] * out[k]
        out[i] = s / L[i, i]
    return True


@_jit
def _iterate(cu, lo, hi, S, side, sigma, idx, bnd, mu, c):
    """Primal-dual active-set steps from the rows held at ``side`` (+1 upper, -1 lower, 0
    free). Returns the number of active rows of a verified point (``mu`` their multipliers,
    ``idx`` their rows, ``c`` all row values), or -1."""
    r = cu.shape[0]
    tol_p = TOL * sigma
    for _ in range(ITERATIONS):
        na = 0
        for i in range(r):
            if side[i] != 0:
                idx[na] = i
                b = hi[i] if side[i] > 0 else lo[i]
                bnd[na] = cu[i] - b
                na += 1
        if na == 0:
            return -1  # called only for an infeasible unconstrained point
        if not _cholesky_solve(S, idx, na, bnd, np.empty((na, na)), mu):
            return -1
        big = 0.0
        for k in range(na):
            big = max(big, abs(mu[k]))
        tol_d = TOL * big
        for i in range(r):
            s = cu[i]
            for k in range(na):
                s -= S[i, idx[k]] * mu[k]
            c[i] = s
        changed = False
        for k in range(na):
            i = idx[k]
            b = hi[i] if side[i] > 0 else lo[i]
            if abs(c[i] - b) > tol_p + TOL * abs(b):
                return -1  # the active rows contradict each other
            if side[i] * mu[k] < -tol_d:  # the wrong sign: release it
                side[i] = 0
                changed = True
        for i in range(r):
            if side[i] == 0:
                if c[i] > hi[i] + tol_p + TOL * abs(hi[i]):
                    side[i] = 1
                    changed = True
                elif c[i] < lo[i] - tol_p - TOL * abs(lo[i]):
                    side[i] = -1
                    changed = True
        if not changed:
            return na
    return -1


@_jit
def active_window(v, Gx, rest, box, D, slo0, shi0, dep, sLo, sHi, S, T, src, prev, side,
                  out):
    """The constrained window's last state from ``v = [xbar; vec(data)]``, into ``out``.

    ``Gx`` (Kn, n + q) maps v to the unconstrained minimizer; the rows are the state box
    (``box``: the first Kn rows, ``D * X``) and ``rest`` (scaled, in X); the scaled bounds are
    ``slo0``, ``shi0`` plus, on the rows ``dep``, ``sLo @ d``, ``sHi @ d``. ``S`` (r, r) and
    ``T`` (r, n) are ``A M A'`` and ``A M`` on the last state. ``prev`` holds the previous
    window's active sides, ``src[i]`` the previous row that row i continues (-1: none);
    ``side`` receives this window's. Returns FEASIBLE, SOLVED or FALLBACK.
    """
    Kn = Gx.shape[0]
    n = out.shape[0]
    r = slo0.shape[0]
    Xu = np.dot(Gx, v)
    cu = np.empty(r)
    nb_ = 0
    if box:
        nb_ = Kn
        for i in range(Kn):
            cu[i] = D[i] * Xu[i]
    if rest.shape[0]:
        cu[nb_:] = np.dot(rest, Xu)
    lo = slo0.copy()
    hi = shi0.copy()
    d = v[n:]
    for k in range(dep.shape[0]):
        i = dep[k]
        a = 0.0
        b = 0.0
        for j in range(d.shape[0]):
            a += sLo[k, j] * d[j]
            b += sHi[k, j] * d[j]
        lo[i] += a
        hi[i] += b
    feasible = True
    sigma = 1.0  # row values are in standard deviations: the problem's own scale
    for i in range(r):
        if cu[i] < lo[i] or cu[i] > hi[i]:
            feasible = False
        sigma = max(sigma, abs(cu[i]))
    if feasible:
        for i in range(n):
            out[i] = Xu[Kn - n + i]
        side[:] = 0
        return FEASIBLE
    if sigma >= 0.5 * BIG:
        # the stand-in for an absent bound is within reach: DAQP's route refuses such data
        side[:] = 0
        return FALLBACK
    idx = np.empty(r, dtype=np.int64)
    bnd = np.empty(r)
    mu = np.empty(r)
    c = np.empty(r)
    for start in range(2):
        for i in range(r):
            j = src[i]
            side[i] = prev[j] if start == 0 and j >= 0 else 0
            if side[i] == 0:
                if cu[i] > hi[i]:
                    side[i] = 1
                elif cu[i] < lo[i]:
                    side[i] = -1
        na = _iterate(cu, lo, hi, S, side, sigma, idx, bnd, mu, c)
        if na > 0:
            for j in range(n):
                s = Xu[Kn - n + j]
                for k in range(na):
                    s -= T[idx[k], j] * mu[k]
                out[j] = s
            if box:  # the bounds are met to round-off; on the state box projecting is exact
                for j in range(n):
                    i = Kn - n + j
                    out[j] = min(max(out[j], lo[i] / D[i]), hi[i] / D[i])
            return SOLVED
    side[:] = 0
    return FALLBACK


@_jit
def active_fast_step(data, h, Nw, y, u, xbar, v, Gx, rest, box, D, slo0, shi0, dep, sLo, sHi,
                     S, T, src, prev, side, out):
    """Store a sample (``mhe_store``) and solve the full window ending at slot h.

    Returns ``mhe_store``'s status when it is not 0, else ``active_window``'s.
    """
    status = mhe_store(data, h, Nw, y, u)
    if status != 0:
        return status
    return active_data_window(data, h + 1, Nw, xbar, v, Gx, rest, box, D, slo0, shi0, dep,
                              sLo, sHi, S, T, src, prev, side, out)


@_jit
def active_data_window(data, start, L, xbar, v, Gx, rest, box, D, slo0, shi0, dep, sLo, sHi,
                       S, T, src, prev, side, out):
    """``active_window`` on the window ``data[start:start + L]`` with arrival mean xbar."""
    n = xbar.shape[0]
    q = data.shape[1]
    for i in range(n):
        v[i] = xbar[i]
    col = n
    for k in range(L):
        for j in range(q):
            v[col] = data[start + k, j]
            col += 1
    return active_window(v, Gx, rest, box, D, slo0, shi0, dep, sLo, sHi, S, T, src, prev,
                         side, out)
