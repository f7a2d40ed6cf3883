"""The covariance recursion of larger models, through BLAS.

``_filter_kernels.covariance_pass`` writes small dense algebra out as loops: no call overhead,
the fastest for a few states. Its cost grows as ``n^3 + n^2 p^2`` per step in scalar loops, and
a record with gaps cannot stop at convergence, so a model of dozens of states with missing
measurements spent milliseconds a step. This pass computes the same recursion with BLAS's
matrix product (``_blas``), in the standard form

    Pf = P - M (C P),     P+ = A Pf A' + Q - A M S' - S (A M)' - S W S',

    W = Re_o^-1 padded with zeros at the missing rows and columns,  M = (C P)' W,

which equals the Joseph forms of the small kernel in exact arithmetic, at ``2 n^3 + O(n^2 p)``
per step. A step allocates nothing: every product is written into a buffer of the pass or
straight into the outputs, and the zero-padded W turns the observed rows' products into
products of all p rows (no gathering of the observed columns of each matrix, no scattering of
the gains back). Its checks are the small kernel's: a variance that has lost all but six digits
to cancellation, relative to the sizes of the terms it was summed from (here bounds of them, and
with the gain's error to first order, as the standard form needs), stops the pass and asks for
the square-root form.
"""

from __future__ import annotations

import math

import numpy as np

from ._blas import gemm, routines, solve_lower, threads
from ._filter_kernels import LOG_2PI, LOST_RTOL
from ._kernels import as_steps, at_step, kernel_jit, relative_change, settled, spd_inverse

_jit = kernel_jit()

# From this many states on, a converged tail's means run through BLAS (``steady_means``): below
# it the loops of ``_filter_kernels.means_pass_steps`` are as fast (measured).
MEANS_FROM = 12


def covariance_pass(A, C, Q, R, S, P0, observed, last_missing, N,
                    Pp, Pf, G, M, Re, W, logdet):
    """``_filter_kernels.covariance_pass`` through BLAS: same arguments, outputs and returns;
    the matrices constant (2-D) or per step (``as_steps``)."""
    return covariance_pass_steps(as_steps(A), as_steps(C), as_steps(Q), as_steps(R),
                                 as_steps(S), P0, observed, last_missing, N,
                                 Pp, Pf, G, M, Re, W, logdet)


def covariance_pass_steps(A, C, Q, R, S, P0, observed, last_missing, N,
                          Pp, Pf, G, M, Re, W, logdet):
    """``covariance_pass`` with step k's matrices, each (N or 1, ., .); as the loop kernel's
    ``covariance_pass_steps``, only a model with every matrix constant stops at convergence."""
    A, C, Q, R, S = (np.ascontiguousarray(X) for X in (A, C, Q, R, S))  # BLAS reads rows
    with threads(Pp.shape[1]):
        return _covariance_pass(routines(), A, C, Q, R, S, P0, observed, last_missing, N,
                                Pp, Pf, G, M, Re, W, logdet)


@_jit
def _covariance_pass(blas, A, C, Q, R, S, P0, observed, last_missing, N,
                     Pp, Pf, G, M, Re, W, logdet):
    n = Pp.shape[1]
    p = Re.shape[1]
    constant = (A.shape[0] == 1 and C.shape[0] == 1 and Q.shape[0] == 1 and R.shape[0] == 1
                and S.shape[0] == 1)
    cap = logdet.shape[0]
    all_observed = observed.shape[0] == 0
    correlated = _nonzero(S[0])
    # every temporary once: a step allocates nothing
    obs = np.empty(p, np.int64)
    CP = np.empty((p, n))  # C P, the transpose of P C'
    # row-major X Y' runs through BLAS's slowest kernel: the transposes are formed instead
    At = np.ascontiguousarray(A[0].T)
    Ct = np.ascontiguousarray(C[0].T)
    Reo = np.empty((p, p))  # Re of the observed rows
    Lw = np.empty((p, p))
    Rinv = np.empty((p, p))
    AM = np.empty((n, p))
    SW = np.empty((n, p))
    T = np.empty((n, n))
    T2 = np.empty((n, n))
    root = np.empty((n, 1))
    bound = np.empty((n, 1))
    absA = np.abs(A[0])
    Pp[0] = P0
    change = math.inf
    for k in range(cap):
        Ak = at_step(A, k)
        Ck = at_step(C, k)
        Qk = at_step(Q, k)
        Rk = at_step(R, k)
        Sk = at_step(S, k)
        if k > 0 and S.shape[0] > 1:
            correlated = _nonzero(Sk)
        if k > 0 and A.shape[0] > 1:
            absA = np.abs(Ak)
            At[:] = Ak.T
        if k > 0 and C.shape[0] > 1:
            Ct[:] = Ck.T
        P = Pp[k]
        no = np.int64(0)  # not Literal[int](0): one specialization of the callees
        for r in range(p):
            if all_observed or observed[k, r]:
                obs[no] = r
                no += 1
        gemm(blas, False, False, p, n, n, 1.0, Ck, P, 0.0, CP)
        Rek = Re[k]
        Rek[:] = Rk
        gemm(blas, False, False, p, p, n, 1.0, CP, Ct, 1.0, Rek)
        for a in range(no):
            for b in range(no):
                Reo[a, b] = Rek[obs[a], obs[b]]
        # the inverse by the loops every kernel shares, not LAPACK: OpenBLAS's potrf and potri
        # round differently when two threads call them at once (measured), and a batch on two
        # threads must give the one-thread bits
        ld = spd_inverse(Reo, no, Lw, Rinv)
        if math.isnan(ld):
            return k, k
        logdet[k] = ld
        # W is Re_o^-1 padded with zeros at the missing rows and columns: the products below
        # with all p columns are those of the observed ones, with exact zeros at the others
        Wk = W[k]
        Wk[:] = 0.0
        cond = 0.0
        for a in range(no):
            cond = max(cond, Reo[a, a] * Rinv[a, a])
            for b in range(no):
                Wk[obs[a], obs[b]] = Rinv[a, b]
        Mk = M[k]
        Gk = G[k]
        gemm(blas, True, False, n, p, p, 1.0, CP, Wk, 0.0, Mk)
        gemm(blas, False, False, n, p, n, 1.0, Ak, Mk, 0.0, Gk)
        if correlated:
            AM[:] = Gk
            gemm(blas, False, False, n, p, p, 1.0, Sk, Wk, 0.0, SW)
            gemm(blas, False, False, n, p, p, 1.0, Sk, Wk, 1.0, Gk)
        # Pf = P - M PC'; its entries' rounding is relative to |P| + |M| |PC'|, and an error
        # dM ~ eps cond(Re_o) |M| of the gain enters to first order in this form: it must leave
        # six digits too
        Pfk = Pf[k]
        gemm(blas, False, False, n, n, p, 1.0, Mk, CP, 0.0, T)
        _symmetric_sum(n, P, -1.0, T, Pfk)
        for i in range(n):
            terms = 0.0
            for a in range(p):
                terms += abs(Mk[i, a] * CP[a, i])
            size = abs(P[i, i]) + (1.0 + cond) * terms
            if not Pfk[i, i] >= LOST_RTOL * size:
                return k, -2 - k
        # P+ = A Pf A' + Q - A M S' - S (A M)' - S W S'
        Pn = Pp[k + 1]
        gemm(blas, False, False, n, n, n, 1.0, Ak, Pfk, 0.0, T)
        gemm(blas, False, False, n, n, n, 1.0, T, At, 0.0, T2)
        if correlated and no:
            gemm(blas, False, True, n, n, p, -1.0, AM, Sk, 1.0, T2)
            gemm(blas, False, True, n, n, p, -1.0, Sk, AM, 1.0, T2)
            gemm(blas, False, True, n, n, p, -1.0, SW, Sk, 1.0, T2)
        _symmetric_sum(n, Qk, 1.0, T2, Pn)
        # (A Pf A')_ii is summed from terms bounded by (sum_a |A_ia| sqrt(Pf_aa))^2 (Pf is
        # positive semi-definite: |Pf_ab| <= sqrt(Pf_aa Pf_bb))
        for a in range(n):
            root[a, 0] = math.sqrt(max(Pfk[a, a], 0.0))
        gemm(blas, False, False, n, 1, n, 1.0, absA, root, 0.0, bound)
        for i in range(n):
            size = bound[i, 0] * bound[i, 0] + abs(Qk[i, i])
            if correlated:
                for b in range(p):
                    size += 2.0 * abs(AM[i, b] * Sk[i, b]) + abs(SW[i, b] * Sk[i, b])
            if not Pn[i, i] >= LOST_RTOL * size:
                return k, -2 - k
        if constant:
            previous = change
            # no stop before the last gap: its changes are not needed until the step before
            if k >= last_missing:
                change = relative_change(Pn, P)
            cycle = relative_change(Pn, Pp[k - 1]) if k > last_missing else math.inf
            if k > last_missing and settled(change, previous, cycle):
                Pp[k + 1] = P
                return k + 1, -1
        if k + 1 == N:
            return k + 1, -1
    return -1, -1


@_jit
def _symmetric_sum(n, base, sign, X, out):
    """``out = base + sign (X + X') / 2``, exactly symmetric, ``base`` symmetric: one pass
    instead of a copy, a product accumulated into it and a symmetrization."""
    for i in range(n):
        for j in range(i + 1):
            v = base[i, j] + sign * (0.5 * (X[i, j] + X[j, i]))
            out[i, j] = v
            out[j, i] = v


@_jit
def _nonzero(X):
    """Whether any entry of the matrix X is nonzero."""
    for i in range(X.shape[0]):
        for j in range(X.shape[1]):
            if X[i, j] != 0.0:
                return True
    return False


def rts_covariances(A, C, R, S, y, Pp, Pf, Jk, Ps, rtol):
    """``_kernels.rts_covariances`` through BLAS: same arguments, outputs and return.

    ``J[k] = (P(k|k) A' - M_o S_o') P(k+1|k)^-1`` by a Cholesky solve, and
    ``Ps[k] = P(k|k) + J[k] (Ps[k+1] - P(k+1|k)) J[k]'``: ``O(n^3)`` a step in matrix products,
    where the loop kernel's last product alone is ``n^4``. The matrices are constant (2-D) or
    per step (``as_steps``).
    """
    return rts_covariances_steps(as_steps(A), as_steps(C), as_steps(R), as_steps(S), y, Pp,
                                 Pf, Jk, Ps, rtol)


def rts_covariances_steps(A, C, R, S, y, Pp, Pf, Jk, Ps, rtol):
    """``rts_covariances`` with step k's A, C, R and S, each (N or 1, ., .)."""
    A, C, R, S, Pp, Pf = (np.ascontiguousarray(X) for X in (A, C, R, S, Pp, Pf))
    with threads(Pf.shape[1]):
        return _rts_covariances(routines(), A, C, R, S, y, Pp, Pf, Jk, Ps, rtol)


@_jit
def _rts_covariances(blas, A, C, R, S, y, Pp, Pf, Jk, Ps, rtol):
    N = Pf.shape[0]
    n = Pf.shape[1]
    p = y.shape[1]
    last = N - 1
    At = np.ascontiguousarray(at_step(A, last).T)
    Ct = np.ascontiguousarray(at_step(C, last).T)
    correlated = _nonzero(at_step(S, last))
    Ps[N] = Pp[N]
    # every temporary once: a step allocates nothing but the Cholesky factor
    obs = np.empty(p, np.int64)
    Reo = np.empty((p, p))
    Lw = np.empty((p, p))
    Rinv = np.empty((p, p))
    PCt = np.empty((n, p))
    Rek = np.empty((p, p))
    PCo = np.empty((n, p))
    SoT = np.empty((p, n))
    MR = np.empty((n, p))
    cross = np.empty((n, n))
    corr = np.empty((n, n))
    Linv = np.empty((n, n))
    Pinv = np.empty((n, n))
    D = np.empty((n, n))
    T = np.empty((n, n))
    Jt = np.empty((n, n))
    root = np.empty(n)  # 1 / sqrt(diag P(k+1|k))
    for k in range(N - 1, -1, -1):
        Ck = at_step(C, k)
        Rk = at_step(R, k)
        Sk = at_step(S, k)
        if k < last:
            if A.shape[0] > 1:
                At[:] = at_step(A, k).T
            if C.shape[0] > 1:
                Ct[:] = Ck.T
            if S.shape[0] > 1:
                correlated = _nonzero(Sk)
        # cross = P(k|k) A' - M_o S_o'
        gemm(blas, False, False, n, n, n, 1.0, Pf[k], At, 0.0, cross)
        if correlated:
            no = np.int64(0)  # not Literal[int](0): one specialization of the callees
            for r in range(p):
                if not math.isnan(y[k, r]):
                    obs[no] = r
                    no += 1
            if no > 0:
                gemm(blas, False, False, n, p, n, 1.0, Pp[k], Ct, 0.0, PCt)
                Rek[:] = Rk
                gemm(blas, False, False, p, p, n, 1.0, Ck, PCt, 1.0, Rek)
                for a in range(no):
                    for b in range(no):
                        Reo[a, b] = Rek[obs[a], obs[b]]
                spd_inverse(Reo, no, Lw, Rinv)
                for i in range(n):
                    for a in range(no):
                        PCo[i, a] = PCt[i, obs[a]]
                        SoT[a, i] = Sk[i, obs[a]]
                gemm(blas, False, False, n, no, no, 1.0, PCo, Rinv, 0.0, MR)
                gemm(blas, False, False, n, n, no, -1.0, MR, SoT, 1.0, cross)
        P = Pp[k + 1]
        for i in range(n):
            if not P[i, i] > 0.0:
                return k + 1
            root[i] = 1.0 / math.sqrt(P[i, i])
        # P^-1 through the correlation matrix (unit-free; its conditioning is what the trace
        # test below judges): corr = L L', corr^-1 = L^-T L^-1, trace(corr^-1) = |L^-1|_F^2
        for i in range(n):
            for j in range(n):
                corr[i, j] = P[i, j] * (root[i] * root[j])
                Linv[i, j] = 1.0 if i == j else 0.0
        try:
            L = np.linalg.cholesky(corr)
        except Exception:  # not positive definite
            return k + 1
        solve_lower(blas, n, n, L, Linv)
        trace = 0.0
        for i in range(n):
            for j in range(i + 1):
                trace += Linv[i, j] * Linv[i, j]
        # trace(corr^-1) <= 1 / (n rtol) keeps every eigenvalue of corr above n rtol, which
        # is at least rtol times the largest (corr's trace is n): the inverse is taken only
        # where the generalized inverse would keep every direction too, so that the two
        # routes give one gain (a direction between the cuts, inverted here, made the
        # backward recursion diverge: review)
        if not trace * rtol * n <= 1.0:
            return k + 1
        gemm(blas, True, False, n, n, n, 1.0, Linv, Linv, 0.0, Pinv)
        for i in range(n):
            for j in range(n):
                Pinv[i, j] *= root[i] * root[j]
        J = Jk[k]
        gemm(blas, False, False, n, n, n, 1.0, cross, Pinv, 0.0, J)
        # Ps[k] = P(k|k) + J (Ps[k+1] - P(k+1|k)) J'
        Pn = Ps[k + 1]
        for i in range(n):
            for j in range(n):
                D[i, j] = Pn[i, j] - P[i, j]
                Jt[j, i] = J[i, j]
        gemm(blas, False, False, n, n, n, 1.0, J, D, 0.0, T)
        gemm(blas, False, False, n, n, n, 1.0, T, Jt, 0.0, D)
        _symmetric_sum(n, Pf[k], 1.0, D, Ps[k])
    return -1


def steady_means(A, B, C, D, G, M, W, logdet, y, u, xp, xf, innov, loglik, start,
                 keep_filtered):
    """Steps ``start`` to N - 1 of ``_filter_kernels.means_pass_steps`` with the converged
    gains, through BLAS; arguments as ``_steady_tail.steady_tail`` takes them. The tail must
    be fully observed (the covariance pass stops only after the last gap).

    With the gains fixed the recursion is ``x+ = F x + G y + H u``, ``F = A - G C``,
    ``H = B - G D``: the inputs' part of every step is one matrix product over the whole
    tail, the steps themselves one matrix-vector product each, and the innovations, filtered
    means and log-likelihood terms matrix products over the tail once the means are known.
    The operations differ from the loops' (round-off, not bits), at about a fifth of their
    time for 64 states (measured).
    """
    # BLAS reads rows: a model's matrices keep the order they were given in (Fortran from a
    # DataFrame), and the steady filter's gains are Fortran-ordered; these are small
    A, B, C, D, G, M, W = (np.ascontiguousarray(X) for X in (A, B, C, D, G, M, W))
    with threads(A.shape[0]):
        _steady_means(routines(), A, B, C, D, G, M, W, float(logdet), y, u, xp, xf, innov,
                      loglik, int(start), bool(keep_filtered))


@_jit
def _steady_means(blas, A, B, C, D, G, M, W, logdet, y, u, xp, xf, innov, loglik, start,
                  keep_filtered):
    nser, N, p = y.shape
    n = A.shape[0]
    m = B.shape[1]
    L = N - start
    if L <= 0:
        return
    keep_innov = innov.shape[1] > 0
    su = u.shape[0] > 1
    # the transposes of x+' = x' F' + y' G' + u' H': row-major products of the tail's rows
    F = A.copy()
    gemm(blas, False, False, n, n, p, -1.0, G, C, 1.0, F)
    Ft = np.ascontiguousarray(F.T)
    H = B.copy()
    gemm(blas, False, False, n, m, p, -1.0, G, D, 1.0, H)
    Ht = np.ascontiguousarray(H.T)
    Gt = np.ascontiguousarray(G.T)
    Ct = np.ascontiguousarray(C.T)
    Dt = np.ascontiguousarray(D.T)
    Mt = np.ascontiguousarray(M.T)
    E = np.empty((L, p))
    EW = np.empty((L, p))
    for s_ in range(nser):
        us = s_ if su else 0
        X = xp[s_]
        Y = y[s_, start:]
        U = u[us, start:]
        # xp[k + 1] = drive[k] + xp[k] F', the drive written in place first
        gemm(blas, False, False, L, n, p, 1.0, Y, Gt, 0.0, X[start + 1:])
        if m > 0:  # (an empty inner dimension is a leading dimension of 0 to BLAS)
            gemm(blas, False, False, L, n, m, 1.0, U, Ht, 1.0, X[start + 1:])
        for k in range(start, N):
            gemm(blas, False, False, 1, n, n, 1.0, X[k:k + 1], Ft, 1.0, X[k + 1:k + 2])
        # e = y - C x - D u, xf = x + M e, and the log-likelihood's quadratic forms
        E[:] = Y
        gemm(blas, False, False, L, p, n, -1.0, X[start:N], Ct, 1.0, E)
        if m > 0:
            gemm(blas, False, False, L, p, m, -1.0, U, Dt, 1.0, E)
        if keep_innov:
            innov[s_, start:] = E
        if keep_filtered:
            Xf = xf[s_, start:]
            Xf[:] = X[start:N]
            gemm(blas, False, False, L, n, p, 1.0, E, Mt, 1.0, Xf)
        gemm(blas, False, False, L, p, p, 1.0, E, W, 0.0, EW)
        ll = loglik[s_]
        constant = p * LOG_2PI + logdet
        for k in range(L):
            quad = 0.0
            for r in range(p):
                quad += EW[k, r] * E[k, r]
            ll -= 0.5 * (constant + quad)
        loglik[s_] = ll
