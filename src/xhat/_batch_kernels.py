"""Compiled full-information estimation: the block-tridiagonal normal equations in one pass.

The Hessian of the full-information cost depends on the model and on which measurements are
missing, not on their values, so its block LDL' factorization is computed once and shared by
every series of a batch; each series then costs one forward and one backward substitution.
"""

from __future__ import annotations

import math

import numpy as np

from ._kernels import (
    at_step,
    kernel_jit,
    relative_change_in,
    relative_change_scalar,
    settled,
    spd_inverse,
)

_jit = kernel_jit()


def factor(pattern, Hkk, Hnn, Hoff, P0inv, last_missing, Dinv, Mk, kept):
    """Block LDL' of the Hessian: ``Dinv[k] = D[k]^-1``, ``Mk[k] = H[k+1, k] D[k]^-1``.

    ``H[k, k] = Hkk[c_k] + Hnn[c_{k-1}]`` (with ``P0^-1`` at k = 0 and no ``Hkk`` at k = N),
    ``H[k+1, k] = Hoff[c_k]``; ``D[k+1] = H[k+1, k+1] - Mk[k] H[k+1, k]'``. Like the Riccati
    recursion it is (the information filter), D converges; once it repeats to a few ulps after
    the last missing sample, the interior blocks stop changing. ``Dinv`` has N + 2 slots:
    slots ``0..Kc`` hold blocks ``0..Kc`` and every interior block ``k > Kc`` equals slot Kc;
    the last block (k = N, which has no ``Hkk``) goes to slot N + 1. Returns ``(Kc, failed)``;
    ``kept[0]`` is the least fraction ``D[k]_ii / H[k, k]_ii`` of a pivot's diagonal that the
    elimination left (a small one is digits lost to cancellation: the normal equations of noise
    far smaller than the states' uncertainty, which the covariance form does not suffer).

    One state (the tank) goes to ``factor_scalar``, the loop kernel's operations without the
    loops: a fraction of its compile time on a first run.
    """
    kernel = factor_scalar if Dinv.shape[1] == 1 else factor_loops
    return kernel(pattern, Hkk, Hnn, Hoff, P0inv, last_missing, Dinv, Mk, kept)


@_jit
def factor_loops(pattern, Hkk, Hnn, Hoff, P0inv, last_missing, Dinv, Mk, kept):
    """``factor`` for any number of states."""
    N = Mk.shape[0]
    n = Dinv.shape[1]
    D = np.empty((n, n))
    L = np.empty((n, n))
    root = np.empty(n)
    Kc = N  # until converged, every block has its own slot
    k = 0
    change = math.inf
    kept[0] = 1.0
    while True:
        last = k == N
        slot = N + 1 if last else k
        prev = min(k - 1, Kc)
        for i in range(n):
            for j in range(n):
                s = P0inv[i, j] if k == 0 else Hnn[pattern[k - 1], i, j]
                if not last:
                    s += Hkk[pattern[k], i, j]
                h = s
                if k > 0:
                    c = pattern[k - 1]
                    for a in range(n):
                        s -= Mk[prev, i, a] * Hoff[c, j, a]
                D[i, j] = s
                if i == j and h > 0.0:
                    kept[0] = min(kept[0], s / h)
        for i in range(n):
            for j in range(i + 1, n):
                s = 0.5 * (D[i, j] + D[j, i])
                D[i, j] = s
                D[j, i] = s
        if math.isnan(spd_inverse(D, n, L, Dinv[slot])):
            return Kc, k
        if last:
            return Kc, -1
        c = pattern[k]
        for i in range(n):
            for j in range(n):
                s = 0.0
                for a in range(n):
                    s += Hoff[c, i, a] * Dinv[slot, a, j]
                Mk[slot, i, j] = s
        if k > max(last_missing, 0) and Kc == N:
            previous = change
            change = relative_change_in(Dinv[k], Dinv[k - 1], root)
            cycle = relative_change_in(Dinv[k], Dinv[k - 2], root) if k > 1 else math.inf
            if settled(change, previous, cycle):
                Kc = k
                k = N  # every later interior block equals this one; only the last remains
                continue
        k += 1


@_jit
def factor_scalar(pattern, Hkk, Hnn, Hoff, P0inv, last_missing, Dinv, Mk, kept):
    """``factor_loops`` for one state, term for term and in its order (``spd_inverse`` of a
    1 x 1 block is ``0.0 + (1 / sqrt(d))^2``), so that the two agree bit for bit."""
    N = Mk.shape[0]
    Kc = N
    k = 0
    change = math.inf
    kept[0] = 1.0
    while True:
        last = k == N
        slot = N + 1 if last else k
        prev = min(k - 1, Kc)
        s = P0inv[0, 0] if k == 0 else Hnn[pattern[k - 1], 0, 0]
        if not last:
            s += Hkk[pattern[k], 0, 0]
        h = s
        if k > 0:
            s -= Mk[prev, 0, 0] * Hoff[pattern[k - 1], 0, 0]
        if h > 0.0:
            kept[0] = min(kept[0], s / h)
        if not 0.0 < s < math.inf:
            return Kc, k
        inv = 1.0 / math.sqrt(s)
        Dinv[slot, 0, 0] = 0.0 + inv * inv
        if last:
            return Kc, -1
        Mk[slot, 0, 0] = 0.0 + Hoff[pattern[k], 0, 0] * Dinv[slot, 0, 0]
        if k > max(last_missing, 0) and Kc == N:
            previous = change
            change = relative_change_scalar(Dinv[k, 0, 0], Dinv[k - 1, 0, 0])
            cycle = relative_change_scalar(Dinv[k, 0, 0], Dinv[k - 2, 0, 0]) if k > 1 \
                else math.inf
            if settled(change, previous, cycle):
                Kc = k
                k = N  # every later interior block equals this one; only the last remains
                continue
        k += 1


@_jit
def covariances(Dinv, Mk, Kc, cov):
    """Diagonal blocks of ``H^-1``: ``cov[k] = Dinv[k] + Mk[k]' cov[k+1] Mk[k]``.

    In the interior (``k >= Kc``, constant blocks) the backward recursion converges too; once
    it repeats to a few ulps the rest of the interior is filled with that value.
    """
    N = Mk.shape[0]
    n = Dinv.shape[1]
    T = np.empty((n, n))
    root = np.empty(n)
    change = math.inf
    for i in range(n):
        for j in range(n):
            cov[N, i, j] = Dinv[N + 1, i, j]
    k = N - 1
    while k >= 0:
        j_ = min(k, Kc)
        for i in range(n):
            for j in range(n):
                s = 0.0
                for a in range(n):
                    s += cov[k + 1, i, a] * Mk[j_, a, j]
                T[i, j] = s
        for i in range(n):
            for j in range(i, n):
                s = Dinv[j_, i, j]
                for a in range(n):
                    s += Mk[j_, a, i] * T[a, j]
                cov[k, i, j] = s
                cov[k, j, i] = s
        if k > Kc and k < N - 2:
            previous = change
            change = relative_change_in(cov[k], cov[k + 1], root)
            done = settled(change, previous, relative_change_in(cov[k], cov[k + 2], root))
        else:
            done = False
        if done:
            # Written out: the broadcasting slice assignment ``cov[Kc:k] = cov[k]`` compiles
            # numba's generic broadcast with its error formatting, ~2.5 s of a cold first run.
            for r in range(Kc, k):
                for i in range(n):
                    for j in range(n):
                        cov[r, i, j] = cov[k, i, j]
            k = Kc - 1
            continue
        k -= 1


@_jit
def solve(pattern, Ju_next, Jy_next, Ju_k, Jy_k, W, Dinv, Mk, Kc, A, B, C, D, P0inv,
          y, u, x0, X, w, v, cost):
    """Estimates, noises and costs of many series with the shared factorization.

    ``rhs[k] = (Ju_k u_k + Jy_k y_k) + (Ju_next u_{k-1} + Jy_next y_{k-1})`` (plus
    ``P0^-1 x0`` at k = 0), forward ``z[k] = rhs[k] - Mk[k-1] z[k-1]``, backward
    ``X[k] = Dinv[k] z[k] - Mk[k]' X[k+1]``. Missing (NaN) measurements contribute nothing;
    their ``v`` is NaN. ``cost`` is the lab's J. A, B, C and D are per step (N, ., .) or
    constant (1, ., .) (``_kernels.as_steps``), as the residuals read them; the blocks are
    per pattern, or per step with ``pattern = arange(N)`` for a time-varying model.
    """
    nser, N, p = y.shape
    n = A.shape[1]
    m = B.shape[2]
    su = u.shape[0] > 1
    sx = x0.shape[0] > 1
    z = np.empty((N + 1, n))
    t = np.empty(n)
    r = np.empty(n + p)
    for s_ in range(nser):
        us = s_ if su else 0
        xs = s_ if sx else 0
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += P0inv[i, j] * x0[xs, j]
            z[0, i] = acc
        for k in range(N):
            c = pattern[k]
            for i in range(n):
                a_k = 0.0
                a_n = 0.0
                for j in range(m):
                    a_k += Ju_k[c, i, j] * u[us, k, j]
                    a_n += Ju_next[c, i, j] * u[us, k, j]
                for j in range(p):
                    yj = y[s_, k, j]
                    if not math.isnan(yj):
                        a_k += Jy_k[c, i, j] * yj
                        a_n += Jy_next[c, i, j] * yj
                z[k, i] += a_k
                t[i] = a_n
            # z[k] is complete: z[k+1] starts as rhs part from step k minus Mk[k] z[k]
            j_ = min(k, Kc)
            for i in range(n):
                acc = t[i]
                for j in range(n):
                    acc -= Mk[j_, i, j] * z[k, j]
                z[k + 1, i] = acc
        for k in range(N, -1, -1):
            slot = N + 1 if k == N else min(k, Kc)
            for i in range(n):
                acc = 0.0
                for j in range(n):
                    acc += Dinv[slot, i, j] * z[k, j]
                if k < N:
                    for j in range(n):
                        acc -= Mk[slot, j, i] * X[s_, k + 1, j]
                t[i] = acc
            for i in range(n):
                X[s_, k, i] = t[i]
        # noises and the cost
        total = 0.0
        for i in range(n):
            d0 = X[s_, 0, i] - x0[xs, i]
            for j in range(n):
                total += d0 * P0inv[i, j] * (X[s_, 0, j] - x0[xs, j])
        for k in range(N):
            c = pattern[k]
            kA = k if A.shape[0] > 1 else 0
            kB = k if B.shape[0] > 1 else 0
            kC = k if C.shape[0] > 1 else 0
            kD = k if D.shape[0] > 1 else 0
            for i in range(n):
                acc = X[s_, k + 1, i]
                for j in range(n):
                    acc -= A[kA, i, j] * X[s_, k, j]
                for j in range(m):
                    acc -= B[kB, i, j] * u[us, k, j]
                w[s_, k, i] = acc
                r[i] = acc
            for i in range(p):
                acc = y[s_, k, i]
                for j in range(n):
                    acc -= C[kC, i, j] * X[s_, k, j]
                for j in range(m):
                    acc -= D[kD, i, j] * u[us, k, j]
                v[s_, k, i] = acc
                r[n + i] = 0.0 if math.isnan(acc) else acc
            for i in range(n + p):
                for j in range(n + p):
                    total += r[i] * W[c, i, j] * r[j]
        cost[s_] = total


@_jit
def solve_scalar(pattern, Ju_next, Jy_next, Ju_k, Jy_k, W, Dinv, Mk, Kc, A, B, C, D, P0inv,
                 y, u, x0, X, w, v, cost):
    """``solve`` written out for one state, one output and at most one input."""
    nser, N, _ = y.shape
    a = A[0, 0]
    c = C[0, 0]
    has_u = B.shape[1] == 1
    b = B[0, 0] if has_u else 0.0
    d = D[0, 0] if has_u else 0.0
    su = u.shape[0] > 1
    sx = x0.shape[0] > 1
    p0 = P0inv[0, 0]
    npat = Ju_k.shape[0]
    # per-pattern scalars as flat arrays; per-step gains of the converged tail as locals
    juk = Ju_k[:, 0, 0] if has_u else np.zeros(npat)
    jun = Ju_next[:, 0, 0] if has_u else np.zeros(npat)
    jyk = Jy_k[:, 0, 0]
    jyn = Jy_next[:, 0, 0]
    w00 = W[:, 0, 0]
    w01 = W[:, 0, 1]
    w11 = W[:, 1, 1]
    mk = Mk[:, 0, 0]
    dv = Dinv[:, 0, 0]
    z = np.empty(N + 1)
    zero_u = np.zeros(N)
    for s_ in range(nser):
        uk_ = u[s_ if su else 0, :, 0] if has_u else zero_u
        yk_ = y[s_, :, 0]
        Xs = X[s_, :, 0]
        ws = w[s_, :, 0]
        vs = v[s_, :, 0]
        x0s = x0[s_ if sx else 0, 0]
        zk = p0 * x0s
        if npat == 1 and (jyk[0] != 0.0 or jyn[0] != 0.0):  # no gaps: one set of weights
            juk0, jun0, jyk0, jyn0 = juk[0], jun[0], jyk[0], jyn[0]
            for k in range(N):
                uk = uk_[k]
                yk = yk_[k]
                zk += juk0 * uk + jyk0 * yk
                z[k] = zk
                zk = jun0 * uk + jyn0 * yk - mk[k if k < Kc else Kc] * zk
        else:
            for k in range(N):
                pc = pattern[k]
                uk = uk_[k]
                yk = yk_[k]
                a_k = juk[pc] * uk
                a_n = jun[pc] * uk
                if yk == yk:  # not NaN
                    a_k += jyk[pc] * yk
                    a_n += jyn[pc] * yk
                zk += a_k
                z[k] = zk
                zk = a_n - mk[k if k < Kc else Kc] * zk
        # backward substitution, with the noises and the cost of each step on the way
        xk = dv[N + 1] * zk
        Xs[N] = xk
        total = 0.0
        for k in range(N - 1, -1, -1):
            j = k if k < Kc else Kc
            x_next = xk
            xk = dv[j] * z[k] - mk[j] * x_next
            Xs[k] = xk
            pc = pattern[k]
            uk = uk_[k]
            wk = x_next - a * xk - b * uk
            vk = yk_[k] - c * xk - d * uk
            ws[k] = wk
            vs[k] = vk
            if vk == vk:
                total += wk * w00[pc] * wk + 2.0 * wk * w01[pc] * vk + vk * w11[pc] * vk
            else:
                total += wk * w00[pc] * wk
        d0 = xk - x0s
        total += d0 * p0 * d0
        cost[s_] = total


@_jit
def step_blocks(A, B, C, D, W, which, Hkk, Hnn, Hoff, Ju_next, Jy_next, Ju_k, Jy_k):
    """The normal-equation blocks of every step of a time-varying model, as ``batch``'s
    ``_step_weights`` forms those of one pattern: with ``G = [A_k; C_k]``, ``BD = [B_k; D_k]``
    and the step's weight ``W[which[k]]`` (zero at missing outputs), ``Hkk = G' W G``,
    ``Hnn = W_xx``, ``Hoff = -W_x. G``, ``Ju_next = W_x. BD``, ``Jy_next = -W_xy``,
    ``Ju_k = -G' W BD``, ``Jy_k = G' W_.y``. A, B, C, D per step or constant
    (``as_steps``); each output (N, ., .)."""
    N = which.shape[0]
    n = Hkk.shape[1]
    p = C.shape[1]
    m = B.shape[2]
    d = n + p
    G = np.empty((d, n))
    BD = np.empty((d, m))
    GtW = np.empty((n, d))
    for k in range(N):
        Ak, Bk, Ck, Dk = at_step(A, k), at_step(B, k), at_step(C, k), at_step(D, k)
        Wk = W[which[k]]
        for i in range(n):
            for j in range(n):
                G[i, j] = Ak[i, j]
            for j in range(m):
                BD[i, j] = Bk[i, j]
        for i in range(p):
            for j in range(n):
                G[n + i, j] = Ck[i, j]
            for j in range(m):
                BD[n + i, j] = Dk[i, j]
        for i in range(n):
            for b in range(d):
                s = 0.0
                for a in range(d):
                    s += G[a, i] * Wk[a, b]
                GtW[i, b] = s
        for i in range(n):
            for j in range(n):
                s = 0.0
                h = 0.0
                for b in range(d):
                    s += GtW[i, b] * G[b, j]
                    h += Wk[i, b] * G[b, j]
                Hkk[k, i, j] = s
                Hnn[k, i, j] = Wk[i, j]
                Hoff[k, i, j] = -h
            for j in range(m):
                s = 0.0
                h = 0.0
                for b in range(d):
                    s += GtW[i, b] * BD[b, j]
                    h += Wk[i, b] * BD[b, j]
                Ju_k[k, i, j] = -s
                Ju_next[k, i, j] = h
            for j in range(p):
                Jy_k[k, i, j] = GtW[i, n + j]
                Jy_next[k, i, j] = -Wk[i, n + j]
