"""The mean recursion once the gains have converged, compiled for the model's own sizes.

After convergence every step of the filter is the same few dozen multiply-adds (a 4-state,
2-output model: about 60). Written as loops over runtime sizes they cost twice that: loops of two
or four trips do not unroll, and the state cannot stay in registers. This kernel is the same
recursion, operation for operation (the results are bit for bit those of
``_filter_kernels.means_pass_steps``), compiled once per (n, p, m): the sizes are compile-time
constants, so LLVM unrolls every loop. A 4x2 model with one input runs 24 ns a step instead
of 47 (measured, this machine).

Each new size compiles once per machine (about a second; numba's cache keeps it), so it is
taken only for small models (``SMALL``) and long converged tails (``LONG`` series-steps, tens
of milliseconds a call): a short record keeps the generic loops and compiles nothing new.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba.core import types
from numba.extending import overload

LOG_2PI = math.log(2.0 * math.pi)

# sizes up to this (n, p and m) are compiled for; beyond it, the loops' own overhead is small
SMALL = 8
# a tail of fewer series-steps than this (a few ms of work) is not worth a new compilation
LONG = 100_000


def use_tail(n: int, p: int, m: int, steps: int) -> bool:
    """Whether a converged tail of ``steps`` series-steps runs in the size-compiled kernel."""
    return max(n, p, m) <= SMALL and steps >= LONG


def _tail(nn, pp, mm, A, B, C, D, G, M, W, ld, y, u, xp, xf, innov, loglik, start,
          keep_filtered):
    """Typing stub of the size-specialized tail: ``_tail_overload`` supplies the code."""
    raise NotImplementedError


@overload(_tail, jit_options=dict(nogil=True, error_model="numpy"))
def _tail_overload(nn, pp, mm, A, B, C, D, G, M, W, ld, y, u, xp, xf, innov, loglik, start,
                   keep_filtered):
    if not all(isinstance(t, types.IntegerLiteral) for t in (nn, pp, mm)):
        return None
    # the closure's constants: every loop below has a trip count known to the compiler
    n, p, m = nn.literal_value, pp.literal_value, mm.literal_value

    def impl(nn, pp, mm, A, B, C, D, G, M, W, ld, y, u, xp, xf, innov, loglik, start,
             keep_filtered):
        nser, N, _ = y.shape
        keep_innov = innov.shape[1] > 0
        su = u.shape[0] > 1
        e = np.empty(p)
        x = np.empty(n)
        xn = np.empty(n)
        for s_ in range(nser):
            us = s_ if su else 0
            for i in range(n):
                x[i] = xp[s_, start, i]
            ll = loglik[s_]
            for k in range(start, N):
                for i in range(n):
                    xp[s_, k, i] = x[i]
                nobs = 0
                for r in range(p):
                    yr = y[s_, k, r]
                    v = yr
                    for c in range(m):
                        v -= D[r, c] * u[us, k, c]
                    for c in range(n):
                        v -= C[r, c] * x[c]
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
                        quad += e[r] * W[r, c] * e[c]
                if nobs > 0:
                    ll -= 0.5 * (nobs * LOG_2PI + ld + quad)
                for i in range(n):
                    s = 0.0
                    f = x[i]
                    for c in range(n):
                        s += A[i, c] * x[c]
                    for c in range(m):
                        s += B[i, c] * u[us, k, c]
                    for r in range(p):
                        s += G[i, r] * e[r]
                        f += M[i, r] * e[r]
                    xn[i] = s
                    if keep_filtered:
                        xf[s_, k, i] = f
                for i in range(n):
                    x[i] = xn[i]
            for i in range(n):
                xp[s_, N, i] = x[i]
            loglik[s_] = ll

    return impl


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _steady_tail(nn, pp, mm, A, B, C, D, G, M, W, ld, y, u, xp, xf, innov, loglik, start,
                 keep_filtered):
    nb.literally(nn)
    nb.literally(pp)
    nb.literally(mm)
    _tail(nn, pp, mm, A, B, C, D, G, M, W, ld, y, u, xp, xf, innov, loglik, start,
          keep_filtered)


def steady_tail(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, G: np.ndarray,
                M: np.ndarray, W: np.ndarray, logdet: float, y: np.ndarray, u: np.ndarray,
                xp: np.ndarray, xf: np.ndarray, innov: np.ndarray, loglik: np.ndarray,
                start: int, keep_filtered: bool) -> None:
    """Steps ``start`` to N - 1 of ``means_pass_steps`` with the converged gains G, M, W
    (2-D) and ``logdet``, continuing from ``xp[:, start]`` and the log-likelihood so far in
    ``loglik``; the arrays as ``means_pass_steps`` takes them (A, B, C, D 2-D)."""
    sizes = (A.shape[0], C.shape[0], B.shape[1])
    args = (A, B, C, D, G, M, W, float(logdet), y, u, xp, xf, innov, loglik, int(start),
            bool(keep_filtered))
    key = sizes + tuple(nb.typeof(a) for a in args[:7] + args[8:14])
    entry = _ENTRIES.get(key)
    if entry is not None:
        entry(*sizes, *args)
        return
    _steady_tail(*sizes, *args)  # compiles, or loads numba's cache, for these sizes
    literal = tuple(types.literal(v) for v in sizes)
    for sig, cres in _steady_tail.overloads.items():
        if tuple(sig[:3]) == literal and tuple(sig[3:10]) + tuple(sig[11:17]) == key[3:]:
            _ENTRIES[key] = cres.entry_point
            break


# A call with plain ints would go through numba's literal dispatch, which re-runs its typing
# passes (milliseconds) on every call: the compiled entry of each size and layout is kept here.
_ENTRIES: dict[tuple, object] = {}
