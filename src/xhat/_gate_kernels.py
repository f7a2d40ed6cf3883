"""The compiled recursion of a gated Kalman filter (:mod:`xhat.gating`).

A gate makes the observation pattern depend on the data: whether sample k is used depends on
its innovation, which depends on every earlier decision through the covariance. So the
covariance and the mean recursions of a gated series cannot be separated as the ungated filter
separates them (:mod:`xhat._filter_kernels`): ``gated_pass`` runs both in one pass over one
series, step by step: predict, test the innovation, update with the rows that passed.

The arithmetic of every step is that of ``covariance_pass_steps`` and ``means_pass_steps``
term for term and in their order, restricted to the accepted rows, so that a gated run equals
the ungated filter run on the record with the rejected samples set to NaN (to round-off: that
filter stops its covariance recursion at convergence after the last gap, this one never does,
since a later rejection may come).
"""

from __future__ import annotations

import math

import numpy as np

from ._filter_kernels import EPS, LOG_2PI, LOST_RTOL, _sandwich, _sandwich_size
from ._kernels import kernel_jit, spd_inverse

_jit = kernel_jit()


@_jit
def gated_pass(A, B, C, D, Q, R, S, P0, y, u, x0, thresholds, by_component,
               xp, xf, innov, Pp, Pf, G, Re, rejected):
    """One series of the gated filter. Returns ``(log_likelihood, failed)``.

    The matrices are (N or 1, ., .), read at step k (``_kernels.as_steps``); ``y`` (N, p)
    with NaN for missing, ``u`` (N, m), ``x0`` (n,), ``P0`` (n, n). ``thresholds[j]`` is the
    gate on a chi-square statistic with j degrees of freedom: the whole observed sub-vector's
    ``e' Re_o^-1 e > thresholds[no]`` rejects the sample, or (``by_component``) each
    observed ``e_r^2 > thresholds[1] Re_rr`` rejects component r. Outputs: ``xp`` (N+1, n),
    ``xf`` (N, n), ``rejected`` (N, p) bool (all written); ``innov`` (N, p), ``Pp``
    (N+1, n, n), ``Pf`` (N, n, n), ``G`` (N, n, p, zero columns for the rows not used) and
    ``Re`` (N, p, p) written when they have N rows (zero rows: not kept). ``failed`` as in
    ``covariance_pass``: the sample whose innovation covariance (over the rows tested) is not
    positive definite, ``-2 - k`` when a variance of step k lost its accuracy, or -1.
    """
    N, p = y.shape
    n = x0.shape[0]
    m = u.shape[1]
    keep = Pp.shape[0] > 0
    keep_innov = innov.shape[0] > 0
    P = P0.copy()
    x = x0.copy()
    xn = np.empty(n)
    v = np.empty(p)
    PCt = np.empty((n, p))
    Rek = np.empty((p, p))
    obs = np.empty(p, np.int64)
    e = np.empty(p)
    Reo = np.empty((p, p))
    Lw = np.empty((p, p))
    Rinv = np.empty((p, p))
    Mo = np.empty((n, p))
    Go = np.empty((n, p))
    F = np.empty((n, n))
    E = np.empty((n, n))
    T = np.empty((n, n))
    Pn = np.empty((n, n))
    Pk = np.empty((n, n))
    ll = 0.0
    for k in range(N):
        kA = k if A.shape[0] > 1 else 0
        kB = k if B.shape[0] > 1 else 0
        kC = k if C.shape[0] > 1 else 0
        kD = k if D.shape[0] > 1 else 0
        kQ = k if Q.shape[0] > 1 else 0
        kR = k if R.shape[0] > 1 else 0
        kS = k if S.shape[0] > 1 else 0
        for i in range(n):
            xp[k, i] = x[i]
            for j in range(n):
                Pk[i, j] = P[i, j]
                if keep:
                    Pp[k, i, j] = P[i, j]
        # the innovation, as means_pass_steps forms it
        for r in range(p):
            val = y[k, r]
            for c in range(m):
                val -= D[kD, r, c] * u[k, c]
            for c in range(n):
                val -= C[kC, r, c] * x[c]
            v[r] = val
            rejected[k, r] = False
            if keep_innov:
                innov[k, r] = val
        # its covariance, as covariance_pass_steps forms it
        for i in range(n):
            for r in range(p):
                s = 0.0
                for j in range(n):
                    s += P[i, j] * C[kC, r, j]
                PCt[i, r] = s
        for r in range(p):
            for c in range(p):
                s = R[kR, r, c]
                for j in range(n):
                    s += C[kC, r, j] * PCt[j, c]
                Rek[r, c] = s
                if keep:
                    Re[k, r, c] = s
        # the rows tested: observed ones, and with by_component only those within the gate
        no = np.int64(0)
        for r in range(p):
            if not math.isnan(y[k, r]):
                if by_component and Rek[r, r] > 0.0 and \
                        not v[r] * v[r] <= thresholds[1] * Rek[r, r]:
                    rejected[k, r] = True
                else:
                    obs[no] = r
                    no += 1
        for a in range(no):
            e[a] = v[obs[a]]
            for b in range(no):
                Reo[a, b] = Rek[obs[a], obs[b]]
        ld = spd_inverse(Reo, no, Lw, Rinv)
        if math.isnan(ld):
            return ll, k
        quad = 0.0
        for a in range(no):
            for b in range(no):
                quad += e[a] * Rinv[a, b] * e[b]
        if not by_component and no > 0 and not quad <= thresholds[no]:
            for a in range(no):
                rejected[k, obs[a]] = True
            no = np.int64(0)
            ld = spd_inverse(Reo, no, Lw, Rinv)
            quad = 0.0
        if no > 0:
            ll -= 0.5 * (no * LOG_2PI + ld + quad)
        # M_o = P C_o' Re_o^-1, G_o = (A P C_o' + S_o) Re_o^-1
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
                    s += A[kA, i, j] * Mo[j, b]
                for a in range(no):
                    s += S[kS, i, obs[a]] * Rinv[a, b]
                Go[i, b] = s
        if keep:
            for i in range(n):
                for r in range(p):
                    G[k, i, r] = 0.0
                for b in range(no):
                    G[k, i, obs[b]] = Go[i, b]
        # the means, as means_pass_steps updates them
        for i in range(n):
            s = 0.0
            f = x[i]
            for c in range(n):
                s += A[kA, i, c] * x[c]
            for c in range(m):
                s += B[kB, i, c] * u[k, c]
            for a in range(no):
                s += Go[i, a] * e[a]
                f += Mo[i, a] * e[a]
            xn[i] = s
            xf[k, i] = f
        for i in range(n):
            x[i] = xn[i]
        # Joseph forms and their accuracy tests, as covariance_pass_steps
        for i in range(n):
            for j in range(n):
                s = 1.0 if i == j else 0.0
                ee = s
                for b in range(no):
                    s -= Mo[i, b] * C[kC, obs[b], j]
                    ee += abs(Mo[i, b] * C[kC, obs[b], j])
                F[i, j] = s
                E[i, j] = ee
        _sandwich(F, P, T, Pn)
        for i in range(n):
            for j in range(n):
                s = Pn[i, j]
                for a in range(no):
                    for b in range(no):
                        s += Mo[i, a] * R[kR, obs[a], obs[b]] * Mo[j, b]
                T[i, j] = s
        for i in range(n):
            for j in range(n):
                if keep:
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
                    size += abs(Mo[i, a] * R[kR, obs[a], obs[b]] * Mo[i, b])
                    second += abs(Mo[i, a] * Reo[a, b] * Mo[i, b])
            if not 0.5 * (T[i, i] + T[i, i]) >= LOST_RTOL * size + gain_error * second / 1e-6:
                return ll, -2 - k
        for i in range(n):
            for j in range(n):
                s = A[kA, i, j]
                ee = abs(s)
                for b in range(no):
                    s -= Go[i, b] * C[kC, obs[b], j]
                    ee += abs(Go[i, b] * C[kC, obs[b], j])
                F[i, j] = s
                E[i, j] = ee
        _sandwich(F, P, T, Pn)
        for i in range(n):
            for j in range(n):
                s = Pn[i, j] + Q[kQ, i, j]
                for a in range(no):
                    s -= S[kS, i, obs[a]] * Go[j, a] + Go[i, a] * S[kS, j, obs[a]]
                    for b in range(no):
                        s += Go[i, a] * R[kR, obs[a], obs[b]] * Go[j, b]
                T[i, j] = s
        for i in range(n):
            for j in range(n):
                P[i, j] = 0.5 * (T[i, j] + T[j, i])
        for i in range(n):
            size = _sandwich_size(E, F, Pk, i) + abs(Q[kQ, i, i])
            for a in range(no):
                size += 2.0 * abs(S[kS, i, obs[a]] * Go[i, a])
                for b in range(no):
                    size += abs(Go[i, a] * R[kR, obs[a], obs[b]] * Go[i, b])
            if not P[i, i] >= LOST_RTOL * size:
                return ll, -2 - k
    for i in range(n):
        xp[N, i] = x[i]
        if keep:
            for j in range(n):
                Pp[N, i, j] = P[i, j]
    return ll, -1
