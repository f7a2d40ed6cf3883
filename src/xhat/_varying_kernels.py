"""Compiled recursions of time-varying models: every matrix is read "at step k".

Each matrix argument is a 3-D array whose leading axis is either the record's N steps or 1 (a
constant matrix, the zero-stride case): step k reads ``X[k]`` or ``X[0]`` (``_at``). The
covariance recursion of a time-varying model has no fixed point, so it runs over every step;
the mean recursions and the smoother read the per-step gains it wrote. Small dense algebra is
written out as loops (no allocation per step); from ``LARGE`` states on the covariance pass
runs through BLAS. The conventions, outputs and numerical checks are those of the
time-invariant kernels in ``_filter_kernels``, ``_large_kernels`` and ``_kernels``.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._filter_kernels import LOST_RTOL, _sandwich, _sandwich_size
from ._kernels import _inverse_in_place, _lower_factor, spd_inverse

_jit = nb.njit(cache=True, nogil=True, error_model="numpy")

EPS = np.finfo(np.float64).eps
LOG_2PI = math.log(2.0 * math.pi)


@_jit
def _at(X, k):
    """Step k of a per-step (N, ., .) or constant (1, ., .) matrix."""
    return X[k] if X.shape[0] > 1 else X[0]


@_jit
def covariance_pass(A, C, Q, R, S, P0, observed, Pp, Pf, G, M, Re, W, logdet):
    """The covariance recursion over all N = len(logdet) steps, with step k's matrices.

    Outputs as ``_filter_kernels.covariance_pass`` (``Pp`` (N+1, n, n), the others N long).
    Returns ``failed``: the step whose innovation covariance is not positive definite,
    ``-2 - k`` when a variance of step k lost its accuracy to cancellation, or -1.
    """
    N = logdet.shape[0]
    n = Pp.shape[1]
    p = Re.shape[1]
    all_observed = observed.shape[0] == 0
    P = P0.copy()
    PCt = np.empty((n, p))
    obs = np.empty(p, np.int64)
    Reo = np.empty((p, p))
    Lw = np.empty((p, p))
    Rinv = np.empty((p, p))
    Mo = np.empty((n, p))
    Go = np.empty((n, p))
    F = np.empty((n, n))
    E = np.empty((n, n))
    T = np.empty((n, n))
    Pn = np.empty((n, n))
    for k in range(N):
        Ak = _at(A, k)
        Ck = _at(C, k)
        Qk = _at(Q, k)
        Rk = _at(R, k)
        Sk = _at(S, k)
        for i in range(n):
            for j in range(n):
                Pp[k, i, j] = P[i, j]
        no = 0
        for r in range(p):
            if all_observed or observed[k, r]:
                obs[no] = r
                no += 1
        for i in range(n):
            for r in range(p):
                s = 0.0
                for j in range(n):
                    s += P[i, j] * Ck[r, j]
                PCt[i, r] = s
        for r in range(p):
            for c in range(p):
                s = Rk[r, c]
                for j in range(n):
                    s += Ck[r, j] * PCt[j, c]
                Re[k, r, c] = s
        for a in range(no):
            for b in range(no):
                Reo[a, b] = Re[k, obs[a], obs[b]]
        ld = spd_inverse(Reo, no, Lw, Rinv)
        if math.isnan(ld):
            return k
        logdet[k] = ld
        for r in range(p):
            for c in range(p):
                W[k, r, c] = 0.0
        for a in range(no):
            for b in range(no):
                W[k, obs[a], obs[b]] = Rinv[a, b]
        for i in range(n):
            for b in range(no):
                s = 0.0
                for a in range(no):
                    s += PCt[i, obs[a]] * Rinv[a, b]
                Mo[i, b] = s
        for i in range(n):
            for b in range(no):
                s = 0.0
                for j in range(n):
                    s += Ak[i, j] * Mo[j, b]
                for a in range(no):
                    s += Sk[i, obs[a]] * Rinv[a, b]
                Go[i, b] = s
        for i in range(n):
            for r in range(p):
                G[k, i, r] = 0.0
                M[k, i, r] = 0.0
            for b in range(no):
                G[k, i, obs[b]] = Go[i, b]
                M[k, i, obs[b]] = Mo[i, b]
        # Joseph forms, as in the time-invariant kernel (see there for the checks)
        for i in range(n):
            for j in range(n):
                s = 1.0 if i == j else 0.0
                e = s
                for b in range(no):
                    s -= Mo[i, b] * Ck[obs[b], j]
                    e += abs(Mo[i, b] * Ck[obs[b], j])
                F[i, j] = s
                E[i, j] = e
        _sandwich(F, P, T, Pn)
        for i in range(n):
            for j in range(n):
                s = Pn[i, j]
                for a in range(no):
                    for b in range(no):
                        s += Mo[i, a] * Rk[obs[a], obs[b]] * Mo[j, b]
                T[i, j] = s
        for i in range(n):
            for j in range(n):
                Pf[k, i, j] = 0.5 * (T[i, j] + T[j, i])
        cond = 0.0
        for a in range(no):
            cond = max(cond, Reo[a, a] * Rinv[a, a])
        gain_error = (EPS * cond) ** 2
        for i in range(n):
            size = _sandwich_size(E, F, P, i)
            second = 0.0
            for a in range(no):
                for b in range(no):
                    size += abs(Mo[i, a] * Rk[obs[a], obs[b]] * Mo[i, b])
                    second += abs(Mo[i, a] * Reo[a, b] * Mo[i, b])
            if not Pf[k, i, i] >= LOST_RTOL * size + gain_error * second / 1e-6:
                return -2 - k
        for i in range(n):
            for j in range(n):
                s = Ak[i, j]
                e = abs(s)
                for b in range(no):
                    s -= Go[i, b] * Ck[obs[b], j]
                    e += abs(Go[i, b] * Ck[obs[b], j])
                F[i, j] = s
                E[i, j] = e
        _sandwich(F, P, T, Pn)
        for i in range(n):
            for j in range(n):
                s = Pn[i, j] + Qk[i, j]
                for a in range(no):
                    s -= Sk[i, obs[a]] * Go[j, a] + Go[i, a] * Sk[j, obs[a]]
                    for b in range(no):
                        s += Go[i, a] * Rk[obs[a], obs[b]] * Go[j, b]
                T[i, j] = s
        for i in range(n):
            for j in range(n):
                P[i, j] = 0.5 * (T[i, j] + T[j, i])
        for i in range(n):
            size = _sandwich_size(E, F, Pp[k], i) + abs(Qk[i, i])
            for a in range(no):
                size += 2.0 * abs(Sk[i, obs[a]] * Go[i, a])
                for b in range(no):
                    size += abs(Go[i, a] * Rk[obs[a], obs[b]] * Go[i, b])
            if not P[i, i] >= LOST_RTOL * size:
                return -2 - k
    for i in range(n):
        for j in range(n):
            Pp[N, i, j] = P[i, j]
    return -1


@_jit
def covariance_pass_large(A, C, Q, R, S, P0, observed, Pp, Pf, G, M, Re, W, logdet):
    """``covariance_pass`` through BLAS (the standard form and checks of ``_large_kernels``)."""
    N = logdet.shape[0]
    n = Pp.shape[1]
    p = Re.shape[1]
    all_observed = observed.shape[0] == 0
    P = P0.copy()
    obs = np.empty(p, np.int64)
    Reo = np.empty((p, p))
    Lw = np.empty((p, p))
    Rinv = np.empty((p, p))
    root = np.empty(n)
    for k in range(N):
        Ak = np.ascontiguousarray(_at(A, k))
        Ck = np.ascontiguousarray(_at(C, k))
        Qk = _at(Q, k)
        Rk = _at(R, k)
        Sk = _at(S, k)
        correlated = False
        for i in range(n):
            for r in range(p):
                if Sk[i, r] != 0.0:
                    correlated = True
        Pp[k] = P
        no = 0
        for r in range(p):
            if all_observed or observed[k, r]:
                obs[no] = r
                no += 1
        PCt = P @ np.ascontiguousarray(Ck.T)
        Re[k] = Ck @ PCt + Rk
        for a in range(no):
            for b in range(no):
                Reo[a, b] = Re[k, obs[a], obs[b]]
        ld = spd_inverse(Reo, no, Lw, Rinv)
        if math.isnan(ld):
            return k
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
                return -2 - k
        T = (Ak @ Pf[k]) @ np.ascontiguousarray(Ak.T) + Qk
        if correlated and no:
            T -= AM @ So.T
            T -= So @ AM.T
            T -= SR @ So.T
        for i in range(n):
            for j in range(n):
                P[i, j] = 0.5 * (T[i, j] + T[j, i])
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
                return -2 - k
    Pp[N] = P
    return -1


@_jit
def means_pass(A, B, C, D, G, M, W, logdet, y, u, x0, xp, xf, innov, loglik, keep_filtered):
    """The mean recursion of many series with step k's matrices and gains (from
    ``covariance_pass``): shapes as ``_filter_kernels.means_pass``; NaN in y is missing."""
    nser, N, p = y.shape
    n = xp.shape[2]
    m = u.shape[2]
    keep_innov = innov.shape[1] > 0
    e = np.empty(p)
    x = np.empty(n)
    xn = np.empty(n)
    su = u.shape[0] > 1
    sx = x0.shape[0] > 1
    for s_ in range(nser):
        us = s_ if su else 0
        for i in range(n):
            x[i] = x0[s_ if sx else 0, i]
        ll = 0.0
        for k in range(N):
            Ak = _at(A, k)
            Bk = _at(B, k)
            Ck = _at(C, k)
            Dk = _at(D, k)
            for i in range(n):
                xp[s_, k, i] = x[i]
            nobs = 0
            for r in range(p):
                yr = y[s_, k, r]
                v = yr
                for c in range(m):
                    v -= Dk[r, c] * u[us, k, c]
                for c in range(n):
                    v -= Ck[r, c] * x[c]
                if keep_innov:
                    innov[s_, k, r] = v
                if math.isnan(yr):
                    e[r] = 0.0
                else:
                    e[r] = v
                    nobs += 1
            quad = 0.0
            for r in range(p):
                for c in range(p):
                    quad += e[r] * W[k, r, c] * e[c]
            if nobs > 0:
                ll -= 0.5 * (nobs * LOG_2PI + logdet[k] + quad)
            for i in range(n):
                s = 0.0
                f = x[i]
                for c in range(n):
                    s += Ak[i, c] * x[c]
                for c in range(m):
                    s += Bk[i, c] * u[us, k, c]
                for r in range(p):
                    s += G[k, i, r] * e[r]
                    f += M[k, i, r] * e[r]
                xn[i] = s
                if keep_filtered:
                    xf[s_, k, i] = f
            for i in range(n):
                x[i] = xn[i]
        for i in range(n):
            xp[s_, N, i] = x[i]
        loglik[s_] = ll


@_jit
def rts_covariances(A, C, R, S, y, Pp, Pf, Jk, Ps, rtol):
    """``_kernels.rts_covariances`` with step k's A, C, R and S: the RTS gains ``J[k]`` and
    the smoothed covariances; the same return (the first singular ``P(k+1|k)``, or -1)."""
    N = Pf.shape[0]
    n = Pf.shape[1]
    p = y.shape[1]
    for i in range(n):
        for j in range(n):
            Ps[N, i, j] = Pp[N, i, j]
    work = np.empty(n)
    obs = np.empty(p, np.int64)
    Re = np.empty((p, p))
    Lw = np.empty((p, p))
    Rinv = np.empty((p, p))
    cross = np.empty((n, n))
    Pinv = np.empty((n, n))
    dP = np.empty((n, n))
    for k in range(N - 1, -1, -1):
        Ak = _at(A, k)
        Ck = _at(C, k)
        Rk = _at(R, k)
        Sk = _at(S, k)
        has_cross = False
        for i in range(n):
            for j in range(p):
                if Sk[i, j] != 0.0:
                    has_cross = True
        for i in range(n):
            for j in range(n):
                s = 0.0
                for a in range(n):
                    s += Pf[k, i, a] * Ak[j, a]
                cross[i, j] = s
        if has_cross:
            no = 0
            for r in range(p):
                if not math.isnan(y[k, r]):
                    obs[no] = r
                    no += 1
            if no > 0:
                for a in range(no):
                    for b in range(no):
                        s = Rk[obs[a], obs[b]]
                        for i in range(n):
                            for j in range(n):
                                s += Ck[obs[a], i] * Pp[k, i, j] * Ck[obs[b], j]
                        Re[a, b] = s
                spd_inverse(Re, no, Lw, Rinv)
                for i in range(n):
                    for j in range(n):
                        s = 0.0
                        for a in range(no):
                            pc = 0.0
                            for t in range(n):
                                pc += Pp[k, i, t] * Ck[obs[a], t]
                            for b in range(no):
                                s += pc * Rinv[a, b] * Sk[j, obs[b]]
                        cross[i, j] -= s
        for i in range(n):
            for j in range(n):
                Pinv[i, j] = Pp[k + 1, i, j]
        if not _inverse_in_place(Pinv, work):
            return k + 1
        trace = 0.0
        for i in range(n):
            trace += Pp[k + 1, i, i] * Pinv[i, i]
        if not trace * rtol <= 1.0:
            return k + 1
        J = Jk[k]
        for i in range(n):
            for j in range(n):
                s = 0.0
                for a in range(n):
                    s += cross[i, a] * Pinv[a, j]
                J[i, j] = s
        for i in range(n):
            for j in range(n):
                dP[i, j] = Ps[k + 1, i, j] - Pp[k + 1, i, j]
        for i in range(n):
            for j in range(n):
                s = 0.0
                for a in range(n):
                    for b in range(n):
                        s += J[i, a] * dP[a, b] * J[j, b]
                cross[i, j] = Pf[k, i, j] + s
        for i in range(n):
            for j in range(n):
                Ps[k, i, j] = 0.5 * (cross[i, j] + cross[j, i])
    return -1


@_jit
def sqrt_kalman_loop(A, B, C, D, F, y, u, x0, P0_factor,
                     xp, Pp, xf, Pf, gains, innov, innov_cov):
    """``_kernels.sqrt_kalman_loop`` (the array algorithm) with step k's matrices and noise
    factor ``F[k]`` (``F F' = [[Ry, Sxy'], [Sxy, Qx]]`` of step k). Returns
    ``(loglik, failed)``, ``failed`` the step whose innovation covariance is singular, or -1."""
    N, p = y.shape
    n = xp.shape[1]
    m = u.shape[1]
    x = x0.copy()
    Ps = P0_factor.copy()
    loglik = 0.0
    obs = np.empty(p, np.int64)
    e = np.empty(p)
    for k in range(N):
        Ak = np.ascontiguousarray(_at(A, k))
        Bk = _at(B, k)
        Ck = np.ascontiguousarray(_at(C, k))
        Dk = _at(D, k)
        Fk = _at(F, k)
        P = Ps @ Ps.T
        for i in range(n):
            xp[k, i] = x[i]
            for j in range(n):
                Pp[k, i, j] = 0.5 * (P[i, j] + P[j, i])
        no = 0
        for r in range(p):
            yhat = 0.0
            for j in range(m):
                yhat += Dk[r, j] * u[k, j]
            for j in range(n):
                yhat += Ck[r, j] * x[j]
            e[r] = y[k, r] - yhat
            innov[k, r] = e[r]
            if not math.isnan(y[k, r]):
                obs[no] = r
                no += 1
        CP = Ck @ Ps
        Re_full = CP @ CP.T
        for r in range(p):
            for c in range(p):
                s = Re_full[r, c]
                for j in range(p + n):
                    s += Fk[r, j] * Fk[c, j]
                innov_cov[k, r, c] = s
        width = n + p + n
        pre = np.zeros((no + n, width))
        post = np.zeros((no + n, width))
        for a in range(no):
            for j in range(n):
                pre[a, j] = CP[obs[a], j]
                post[a, j] = CP[obs[a], j]
            for j in range(p + n):
                pre[a, n + j] = Fk[obs[a], j]
                post[a, n + j] = Fk[obs[a], j]
        APs = Ak @ Ps
        for i in range(n):
            for j in range(n):
                pre[no + i, j] = APs[i, j]
                post[no + i, j] = Ps[i, j]
            for j in range(p + n):
                pre[no + i, n + j] = Fk[p + i, j]
        if not np.isfinite(pre).all():
            return math.nan, k
        Lp = _lower_factor(pre)
        Lf = _lower_factor(post)
        z = np.empty(no)
        logdet = 0.0
        for a in range(no):
            d = Lp[a, a]
            if not abs(d) > 0.0:
                return math.nan, k
            s = e[obs[a]]
            for b in range(a):
                s -= Lp[a, b] * z[b]
            z[a] = s / d
            logdet += 2.0 * math.log(abs(d))
        if no > 0:
            quad = 0.0
            for a in range(no):
                quad += z[a] * z[a]
            loglik -= 0.5 * (no * LOG_2PI + logdet + quad)
        for i in range(n):
            for r in range(p):
                gains[k, i, r] = 0.0
        for i in range(n):
            for b in range(no - 1, -1, -1):
                s = Lp[no + i, b]
                for c in range(b + 1, no):
                    s -= gains[k, i, obs[c]] * Lp[c, b]
                gains[k, i, obs[b]] = s / Lp[b, b]
        for i in range(n):
            s = 0.0
            for a in range(no):
                s += Lf[no + i, a] * (z[a] * Lp[a, a] / Lf[a, a])
            xf[k, i] = x[i] + s
        Pfs = np.ascontiguousarray(Lf[no:, no:no + n])
        Pfm = Pfs @ Pfs.T
        for i in range(n):
            for j in range(n):
                Pf[k, i, j] = 0.5 * (Pfm[i, j] + Pfm[j, i])
        xn = np.empty(n)
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += Ak[i, j] * x[j]
            for j in range(m):
                s += Bk[i, j] * u[k, j]
            for a in range(no):
                s += Lp[no + i, a] * z[a]
            xn[i] = s
        x = xn
        Ps = np.ascontiguousarray(Lp[no:, no:no + n])
    P = Ps @ Ps.T
    for i in range(n):
        xp[N, i] = x[i]
        for j in range(n):
            Pp[N, i, j] = 0.5 * (P[i, j] + P[j, i])
    return loglik, -1


@_jit
def simulate(A, B, C, D, u, w, v, x0, states, outputs):
    """``x[k+1] = A[k] x + B[k] u[k] + w[k]``, ``y[k] = C[k] x + D[k] u[k] + v[k]``."""
    N, m = u.shape
    n = states.shape[1]
    p = outputs.shape[1]
    x = x0.copy()
    for k in range(N):
        Ak = _at(A, k)
        Bk = _at(B, k)
        Ck = _at(C, k)
        Dk = _at(D, k)
        for i in range(n):
            states[k, i] = x[i]
        for r in range(p):
            s = v[k, r]
            for j in range(n):
                s += Ck[r, j] * x[j]
            for j in range(m):
                s += Dk[r, j] * u[k, j]
            outputs[k, r] = s
        xn = np.empty(n)
        for i in range(n):
            s = w[k, i]
            for j in range(n):
                s += Ak[i, j] * x[j]
            for j in range(m):
                s += Bk[i, j] * u[k, j]
            xn[i] = s
        x = xn
    for i in range(n):
        states[N, i] = x[i]
