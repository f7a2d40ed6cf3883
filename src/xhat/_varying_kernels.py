"""The simulation of time-varying models: every matrix is read "at step k".

Each matrix argument is a 3-D array whose leading axis is either the record's N steps or 1 (a
constant matrix, the zero-stride case): step k reads ``X[k]`` or ``X[0]``
(``_kernels.at_step``). The estimators' recursions of time-varying models are the
time-invariant ones: the ``*_steps`` kernels of ``_filter_kernels``, ``_large_kernels`` and
``_kernels`` read their matrices at step k too, and stop at convergence only when every
matrix is constant.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ._kernels import at_step

_jit = nb.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def simulate(A, B, C, D, u, w, v, x0, states, outputs):
    """``x[k+1] = A[k] x + B[k] u[k] + w[k]``, ``y[k] = C[k] x + D[k] u[k] + v[k]``."""
    N, m = u.shape
    n = states.shape[1]
    p = outputs.shape[1]
    x = x0.copy()
    for k in range(N):
        Ak = at_step(A, k)
        Bk = at_step(B, k)
        Ck = at_step(C, k)
        Dk = at_step(D, k)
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
