"""The compiled time loops.

Every recursion over time lives here, compiled by numba with ``cache=True`` so that a second
process loads the machine code instead of compiling again. The kernels take validated,
C-contiguous float64 arrays and write into arrays the caller allocates, so that a caller can
choose what to keep. Small dense algebra is written out as loops: for the state sizes of
estimation problems (n, p of a few) that beats calling LAPACK per step by an order of magnitude.
"""

from __future__ import annotations

import math
from typing import Any

import numba as nb
import numpy as np
from numba.core import config
from numba.core.compiler_lock import global_compiler_lock

# LLVM's optimization level for the kernels. Their loops run over a few states, where -O3's
# vectorizer and unroller find nothing to win: every benchmark runs as fast at -O1, with the
# same bits, and a cold start compiles a tenth faster. (The level is numba's process-wide
# setting, changed only while the compiler lock is held, for a kernel's own compilation.)
OPT_LEVEL = 1


def kernel_jit(**options: Any) -> Any:
    """``numba.njit(cache=True, nogil=True, error_model="numpy", **options)``, each
    specialization compiled at LLVM level :data:`OPT_LEVEL` (loaded from numba's cache when
    it is there)."""
    decorate = nb.njit(cache=True, nogil=True, error_model="numpy", **options)

    def jit(fn: Any) -> Any:
        dispatcher = decorate(fn)
        compile_ = dispatcher.compile

        def compile(sig: Any) -> Any:
            with global_compiler_lock:
                saved = config.OPT
                config.OPT = type(saved)(OPT_LEVEL)
                try:
                    return compile_(sig)
                finally:
                    config.OPT = saved

        dispatcher.compile = compile  # numba calls self.compile: cold calls and callers' typing
        return dispatcher

    return jit


_jit = kernel_jit(fastmath=False)

LOG_2PI = math.log(2.0 * math.pi)


def as_steps(X: np.ndarray) -> np.ndarray:
    """A model matrix as the kernels that read "matrix at step k" take it: (N, ., .) per step
    as given, a constant (., .) as (1, ., .) (a view: a stride of zero along the steps).

    Examples
    --------
    >>> import numpy as np
    >>> as_steps(np.eye(2)).shape, as_steps(np.zeros((5, 2, 2))).shape
    ((1, 2, 2), (5, 2, 2))
    """
    return np.ascontiguousarray(X if X.ndim == 3 else X[None])


@_jit
def at_step(X, k):
    """Step k of a per-step (N, ., .) or constant (1, ., .) matrix: one kernel serves
    time-invariant and time-varying models, a constant matrix read at index 0 every step."""
    return X[k if X.shape[0] > 1 else 0]


@_jit
def spd_inverse(S, no, L, out):
    """inv(S[:no, :no]) into out[:no, :no] through the Cholesky factor L (scratch, at least
    no x no); returns log det S, or NaN when S is not positive definite. No allocation: the
    one small-matrix inverse every recursion shares."""
    logdet = 0.0
    for j in range(no):
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not 0.0 < d < math.inf:
            return math.nan
        d = math.sqrt(d)
        L[j, j] = d
        logdet += 2.0 * math.log(d)
        for i in range(j + 1, no):
            s = S[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    # out = inv(L)' inv(L); first inv(L) into the strict upper part-free buffer out (lower)
    for j in range(no):
        out[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, no):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * out[k, j]
            out[i, j] = s / L[i, i]
    for i in range(no):
        for j in range(i, no):
            s = 0.0
            for k in range(j, no):
                s += out[k, i] * out[k, j]
            L[i, j] = s  # reuse the upper triangle of L as scratch for the product
    for i in range(no):
        for j in range(i, no):
            out[i, j] = L[i, j]
            out[j, i] = L[i, j]
    return logdet


# A recursion whose relative step, times the geometric tail 1 / (1 - ratio) of the steps still
# to come, is below this has converged: what remains is round-off.
CONVERGED_RTOL = 8 * np.finfo(np.float64).eps


@_jit
def relative_change(new, old):
    """``max_ij |new_ij - old_ij| / sqrt(new_ii new_jj)`` of two symmetric semi-definite
    matrices: each entry's change in the units of its own variances, so that a state of
    variance 1e-6 next to one of 1e4 is judged on its own scale. A change where the diagonal
    is zero counts as infinite; no change there counts as none."""
    return relative_change_in(new, old, np.empty(new.shape[0]))


@_jit
def relative_change_in(new, old, root):
    """``relative_change`` with ``root`` (n,) as scratch: a recursion that tests every step
    allocates nothing (an allocation costs as much as the test of a small matrix)."""
    n = new.shape[0]
    for i in range(n):
        root[i] = math.sqrt(abs(new[i, i]))
    worst = 0.0
    for i in range(n):
        for j in range(n):
            d = abs(new[i, j] - old[i, j])
            if d == 0.0:
                continue
            scale = root[i] * root[j]  # a product of roots: no overflow
            if not d <= worst * scale:  # d / scale > worst, without dividing by zero
                worst = d / scale if scale > 0.0 else math.inf
    return worst


@_jit
def relative_change_scalar(new, old):
    """``_kernels.relative_change`` of 1 x 1 matrices, operation for operation."""
    root = math.sqrt(abs(new))
    worst = 0.0
    d = abs(new - old)
    if d == 0.0:
        return worst
    scale = root * root
    if not d <= worst * scale:
        worst = d / scale if scale > 0.0 else math.inf
    return worst


@_jit
def settled(change, previous, cycle):
    """Whether a contracting recursion has converged to round-off.

    ``change`` and ``previous`` are the relative changes (``relative_change``) of the last two
    steps, ``cycle`` that between the newest value and the one two steps back. The recursion is
    done when it repeats exactly (a fixed point, or the period-2 cycle round-off can settle
    in), or when the sum of the steps still to come, estimated as the geometric tail
    ``change / (1 - ratio)`` from their ratio, is a few ulps. A slow recursion (a pole at
    0.999999) thus runs until its remaining drift, not its last step, is negligible.
    """
    if change == 0.0 or (cycle == 0.0 and change <= CONVERGED_RTOL):
        return True
    if not previous > change:
        return False
    return change <= CONVERGED_RTOL * (1.0 - change / previous)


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


@_jit
def _inverse_in_place(M, work):
    """Overwrite the SPD matrix M with its inverse (Gauss-Jordan on SPD, no pivoting needed).

    Returns False when a pivot is not positive. ``work`` is an (n,) scratch vector.
    """
    n = M.shape[0]
    for k in range(n):
        piv = M[k, k]
        if not piv > 0.0:
            return False
        inv = 1.0 / piv
        for j in range(n):
            work[j] = M[k, j]
        for i in range(n):
            if i == k:
                continue
            f = M[i, k] * inv
            if f != 0.0:
                for j in range(n):
                    M[i, j] -= f * work[j]
            M[i, k] = -f
        for j in range(n):
            M[k, j] = work[j] * inv
        M[k, k] = inv
    return True


def information_solve(Hd, Hs, rhs, x, cov, want_cov):
    """Solve the SPD block-tridiagonal system ``H x = rhs`` in O(N n^3).

    ``Hd`` (N+1, n, n) are the diagonal blocks, ``Hs`` (N, n, n) the sub-diagonal blocks
    ``H[k+1, k]``. Block LDL': ``D[k+1] = Hd[k+1] - Hs[k] D[k]^-1 Hs[k]'``. When ``want_cov``,
    ``cov`` receives the diagonal blocks of ``H^-1`` (the smoothed covariances) by the backward
    recursion ``Sigma[k] = D[k]^-1 + M[k]' Sigma[k+1] M[k]``. ``Hd`` is overwritten with
    ``D^-1`` and ``Hs`` with ``M``. Returns the first block index that is not positive
    definite, or -1.

    One state (the tank's MHE windows) goes to ``information_solve_scalar``, the loop
    kernel's operations without the loops: a fraction of its compile time on a first run.
    """
    kernel = information_solve_scalar if Hd.shape[1] == 1 else information_solve_loops
    return kernel(Hd, Hs, rhs, x, cov, want_cov)


@_jit
def information_solve_loops(Hd, Hs, rhs, x, cov, want_cov):
    """``information_solve`` for any number of states."""
    K = Hd.shape[0]
    n = Hd.shape[1]
    work = np.empty(n)
    tmp = np.empty((n, n))
    z = np.empty(n)
    for k in range(K):
        if k > 0:
            # D[k] = Hd[k] - Hs[k-1] Dinv[k-1] Hs[k-1]' = Hd[k] - M[k-1] Hs[k-1]'
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    for a in range(n):
                        s += Hs[k - 1, i, a] * Hd[k - 1, a, j]
                    tmp[i, j] = s  # M[k-1] = Hs[k-1] Dinv[k-1]
            for i in range(n):
                for j in range(n):
                    s = Hd[k, i, j]
                    for a in range(n):
                        s -= tmp[i, a] * Hs[k - 1, j, a]
                    Hd[k, i, j] = s
            for i in range(n):
                for j in range(n):
                    Hs[k - 1, i, j] = tmp[i, j]
            # forward substitution z[k] = rhs[k] - M[k-1] z[k-1]
            for i in range(n):
                s = rhs[k, i]
                for a in range(n):
                    s -= tmp[i, a] * x[k - 1, a]
                x[k, i] = s
        else:
            for i in range(n):
                x[0, i] = rhs[0, i]
        for i in range(n):
            for j in range(i + 1, n):
                s = 0.5 * (Hd[k, i, j] + Hd[k, j, i])
                Hd[k, i, j] = s
                Hd[k, j, i] = s
        if not _inverse_in_place(Hd[k], work):
            return k
    # backward: x[K-1] = Dinv z; x[k] = Dinv[k] z[k] - M[k]' x[k+1]
    for k in range(K - 1, -1, -1):
        for i in range(n):
            s = 0.0
            for a in range(n):
                s += Hd[k, i, a] * x[k, a]
            z[i] = s
        if k < K - 1:
            for i in range(n):
                for a in range(n):
                    z[i] -= Hs[k, a, i] * x[k + 1, a]
        for i in range(n):
            x[k, i] = z[i]
    if want_cov:
        for i in range(n):
            for j in range(n):
                cov[K - 1, i, j] = Hd[K - 1, i, j]
        for k in range(K - 2, -1, -1):
            # Sigma[k] = Dinv[k] + M[k]' Sigma[k+1] M[k]
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    for a in range(n):
                        s += cov[k + 1, i, a] * Hs[k, a, j]
                    tmp[i, j] = s
            for i in range(n):
                for j in range(n):
                    s = Hd[k, i, j]
                    for a in range(n):
                        s += Hs[k, a, i] * tmp[a, j]
                    cov[k, i, j] = s
            for i in range(n):
                for j in range(i + 1, n):
                    s = 0.5 * (cov[k, i, j] + cov[k, j, i])
                    cov[k, i, j] = s
                    cov[k, j, i] = s
    return -1


@_jit
def information_solve_scalar(Hd, Hs, rhs, x, cov, want_cov):
    """``information_solve_loops`` for one state, term for term and in its order (the
    1 x 1 ``_inverse_in_place`` is ``1 / pivot``), so that the two agree bit for bit."""
    K = Hd.shape[0]
    for k in range(K):
        if k > 0:
            t = 0.0 + Hs[k - 1, 0, 0] * Hd[k - 1, 0, 0]
            Hd[k, 0, 0] = Hd[k, 0, 0] - t * Hs[k - 1, 0, 0]
            Hs[k - 1, 0, 0] = t
            x[k, 0] = rhs[k, 0] - t * x[k - 1, 0]
        else:
            x[0, 0] = rhs[0, 0]
        pivot = Hd[k, 0, 0]
        if not pivot > 0.0:
            return k
        Hd[k, 0, 0] = 1.0 / pivot
    for k in range(K - 1, -1, -1):
        z = 0.0 + Hd[k, 0, 0] * x[k, 0]
        if k < K - 1:
            z = z - Hs[k, 0, 0] * x[k + 1, 0]
        x[k, 0] = z
    if want_cov:
        cov[K - 1, 0, 0] = Hd[K - 1, 0, 0]
        for k in range(K - 2, -1, -1):
            t = 0.0 + cov[k + 1, 0, 0] * Hs[k, 0, 0]
            cov[k, 0, 0] = Hd[k, 0, 0] + Hs[k, 0, 0] * t
    return -1


@_jit
def information_assemble(pattern, Hkk, Hnn, Hoff, Ju_next, Jy_next, Ju_k, Jy_k,
                         y, u, prior_info, prior_vec, Hd, Hs, rhs):
    """Normal equations of the full-information cost, per-step weights chosen by ``pattern``.

    For step k with pattern c: ``Hd[k] += Hkk[c]``, ``Hd[k+1] += Hnn[c]``, ``Hs[k] = Hoff[c]``,
    ``rhs[k+1] += Ju_next[c] u[k] + Jy_next[c] y[k]``, ``rhs[k] += Ju_k[c] u[k] + Jy_k[c] y[k]``
    (``y`` with missing entries set to zero; their columns of the J matrices are zero).
    """
    N = y.shape[0]
    n = Hd.shape[1]
    m = u.shape[1]
    p = y.shape[1]
    for i in range(n):
        rhs[0, i] = prior_vec[i]
        for j in range(n):
            Hd[0, i, j] = prior_info[i, j]
    for k in range(N):
        c = pattern[k]
        for i in range(n):
            s_next = 0.0
            s_k = 0.0
            for j in range(m):
                s_next += Ju_next[c, i, j] * u[k, j]
                s_k += Ju_k[c, i, j] * u[k, j]
            for j in range(p):
                s_next += Jy_next[c, i, j] * y[k, j]
                s_k += Jy_k[c, i, j] * y[k, j]
            rhs[k, i] += s_k
            rhs[k + 1, i] = s_next
            for j in range(n):
                Hd[k, i, j] += Hkk[c, i, j]
                Hd[k + 1, i, j] = Hnn[c, i, j]
                Hs[k, i, j] = Hoff[c, i, j]


def rts_covariances(A, C, R, S, y, Pp, Pf, Jk, Ps, rtol):
    """The Rauch-Tung-Striebel gains and smoothed covariances, which need no data.

    ``J[k] = Cov(x[k], x[k+1] | y[..k]) P(k+1|k)^-1``, that covariance being
    ``P(k|k) A' - M[k] S_o'`` (the cross term is there because w[k] is correlated with v[k]),
    and ``Ps[k] = P(k|k) + J[k] (Ps[k+1] - P(k+1|k)) J[k]'``. ``y`` is used only for its
    missing (NaN) pattern. Returns the first sample whose predicted covariance is singular,
    or -1: singular also to round-off, when the trace of the inverse of its correlation matrix
    (at least the inverse of its smallest eigenvalue) exceeds ``1 / rtol``. A, C, R and S are
    constant (2-D) or per step (``as_steps``): ``rts_covariances_steps`` reads them at step k.
    """
    return rts_covariances_steps(as_steps(A), as_steps(C), as_steps(R), as_steps(S), y, Pp,
                                 Pf, Jk, Ps, rtol)


@_jit
def rts_covariances_steps(A, C, R, S, y, Pp, Pf, Jk, Ps, rtol):
    """``rts_covariances`` with step k's A, C, R and S, each (N or 1, ., .)."""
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
    constant = A.shape[0] == 1 and C.shape[0] == 1 and R.shape[0] == 1 and S.shape[0] == 1
    for k in range(N - 1, -1, -1):
        # A converged stretch (constant model, the same covariances and missing pattern as the
        # step after; Pp[k] too, which the cross term of S reads): the same inputs give the
        # same bits, so the step is a copy
        # (written out: at the kernels' -O1 a helper call per step, with its array views,
        # cost more than the step it saves)
        if constant and k + 2 <= N - 1:
            same = True
            for i in range(n):
                for j in range(n):
                    if Pf[k, i, j] != Pf[k + 1, i, j] or Pp[k + 1, i, j] != Pp[k + 2, i, j] \
                            or Pp[k, i, j] != Pp[k + 1, i, j]:
                        same = False
            for r in range(p):
                if math.isnan(y[k, r]) != math.isnan(y[k + 1, r]):
                    same = False
            if same:
                settled_ = True
                for i in range(n):
                    for j in range(n):
                        Jk[k, i, j] = Jk[k + 1, i, j]
                        if Ps[k + 1, i, j] != Ps[k + 2, i, j]:
                            settled_ = False
                if settled_:
                    for i in range(n):
                        for j in range(n):
                            Ps[k, i, j] = Ps[k + 1, i, j]
                else:
                    _smoothed_step(Jk[k], Pf[k], Pp[k + 1], Ps[k + 1], dP, cross, Ps[k])
                continue
        # step k's matrices by index, a constant one at 0: no view (and no reference
        # count) per matrix and step
        kA = k if A.shape[0] > 1 else 0
        kC = k if C.shape[0] > 1 else 0
        kR = k if R.shape[0] > 1 else 0
        kS = k if S.shape[0] > 1 else 0
        has_cross = False
        for i in range(n):
            for j in range(p):
                if S[kS, i, j] != 0.0:
                    has_cross = True
        for i in range(n):
            for j in range(n):
                s = 0.0
                for a in range(n):
                    s += Pf[k, i, a] * A[kA, j, a]
                cross[i, j] = s
        if has_cross:
            no = np.int64(0)  # not Literal[int](0): one specialization of the callees
            for r in range(p):
                if not math.isnan(y[k, r]):
                    obs[no] = r
                    no += 1
            if no > 0:
                for a in range(no):
                    for b in range(no):
                        s = R[kR, obs[a], obs[b]]
                        for i in range(n):
                            for j in range(n):
                                s += C[kC, obs[a], i] * Pp[k, i, j] * C[kC, obs[b], j]
                        Re[a, b] = s
                spd_inverse(Re, no, Lw, Rinv)
                # cross -= P C_o' Re^-1 S_o'
                for i in range(n):
                    for j in range(n):
                        s = 0.0
                        for a in range(no):
                            pc = 0.0
                            for t in range(n):
                                pc += Pp[k, i, t] * C[kC, obs[a], t]
                            for b in range(no):
                                s += pc * Rinv[a, b] * S[kS, j, obs[b]]
                        cross[i, j] -= s
        for i in range(n):
            for j in range(n):
                Pinv[i, j] = Pp[k + 1, i, j]
        if not _inverse_in_place(Pinv, work):
            return k + 1
        trace = 0.0
        for i in range(n):
            trace += Pp[k + 1, i, i] * Pinv[i, i]
        # trace(corr^-1) <= 1 / (n rtol) keeps every eigenvalue of corr above n rtol, which
        # is at least rtol times the largest (corr's trace is n): the inverse is taken only
        # where the generalized inverse would keep every direction too, so that the two
        # routes give one gain (a direction between the cuts, inverted here, made the
        # backward recursion diverge: review)
        if not trace * rtol * n <= 1.0:
            return k + 1
        J = Jk[k]
        for i in range(n):
            for j in range(n):
                s = 0.0
                for a in range(n):
                    s += cross[i, a] * Pinv[a, j]
                J[i, j] = s
        _smoothed_step(J, Pf[k], Pp[k + 1], Ps[k + 1], dP, cross, Ps[k])
    return -1


@_jit
def _smoothed_step(J, Pf, Pp_next, Ps_next, dP, work, out):
    """``out = sym(Pf + J (Ps_next - Pp_next) J')``; dP and work are (n, n) scratch."""
    n = Pf.shape[0]
    for i in range(n):
        for j in range(n):
            dP[i, j] = Ps_next[i, j] - Pp_next[i, j]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for a in range(n):
                for b in range(n):
                    s += J[i, a] * dP[a, b] * J[j, b]
            work[i, j] = Pf[i, j] + s
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (work[i, j] + work[j, i])


@_jit
def smoothed_covariances(J, Pf, Pp, Ps, start):
    """``Ps[k] = sym(Pf[k] + J[k] (Ps[k+1] - Pp[k+1]) J[k]')`` from ``k = start - 1`` down to
    0, with given gains J (N, n, n) and ``Ps[start]``: the smoother's backward covariance
    recursion (2 n^3 a step)."""
    n = Pf.shape[1]
    dP = np.empty((n, n))
    T = np.empty((n, n))
    for k in range(start - 1, -1, -1):
        for i in range(n):
            for j in range(n):
                dP[i, j] = Ps[k + 1, i, j] - Pp[k + 1, i, j]
        for i in range(n):  # T = J dP, then J dP J' by rows of T
            for b in range(n):
                s = 0.0
                for a in range(n):
                    s += J[k, i, a] * dP[a, b]
                T[i, b] = s
        for i in range(n):
            for j in range(i, n):
                s = 0.0
                t = 0.0
                for b in range(n):
                    s += T[i, b] * J[k, j, b]
                    t += T[j, b] * J[k, i, b]
                v = 0.5 * ((Pf[k, i, j] + s) + (Pf[k, j, i] + t))
                Ps[k, i, j] = v
                Ps[k, j, i] = v


@_jit
def rts_means(J, xp, xf, xs):
    """The smoothed means of many series, ``x(k|N) = x(k|k) + J[k] (x(k+1|N) - x(k+1|k))``:
    ``xp`` (S, N+1, n), ``xf`` (S, N, n), ``xs`` (S, N+1, n) out; ``J`` (N, n, n) shared."""
    nser, N, n = xf.shape
    t = np.empty(n)
    for s_ in range(nser):
        for i in range(n):
            xs[s_, N, i] = xp[s_, N, i]
        for k in range(N - 1, -1, -1):
            for i in range(n):
                acc = xf[s_, k, i]
                for a in range(n):
                    acc += J[k, i, a] * (xs[s_, k + 1, a] - xp[s_, k + 1, a])
                t[i] = acc
            for i in range(n):
                xs[s_, k, i] = t[i]


@_jit
def _lower_factor(M):
    """A lower-triangular ``L`` with ``L L' = M M'``, by QR of ``M'`` (the array algorithm)."""
    _, r = np.linalg.qr(np.ascontiguousarray(M.T))
    return np.ascontiguousarray(r.T)


def sqrt_kalman_loop(A, B, C, D, F, y, u, x0, P0_factor,
                     xp, Pp, xf, Pf, gains, innov, innov_cov, factor_out):
    """The Kalman filter propagating Cholesky-like factors of the covariances (array form).

    ``F`` (p+n, p+n) satisfies ``F F' = [[R, S'], [S, Q]]``. Per step the pre-array
    ``[[C_o P^1/2, F_v,o], [A P^1/2, F_w]]`` is triangularized by QR into
    ``[[Re^1/2, 0], [Kbar, P+^1/2]]``: the covariance is never formed by subtraction, so it stays
    positive semi-definite whatever the conditioning. Same outputs and return convention as
    ``kalman_step_loop``; ``factor_out`` (n, n) receives the last factor ``P[N]^1/2``, so that a
    long record can be run in pieces without ever forming P. The matrices and ``F`` are
    constant (2-D) or per step (``as_steps``): ``sqrt_kalman_steps`` reads them at step k.
    """
    return sqrt_kalman_steps(as_steps(A), as_steps(B), as_steps(C), as_steps(D), as_steps(F),
                             y, u, x0, P0_factor, xp, Pp, xf, Pf, gains, innov, innov_cov,
                             factor_out)


@_jit
def sqrt_kalman_steps(A, B, C, D, F, y, u, x0, P0_factor,
                      xp, Pp, xf, Pf, gains, innov, innov_cov, factor_out):
    """``sqrt_kalman_loop`` with step k's matrices and noise factor, each (N or 1, ., .)."""
    N, p = y.shape
    n = xp.shape[1]
    m = u.shape[1]
    x = x0.copy()
    Ps = P0_factor.copy()
    loglik = 0.0
    obs = np.empty(p, np.int64)
    e = np.empty(p)
    for k in range(N):
        Ak = at_step(A, k)
        Bk = at_step(B, k)
        Ck = at_step(C, k)
        Dk = at_step(D, k)
        Fk = at_step(F, k)
        P = Ps @ Ps.T
        for i in range(n):
            xp[k, i] = x[i]
            for j in range(n):
                Pp[k, i, j] = 0.5 * (P[i, j] + P[j, i])
        no = np.int64(0)  # not Literal[int](0): one specialization of the callees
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
        if not np.isfinite(pre).all():  # the factor overflowed: no QR of infinities
            return math.nan, k
        Lp = _lower_factor(pre)
        Lf = _lower_factor(post)
        # normalized innovation z = Re^-1/2 e_o by forward substitution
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
        # gains: G = Kbar Re^-1/2, M = Mbar Re^-1/2 (Re^1/2 lower triangular, from either array)
        for i in range(n):
            for r in range(p):
                gains[k, i, r] = 0.0
        for i in range(n):
            for b in range(no - 1, -1, -1):
                s = Lp[no + i, b]
                for c in range(b + 1, no):
                    s -= gains[k, i, obs[c]] * Lp[c, b]
                gains[k, i, obs[b]] = s / Lp[b, b]
        Mz = np.zeros(n)
        for i in range(n):
            s = 0.0
            for a in range(no):
                s += Lf[no + i, a] * (z[a] * Lp[a, a] / Lf[a, a])
            Mz[i] = s
        for i in range(n):
            xf[k, i] = x[i] + Mz[i]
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
            factor_out[i, j] = Ps[i, j]
    return loglik, -1
