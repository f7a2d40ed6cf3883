"""Full-information estimation (lab section 3): the whole trajectory as one least-squares problem.

Unconstrained, the normal equations are block-tridiagonal and are solved exactly in O(N n^3) by
a compiled block LDL' recursion, which also yields the smoothed covariances. With constraints
the same quadratic is solved exactly by an active-set iteration on its sparse KKT system (the
interior-point solver Clarabel, then OSQP, only to find the active set when that iteration
cannot), and the answer is verified against the problem's own scale (``_qp``).
``batch_problem`` returns the problem as a cvxpy ``Problem`` for users who want to add their own
convex terms (the YALMIP route of the lab).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from . import _batch_kernels, _display, _kernels, _memory, _qp, _smoothed_cost, parallel, per_series
from ._generalized import generalized_inverse
from ._validate import (
    DEFINITE_RTOL,
    all_finite,
    as_batch,
    as_batch_state,
    as_covariance,
    as_state,
    check_model,
    held_inputs,
    model_and_data,
)
from .constraints import Constraints
from .exceptions import NumericalError, ShapeError
from .frames import take_data, with_labels
from .kalman import LostDigits, check_estimates
from .model import LinearModel
from .smoother import rts_smoother
from .varying import refuse_time_varying

__all__ = ["BatchResult", "batch_estimate", "batch_problem"]


@dataclass(frozen=True, eq=False, repr=False)
class BatchResult:
    """The full-information estimate.

    Row k is sample k, counted from 0 (MATLAB's row k+1): ``means[k]`` estimates ``x[k]`` from
    the whole record, ``x(k|N-1)`` (equal to the smoother's when unconstrained); row N, past
    the record, is the filter's prediction ``x(N|N-1)``.

    Attributes
    ----------
    means : (N+1, n) array
        ``xhat[0..N]``; the last is the estimate of the next state.
    process_noise : (N, n) array
        ``xhat[k+1] - A xhat[k] - B u[k]``.
    measurement_noise : (N, p) array
        ``y[k] - C xhat[k] - D u[k]`` (NaN where y is missing).
    cost : float
        The value of the lab's cost J at the estimate.
    covariances : (N+1, n, n) array or None
        Posterior covariances (the inverse Hessian's diagonal blocks); unconstrained only.
    status : str
        "solved" for the direct solve, else the QP solver's status.
    """

    means: np.ndarray
    process_noise: np.ndarray
    measurement_noise: np.ndarray
    cost: float
    covariances: np.ndarray | None
    status: str
    labels: Any = field(default=None, repr=False)  # how the data were labelled (to_pandas)

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)

    def to_pandas(self, *, which: str | None = None, index: Any = None,
                  names: list[str] | tuple[str, ...] | None = None,
                  level: float | None = None) -> Any:
        """The estimates as a pandas DataFrame indexed like the data: see
        :func:`xhat.to_pandas` (N+1 rows; bounds when unconstrained).

        Parameters
        ----------
        which : {"estimated"}, optional
            The one estimate a full-information result has (the default); another is an
            error.
        index : pandas Index, Series or DataFrame, optional
            The time index of the data (extended by one period for the last row); by default
            the index of the data the result was estimated from, when that was a pandas object.
        names : sequence of n str, optional
            Column names of the states; by default the model's ``state_names``.
        level : float in (0, 1), optional
            Adds the columns ``<name>_lower`` and ``<name>_upper``, two-sided bounds of that
            coverage; unconstrained problems only (a constrained one has no covariances).

        Returns
        -------
        pandas.DataFrame
            One row per time, one column per state (and per bound with ``level``).

        Examples
        --------
        >>> import numpy as np, xhat
        >>> b = xhat.batch_estimate(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
        >>> b.to_pandas(level=0.95).shape
        (6, 3)
        """
        from .frames import to_pandas

        return to_pandas(self, which=which, index=index, names=names, level=level)


@dataclass(frozen=True, eq=False)
class InformationForm:
    """The cost ``J(X) = X' H X - 2 rhs' X + const`` in block form, with per-step weights.

    ``weights[c]`` is the inverse joint covariance of ``[w; v_o]`` for the observation pattern
    ``c``; ``pattern[k]`` says which one step k uses and ``observed[c]`` which outputs it has.
    """

    Hd: np.ndarray
    Hs: np.ndarray
    rhs: np.ndarray
    pattern: np.ndarray
    observed: np.ndarray
    weights: list[np.ndarray]


_WEIGHTS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _weights(model: LinearModel, observed: np.ndarray) -> dict[str, np.ndarray]:
    """Normal-equation blocks of one step whose observed outputs are ``observed`` (p,) bool.

    Models are immutable, so the blocks are computed once per model and pattern.
    """
    cache = _WEIGHTS.setdefault(model, {})
    key = ("step", np.asarray(observed, dtype=bool).tobytes())
    if key not in cache:
        blocks = _step_weights(model, np.asarray(observed, dtype=bool))
        for arr in blocks.values():
            arr.setflags(write=False)
        cache[key] = blocks
    return cache[key]


def _stacked_weights(model: LinearModel, observed: np.ndarray
                     ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The blocks of every pattern in ``observed`` (c, p) stacked for the kernels, and the
    weights ``W`` padded to (c, n + p, n + p) with zeros for missing outputs; cached."""
    cache = _WEIGHTS.setdefault(model, {})
    key = ("stacked", observed.shape, np.asarray(observed, dtype=bool).tobytes())
    if key not in cache:
        n, p = model.n, model.p
        blocks = [_weights(model, obs) for obs in observed]
        stack = {k: np.ascontiguousarray(np.array([b[k] for b in blocks])) for k in blocks[0]
                 if k not in ("W", "E")}
        W = np.zeros((len(blocks), n + p, n + p))
        for c, (obs, b) in enumerate(zip(observed, blocks, strict=True)):
            idx = np.concatenate([np.arange(n), n + np.flatnonzero(obs)])
            W[c][np.ix_(idx, idx)] = b["W"]
        cache[key] = (stack, W)
    return cache[key]


def _step_weights(model: LinearModel, observed: np.ndarray) -> dict[str, np.ndarray]:
    n, p = model.n, model.p
    o = np.flatnonzero(observed)
    joint = np.block([[model.Qx, model.Sxy[:, o]], [model.Sxy[:, o].T, model.Ry[np.ix_(o, o)]]])
    W, E = noise_weight(joint)
    G = np.vstack([model.A, model.C[o]])
    BD = np.vstack([model.B, model.D[o]])
    pad_y = np.zeros((n + len(o), p))
    pad_y[n:, o] = np.eye(len(o))
    return dict(
        W=W,
        E=E,
        Hkk=G.T @ W @ G,
        Hnn=W[:n, :n],
        Hoff=-W[:n] @ G,
        Ju_next=W[:n] @ BD,
        Jy_next=-W[:n] @ pad_y,
        Ju_k=-G.T @ W @ BD,
        Jy_k=G.T @ W @ pad_y,
    )


def noise_weight(joint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The weight W of the joint noise ``z = [w; v]`` of one step, and the equalities E z = 0
    that confine z to the range of its covariance.

    A definite covariance gives its inverse and no equalities. A singular one (noise entering
    through G, q < n, the usual case) gives ``E`` (s, n + p), a basis of the directions it has no
    noise in, so that the estimate optimizes over the noise in its own space: ``E z = 0`` says
    ``z = [G w; H w + v]`` for some w and v (x[k+1] = A x[k] + B u[k] + G w[k]). On that set W
    weighs z as the inverse would (a generalized inverse), and it adds ``|E z|^2``, which is zero
    there, so that W is definite and the normal equations stay banded and solvable. Both are
    decided on the correlation matrix, so that they are free of units.
    """
    sd = np.sqrt(np.diag(joint))
    sd = np.where(sd > 0, sd, 1.0)  # a zero variance has a zero row and column: an equality
    lam, V = np.linalg.eigh(joint / np.outer(sd, sd))
    null = lam <= DEFINITE_RTOL * max(float(lam[-1]), 1.0)
    inv = np.where(null, 1.0, 1.0 / np.where(null, 1.0, lam))
    W = (V * inv) @ V.T / np.outer(sd, sd)
    E = V[:, null].T / sd[None, :]
    return 0.5 * (W + W.T), E


def observation_patterns(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows of the observed-mask (c, p), in lexicographic order, and each
    sample's row index (N,)."""
    N, p = mask.shape
    if mask.all():
        return np.ones((1, p), dtype=bool), np.zeros(N, dtype=np.int64)
    if p > 62:
        observed, pattern = np.unique(mask, axis=0, return_inverse=True)
        return observed, pattern.reshape(-1).astype(np.int64)
    # a row as the bits of one integer, the first column the highest: one sort of integers
    # (the same order as rows sorted), where sorting rows costs ten times as much
    bits = np.left_shift(1, np.arange(p - 1, -1, -1, dtype=np.int64))
    codes, pattern = np.unique(mask @ bits, return_inverse=True)
    return (codes[:, None] & bits) != 0, pattern.reshape(-1).astype(np.int64)


def information_form(model: LinearModel, y: np.ndarray, u: np.ndarray, x0: np.ndarray,
                     P0inv: np.ndarray) -> InformationForm:
    """Assemble the block normal equations of the full-information cost for one record."""
    N = y.shape[0]
    mask = ~np.isnan(y)
    observed, pattern = observation_patterns(mask)
    blocks = [_weights(model, obs) for obs in observed]
    stack = {k: np.ascontiguousarray(np.array([b[k] for b in blocks]))
             for k in blocks[0] if k not in ("W", "E")}
    for weights in stack.values():  # read-only as the MHE's cached ones: one specialization
        weights.flags.writeable = False
    n = model.n
    Hd = np.empty((N + 1, n, n))
    Hs = np.empty((N, n, n))
    rhs = np.empty((N + 1, n))
    _kernels.information_assemble(
        pattern, stack["Hkk"], stack["Hnn"], stack["Hoff"], stack["Ju_next"], stack["Jy_next"],
        stack["Ju_k"], stack["Jy_k"], np.where(mask, y, 0.0), u, P0inv, P0inv @ x0,
        Hd, Hs, rhs,
    )
    return InformationForm(Hd, Hs, rhs, pattern, observed, [b["W"] for b in blocks])


def prior_weight(P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The weight W of the prior term ``|x[0] - x0|^2`` and the equalities
    ``E (x[0] - x0) = 0`` that confine it to the range of ``P0``.

    A definite P0 gives its inverse and no equalities. A singular one (P0 = 0 for a known
    initial state, or a prior that pins some directions) gives those of :func:`noise_weight`:
    ``x[0] - x0`` stays in the range of P0, where W weighs it by a generalized inverse, and W
    is definite. The verdict is that of :func:`noise_weight`, on the correlation matrix ``C``
    (free of units), made cheap for a definite P0: the inverse that the Cholesky factor gives
    bounds C's smallest eigenvalue from below by ``1 / trace(C^-1)``, and only when that bound
    does not settle it is ``C`` decomposed.

    Parameters
    ----------
    P0 : (n, n) array
        A symmetric positive semi-definite covariance.

    Returns
    -------
    W : (n, n) array
        Positive definite.
    E : (r, n) array
        ``r`` is the dimension of P0's null space (zero for a definite P0).

    Examples
    --------
    >>> import numpy as np
    >>> W, E = prior_weight(np.diag([2.0, 0.0]))
    >>> float(W[0, 0]), E.shape
    (0.5, (1, 2))
    """
    n = len(P0)
    none = np.empty((0, n))
    if n == 1 and P0[0, 0] > 0:
        return 1.0 / P0, none
    try:
        chol = np.linalg.cholesky(P0)
    except np.linalg.LinAlgError:
        return noise_weight(P0)
    inv = np.linalg.solve(chol.T, np.linalg.solve(chol, np.eye(n)))
    # trace(C^-1) = sum_i P_ii (P^-1)_ii >= 1 / lambda_min(C), and lambda_max(C) <= n
    if float(np.diag(P0) @ np.diag(inv)) * n * DEFINITE_RTOL < 1.0:
        return 0.5 * (inv + inv.T), none
    return noise_weight(P0)


def prior_equalities(E0: np.ndarray, x0: np.ndarray, K: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """The rows ``E0 x[0] = E0 x0`` of a singular prior (see :func:`prior_weight`) on ``K``
    stacked states."""
    r, n = E0.shape
    A = sp.csr_matrix((E0.ravel(), (np.repeat(np.arange(r), n), np.tile(np.arange(n), r))),
                      shape=(r, K * n))
    return A, E0 @ x0


def residuals(model: LinearModel, X: np.ndarray, y: np.ndarray, u: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Process and measurement noise implied by a trajectory ``X`` (N+1, n)."""
    w = X[1:] - X[:-1] @ model.A.T - u @ model.B.T
    v = y - X[:-1] @ model.C.T - u @ model.D.T
    return w, v


def full_information_cost(form: InformationForm, model: LinearModel, X: np.ndarray,
                          y: np.ndarray, u: np.ndarray, x0: np.ndarray,
                          P0inv: np.ndarray) -> float:
    """The lab's cost J of the trajectory ``X``."""
    w, v = residuals(model, X, y, u)
    d0 = X[0] - x0
    total = float(d0 @ P0inv @ d0)
    for c, W in enumerate(form.weights):
        rows = form.pattern == c
        z = np.hstack([w[rows], v[rows][:, form.observed[c]]])
        total += float(np.einsum("ki,ij,kj->", z, W, z))
    return total


def block_tridiagonal_matrix(Hd: np.ndarray, Hs: np.ndarray) -> sp.csc_matrix:
    """The sparse symmetric matrix with diagonal blocks ``Hd`` and sub-diagonal blocks ``Hs``."""
    K, n, _ = Hd.shape
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    base = np.arange(K)[:, None, None] * n
    rows = [(base + i).ravel(), (base[1:] + i).ravel(), (base[:-1] + j).ravel()]
    cols = [(base + j).ravel(), (base[:-1] + j).ravel(), (base[1:] + i).ravel()]
    vals = [Hd.ravel(), Hs.ravel(), Hs.ravel()]
    return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(K * n, K * n))


def _solve_qp(H: sp.csc_matrix, rhs: np.ndarray, A: sp.csr_matrix, lower: np.ndarray,
              upper: np.ndarray, n: int = 1) -> tuple[np.ndarray, str]:
    """min X'HX - 2 rhs'X s.t. lower <= A X <= upper over the stacked states (n per time).

    Exact: the KKT system of the optimal active set, verified (see ``_qp``); Clarabel and
    OSQP only find that set when a cheap active-set iteration does not.
    """
    return _qp.solve(H, rhs, A, lower, upper,
                     where=lambda j: f"state {j // n}, component {j % n}")


def batch_estimate(
    model: LinearModel,
    y: Any,
    u: Any = None,
    *,
    x0: Any = None,
    P0: Any,
    constraints: Constraints | None = None,
    inputs: str = "complete",
    series: str | None = None,
) -> BatchResult:
    """Estimate the whole state trajectory by minimizing the lab's cost J (section 3).

    ``J = |x0 - xhat[0]|^2_{P0^-1} + sum_k |[w_k; v_k]|^2_{[[Q, S], [S', R]]^-1}`` with
    ``w_k = xhat[k+1] - A xhat[k] - B u[k]`` and ``v_k = y[k] - C xhat[k] - D u[k]``. Missing
    measurements (NaN) drop out of the sum. Unconstrained, the estimate equals the RTS smoother
    and its last state the Kalman prediction.

    Parameters
    ----------
    model : LinearModel or sequence of LinearModel
        A sequence of S models of equal dimensions is one model per series, for ``y`` of
        shape (S, N, p): the same as S separate calls (:mod:`xhat.per_series`).
        A singular joint noise
        covariance (noise entering through G with q < n, the usual case) confines the noise to
        its own space, ``x[k+1] = A x[k] + B u[k] + G w[k]``: J weighs it by a generalized
        inverse and the estimate optimizes over that space only (equalities on each step's
        noise). Unconstrained, that problem is solved by the RTS recursion, whose estimate it
        is; with constraints, the QP carries the equalities.
    y : (..., N, p) array_like
        Leading dimensions are independent series (one factorization serves them all).
    u : (N, m) or (..., N, m) array_like, optional
    x0 : (n,) or (..., n) array_like
        Prior mean of ``x[0]`` (the lab's x1), shared or per series.
    P0 : (n, n) array_like
        Prior covariance of ``x[0]`` (the lab's P1), positive semi-definite. A singular P0
        (P0 = 0 for a known initial state, or a prior that pins some directions) confines
        ``xhat[0] - x0`` to its range, weighed there by a generalized inverse (equalities, as
        for singular noise); unconstrained, the RTS recursion solves that problem exactly.
        Or ``"diffuse"`` (exact diffuse initialization; x0 may be omitted), ``"stationary"``
        (the Lyapunov solution of a stable model) or :class:`xhat.priors.Diffuse`.
    constraints : Constraints, optional
        Bounds on states and noises, ``G x <= h``; the sparse QP is solved exactly (active
        bounds met bitwise), with Clarabel and OSQP to find the active set when needed.
    inputs : {"complete", "hold"}
        Missing inputs: an error, or the last value held; as in :func:`xhat.kalman_filter`.
    series : {"rows", "columns"}, optional
        The axis of a pandas ``y`` that holds the series; as in :func:`xhat.kalman_filter`.

    Returns
    -------
    BatchResult

    Examples
    --------
    >>> import numpy as np, xhat
    >>> m = xhat.tank()
    >>> data = xhat.simulate(m, np.ones(100), 10.0, seed=5)
    >>> b = xhat.batch_estimate(m, data.y, data.u, x0=10.0, P0=0.2)
    >>> k = xhat.kalman_filter(m, data.y, data.u, x0=10.0, P0=0.2)
    >>> bool(abs(b.means[-1, 0] - k.predicted_means[-1, 0]) < 1e-9)
    True
    """
    from . import _dask  # imports no Dask: a Dask array does (see _dask.is_dask)
    if _dask.is_dask(y, u, x0):
        return _dask.run(batch_estimate, model, y, u, x0=x0, P0=P0,
                         constraints=constraints, inputs=inputs, series=series)
    if per_series.is_sequence_of_models(model):
        return per_series.run(batch_estimate, model, y, u, x0=x0, P0=P0, series=series,
                              constraints=constraints, inputs=inputs)
    y, u, labels = take_data(model, y, u, series)
    u = held_inputs(u, inputs, model.m)
    from . import priors  # P0="diffuse", "stationary" or priors.Diffuse

    x0, P0, diffuse = priors.resolve_prior(model, x0, P0, y, u)
    if diffuse is not None:
        return with_labels(priors.batch_estimate(model, y, u, x0, diffuse, constraints), labels)
    if model.time_varying:  # no steady state: every step's own matrices (xhat.varying)
        from . import varying

        if isinstance(constraints, Constraints) and not constraints.is_empty:
            from ._varying_qp import constrained_estimate

            return with_labels(constrained_estimate(model, y, u, x0, P0, constraints), labels)
        return with_labels(varying.batch_estimate(model, y, u, x0, P0, constraints), labels)
    return with_labels(_batch_estimate(model, y, u, x0, P0, constraints), labels)


def _batch_estimate(model: LinearModel, y: Any, u: Any, x0: Any, P0: Any,
                    constraints: Constraints | None) -> BatchResult:
    y3, u3, batch = as_batch(model, y, u)
    x03 = as_batch_state(x0, "x0", model.n, batch)
    P0 = as_covariance(P0, "P0", model.n)
    P0inv, E0 = prior_weight(P0)
    if constraints is not None and not isinstance(constraints, Constraints):
        raise ShapeError(f"constraints: expected xhat.Constraints, got "
                         f"{type(constraints).__name__}")
    constrained = constraints is not None and not constraints.is_empty
    missing = not all_finite(y3)
    if not constrained and (not _noise_definite(model) or E0.shape[0]):
        # the normal equations of the states are singular (or, with the prior's equalities,
        # not those of the kernel): the smoother's recursion is the exact minimizer
        return _reshape(_smoothed(model, y, u, x0, P0, y3, u3, x03, batch), batch)
    try:
        if not constrained and not (missing and len(y3) > 1):
            return _reshape(_unconstrained(model, y3, u3, x03, P0inv, exact=True), batch)
        runs = []
        for i in range(len(y3)):
            yi, ui = y3[i:i + 1], u3[i:i + 1] if len(u3) > 1 else u3
            xi = x03[i:i + 1] if len(x03) > 1 else x03
            runs.append(_constrained(model, yi[0], ui[0], xi[0], P0inv, E0, constraints)
                        if constrained
                        else _unconstrained(model, yi, ui, xi, P0inv, exact=True))
        return _reshape(_stack(runs), batch)
    except Cancelled:
        pass
    # noise far below the states' uncertainty: the normal equations lose the digits that the
    # covariance form keeps, and the smoother's trajectory is the same minimizer, unless the
    # covariance form runs out of digits too: then the normal equations, as they are
    try:
        return _reshape(_smoothed(model, y, u, x0, P0, y3, u3, x03, batch), batch)
    except LostDigits:
        if missing and len(y3) > 1:
            return _reshape(_stack([_unconstrained(
                model, y3[i:i + 1], u3[i:i + 1] if len(u3) > 1 else u3,
                x03[i:i + 1] if len(x03) > 1 else x03, P0inv) for i in range(len(y3))]),
                batch)
        return _reshape(_unconstrained(model, y3, u3, x03, P0inv), batch)


class Cancelled(Exception):
    """The block elimination of the normal equations cancelled more than ``CANCELLED`` of a
    pivot (``_batch_kernels.factor``'s ``kept``), or could not go on: an internal signal to
    take the covariance form instead, never seen by a user."""


# A pivot left with less than this fraction of its diagonal has lost three digits or more, and
# the estimate carries the loss (measured: at 5e-8, errors of 1e-4 in the means of a model
# with a process noise variance of 1e-9 next to 1; at 5e-5, 1e-10 to 6e-9). Models with noise
# of the states' own size keep 0.1 to 0.5 (the tank, random models of 2 to 32 states).
CANCELLED = 1e-3


def _unconstrained(model: LinearModel, y3: np.ndarray, u3: np.ndarray, x03: np.ndarray,
                   P0inv: np.ndarray, mk: bool = False, exact: bool = False) -> Any:
    """Series (S, N, p) sharing one observation pattern: one factorization, S solves. With
    ``exact``, a factorization that fails or cancels (``Cancelled``) raises ``Cancelled``.

    ``mk=True`` returns ``(result, Mk)`` with the factor's ``Mk[k] = H[k+1, k] D[k]^-1``
    (N, n, n), one per step: ``Cov(x[k], x[k+1] | y) = -Mk[k]' covariances[k+1]`` (the fit's
    E-step under a diffuse prior)."""
    nser, N, p = y3.shape
    n = model.n
    _memory.require(8.0 * ((3 * N + 3) * n * n + nser * ((2 * N + 1) * n + N * p)), "y",
                    f"the full-information estimate of {nser} series x {N} samples "
                    "(trajectories and their covariances)", "split the record or the batch")
    observed, pattern = observation_patterns(~np.isnan(y3[0]))
    stack, W = _stacked_weights(model, observed)
    gaps = np.flatnonzero(pattern != pattern[-1]) if len(observed) > 1 else np.empty(0, int)
    last_missing = int(gaps[-1]) + 1 if gaps.size else 0
    if not observed[pattern[-1]].all():
        last_missing = N  # the pattern at the end has gaps: no convergence shortcut
    scalar = n == 1 and p == 1 and model.m <= 1
    ABCD = (model.A, model.B, model.C, model.D) if scalar else \
        tuple(_kernels.as_steps(M) for M in (model.A, model.B, model.C, model.D))
    X, w, v, cost, cov, Mk, Kc = factored_solve(pattern, stack, W, P0inv, last_missing, ABCD,
                                                y3, u3, x03, exact=exact, scalar=scalar)
    result = BatchResult(X, w, v, cost, cov, "solved")
    return (result, Mk[np.minimum(np.arange(N), Kc)]) if mk else result


def factored_solve(pattern: np.ndarray, stack: dict[str, np.ndarray], W: np.ndarray,
                   P0inv: np.ndarray, last_missing: int, ABCD: tuple[np.ndarray, ...],
                   y3: np.ndarray, u3: np.ndarray, x03: np.ndarray, *, exact: bool = False,
                   scalar: bool = False) -> tuple:
    """Factor the block-tridiagonal normal equations whose blocks of step k are
    ``stack[...][pattern[k]]`` (weights ``W[pattern[k]]``) and solve them for every series:
    ``(X, w, v, cost, covariances, Mk, Kc)``. ``ABCD`` as the solve kernel reads them (per
    step or constant, or 2-D for the one-state kernel with ``scalar``); with ``exact``, a
    factorization that fails or cancels raises ``Cancelled``."""
    nser, N, p = y3.shape
    n = P0inv.shape[0]
    Dinv = np.empty((N + 2, n, n))
    Mk = np.empty((N, n, n))
    kept = np.ones(1)
    Kc, failed = _batch_kernels.factor(pattern, stack["Hkk"], stack["Hnn"], stack["Hoff"],
                                       P0inv, last_missing, Dinv, Mk, kept)
    if exact and (failed >= 0 or not kept[0] >= CANCELLED):
        raise Cancelled
    if failed >= 0:
        raise NumericalError(f"the full-information Hessian lost definiteness at state "
                             f"{failed}; the problem is too ill-conditioned")
    X = np.empty((nser, N + 1, n))
    w = np.empty((nser, N, n))
    v = np.empty((nser, N, p))
    cost = np.empty(nser)
    kernel = _batch_kernels.solve_scalar if scalar else _batch_kernels.solve

    def block(b: slice) -> None:  # series b (shared u, x0 stay whole)
        kernel(pattern, stack["Ju_next"], stack["Jy_next"], stack["Ju_k"], stack["Jy_k"], W,
               Dinv, Mk, Kc, *ABCD, P0inv, y3[b],
               u3[b] if len(u3) > 1 else u3, x03[b] if len(x03) > 1 else x03, X[b], w[b], v[b],
               cost[b])

    parallel.run_blocks(block, parallel.blocks(nser, N))
    check_estimates(X, cost, "full-information cost")
    cov = np.empty((N + 1, n, n))
    _batch_kernels.covariances(Dinv, Mk, Kc, cov)
    return X, w, v, cost, cov, Mk, Kc


def _noise_definite(model: LinearModel) -> bool:
    """Whether ``[[Q, S], [S', R]]`` is positive definite, judged on its correlation matrix (as
    the model's validator judges covariances), so that the verdict is free of units. Models are
    immutable: decided once per model."""
    cache = _WEIGHTS.setdefault(model, {})
    if "definite" not in cache:
        cache["definite"] = _joint_definite(model)
    return cache["definite"]


def _joint_definite(model: LinearModel) -> bool:
    joint = np.block([[model.Qx, model.Sxy], [model.Sxy.T, model.Ry]])
    sd = np.sqrt(np.diag(joint))
    if not (sd > 0).all():
        return False
    return bool(np.linalg.eigvalsh(joint / np.outer(sd, sd))[0] > DEFINITE_RTOL)


def _smoothed(model: LinearModel, y: Any, u: Any, x0: Any, P0: Any, y3: np.ndarray,
              u3: np.ndarray, x03: np.ndarray, batch: tuple[int, ...]) -> BatchResult:
    """The unconstrained estimate for a singular noise or prior covariance, stacked (S, ...).

    With w confined to the range of Q (or x[0] - x0 to the range of P0) the normal equations
    of the states are singular, but the minimizer is still the mean of the states given the
    record: the RTS smoother's estimate and covariances, which need no inverse of Q or P0. J
    weighs the noise and the prior by generalized inverses.
    """
    s = rts_smoother(model, y, u, x0=x0, P0=P0)
    P0inv, E0 = prior_weight(P0)
    X, w, v, cost, cov = _smoothed_cost.from_smoother(
        model, s.means, s.covariances, y3, u3, x03,
        generalized_inverse(P0) if E0.shape[0] else P0inv, batch)
    check_estimates(X, cost, "full-information cost")
    return BatchResult(X, w, v, cost, cov, "solved")


def _constrained(model: LinearModel, y: np.ndarray, u: np.ndarray, x0: np.ndarray,
                 P0inv: np.ndarray, E0: np.ndarray, constraints: Constraints) -> BatchResult:
    """One series with constraints: the sparse QP, solved exactly (``_solve_qp``); a
    singular noise or prior covariance adds its equalities as rows with lower == upper."""
    form = information_form(model, y, u, x0, P0inv)
    A, lower, upper = constraints.rows(model, y, u)
    equalities = []
    if not _noise_definite(model):
        equalities.append(noise_equalities(model, form, y, u))
    if E0.shape[0]:
        equalities.append(prior_equalities(E0, x0, y.shape[0] + 1))
    for Ae, be in equalities:
        A, lower, upper = sp.vstack([A, Ae], format="csr"), np.concatenate([lower, be]), \
            np.concatenate([upper, be])
    H = block_tridiagonal_matrix(form.Hd, form.Hs)
    flat, status = _solve_qp(H, form.rhs, A, lower, upper, model.n)
    X = flat.reshape(-1, model.n)
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is reported below
        w, v = residuals(model, X, y, u)
        cost = full_information_cost(form, model, X, y, u, x0, P0inv)
    check_estimates(X[None], np.array([cost]), "full-information cost")
    return BatchResult(X[None], w[None], v[None], np.array([cost]), None, status)


def noise_equalities(model: LinearModel, form: InformationForm, y: np.ndarray, u: np.ndarray
                     ) -> tuple[sp.csr_matrix, np.ndarray]:
    """The rows ``E z_k = 0`` of every step (see :func:`noise_weight`) on the stacked states:
    ``Ew x[k+1] - (Ew A + Ev C_o) x[k] = Ew B u[k] - Ev (y_o[k] - D_o u[k])``."""
    n, N = model.n, y.shape[0]
    blocks, rhs, rows = [], [], 0
    yz = np.where(np.isnan(y), 0.0, y)
    for c, obs in enumerate(form.observed):
        E = _weights(model, obs)["E"]
        steps = np.flatnonzero(form.pattern == c)
        if not E.shape[0] or not steps.size:
            continue
        o = np.flatnonzero(obs)
        Ew, Ev = E[:, :n], E[:, n:]
        left = -(Ew @ model.A + Ev @ model.C[o])
        s = E.shape[0]
        r = rows + np.arange(steps.size * s).reshape(steps.size, s)
        j = np.broadcast_to(np.arange(n), (s, n))
        rr = np.broadcast_to(r[:, :, None], (steps.size, s, n))
        for offset, coef in ((0, left), (1, Ew)):
            cc = (steps[:, None, None] + offset) * n + j[None]
            blocks.append((rr.ravel(), cc.ravel(), np.broadcast_to(coef, rr.shape).ravel()))
        b = u[steps] @ (Ew @ model.B).T - (yz[steps][:, o] - u[steps] @ model.D[o].T) @ Ev.T
        rhs.append((r.ravel(), b.ravel()))
        rows += steps.size * s
    if not rows:  # the singular directions involve outputs never observed
        return sp.csr_matrix((0, (N + 1) * n)), np.empty(0)
    A = sp.csr_matrix((np.concatenate([b[2] for b in blocks]),
                       (np.concatenate([b[0] for b in blocks]),
                        np.concatenate([b[1] for b in blocks]))), shape=(rows, (N + 1) * n))
    b = np.empty(rows)
    for r, v in rhs:
        b[r] = v
    return A, b


def _stack(runs: list[BatchResult]) -> BatchResult:
    cov = None if runs[0].covariances is None else np.stack([r.covariances for r in runs])
    return BatchResult(np.concatenate([r.means for r in runs]),
                       np.concatenate([r.process_noise for r in runs]),
                       np.concatenate([r.measurement_noise for r in runs]),
                       np.concatenate([r.cost for r in runs]), cov,
                       ", ".join(sorted({r.status for r in runs})))


def _reshape(r: BatchResult, batch: tuple[int, ...]) -> BatchResult:
    """From stacked series (S, ...) to the caller's batch shape; covariances shared or not."""
    def shaped(arr: np.ndarray) -> np.ndarray:
        return arr.reshape(*batch, *arr.shape[1:])

    cov = r.covariances
    if cov is not None:
        if cov.ndim == 4:  # one per series
            cov = shaped(cov)
        elif batch:
            cov = np.broadcast_to(cov, (*batch, *cov.shape))
    return BatchResult(shaped(r.means), shaped(r.process_noise), shaped(r.measurement_noise),
                       float(r.cost[0]) if not batch else r.cost.reshape(batch), cov, r.status)


def batch_problem(model: LinearModel, y: Any, u: Any = None, *, x0: Any, P0: Any,
                  inputs: str = "complete"):
    """The full-information problem as a cvxpy ``Problem``, to extend with any convex term.

    The noise weights enter as ``sum_squares(F @ r)`` with ``F' F`` the inverse covariance,
    which keeps the problem a plain QP for every solver cvxpy knows. A singular covariance (of
    the noise, or P0) comes with equality constraints that keep its residual in its range,
    where ``F' F`` weighs it by a generalized inverse (see :func:`noise_weight`).

    Parameters
    ----------
    model : LinearModel
    y : (N, p) array_like
    u : (N, m) array_like, optional
    x0 : (n,) array_like
    P0 : (n, n) array_like
        Positive semi-definite; a singular P0 adds ``E (X[0] - x0) == 0`` (see
        :func:`prior_weight`).
    inputs : {"complete", "hold"}
        What a missing (NaN) input means: an error ("complete"), or the last value given before
        it, held as a zero-order hold would ("hold").

    Returns
    -------
    problem : cvxpy.Problem
        Minimizes J; add constraints with ``cvxpy.Problem(problem.objective,
        problem.constraints + [...])``.
    X : cvxpy.Variable
        The states, shape (N+1, n).

    Examples
    --------
    >>> import numpy as np, cvxpy as cp, xhat
    >>> m = xhat.tank()
    >>> data = xhat.simulate(m, np.ones(20), 10.0, seed=5)
    >>> prob, X = xhat.batch_problem(m, data.y, data.u, x0=10.0, P0=0.2)
    >>> _ = cp.Problem(prob.objective, [X >= 0]).solve(solver="CLARABEL")
    >>> X.shape
    (21, 1)
    """
    import cvxpy as cp

    check_model(model)
    refuse_time_varying(model, "batch_problem")
    y, u = model_and_data(model, y, held_inputs(u, inputs, model.m))
    x0 = as_state(x0, "x0", model.n)
    P0inv, E0 = prior_weight(as_covariance(P0, "P0", model.n))
    n = model.n
    N = y.shape[0]
    X = cp.Variable((N + 1, n), name="x")
    w = X[1:] - X[:-1] @ model.A.T - u @ model.B.T
    mask = ~np.isnan(y)
    terms = [cp.sum_squares(np.linalg.cholesky(P0inv).T @ (X[0] - x0))]
    observed, pattern = observation_patterns(mask)
    # a singular P0: x[0] - x0 stays in its range
    equalities: list[Any] = [E0 @ (X[0] - x0) == 0] if E0.shape[0] else []
    for c, obs in enumerate(observed):
        rows = np.flatnonzero(pattern == c)
        o = np.flatnonzero(obs)
        W = _weights(model, obs)["W"]
        F = np.linalg.cholesky(W).T
        v = np.where(mask, y, 0.0)[rows][:, o] - X[rows] @ model.C[o].T - u[rows] @ model.D[o].T
        z = cp.hstack([w[rows], v]) if len(o) else w[rows]
        terms.append(cp.sum_squares(z @ F.T))
        E = _weights(model, obs)["E"]
        if E.shape[0]:  # a singular noise covariance: the noise stays in its own space
            equalities.append(z @ E.T == 0)
    return cp.Problem(cp.Minimize(sum(terms)), equalities), X
