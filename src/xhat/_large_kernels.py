"""The covariance recursion of larger models, through BLAS.

``_filter_kernels.covariance_pass`` writes small dense algebra out as loops: no call overhead,
the fastest for a few states. Its cost grows as ``n^3 + n^2 p^2`` per step in scalar loops, and
a record with gaps cannot stop at convergence, so a model of dozens of states with missing
measurements spent milliseconds a step. This pass computes the same recursion with matrix
products that numba hands to BLAS (tens of GFlop/s), in the standard form

    Pf = P - M_o (P C_o')',     P+ = A Pf A' + Q - A M_o S_o' - S_o (A M_o)' - S_o Re_o^-1 S_o'

which equals the Joseph forms of the small kernel in exact arithmetic, at ``2 n^3 + O(n^2 p)``
per step. Its checks are the small kernel's: a variance that has lost all but six digits to
cancellation, relative to the sizes of the terms it was summed from (here bounds of them, and
with the gain's error to first order, as the standard form needs), stops the pass and asks for
the square-root form.
"""

from __future__ import annotations

import math

import numpy as np

from ._filter_kernels import LOST_RTOL
from ._kernels import as_steps, at_step, kernel_jit, relative_change, settled, spd_inverse

_jit = kernel_jit()


def covariance_pass(A, C, Q, R, S, P0, observed, last_missing, N,
                    Pp, Pf, G, M, Re, W, logdet):
    """``_filter_kernels.covariance_pass`` through BLAS: same arguments, outputs and returns;
    the matrices constant (2-D) or per step (``as_steps``)."""
    return covariance_pass_steps(as_steps(A), as_steps(C), as_steps(Q), as_steps(R),
                                 as_steps(S), P0, observed, last_missing, N,
                                 Pp, Pf, G, M, Re, W, logdet)


@_jit
def covariance_pass_steps(A, C, Q, R, S, P0, observed, last_missing, N,
                          Pp, Pf, G, M, Re, W, logdet):
    """``covariance_pass`` with step k's matrices, each (N or 1, ., .); as the loop kernel's
    ``covariance_pass_steps``, only a model with every matrix constant stops at convergence."""
    n = Pp.shape[1]
    p = Re.shape[1]
    constant = (A.shape[0] == 1 and C.shape[0] == 1 and Q.shape[0] == 1 and R.shape[0] == 1
                and S.shape[0] == 1)
    cap = logdet.shape[0]
    all_observed = observed.shape[0] == 0
    # the transposes (and whether w and v are correlated) once for a constant matrix
    At = np.ascontiguousarray(A[0].T)
    Ct = np.ascontiguousarray(C[0].T)
    correlated = _nonzero(S[0])
    P = P0.copy()
    obs = np.empty(p, np.int64)
    Reo = np.empty((p, p))
    Lw = np.empty((p, p))
    Rinv = np.empty((p, p))
    root = np.empty(n)
    change = math.inf
    for k in range(cap):
        Ak = at_step(A, k)
        Ck = at_step(C, k)
        Qk = at_step(Q, k)
        Rk = at_step(R, k)
        Sk = at_step(S, k)
        if k > 0:
            if A.shape[0] > 1:
                At = np.ascontiguousarray(Ak.T)
            if C.shape[0] > 1:
                Ct = np.ascontiguousarray(Ck.T)
            if S.shape[0] > 1:
                correlated = _nonzero(Sk)
        Pp[k] = P
        no = np.int64(0)  # not Literal[int](0): one specialization of the callees
        for r in range(p):
            if all_observed or observed[k, r]:
                obs[no] = r
                no += 1
        PCt = P @ Ct
        Re[k] = Ck @ PCt + Rk
        for a in range(no):
            for b in range(no):
                Reo[a, b] = Re[k, obs[a], obs[b]]
        ld = spd_inverse(Reo, no, Lw, Rinv)
        if math.isnan(ld):
            return k, k
        logdet[k] = ld
        W[k] = 0.0
        for a in range(no):
            for b in range(no):
                W[k, obs[a], obs[b]] = Rinv[a, b]
        PCo = np.empty((n, no))
        So = np.empty((n, no))
        for i in range(n):
            for a in range(no):
                PCo[i, a] = PCt[i, obs[a]]
                So[i, a] = Sk[i, obs[a]]
        Ri = np.ascontiguousarray(Rinv[:no, :no])
        Mo = PCo @ Ri
        AM = Ak @ Mo
        SR = So @ Ri
        G[k] = 0.0
        M[k] = 0.0
        for i in range(n):
            for b in range(no):
                G[k, i, obs[b]] = AM[i, b] + SR[i, b]
                M[k, i, obs[b]] = Mo[i, b]
        # Pf = P - M_o PC_o'; its entries' rounding is relative to |P| + |M_o| |PC_o'|, and an
        # error dM ~ eps cond(Re_o) |M| of the gain enters to first order in this form: it must
        # leave six digits too
        T = P - Mo @ PCo.T
        cond = 0.0
        for a in range(no):
            cond = max(cond, Reo[a, a] * Rinv[a, a])
        for i in range(n):
            for j in range(n):
                Pf[k, i, j] = 0.5 * (T[i, j] + T[j, i])
        for i in range(n):
            terms = 0.0
            for a in range(no):
                terms += abs(Mo[i, a] * PCo[i, a])
            size = abs(P[i, i]) + (1.0 + cond) * terms
            if not Pf[k, i, i] >= LOST_RTOL * size:
                return k, -2 - k
        T = (Ak @ Pf[k]) @ At + Qk
        if correlated and no:
            T -= AM @ So.T
            T -= So @ AM.T
            T -= SR @ So.T
        for i in range(n):
            for j in range(n):
                P[i, j] = 0.5 * (T[i, j] + T[j, i])
        # (A Pf A')_ii is summed from terms bounded by (sum_a |A_ia| sqrt(Pf_aa))^2 (Pf is
        # positive semi-definite: |Pf_ab| <= sqrt(Pf_aa Pf_bb))
        for a in range(n):
            root[a] = math.sqrt(max(Pf[k, a, a], 0.0))
        for i in range(n):
            s = 0.0
            for a in range(n):
                s += abs(Ak[i, a]) * root[a]
            size = s * s + abs(Qk[i, i])
            if correlated:
                for b in range(no):
                    size += 2.0 * abs(AM[i, b] * So[i, b]) + abs(SR[i, b] * So[i, b])
            if not P[i, i] >= LOST_RTOL * size:
                return k, -2 - k
        if constant:
            previous = change
            # no stop before the last gap: its changes are not needed until the step before
            if k >= last_missing:
                change = relative_change(P, Pp[k])
            cycle = relative_change(P, Pp[k - 1]) if k > last_missing else math.inf
            if k > last_missing and settled(change, previous, cycle):
                Pp[k + 1] = Pp[k]
                return k + 1, -1
        if k + 1 == N:
            Pp[k + 1] = P
            return k + 1, -1
    return -1, -1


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


@_jit
def rts_covariances_steps(A, C, R, S, y, Pp, Pf, Jk, Ps, rtol):
    """``rts_covariances`` with step k's A, C, R and S, each (N or 1, ., .)."""
    N = Pf.shape[0]
    n = Pf.shape[1]
    p = y.shape[1]
    last = N - 1
    At = np.ascontiguousarray(at_step(A, last).T)
    Ct = np.ascontiguousarray(at_step(C, last).T)
    correlated = _nonzero(at_step(S, last))
    Ps[N] = Pp[N]
    obs = np.empty(p, np.int64)
    Reo = np.empty((p, p))
    Lw = np.empty((p, p))
    Rinv = np.empty((p, p))
    for k in range(N - 1, -1, -1):
        Ck = at_step(C, k)
        Rk = at_step(R, k)
        Sk = at_step(S, k)
        if k < last:
            if A.shape[0] > 1:
                At = np.ascontiguousarray(at_step(A, k).T)
            if C.shape[0] > 1:
                Ct = np.ascontiguousarray(Ck.T)
            if S.shape[0] > 1:
                correlated = _nonzero(Sk)
        cross = Pf[k] @ At
        if correlated:
            no = np.int64(0)  # not Literal[int](0): one specialization of the callees
            for r in range(p):
                if not math.isnan(y[k, r]):
                    obs[no] = r
                    no += 1
            if no > 0:
                PCt = Pp[k] @ Ct
                Re = Ck @ PCt + Rk
                for a in range(no):
                    for b in range(no):
                        Reo[a, b] = Re[obs[a], obs[b]]
                spd_inverse(Reo, no, Lw, Rinv)
                PCo = np.empty((n, no))
                SoT = np.empty((no, n))
                for i in range(n):
                    for a in range(no):
                        PCo[i, a] = PCt[i, obs[a]]
                        SoT[a, i] = Sk[i, obs[a]]
                cross -= (PCo @ np.ascontiguousarray(Rinv[:no, :no])) @ SoT
        P = np.ascontiguousarray(Pp[k + 1])
        root = np.empty(n)
        for i in range(n):
            if not P[i, i] > 0.0:
                return k + 1
            root[i] = math.sqrt(P[i, i])
        corr = P / np.outer(root, root)
        # P^-1 through the correlation matrix (unit-free; its conditioning is what the trace
        # test below judges)
        try:
            L = np.linalg.cholesky(corr)
        except Exception:  # not positive definite
            return k + 1
        Linv = np.linalg.inv(L)
        inv_corr = Linv.T @ Linv
        trace = 0.0
        for i in range(n):
            trace += inv_corr[i, i]
        if not trace * rtol <= 1.0:
            return k + 1
        Pinv = inv_corr / np.outer(root, root)
        J = cross @ Pinv
        Jk[k] = J
        T = Pf[k] + (J @ (Ps[k + 1] - Pp[k + 1])) @ np.ascontiguousarray(J.T)
        for i in range(n):
            for j in range(n):
                Ps[k, i, j] = 0.5 * (T[i, j] + T[j, i])
    return -1
