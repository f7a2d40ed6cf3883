"""Generalized inverses of singular covariances, every step of a record at once.

A singular covariance (noise through G with fewer noises than states, a known initial state
P0 = 0) has no inverse; its generalized inverse weighs a vector in its range as the inverse
would. The smoother's gains through ``P(k+1|k)^+`` and the full-information cost's weights are
computed here for whole stacks of matrices in single numpy calls: none of it runs per step in
Python, so a singular model costs about what a regular one does.
"""

from __future__ import annotations

import numpy as np

from . import _kernels
from ._validate import DEFINITE_RTOL
from .model import LinearModel

# a stack is worked in pieces of this many matrices: the temporaries of a piece stay small
PIECE = 1 << 14


def generalized_inverse(joint: np.ndarray) -> np.ndarray:
    """A generalized inverse ``X`` (``joint X joint = joint``) of a covariance (d, d), which
    weighs a noise in its range as the inverse would: ``D^-1 pinv(corr) D^-1`` with the
    correlation matrix ``corr``, so that the rank decided by pinv's relative cut (the tolerance
    of :func:`xhat.batch.noise_weight`) is free of units.

    Examples
    --------
    >>> import numpy as np
    >>> generalized_inverse(np.diag([4.0, 0.0]))
    array([[0.25, 0.  ],
           [0.  , 0.  ]])
    """
    return generalized_inverses(joint[None])[0]


def generalized_inverses(joints: np.ndarray) -> np.ndarray:
    """:func:`generalized_inverse` of each matrix of a stack (K, d, d), in one call per piece.

    Examples
    --------
    >>> import numpy as np
    >>> generalized_inverses(np.stack([np.eye(2), 2.0 * np.eye(2)]))[:, 0, 0]
    array([1. , 0.5])
    """
    out = np.empty(joints.shape)
    for start in range(0, len(joints), PIECE):
        part = joints[start:start + PIECE]
        sd = np.sqrt(np.diagonal(part, axis1=-2, axis2=-1))
        sd = np.where(sd > 0, sd, 1.0)  # a zero variance has a zero row and column
        unit = sd[:, :, None] * sd[:, None, :]
        X = np.linalg.pinv(part / unit, rcond=DEFINITE_RTOL, hermitian=True) / unit
        out[start:start + PIECE] = 0.5 * (X + np.swapaxes(X, 1, 2))
    return out


def padded(joints: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """Each covariance of ``joints`` (K, d, d) with the rows and columns that ``kept`` (K, d)
    drops replaced by those of the identity.

    The generalized inverse of the result is that of the kept block, with the identity in the
    dropped places (the matrix is block diagonal, and the unit variances do not move pinv's
    relative cut: a kept block with any variance has an eigenvalue of at least 1 in
    correlation units). A quadratic form with zeros in the dropped places is therefore that of
    the kept components alone, and every observation pattern takes the same stacked call.
    """
    both = kept[:, :, None] & kept[:, None, :]
    out = np.where(both, joints, 0.0)
    d = joints.shape[-1]
    out[:, np.arange(d), np.arange(d)] += ~kept
    return out


def gains(model: LinearModel, missing: np.ndarray, Pp: np.ndarray, Pf: np.ndarray,
          J: np.ndarray, Ps: np.ndarray, upto: int) -> None:
    """The RTS gains ``J[k] = Cov(x[k], x[k+1] | y[..k]) P(k+1|k)^+`` and smoothed
    covariances of steps ``k < upto``, into ``J`` (N, n, n) and ``Ps`` (N+1, n, n), from
    ``Ps[upto]`` on: the steps whose predicted covariance is singular (a singular P0 or Q, a
    singular A) or too ill-conditioned to invert, and every step before them.

    The cross-covariance lies in the range of P(k+1|k), so a generalized inverse gives the
    exact conditional means and covariances where ``P(k+1|k)^-1`` does not exist (and its
    numerical inverse is round-off); where the inverse exists the two are the same gain. A
    known initial state (P0 = 0) makes only the first few predictions singular: the steps after
    them keep the inverse, computed by the caller's kernel. Any matrix of the model may be per
    step; one series, ``missing`` (N, p).
    """
    if upto <= 0:
        return
    k = slice(0, upto)
    A, C, Ry, Sxy = (_kernels.as_steps(X) for X in (model.A, model.C, model.Ry, model.Sxy))
    A, C, Ry, Sxy = (X[k] if len(X) > 1 else X for X in (A, C, Ry, Sxy))
    cross = Pf[k] @ np.swapaxes(A, 1, 2)
    if np.any(Sxy != 0):  # w[k] correlated with v[k]: cross -= P C_o' Re_o^-1 S_o'
        seen = ~missing[k]
        PC = Pp[k] @ np.swapaxes(C, 1, 2)
        Re = padded(C @ PC + Ry, seen)
        # (the rows of Re^-1 S' at a missing output meet the zeroed columns of P C')
        cross -= np.where(seen[:, None, :], PC, 0.0) @ np.linalg.solve(Re, np.swapaxes(Sxy, 1, 2))
    J[k] = cross @ generalized_inverses(Pp[1:upto + 1])
    _kernels.smoothed_covariances(J, Pf, Pp, Ps, upto)
