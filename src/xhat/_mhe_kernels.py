"""Compiled kernels of the moving horizon estimator's full constrained window.

Once the window is full, gap-free and its arrival weight fixed, its QP has a fixed Hessian: the
unconstrained (or equality-constrained) minimizer is a precomputed affine map ``X_u = Gx v`` of
``v = [xbar; vec(window data)]``, and with the inverse ``M`` of the Hessian (on the equalities'
null space when there are any) every constrained minimizer is ``X = X_u - M A_a' mu`` for the
active rows ``A_a``. In the rows' own values ``c = A X`` (rows scaled to unit norm in standard
deviations), ``c = c_u - S[:, a] mu`` with the precomputed ``S = A M A'``, so the QP is solved
in its dual, a QP in the multipliers ``mu`` of the few active rows: a dual active-set method
(Lawson and Hanson's, as Goldfarb and Idnani's: add the most violated row, drop a row whose
multiplier would change sign) costs O(r a + a^3) a step for r rows, a active, the Schur
complement ``S[a, a]`` factored afresh. It starts from the previous window's active set shifted
by one sample, and its point is accepted only once verified: every row within its bounds and
every multiplier of its sign, relative to the problem's own scale. Otherwise (dependent active
rows, an iteration limit) the caller solves the window QP by DAQP and the sparse solvers.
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
ITERATIONS = 8  # solves that prune a starting set; the main loop has 4 ITERATIONS + r

FEASIBLE = 0  # the unconstrained minimizer meets every row: it is the estimate
SOLVED = 7  # the active-set iteration verified a point with active rows
FALLBACK = 4  # not verified: the caller solves the QP by DAQP


@_jit
def _cholesky_solve(S, idx, na, rhs, L, out):
    """``S[idx, idx]^-1 rhs`` (first ``na`` entries) by Cholesky into ``out``, leaving out a
    row whose pivot is not positive relative to its diagonal: one dependent on the rows before
    it (on the equalities' null space), whose multiplier is then zero and whose value the
    caller checks. Returns the number of rows kept."""
    keep = np.empty(na, dtype=np.int64)
    nk = 0
    for i in range(na):
        for j in range(nk):
            s = S[idx[i], idx[keep[j]]]
            for k in range(j):
                s -= L[nk, k] * L[j, k]
            L[nk, j] = s / L[j, j]
        s = S[idx[i], idx[i]]
        for k in range(nk):
            s -= L[nk, k] * L[nk, k]
        if s > TOL * S[idx[i], idx[i]]:
            L[nk, nk] = math.sqrt(s)
            keep[nk] = i
            nk += 1
    z = np.empty(nk)
    for i in range(nk):
        s = rhs[keep[i]]
        for k in range(i):
            s -= L[i, k] * z[k]
        z[i] = s / L[i, i]
    for i in range(nk - 1, -1, -1):
        s = z[i]
        for k in range(i + 1, nk):
            s -= L[k, i] * z[k]
        z[i] = s / L[i, i]
    for i in range(na):
        out[i] = 0.0
    for i in range(nk):
        out[keep[i]] = z[i]
    return nk


@_jit
def _solve_held(cu, lo, hi, S, side, idx, bnd, mu):
    """The multipliers of the rows held at ``side``: ``S[a, a] mu = cu[a] - b_a``. Returns
    the number of held rows (their indices in ``idx``), -1 when none is independent."""
    na = 0
    for i in range(cu.shape[0]):
        if side[i] != 0:
            idx[na] = i
            bnd[na] = cu[i] - (hi[i] if side[i] > 0 else lo[i])
            na += 1
    if na and _cholesky_solve(S, idx, na, bnd, np.empty((na, na)), mu) == 0:
        return -1
    return na


@_jit
def _iterate(cu, lo, hi, S, side, sigma, idx, bnd, mu, lam, c):
    """The dual active-set method (Lawson and Hanson's, on the dual: a QP in the
    multipliers ``lam >= 0`` of the rows held at ``side``, +1 upper, -1 lower): add the most
    violated row, step back to the last sign-feasible multipliers when one would change
    sign, and drop it. From the rows held at ``side`` (the previous window's, less those of
    the wrong sign). Returns the number of active rows of a verified point (``mu`` their
    signed multipliers, ``idx`` their rows, ``c`` all row values), or -1."""
    r = cu.shape[0]
    tol_p = TOL * sigma
    for _ in range(ITERATIONS):  # the starting set: drop the rows of the wrong sign
        na = _solve_held(cu, lo, hi, S, side, idx, bnd, mu)
        if na < 0:
            return -1
        wrong = False
        for k in range(na):
            if side[idx[k]] * mu[k] <= 0.0:
                side[idx[k]] = 0
                wrong = True
        if not wrong:
            break
    if wrong:
        return -1
    for k in range(na):
        lam[idx[k]] = side[idx[k]] * mu[k]
    added = -1
    for _ in range(4 * ITERATIONS + r):
        if added >= 0:
            na = _solve_held(cu, lo, hi, S, side, idx, bnd, mu)
            if na < 0:
                return -1
            big = 0.0
            for k in range(na):
                big = max(big, abs(mu[k]))
            alpha = 1.0
            drop = -1
            for k in range(na):
                i = idx[k]
                new = side[i] * mu[k]
                if i == added and new <= TOL * big:
                    return -1  # a row dependent on the held ones: DAQP decides
                if new <= 0.0:
                    step = lam[i] / (lam[i] - new)
                    if step < alpha:
                        alpha, drop = step, i
            if drop >= 0:  # back to the last sign-feasible point; drop the row that left
                for k in range(na):
                    i = idx[k]
                    lam[i] += alpha * (side[i] * mu[k] - lam[i])
                lam[drop] = 0.0
                side[drop] = 0
                for k in range(na):
                    if lam[idx[k]] <= 0.0:
                        side[idx[k]] = 0
                        lam[idx[k]] = 0.0
                continue
            for k in range(na):
                lam[idx[k]] = side[idx[k]] * mu[k]
        for i in range(r):
            s = cu[i]
            for k in range(na):
                s -= S[i, idx[k]] * mu[k]
            c[i] = s
        worst = 0.0
        added = -1
        for i in range(r):
            if side[i] != 0:
                b = hi[i] if side[i] > 0 else lo[i]
                if abs(c[i] - b) > tol_p + TOL * abs(b):
                    return -1  # the held rows contradict each other
                continue
            up = c[i] - hi[i] - tol_p - TOL * abs(hi[i])
            dn = lo[i] - c[i] - tol_p - TOL * abs(lo[i])
            if up > worst:
                worst, added = up, i
            if dn > worst:
                worst, added = dn, i
        if added < 0:
            return na  # feasible, every multiplier of its sign: verified
        side[added] = 1 if c[added] > hi[added] else -1
        lam[added] = 0.0
    return -1


@_jit
def _stage_minimizer(v, Li, W, Pinv, Sk, Sn, Xu):
    """The unconstrained window minimizer ``H^-1 R v`` from the precomputed block Cholesky
    factor of its block-tridiagonal Hessian (``Li[k]`` the inverse of the k-th diagonal
    factor, ``W[k]`` the sub-diagonal one, both flattened to n * n): O(K n (n + p + m)),
    linear in the horizon. ``R v``: ``Pinv xbar`` on the first state, sample j's data through
    ``Sk`` on state j and ``Sn`` on state j + 1 (the data's blocks side by side, (n, 2 q))."""
    K = Li.shape[0]
    n = Pinv.shape[0]
    q = Sk.shape[1]
    y = np.empty(K * n)  # forward: L y = R v, the right side assembled on the way
    t = np.empty(n)
    carry = np.empty(n)  # sample k-1's data through Sn, for state k
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += Pinv[i, j] * v[j]
        t[i] = s
    for k in range(K):
        if k:
            for i in range(n):
                s = carry[i]
                for j in range(n):
                    s -= W[k - 1, i * n + j] * y[(k - 1) * n + j]
                t[i] += s
        if k < K - 1:
            off = n + k * q
            for i in range(n):
                s0 = 0.0
                s1 = 0.0
                for j in range(q):
                    dj = v[off + j]
                    s0 += Sk[i, j] * dj
                    s1 += Sn[i, j] * dj
                t[i] += s0
                carry[i] = s1
        for i in range(n):
            s = 0.0
            for j in range(i + 1):
                s += Li[k, i * n + j] * t[j]
            y[k * n + i] = s
        for i in range(n):
            t[i] = 0.0
    for k in range(K - 1, -1, -1):  # backward: L' x = y
        for i in range(n):
            s = y[k * n + i]
            if k < K - 1:
                for j in range(n):
                    s -= W[k, j * n + i] * Xu[(k + 1) * n + j]
            t[i] = s
        for i in range(n):
            s = 0.0
            for j in range(i, n):
                s += Li[k, j * n + i] * t[j]
            Xu[k * n + i] = s


@_jit
def active_window(v, GxT, stage, rest, box, D, slo0, shi0, dep, sLo, sHi, S, T, src, prev,
                  side, out):
    """The constrained window's last state from ``v = [xbar; vec(data)]``, into ``out``.

    ``GxT`` (n + q, Kn) maps v to the unconstrained minimizer (transposed), unless ``stage``
    (the arguments of ``_stage_minimizer`` after v) has a factor. The rows are the state box
    (``box``: the first Kn rows, ``D * X``) and ``rest`` (scaled, in X, CSR: pointers,
    columns, values); their scaled
    bounds ``slo0``, ``shi0`` plus, on the rows ``dep``, ``sLo @ d`` and ``sHi @ d``. ``S``
    (r, r) and ``T`` (r, n) are ``A M A'`` and ``A M`` on the last state. ``prev`` holds the
    previous window's active sides, ``src[i]`` the previous row that row i continues (-1:
    none); ``side`` receives this window's. Returns FEASIBLE, SOLVED or FALLBACK.
    """
    n = out.shape[0]
    r = slo0.shape[0]
    Li, W, Pinv, Sk, Sn = stage
    Kn = Li.shape[0] * n if Li.shape[0] else GxT.shape[1]
    Xu = np.zeros(Kn)
    if Li.shape[0]:
        _stage_minimizer(v, Li, W, Pinv, Sk, Sn, Xu)
    else:
        for j in range(v.shape[0]):  # column by column: vectorized, no BLAS call to wake up
            vj = v[j]
            for i in range(Kn):
                Xu[i] += GxT[j, i] * vj
    cu = np.empty(r)
    nb_ = 0
    if box:
        nb_ = Kn
        for i in range(Kn):
            cu[i] = D[i] * Xu[i]
    ptr, col, val = rest
    for i in range(ptr.shape[0] - 1):
        s = 0.0
        for k in range(ptr[i], ptr[i + 1]):
            s += val[k] * Xu[col[k]]
        cu[nb_ + i] = s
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
    lam = np.zeros(r)
    c = np.empty(r)
    for start in range(2):
        for i in range(r):
            j = src[i]
            side[i] = prev[j] if start == 0 and j >= 0 else 0
            lam[i] = 0.0
        na = _iterate(cu, lo, hi, S, side, sigma, idx, bnd, mu, lam, c)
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
def active_fast_step(data, h, Nw, y, u, xbar, v, GxT, stage, rest, box, D, slo0, shi0, dep,
                     sLo, sHi, S, T, src, prev, side, out):
    """Store a sample (``mhe_store``) and solve the full window ending at slot h.

    Returns ``mhe_store``'s status when it is not 0, else ``active_window``'s.
    """
    status = mhe_store(data, h, Nw, y, u)
    if status != 0:
        return status
    return active_data_window(data, h + 1, Nw, xbar, v, GxT, stage, rest, box, D, slo0, shi0,
                              dep, sLo, sHi, S, T, src, prev, side, out)


@_jit
def active_data_window(data, start, L, xbar, v, GxT, stage, rest, box, D, slo0, shi0, dep,
                       sLo, sHi, S, T, src, prev, side, out):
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
    return active_window(v, GxT, stage, rest, box, D, slo0, shi0, dep, sLo, sHi, S, T, src, prev,
                         side, out)
