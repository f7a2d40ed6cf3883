"""Compiled Kalman recursions that exploit time invariance.

The covariance recursion of a time-invariant model does not depend on the data, only on which
measurements are missing. ``covariance_pass`` therefore runs it once, without any data, and
stops as soon as it has converged (the predicted covariance repeats to within a few ulps and no
measurement is missing later on); every later step uses the converged gains. ``means_pass``
then runs only the mean recursion, for any number of series at once, reading the gains of step
``min(k, K - 1)``. Small dense algebra is written out as loops over preallocated buffers: no
allocation and no LAPACK call per step.

The recursions read "matrix at step k" (the ``*_steps`` kernels): each matrix is (N, ., .) per
step or (1, ., .) when constant (``_kernels.as_steps``, a stride of zero), so time-varying
models run the same code; only a model with every matrix constant stops at convergence. The
2-D entry points (``covariance_pass``, ``means_pass``) keep the time-invariant callers' form.
"""

from __future__ import annotations

import math

import numpy as np

from . import _steady_tail
from ._kernels import (
    as_steps,
    kernel_jit,
    relative_change_in,
    relative_change_scalar,
    settled,
    spd_inverse,
)
from ._validate import LARGEST  # data values whose square overflows: a compiled constant

_jit = kernel_jit()

LOG_2PI = math.log(2.0 * math.pi)
# A variance smaller than this fraction of the terms it was summed from has lost all but about
# six of its digits to cancellation (eps / 1e-6): the standard recursion is no longer to be
# trusted and the square-root form is needed.
EPS = np.finfo(np.float64).eps
LOST_RTOL = EPS / 1e-6


def covariance_pass(A, C, Q, R, S, P0, observed, last_missing, N,
                    Pp, Pf, G, M, Re, W, logdet):
    """The covariance recursion, stopping at convergence. Returns ``(K, failed)``.

    Writes step j's prior ``Pp[j]``, posterior ``Pf[j]``, predictor gain ``G[j]``, filter
    gain ``M[j]`` (zero columns for missing outputs), innovation covariance ``Re[j]`` (all
    outputs), ``W[j] = Re_o^-1`` (zero-padded) and ``logdet[j] = log det Re_o`` for
    ``j < K``, and ``Pp[K]``. Steps ``k >= K`` equal step ``K - 1``. The arrays have room for
    ``cap = len(logdet) <= N`` steps; ``K = -1`` means convergence was not reached within
    ``cap`` (call again with more room). ``observed`` is (N, p) bool, or (0, p) when nothing is
    missing; ``failed`` is the sample whose innovation covariance is not positive definite,
    ``-2 - k`` when a variance of step k lost its accuracy to cancellation (or its sign), or
    -1.

    One state and one output (the tank, the lab's system) go to ``covariance_pass_scalar``,
    the same operations in the same order without loops: it compiles in a fraction of the
    general kernel's time, which is most of a first run's compile.
    """
    if A.ndim == 2 and A.shape[0] == 1 and C.shape[0] == 1:
        return covariance_pass_scalar(A, C, Q, R, S, P0, observed, last_missing, N,
                                      Pp, Pf, G, M, Re, W, logdet)
    return covariance_pass_loops(A, C, Q, R, S, P0, observed, last_missing, N,
                                 Pp, Pf, G, M, Re, W, logdet)


def covariance_pass_loops(A, C, Q, R, S, P0, observed, last_missing, N,
                          Pp, Pf, G, M, Re, W, logdet):
    """``covariance_pass`` for any number of states and outputs; the matrices constant
    (2-D) or per step (``as_steps``)."""
    return covariance_pass_steps(as_steps(A), as_steps(C), as_steps(Q), as_steps(R),
                                 as_steps(S), P0, observed, last_missing, N,
                                 Pp, Pf, G, M, Re, W, logdet)


@_jit
def covariance_pass_steps(A, C, Q, R, S, P0, observed, last_missing, N,
                          Pp, Pf, G, M, Re, W, logdet):
    """The covariance recursion with step k's matrices, each (N or 1, ., .).

    Outputs and returns as ``covariance_pass``. Only a model whose A, C, Q, R and S are all
    constant has a fixed point to stop at: a time-varying one runs to ``cap`` (or N).
    """
    n = Pp.shape[1]
    p = Re.shape[1]
    constant = (A.shape[0] == 1 and C.shape[0] == 1 and Q.shape[0] == 1 and R.shape[0] == 1
                and S.shape[0] == 1)
    cap = logdet.shape[0]
    all_observed = observed.shape[0] == 0
    P = P0.copy()
    root = np.empty(n)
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
    change = math.inf
    for k in range(cap):
        # step k's matrices by index, a constant one at 0: no view (and no reference
        # count) per matrix and step
        kA = k if A.shape[0] > 1 else 0
        kC = k if C.shape[0] > 1 else 0
        kQ = k if Q.shape[0] > 1 else 0
        kR = k if R.shape[0] > 1 else 0
        kS = k if S.shape[0] > 1 else 0
        for i in range(n):
            for j in range(n):
                Pp[k, i, j] = P[i, j]
        no = np.int64(0)  # not Literal[int](0): one specialization of the callees
        for r in range(p):
            if all_observed or observed[k, r]:
                obs[no] = r
                no += 1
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
                Re[k, r, c] = s
        for a in range(no):
            for b in range(no):
                Reo[a, b] = Re[k, obs[a], obs[b]]
        ld = spd_inverse(Reo, no, Lw, Rinv)
        if math.isnan(ld):
            return k, k
        logdet[k] = ld
        for r in range(p):
            for c in range(p):
                W[k, r, c] = 0.0
        for a in range(no):
            for b in range(no):
                W[k, obs[a], obs[b]] = Rinv[a, b]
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
        for i in range(n):
            for r in range(p):
                G[k, i, r] = 0.0
                M[k, i, r] = 0.0
            for b in range(no):
                G[k, i, obs[b]] = Go[i, b]
                M[k, i, obs[b]] = Mo[i, b]
        # Joseph forms: Pf = (I - M C) P (I - M C)' + M R M',
        # P+ = (A - G C) P (A - G C)' + Q - S G' - G S' + G R G'
        for i in range(n):
            for j in range(n):
                s = 1.0 if i == j else 0.0
                e = s
                for b in range(no):
                    s -= Mo[i, b] * C[kC, obs[b], j]
                    e += abs(Mo[i, b] * C[kC, obs[b], j])
                F[i, j] = s
                E[i, j] = e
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
                Pf[k, i, j] = 0.5 * (T[i, j] + T[j, i])
        # The Joseph form is exact to first order in an error dM of the gain, but not to
        # second: dM Re dM', with |dM| ~ eps cond(Re) |M|; cond of the equilibrated Re (the
        # one a Cholesky solve feels) is at least max_a Re_aa (Re^-1)_aa.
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
            if not Pf[k, i, i] >= LOST_RTOL * size + gain_error * second / 1e-6:
                return k, -2 - k
        for i in range(n):
            for j in range(n):
                s = A[kA, i, j]
                e = abs(s)
                for b in range(no):
                    s -= Go[i, b] * C[kC, obs[b], j]
                    e += abs(Go[i, b] * C[kC, obs[b], j])
                F[i, j] = s
                E[i, j] = e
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
            size = _sandwich_size(E, F, Pp[k], i) + abs(Q[kQ, i, i])
            for a in range(no):
                size += 2.0 * abs(S[kS, i, obs[a]] * Go[i, a])
                for b in range(no):
                    size += abs(Go[i, a] * R[kR, obs[a], obs[b]] * Go[i, b])
            if not P[i, i] >= LOST_RTOL * size:
                return k, -2 - k
        if constant:
            previous = change
            change = relative_change_in(P, Pp[k], root)
            cycle = relative_change_in(P, Pp[k - 1], root) if k > 0 else math.inf
            if k > last_missing and settled(change, previous, cycle):
                for i in range(n):
                    for j in range(n):
                        Pp[k + 1, i, j] = Pp[k, i, j]
                return k + 1, -1
        if k + 1 == N:
            for i in range(n):
                for j in range(n):
                    Pp[k + 1, i, j] = P[i, j]
            return k + 1, -1
    return -1, -1


@_jit
def covariance_pass_scalar(A, C, Q, R, S, P0, observed, last_missing, N,
                           Pp, Pf, G, M, Re, W, logdet):
    """``covariance_pass_loops`` for one state and one output, written out.

    Every expression is the loop kernel's with n = p = 1, term for term and in its order
    (``0.0 + x`` where a loop sum starts from 0.0, which turns -0.0 into 0.0 as the loop
    does), so that the two agree bit for bit; a missing output is ``no = 0``: the loops over
    the observed outputs do nothing.
    """
    a = A[0, 0]
    c = C[0, 0]
    q = Q[0, 0]
    r = R[0, 0]
    sv = S[0, 0]
    cap = logdet.shape[0]
    all_observed = observed.shape[0] == 0
    P = P0[0, 0]
    Rinv = 0.0
    change = math.inf
    for k in range(cap):
        Pp[k, 0, 0] = P
        seen = all_observed or observed[k, 0]
        PCt = 0.0 + P * c
        Re_k = r + c * PCt
        Re[k, 0, 0] = Re_k
        ld = 0.0
        if seen:  # spd_inverse of the 1 x 1 Re_o
            if not 0.0 < Re_k < math.inf:
                return k, k
            d = math.sqrt(Re_k)
            ld = 0.0 + 2.0 * math.log(d)
            inv = 1.0 / d
            Rinv = 0.0 + inv * inv
        logdet[k] = ld
        W[k, 0, 0] = Rinv if seen else 0.0
        Mo = 0.0
        Go = 0.0
        if seen:
            Mo = 0.0 + PCt * Rinv
            Go = (0.0 + a * Mo) + sv * Rinv
        G[k, 0, 0] = Go
        M[k, 0, 0] = Mo
        # Joseph forms, as in the loop kernel
        F = 1.0
        E = 1.0
        if seen:
            F = F - Mo * c
            E = E + abs(Mo * c)
        Pn = 0.0 + (0.0 + F * P) * F
        T = Pn
        if seen:
            T = T + Mo * r * Mo
        Pf_k = 0.5 * (T + T)
        Pf[k, 0, 0] = Pf_k
        cond = 0.0
        if seen:
            cond = max(cond, Re_k * Rinv)
        gain_error = (EPS * cond) ** 2
        size = 0.0 + E * (0.0 + abs(P) * abs(F))
        second = 0.0
        if seen:
            size += abs(Mo * r * Mo)
            second += abs(Mo * Re_k * Mo)
        if not Pf_k >= LOST_RTOL * size + gain_error * second / 1e-6:
            return k, -2 - k
        F = a
        E = abs(F)
        if seen:
            F = F - Go * c
            E = E + abs(Go * c)
        Pn = 0.0 + (0.0 + F * P) * F
        T = Pn + q
        if seen:
            T = T - (sv * Go + Go * sv)
            T = T + Go * r * Go
        P_prior = P
        P = 0.5 * (T + T)
        size = (0.0 + E * (0.0 + abs(P_prior) * abs(F))) + abs(q)
        if seen:
            size += 2.0 * abs(sv * Go)
            size += abs(Go * r * Go)
        if not P >= LOST_RTOL * size:
            return k, -2 - k
        previous = change
        change = relative_change_scalar(P, P_prior)
        cycle = relative_change_scalar(P, Pp[k - 1, 0, 0]) if k > 0 else math.inf
        if k > last_missing and settled(change, previous, cycle):
            Pp[k + 1, 0, 0] = P_prior
            return k + 1, -1
        if k + 1 == N:
            Pp[k + 1, 0, 0] = P
            return k + 1, -1
    return -1, -1


@_jit
def _sandwich_size(E, F, P, i):
    """``(E |P| |F|')_ii``, ``E`` the sizes of the terms each entry of F was summed from: it
    bounds the rounding error of ``(F P F')_ii`` (a small multiple of eps times this),
    including what F itself lost to cancellation (``I - M C`` when M C is nearly I)."""
    n = F.shape[0]
    s = 0.0
    for a in range(n):
        t = 0.0
        for b in range(n):
            t += abs(P[a, b]) * abs(F[i, b])
        s += E[i, a] * t
    return s


@_jit
def _sandwich(F, P, T, out):
    """out = F P F' (T scratch)."""
    n = F.shape[0]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for a in range(n):
                s += F[i, a] * P[a, j]
            T[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for a in range(n):
                s += T[i, a] * F[j, a]
            out[i, j] = s


def means_pass(A, B, C, D, G, M, W, logdet, K, y, u, x0, xp, xf, innov, loglik, keep_filtered):
    """The mean recursion of many series with gains from ``covariance_pass``.

    ``y`` (S, N, p), ``u`` (S or 1, N, m), ``x0`` (S or 1, n); outputs ``xp`` (S, N+1, n),
    ``xf`` (S, N, n) when ``keep_filtered``, ``innov`` (S, N, p) (or (S, 0, p) to skip),
    ``loglik`` (S,). Step k uses the gains of step ``min(k, K - 1)``; NaN in y is missing.
    A, B, C and D are constant (2-D) or per step (``as_steps``). A long converged tail of a
    small model runs in ``_steady_tail``'s kernel compiled for its sizes (the same bits).
    """
    from . import _large_kernels  # (which imports this module)

    nser, N, p = y.shape
    n = A.shape[0]
    start = max(K - 1, 0)
    constant = A.ndim == 2 and B.ndim == 2 and C.ndim == 2 and D.ndim == 2 and start < N
    tail = constant and _steady_tail.use_tail(n, p, B.shape[1], nser * (N - start))
    # a larger model's converged tail through BLAS, when nothing in it is missing
    blas = constant and not tail and n >= _large_kernels.MEANS_FROM and \
        not np.isnan(y[:, start:]).any()
    means_pass_steps(as_steps(A), as_steps(B), as_steps(C), as_steps(D), G, M, W, logdet, K,
                     y, u, x0, xp, xf, innov, loglik, keep_filtered,
                     start if tail or blas else N)
    if tail or blas:
        j = K - 1
        finish = _steady_tail.steady_tail if tail else _large_kernels.steady_means
        finish(A, B, C, D, G[j], M[j], W[j], logdet[j], y, u, xp, xf, innov, loglik, start,
               keep_filtered)


@_jit
def means_pass_steps(A, B, C, D, G, M, W, logdet, K, y, u, x0, xp, xf, innov, loglik,
                     keep_filtered, stop=-1):
    """``means_pass`` with step k's matrices, each (N or 1, ., .), and the gains of step
    ``min(k, K - 1)``; only steps before ``stop`` when it is given (``xp[:, stop]`` then
    holds the next prediction and ``loglik`` the sum so far)."""
    nser, N, p = y.shape
    if stop >= 0:
        N = stop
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
            j = k if k < K else K - 1
            # step k's matrices by index, a constant one at 0: no view (and no reference
            # count) per matrix and step
            kA = k if A.shape[0] > 1 else 0
            kB = k if B.shape[0] > 1 else 0
            kC = k if C.shape[0] > 1 else 0
            kD = k if D.shape[0] > 1 else 0
            for i in range(n):
                xp[s_, k, i] = x[i]
            nobs = 0
            for r in range(p):
                yr = y[s_, k, r]
                v = yr
                for c in range(m):
                    v -= D[kD, r, c] * u[us, k, c]
                for c in range(n):
                    v -= C[kC, r, c] * x[c]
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
                    quad += e[r] * W[j, r, c] * e[c]
            if nobs > 0:
                ll -= 0.5 * (nobs * LOG_2PI + logdet[j] + quad)
            for i in range(n):
                s = 0.0
                f = x[i]
                for c in range(n):
                    s += A[kA, i, c] * x[c]
                for c in range(m):
                    s += B[kB, i, c] * u[us, k, c]
                for r in range(p):
                    s += G[j, i, r] * e[r]
                    f += M[j, i, r] * e[r]
                xn[i] = s
                if keep_filtered:
                    xf[s_, k, i] = f
            for i in range(n):
                x[i] = xn[i]
        for i in range(n):
            xp[s_, N, i] = x[i]
        loglik[s_] = ll


@_jit
def estimator_pass(A, Bu, By, C, Du, Dy, u, y, x0, out):
    """An LTI system driven by two inputs: ``x+ = A x + Bu u + By y``,
    ``z = C x + Du u + Dy y``, for many series: ``u`` (S or 1, N, m), ``y`` (S, N, p),
    ``x0`` (S or 1, n), ``out`` (S, N, q)."""
    nser, N, p = y.shape
    n = A.shape[0]
    m = Bu.shape[1]
    q = C.shape[0]
    x = np.empty(n)
    xn = np.empty(n)
    su = u.shape[0] > 1
    sx = x0.shape[0] > 1
    for s_ in range(nser):
        us = s_ if su else 0
        for i in range(n):
            x[i] = x0[s_ if sx else 0, i]
        for k in range(N):
            for i in range(q):
                s = 0.0
                for c in range(n):
                    s += C[i, c] * x[c]
                for c in range(m):
                    s += Du[i, c] * u[us, k, c]
                for c in range(p):
                    s += Dy[i, c] * y[s_, k, c]
                out[s_, k, i] = s
            for i in range(n):
                s = 0.0
                for c in range(n):
                    s += A[i, c] * x[c]
                for c in range(m):
                    s += Bu[i, c] * u[us, k, c]
                for c in range(p):
                    s += By[i, c] * y[s_, k, c]
                xn[i] = s
            for i in range(n):
                x[i] = xn[i]


@_jit
def means_pass_scalar(A, B, C, D, G, M, W, logdet, K, y, u, x0, xp, xf, innov, loglik,
                      keep_filtered):
    """``means_pass`` written out for one state, one output and at most one input.

    The tank is the lab's system and the commonest long record; without the inner loops the
    recursion is a handful of fused multiply-adds a step.
    """
    nser, N, _ = y.shape
    a = A[0, 0]
    c = C[0, 0]
    has_u = B.shape[1] == 1
    b = B[0, 0] if has_u else 0.0
    d = D[0, 0] if has_u else 0.0
    keep_innov = innov.shape[1] > 0
    su = u.shape[0] > 1
    sx = x0.shape[0] > 1
    Kc = min(K, N)
    for s_ in range(nser):
        us = s_ if su else 0
        x = x0[s_ if sx else 0, 0]
        ll = 0.0
        quad = 0.0
        nobs = 0
        for k in range(N):
            j = k if k < Kc else Kc - 1
            uk = u[us, k, 0] if has_u else 0.0
            yk = y[s_, k, 0]
            xp[s_, k, 0] = x
            v = yk - c * x - d * uk
            if keep_innov:
                innov[s_, k, 0] = v
            if math.isnan(yk):
                if keep_filtered:
                    xf[s_, k, 0] = x
                x = a * x + b * uk
            else:
                if keep_filtered:
                    xf[s_, k, 0] = x + M[j, 0, 0] * v
                quad += v * v * W[j, 0, 0]
                ll += logdet[j]
                nobs += 1
                x = a * x + b * uk + G[j, 0, 0] * v
        xp[s_, N, 0] = x
        loglik[s_] = -0.5 * (nobs * LOG_2PI + ll + quad)


@_jit
def mhe_store(data, h, Nw, y, u):
    """Check a sample and put it in the doubled ring buffer ``data`` (2 Nw, p + m) at h.

    Returns 0 (stored), 1 (stored, y has a missing entry), 2 (y infinite), 3 (u not finite),
    5 (y too large to square) or 6 (u too large); nothing is stored for 2, 3, 5 and 6.
    """
    p = y.shape[0]
    m = u.shape[0]
    status = 0
    for i in range(p):
        if math.isnan(y[i]):
            status = 1
        elif math.isinf(y[i]):
            return 2
        elif abs(y[i]) > LARGEST:
            return 5
    for i in range(m):
        if not math.isfinite(u[i]):
            return 3
        if abs(u[i]) > LARGEST:
            return 6
    for i in range(p):
        data[h, i] = y[i]
        data[h + Nw, i] = y[i]
    for i in range(m):
        data[h, p + i] = u[i]
        data[h + Nw, p + i] = u[i]
    return status


@_jit
def mhe_mapped(Kx, Kd, data, start, L, xbar, out):
    """``out = Kx xbar + Kd vec(data[start:start + L])``: the unconstrained window estimate."""
    n = Kx.shape[0]
    q = data.shape[1]
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += Kx[i, j] * xbar[j]
        for r in range(L):
            for c in range(q):
                s += Kd[i, r * q + c] * data[start + r, c]
        out[i] = s


@_jit
def mhe_qp_data(G, g0, A, data, start, L, xbar, out):
    """The window QP's vectors, and whether its unconstrained minimizer is already feasible.

    ``out = g0 + G [xbar; vec(data[start:start + L])]`` stacks the unconstrained minimizer X
    (K n), the linear term rhs (K n) and the bounds lo, hi (r each). Returns True when
    ``lo <= A X <= hi``, in which case X solves the constrained QP as well.
    """
    n = xbar.shape[0]
    q = data.shape[1]
    for i in range(out.shape[0]):
        s = g0[i]
        for j in range(n):
            s += G[i, j] * xbar[j]
        col = n
        for r in range(L):
            for c in range(q):
                s += G[i, col] * data[start + r, c]
                col += 1
        out[i] = s
    Kn = A.shape[1]
    r = A.shape[0]
    for i in range(r):
        ax = 0.0
        for j in range(Kn):
            ax += A[i, j] * out[j]
        if ax < out[2 * Kn + i] or ax > out[2 * Kn + r + i]:
            return False
    return True


@_jit
def mhe_fast_step(data, h, Nw, y, u, Kx, Kd, xbar, out):
    """Store a sample and, unless it has a missing entry, apply the window map in one call.

    The steady state of a streaming MHE without constraints: ``mhe_store`` followed by
    ``mhe_mapped`` over the full window ending at slot h. Returns ``mhe_store``'s status; the
    estimate is written to ``out`` only for status 0.
    """
    status = mhe_store(data, h, Nw, y, u)
    if status == 0:
        mhe_mapped(Kx, Kd, data, h + 1, Nw, xbar, out)
    return status


@_jit
def estimator_pass_scalar(A, Bu, By, C, Du, Dy, u, y, x0, out):
    """``estimator_pass`` for one state, one output and at most one input (two outputs:
    the output estimate and the state estimate), written out."""
    nser, N, _ = y.shape
    has_u = Bu.shape[1] == 1
    a = A[0, 0]
    bu = Bu[0, 0] if has_u else 0.0
    by = By[0, 0]
    c0, c1 = C[0, 0], C[1, 0]
    du0 = Du[0, 0] if has_u else 0.0
    du1 = Du[1, 0] if has_u else 0.0
    dy0, dy1 = Dy[0, 0], Dy[1, 0]
    su = u.shape[0] > 1
    sx = x0.shape[0] > 1
    for s_ in range(nser):
        us = s_ if su else 0
        x = x0[s_ if sx else 0, 0]
        for k in range(N):
            uk = u[us, k, 0] if has_u else 0.0
            yk = y[s_, k, 0]
            out[s_, k, 0] = c0 * x + du0 * uk + dy0 * yk
            out[s_, k, 1] = c1 * x + du1 * uk + dy1 * yk
            x = a * x + bu * uk + by * yk


@_jit
def qp_finish(x, lam, lo, hi, box, out):
    """The window's last state from a QP solution ``x``, projected on the state box when
    ``box`` (bounds at the end of ``lo``, ``hi``' first ``len(x)`` entries), into ``out``;
    returns whether any constraint is active (a nonzero multiplier)."""
    n = out.shape[0]
    K = x.shape[0]
    for i in range(n):
        v = x[K - n + i]
        if box:
            v = min(max(v, lo[K - n + i]), hi[K - n + i])
        out[i] = v
    for i in range(lam.shape[0]):
        if lam[i] != 0.0:
            return True
    return False
