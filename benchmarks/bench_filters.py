"""Reference Kalman filters the suite compares xhat with.

Conventions (LAB.md section 0): ``xp[k] = x(k|k-1)`` for k = 0..N with ``xp[0] = x0``,
``xf[k] = x(k|k)`` for k = 0..N-1; covariances likewise. filterpy's ``x`` after ``update`` is
``x(k|k)`` and after ``predict`` ``x(k+1|k)``; pykalman's ``filter`` returns ``x(k|k)``.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _solve_spd(S, Bt, out, work):
    """out = Bt S^-1 for symmetric positive definite S (p, p) and Bt (n, p), by Cholesky."""
    p = S.shape[0]
    n = Bt.shape[0]
    for j in range(p):
        d = S[j, j]
        for k in range(j):
            d -= work[j, k] * work[j, k]
        d = np.sqrt(d)
        work[j, j] = d
        for i in range(j + 1, p):
            t = S[i, j]
            for k in range(j):
                t -= work[i, k] * work[j, k]
            work[i, j] = t / d
    for r in range(n):
        # solve L z = b, then L' w = z, with b = Bt[r]
        for i in range(p):
            t = Bt[r, i]
            for k in range(i):
                t -= work[i, k] * out[r, k]
            out[r, i] = t / work[i, i]
        for i in range(p - 1, -1, -1):
            t = out[r, i]
            for k in range(i + 1, p):
                t -= work[k, i] * out[r, k]
            out[r, i] = t / work[i, i]


@nb.njit(cache=True)
def numba_full_recursion(A, B, C, Q, R, y, u, x0, P0):
    """The plain time-varying recursion at every step (no convergence shortcut), Joseph-form
    measurement update, written as loops over preallocated buffers. Returns ``xp, Pp, xf,
    Pf``."""
    N, p = y.shape
    n = A.shape[0]
    m = B.shape[1]
    xp = np.empty((N + 1, n))
    Pp = np.empty((N + 1, n, n))
    xf = np.empty((N, n))
    Pf = np.empty((N, n, n))
    x = x0.copy()
    P = P0.copy()
    PCt = np.empty((n, p))
    S = np.empty((p, p))
    M = np.empty((n, p))
    work = np.zeros((p, p))
    e = np.empty(p)
    F = np.empty((n, n))
    T = np.empty((n, n))
    Z = np.empty((n, n))
    xk = np.empty(n)
    for k in range(N):
        xp[k] = x
        Pp[k] = P
        for i in range(n):
            for r in range(p):
                t = 0.0
                for j in range(n):
                    t += P[i, j] * C[r, j]
                PCt[i, r] = t
        for r in range(p):
            for c in range(p):
                t = R[r, c]
                for j in range(n):
                    t += C[r, j] * PCt[j, c]
                S[r, c] = t
        _solve_spd(S, PCt, M, work)  # M = P C' S^-1
        for r in range(p):
            t = y[k, r]
            for j in range(n):
                t -= C[r, j] * x[j]
            e[r] = t
        for i in range(n):
            t = x[i]
            for r in range(p):
                t += M[i, r] * e[r]
            xk[i] = t
        for i in range(n):
            for j in range(n):
                t = 1.0 if i == j else 0.0
                for r in range(p):
                    t -= M[i, r] * C[r, j]
                F[i, j] = t
        for i in range(n):  # T = F P
            for j in range(n):
                t = 0.0
                for a in range(n):
                    t += F[i, a] * P[a, j]
                T[i, j] = t
        for i in range(n):  # Z = T F' + M R M'
            for j in range(n):
                t = 0.0
                for a in range(n):
                    t += T[i, a] * F[j, a]
                for a in range(p):
                    for b in range(p):
                        t += M[i, a] * R[a, b] * M[j, b]
                Z[i, j] = t
        for i in range(n):
            for j in range(n):
                Pf[k, i, j] = 0.5 * (Z[i, j] + Z[j, i])
        xf[k] = xk
        for i in range(n):
            t = 0.0
            for j in range(n):
                t += A[i, j] * xk[j]
            for c in range(m):
                t += B[i, c] * u[k, c]
            x[i] = t
        for i in range(n):  # T = A Pf
            for j in range(n):
                t = 0.0
                for a in range(n):
                    t += A[i, a] * Pf[k, a, j]
                T[i, j] = t
        for i in range(n):  # Z = T A' + Q
            for j in range(n):
                t = Q[i, j]
                for a in range(n):
                    t += T[i, a] * A[j, a]
                Z[i, j] = t
        for i in range(n):
            for j in range(n):
                P[i, j] = 0.5 * (Z[i, j] + Z[j, i])
    xp[N] = x
    Pp[N] = P
    return xp, Pp, xf, Pf


def numpy_loop(A, B, C, Q, R, y, u, x0, P0):
    """What a user writes with numpy: one Python iteration per step."""
    N = y.shape[0]
    n = A.shape[0]
    xp = np.empty((N + 1, n))
    Pp = np.empty((N + 1, n, n))
    xf = np.empty((N, n))
    Pf = np.empty((N, n, n))
    eye = np.eye(n)
    x = np.array(x0, dtype=float)
    P = np.array(P0, dtype=float)
    for k in range(N):
        xp[k] = x
        Pp[k] = P
        S = C @ P @ C.T + R
        M = np.linalg.solve(S, C @ P).T
        x = x + M @ (y[k] - C @ x)
        F = eye - M @ C
        P = F @ P @ F.T + M @ R @ M.T
        xf[k] = x
        Pf[k] = P
        x = A @ x + B @ u[k]
        P = A @ P @ A.T + Q
    xp[N] = x
    Pp[N] = P
    return xp, Pp, xf, Pf


def filterpy_loop(filterpy_kalman, A, B, C, Q, R, y, u, x0, P0):
    """filterpy's KalmanFilter, ``update`` then ``predict`` per step."""
    N, p = y.shape
    n = A.shape[0]
    m = B.shape[1]
    kf = filterpy_kalman.KalmanFilter(dim_x=n, dim_z=p, dim_u=m)
    kf.F = A.copy()
    kf.B = B.copy()
    kf.H = C.copy()
    kf.Q = Q.copy()
    kf.R = R.copy()
    kf.x = np.array(x0, dtype=float).reshape(n, 1)
    kf.P = np.array(P0, dtype=float).copy()
    xp = np.empty((N + 1, n))
    Pp = np.empty((N + 1, n, n))
    xf = np.empty((N, n))
    Pf = np.empty((N, n, n))
    uc = u.reshape(N, m, 1)
    zc = y.reshape(N, p, 1)
    update, predict = kf.update, kf.predict
    for k in range(N):
        xp[k] = kf.x[:, 0]
        Pp[k] = kf.P
        update(zc[k])
        xf[k] = kf.x[:, 0]
        Pf[k] = kf.P
        predict(u=uc[k])
    xp[N] = kf.x[:, 0]
    Pp[N] = kf.P
    return xp, Pp, xf, Pf


def pykalman_filter(pykalman, A, B, C, Q, R, y, u, x0, P0):
    """pykalman's ``KalmanFilter.filter``: filtered means and covariances, ``x(k|k)``."""
    kf = pykalman.KalmanFilter(
        transition_matrices=A, observation_matrices=C, transition_covariance=Q,
        observation_covariance=R, transition_offsets=u @ B.T,
        observation_offsets=np.zeros(C.shape[0]), initial_state_mean=np.asarray(x0, float),
        initial_state_covariance=P0)
    return kf.filter(y)
