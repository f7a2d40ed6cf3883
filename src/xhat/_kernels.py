"""The compiled time loops.

Every recursion over time lives here, compiled by numba with ``cache=True`` so that a second
process loads the machine code instead of compiling again. The kernels take validated,
C-contiguous float64 arrays and write into arrays the caller allocates, so that a caller can
choose what to keep. Small dense algebra is written out as loops: for the state sizes of
estimation problems (n, p of a few) that beats calling LAPACK per step by an order of magnitude.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_jit = nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")

LOG_2PI = math.log(2.0 * math.pi)


@_jit
def _cholesky_inverse(S: np.ndarray, out: np.ndarray) -> float:
    """Write inv(S) of the symmetric matrix S into out; return log det S, or NaN if not PD."""
    q = S.shape[0]
    Lc = np.zeros((q, q))
    logdet = 0.0
    for j in range(q):
        d = S[j, j]
        for k in range(j):
            d -= Lc[j, k] * Lc[j, k]
        if not d > 0.0:
            return math.nan
        d = math.sqrt(d)
        Lc[j, j] = d
        logdet += 2.0 * math.log(d)
        for i in range(j + 1, q):
            s = S[i, j]
            for k in range(j):
                s -= Lc[i, k] * Lc[j, k]
            Lc[i, j] = s / d
    # inv(Lc) by forward substitution, then inv(S) = inv(Lc)' inv(Lc)
    Li = np.zeros((q, q))
    for j in range(q):
        Li[j, j] = 1.0 / Lc[j, j]
        for i in range(j + 1, q):
            s = 0.0
            for k in range(j, i):
                s -= Lc[i, k] * Li[k, j]
            Li[i, j] = s / Lc[i, i]
    for i in range(q):
        for j in range(i, q):
            s = 0.0
            for k in range(j, q):
                s += Li[k, i] * Li[k, j]
            out[i, j] = s
            out[j, i] = s
    return logdet


@_jit
def kalman_step_loop(A, B, C, D, Q, R, S, y, u, x0, P0,
                     xp, Pp, xf, Pf, gains, innov, innov_cov):
    """The time-varying Kalman filter in predictor form with Joseph-form updates.

    NaN entries of ``y`` are missing measurements: only the observed components enter the
    update. Returns ``(loglik, failed)``: ``failed`` is -1 on success, else the sample index
    whose innovation covariance was not positive definite.
    """
    N, p = y.shape
    n = A.shape[0]
    m = B.shape[1]
    x = x0.copy()
    P = P0.copy()
    loglik = 0.0
    obs = np.empty(p, np.int64)
    PCt = np.empty((n, p))
    Re = np.empty((p, p))
    e = np.empty(p)
    for k in range(N):
        for i in range(n):
            xp[k, i] = x[i]
            for j in range(n):
                Pp[k, i, j] = P[i, j]
        # predicted output and its covariance
        for i in range(n):
            for r in range(p):
                s = 0.0
                for j in range(n):
                    s += P[i, j] * C[r, j]
                PCt[i, r] = s
        no = 0
        for r in range(p):
            yhat = 0.0
            for j in range(m):
                yhat += D[r, j] * u[k, j]
            for j in range(n):
                yhat += C[r, j] * x[j]
            e[r] = y[k, r] - yhat
            for c in range(p):
                s = R[r, c]
                for j in range(n):
                    s += C[r, j] * PCt[j, c]
                Re[r, c] = s
            if not math.isnan(y[k, r]):
                obs[no] = r
                no += 1
        for r in range(p):
            innov[k, r] = e[r]
            for c in range(p):
                innov_cov[k, r, c] = Re[r, c]
        Reo = np.empty((no, no))
        for a in range(no):
            for b in range(no):
                Reo[a, b] = Re[obs[a], obs[b]]
        Rinv = np.empty((no, no))
        logdet = _cholesky_inverse(Reo, Rinv)
        if math.isnan(logdet):
            return math.nan, k
        # filter gain M = P C_o' Re_o^-1 and predictor gain L = (A P C_o' + S_o) Re_o^-1
        M = np.zeros((n, no))
        G = np.zeros((n, no))
        for i in range(n):
            for b in range(no):
                s = 0.0
                for a in range(no):
                    s += PCt[i, obs[a]] * Rinv[a, b]
                M[i, b] = s
        for i in range(n):
            for b in range(no):
                s = 0.0
                for j in range(n):
                    s += A[i, j] * M[j, b]
                for a in range(no):
                    s += S[i, obs[a]] * Rinv[a, b]
                G[i, b] = s
        quad = 0.0
        for a in range(no):
            for b in range(no):
                quad += e[obs[a]] * Rinv[a, b] * e[obs[b]]
        if no > 0:
            loglik -= 0.5 * (no * LOG_2PI + logdet + quad)
        for i in range(n):
            for r in range(p):
                gains[k, i, r] = 0.0
            for b in range(no):
                gains[k, i, obs[b]] = G[i, b]
        # filtered mean and Joseph-form filtered covariance
        ImKC = np.eye(n)
        for i in range(n):
            s = x[i]
            for b in range(no):
                s += M[i, b] * e[obs[b]]
                for j in range(n):
                    ImKC[i, j] -= M[i, b] * C[obs[b], j]
            xf[k, i] = s
        T1 = ImKC @ P @ ImKC.T
        for i in range(n):
            for j in range(n):
                s = T1[i, j]
                for a in range(no):
                    for b in range(no):
                        s += M[i, a] * R[obs[a], obs[b]] * M[j, b]
                T1[i, j] = s
        for i in range(n):
            for j in range(i, n):
                s = 0.5 * (T1[i, j] + T1[j, i])
                Pf[k, i, j] = s
                Pf[k, j, i] = s
        # prediction: x+ = A x + B u + L e,  P+ = (A-LC) P (A-LC)' + Q - S L' - L S' + L R L'
        xn = np.empty(n)
        AmLC = A.copy()
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += A[i, j] * x[j]
            for j in range(m):
                s += B[i, j] * u[k, j]
            for b in range(no):
                s += G[i, b] * e[obs[b]]
                for j in range(n):
                    AmLC[i, j] -= G[i, b] * C[obs[b], j]
            xn[i] = s
        T2 = AmLC @ P @ AmLC.T
        for i in range(n):
            for j in range(n):
                s = T2[i, j] + Q[i, j]
                for a in range(no):
                    s -= S[i, obs[a]] * G[j, a] + G[i, a] * S[j, obs[a]]
                    for b in range(no):
                        s += G[i, a] * R[obs[a], obs[b]] * G[j, b]
                T2[i, j] = s
        for i in range(n):
            x[i] = xn[i]
            for j in range(i, n):
                s = 0.5 * (T2[i, j] + T2[j, i])
                P[i, j] = s
                P[j, i] = s
    for i in range(n):
        xp[N, i] = x[i]
        for j in range(n):
            Pp[N, i, j] = P[i, j]
    return loglik, -1


@_jit
def lti_simulate(A, B, C, D, w, x0, states, outputs):
    """Run ``x[k+1] = A x[k] + B w[k]``, ``z[k] = C x[k] + D w[k]`` over ``w`` (N, q)."""
    N = w.shape[0]
    n = A.shape[0]
    q = w.shape[1]
    r = C.shape[0]
    x = x0.copy()
    xn = np.empty(n)
    for k in range(N):
        for i in range(n):
            states[k, i] = x[i]
        for i in range(r):
            s = 0.0
            for j in range(n):
                s += C[i, j] * x[j]
            for j in range(q):
                s += D[i, j] * w[k, j]
            outputs[k, i] = s
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += A[i, j] * x[j]
            for j in range(q):
                s += B[i, j] * w[k, j]
            xn[i] = s
        for i in range(n):
            x[i] = xn[i]
    for i in range(n):
        states[N, i] = x[i]
