"""Autocovariance least squares (ALS): the noise covariances that explain a filter's innovations.

Odelson, Rajamani and Rawlings, "A new autocovariance least-squares method for estimating noise
covariances", Automatica 42 (2006) 303-308, with the semidefinite constraints of Rajamani and
Rawlings, Automatica 45 (2009) 142-148.

Run any stable fixed-gain predictor ``xe[k+1] = A xe[k] + B u[k] + L (y[k] - C xe[k] - D u[k])``
on the record. Its error ``e = x - xe`` and innovation ``eps = y - C xe - D u`` obey, with the
state noise ``G w`` and the output noise ``H w + v`` of covariances ``Qx``, ``Ry``, ``Sxy``
(:class:`xhat.LinearModel`), ::

    e[k+1] = Abar e[k] + G w[k] - L (H w[k] + v[k]),    Abar = A - L C
    eps[k] = C e[k] + H w[k] + v[k]

so that in the stationary regime, with ``P = Abar P Abar' + Qx - L Sxy' - Sxy L' + L Ry L'``, ::

    E[eps[k] eps[k]']   = C P C' + Ry
    E[eps[k+j] eps[k]'] = C Abar^j P C' + C Abar^(j-1) (Sxy - L Ry)        (j >= 1)

Every one of these is linear in ``(Q, R, S)``. Stacking lags ``0..L-1`` gives ``M theta = c``
with ``theta`` the free entries of the fitted matrices; the sample autocovariances of the
innovations replace ``c``, and the least-squares ``theta`` subject to
``[[Q, S], [S', R]] >= 0`` is the estimate. The gain need not be optimal: the estimate is
consistent for any stabilizing L, and the steady-state gain of the model's current Q and R is
the default.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.fft
import scipy.linalg

from ._validate import (
    all_finite,
    as_batch_record,
    as_batch_state,
    as_choice,
    as_covariance,
    as_matrix,
    as_positive_int,
    check_model,
    describe,
    held_inputs,
)
from .exceptions import DataError, ShapeError, XhatError
from .model import LinearModel
from .riccati import UNIT_CIRCLE_TOL
from .varying import refuse_time_varying

__all__ = ["ALSFit", "als_fit", "innovation_autocovariances"]

# Default lags: until the closed-loop error, as the whitened innovations see it, has decayed to
# this fraction of its start; the autocovariances beyond carry almost nothing of Q and R.
LAG_DECAY = 1e-3
# Burn-in: the samples dropped at the start, while the prior's error still matters, are those
# where ||Re^-1/2 C Abar^k P0 Abar^k' C' Re^-1/2|| (the prior's part of the whitened
# innovations' covariance) exceeds this.
BURN_RTOL = 1e-3
# With a diffuse prior the size of the initial error is unknown: drop samples until the
# closed-loop error (as for the lags) is reduced by this factor (about sqrt(eps)).
DIFFUSE_DECAY = 1e-8
# Singular values of the (column-normalized) ALS matrix below this fraction of the largest one
# mean that some combination of the parameters leaves every autocovariance unchanged. The matrix
# is built exactly (Lyapunov solves, accurate to ~1e-14), so this only has to clear round-off.
RANK_RTOL = 1e-9
# An eigenvalue of a fitted covariance (in the problem's scaled units) below this fraction of
# the largest, after the semidefinite program, is the boundary the interior-point solver stops
# short of (its tolerances are ~1e-8): it is set to zero.
SNAP_RTOL = 1e-6
# Entries of a singular vector above this fraction of its largest one name the parameters that
# cannot be told apart.
NAMED_RTOL = 0.1

FITTABLE = ("Q", "R", "S")
STRUCTURES = ("full", "diagonal", "scalar")


@dataclass(frozen=True, eq=False)
class ALSFit:
    """The result of :func:`als_fit`.

    Attributes
    ----------
    model : LinearModel
        The given model with the fitted covariances (Q in the noise space when it has noise
        inputs G, H).
    Q : (q, q) array
    R : (p, p) array
    S : (q, p) array or None
        The fitted cross-covariance, or None when S was not fitted (the model's S is kept).
    lags : int
        L, the number of lags ``0..L-1`` whose autocovariances were matched.
    residual : float
        Norm of the weighted least-squares residual at the solution: entry ``(a, b)`` of every
        lag is divided by ``sqrt(c0[a, a] c0[b, b])`` (``c0`` the sample lag-0 covariance), so
        the residual is dimensionless and the fit does not depend on the outputs' units.
    autocovariances : (L, p, p) array
        The sample autocovariances of the innovations, ``[j] = sum_k eps[k+j] eps[k]' / (N-j)``
        over the samples after the burn-in (pooled over the series of a batch).
    solver : str
        ``"lstsq"`` when the unconstrained least-squares solution is already positive
        semi-definite (then it is the constrained optimum), else the cvxpy solver that solved
        the semidefinite program.
    gain : (n, p) array
        The predictor gain L of the filter whose innovations were used.
    burn_in : int
        Samples dropped at the start of the record (the filter's transient from ``x0, P0``).
    """

    model: LinearModel
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray | None
    lags: int
    residual: float
    autocovariances: np.ndarray
    solver: str
    gain: np.ndarray
    burn_in: int


def innovation_autocovariances(model: LinearModel, lags: int, *, gain: Any = None
                               ) -> np.ndarray:
    """The stationary autocovariances of the innovations of a fixed-gain predictor.

    ``[j] = E[eps[k+j] eps[k]']`` for ``j = 0..lags-1``, with ``eps = y - C xe - D u`` the
    innovations of ``xe[k+1] = A xe + B u + L eps`` under the model's noise (formulas in
    :mod:`xhat.als`). With the Kalman gain the lags ``j >= 1`` are zero (the innovations are
    white); with any other gain they are not, and that is what ALS reads Q and R from.

    Parameters
    ----------
    model : LinearModel
        Time-invariant.
    lags : int
        Number of lags L (at least 1).
    gain : (n, p) array_like, optional
        Predictor gain L, with ``A - L C`` stable; the model's steady-state Kalman gain when
        omitted.

    Returns
    -------
    (L, p, p) array

    Examples
    --------
    >>> import xhat
    >>> from xhat.als import innovation_autocovariances
    >>> model = xhat.LinearModel(0.9, None, 1.0, Q=0.5, R=1.0)
    >>> c = innovation_autocovariances(model, 3)
    >>> round(float(c[0, 0, 0]), 4), bool(abs(c[1:]).max() < 1e-12)  # Kalman: white
    (1.8789, True)
    >>> c = innovation_autocovariances(model, 2, gain=0.2)  # (A - L C) P + S - L R at lag 1
    >>> round(float(c[0, 0, 0]), 4), round(float(c[1, 0, 0]), 4)
    (2.0588, 0.5412)
    """
    check_model(model)
    refuse_time_varying(model, "the stationary autocovariances of the innovations")
    lags = as_positive_int(lags, "lags")
    L = _gain(model, gain)
    Qx, Ry, Sxy = (M[None] for M in (model.Qx, model.Ry, model.Sxy))
    return _autocovariances(model.A, model.C, L, Qx, Ry, Sxy, lags)[0]


def als_fit(
    model: LinearModel, y: Any, u: Any = None, *, x0: Any, P0: Any,
    fit: Sequence[str] = ("Q", "R"), structure: Any = "full", lags: Any = None,
    gain: Any = None, inputs: str = "complete",
) -> ALSFit:
    """Fit noise covariances by autocovariance least squares (Odelson, Rajamani, Rawlings).

    The record is filtered with the fixed predictor gain ``gain`` (the steady-state Kalman gain
    of the model as given, when omitted: its Q and R need only be a rough guess), the first
    ``burn_in`` samples are dropped, and the sample autocovariances of the innovations at lags
    ``0..L-1`` are matched, in weighted least squares, by those the model predicts as a
    function of the fitted matrices (:func:`innovation_autocovariances`; the map is linear and
    built once, exactly, from the filter's error dynamics). The fitted matrices are positive
    semi-definite by construction: the unconstrained solution is kept when it already is, and
    otherwise the least-squares problem with ``[[Q, S], [S', R]] >= 0`` is solved as a
    semidefinite program (cvxpy with Clarabel, falling back to the other installed solvers).

    The estimate is consistent for any stabilizing gain; its spread shrinks as
    ``1 / sqrt(N)``. The sample autocovariances are computed by one FFT of the innovations, so
    a long record costs ``O(N log N)``.

    **Identifiability.** The columns of the ALS matrix (normalized to unit length) must be
    linearly independent: otherwise some change of the parameters leaves every autocovariance
    unchanged, and the request is refused naming the parameters involved (full Q and R with
    fewer outputs than states usually cannot all be told apart; nor can Q, R and S together
    from one output).

    **Missing measurements** are refused: the theory is that of a stationary innovation
    sequence of a fixed-gain filter, which a gap breaks (the filter cannot correct over it and
    the autocovariances after it are not those of the formulas). Fit records with gaps with
    ``xhat.fit_noise(method="em")``.

    Parameters
    ----------
    model : LinearModel
        Time-invariant; its A, B, C, D, G and H are known, its Q, R, S are the start (they
        choose the default gain) and the values of the matrices not fitted.
    y : (N, p) or (..., N, p) array_like
        A complete record (no NaN). A batch of records of the same model is pooled: the lag
        products of every series are summed, for one fit from all of them (fit the series one
        at a time for one model each).
    u : (N, m) or (..., N, m) array_like, optional
        Inputs, shared or per series; required when B or D is nonzero.
    x0 : (n,) or (..., n) array_like
        The filter's initial state, shared or per series.
    P0 : (n, n) array_like, "stationary" or "diffuse"
        Covariance of the error of ``x0``; it decides the burn-in: the first samples, for as
        long as ``||Re^-1/2 C Abar^k P0 Abar^k' C' Re^-1/2||`` exceeds ``1e-3`` (the prior's
        part of the whitened innovations, ``Re`` the innovation covariance the model
        predicts), are dropped. "stationary" is the state's stationary covariance (A stable);
        "diffuse" drops samples until the closed-loop error (as for ``lags``) has fallen to
        ``1e-8`` of its start.
    fit : sequence of {"Q", "R", "S"}
        The matrices estimated; the others keep the model's values.
    structure : {"full", "diagonal", "scalar"} or dict
        One structure for every fitted matrix, or a dict from "Q", "R", "S" to one: all
        entries (symmetric), the diagonal only (off-diagonal entries zero; for the
        rectangular S the entries ``(i, i)``), or a non-negative multiple of the model's
        matrix.
    lags : int, optional
        Number of lags L. By default the smallest k >= 1 with
        ``||Re^-1/2 C Abar^k P^1/2|| <= 1e-3 ||Re^-1/2 C P^1/2||`` (``P`` the filter's
        stationary error covariance: the closed-loop error, as the whitened innovations see it,
        decayed to 1e-3 of its start, in any units), at least ``n + 1`` and at least what the
        number of parameters needs, and at most a quarter of the samples after the burn-in.
    gain : (n, p) array_like, optional
        The predictor gain L (the estimator matrix is ``A - L C``, as :func:`xhat.steady_state`
        returns it), which must make ``A - L C`` stable.
    inputs : {"complete", "hold"}
        Missing inputs: an error, or the last value held (as :func:`xhat.kalman_filter`).

    Returns
    -------
    ALSFit

    Raises
    ------
    ShapeError
        Bad arguments, a gain that does not stabilize ``A - L C``, or parameters that cannot
        be told apart (the message names them).
    DataError
        A record with gaps, one too short for the lags, or innovations whose best explanation
        is a measurement noise too small for a valid model.
    NotDetectableError
        When no gain is given and the model has no steady-state filter.

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.als import als_fit
    >>> truth = xhat.LinearModel(0.9, None, 1.0, Q=0.5, R=1.0)
    >>> data = xhat.simulate(truth, 20_000, 0.0, seed=1)
    >>> guess = truth.replace(Q=0.05, R=5.0)
    >>> f = als_fit(guess, data.y, x0=0.0, P0=1.0)
    >>> bool(abs(f.Q[0, 0] - 0.5) < 0.1 and abs(f.R[0, 0] - 1.0) < 0.1), f.solver
    (True, 'lstsq')
    >>> f.model.Q is f.Q or bool(np.array_equal(f.model.Q, f.Q))
    True
    """
    check_model(model)
    refuse_time_varying(model, "ALS (the stationary autocovariances of a fixed-gain filter)")
    fitted = _as_fit(fit)
    structures = _as_structures(structure, fitted)
    L = _gain(model, gain)
    y3, u3, batch = _record(model, y, u, inputs)
    xs0 = as_batch_state(x0, "x0", model.n, batch)
    P0m = _prior(model, P0)
    N = y3.shape[1]
    params = _parameters(model, fitted, structures)

    Abar = model.A - L @ model.C
    decay, burn = _horizons(model, L, Abar, P0m, N)
    available = N - burn
    least = -(-len(params) // model.p**2)  # lags whose equations can hold the parameters
    L_lags = _lags(lags, decay, model.n, least, available)

    eps = _innovations(model, L, y3, u3, xs0)[:, burn:]
    sample = _sample_autocovariances(eps, L_lags)
    var = np.diag(sample[0]).copy()
    if not (var > 0).all():
        i = int(np.argmin(var))
        raise DataError(f"y: the innovations of output {i} are identically zero after the "
                        f"burn-in of {burn} samples; ALS needs a record with noise in it")
    weight = 1.0 / np.sqrt(np.outer(var, var))

    basis = _basis_arrays(model, params)
    M = (_map(model, L, basis, L_lags) * weight).reshape(len(params), -1).T
    fixed = _fixed(model, fitted)
    b = ((sample - _map(model, L, fixed, L_lags)[0]) * weight).reshape(-1)
    theta, residual, solver = _solve(model, params, fitted, M, b, L, L_lags, weight)
    return _result(model, fitted, params, theta, residual, solver, L_lags, sample, L, burn)


# ---------------------------------------------------------------------------------------------
# arguments


def _as_fit(fit: Any) -> tuple[str, ...]:
    if isinstance(fit, str):
        fit = (fit,)
    try:
        names = tuple(fit)
    except TypeError:
        raise ShapeError(f"fit: expected a sequence of 'Q', 'R', 'S', got {describe(fit)}"
                         ) from None
    if not names:
        raise ShapeError("fit: expected at least one of 'Q', 'R', 'S', got none")
    for name in names:
        if not isinstance(name, str) or name not in FITTABLE:
            extra = (" (ALS fits noise covariances only; x0 and P0 need method 'em' or 'mle')"
                     if name in ("x0", "P0") else "")
            raise ShapeError(f"fit: expected a sequence of 'Q', 'R', 'S', got "
                             f"{describe(name)}{extra}")
    if len(set(names)) != len(names):
        raise ShapeError(f"fit: each matrix once, got {names!r}")
    return tuple(n for n in FITTABLE if n in names)


def _as_structures(structure: Any, fitted: tuple[str, ...]) -> dict[str, str]:
    if isinstance(structure, dict):
        unknown = [k for k in structure if k not in FITTABLE]
        if unknown:
            raise ShapeError(f"structure: expected keys among 'Q', 'R', 'S', got "
                             f"{describe(unknown[0])}")
        return {n: as_choice(structure.get(n, "full"), f"structure[{n!r}]", STRUCTURES)
                for n in fitted}
    one = as_choice(structure, "structure", STRUCTURES)
    return dict.fromkeys(fitted, one)


def _gain(model: LinearModel, gain: Any) -> np.ndarray:
    if gain is None:
        from .steady import steady_state

        return np.array(steady_state(model).L)
    L = as_matrix(gain, "gain", (model.n, model.p), vector_as="column" if model.p == 1
                  else "none")
    radius = float(np.max(np.abs(np.linalg.eigvals(model.A - L @ model.C)), initial=0.0))
    if not radius < 1.0 - UNIT_CIRCLE_TOL:
        raise ShapeError(f"gain: expected a gain L that makes A - L C stable (spectral radius "
                         f"below 1), got spectral radius {radius:.6g}")
    return L


def _record(model: LinearModel, y: Any, u: Any, inputs: Any
            ) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """``y`` (S, N, p), ``u`` (1 or S, N, m) and the batch shape; a gap is refused."""
    from .frames import take_data

    y, u, _ = take_data(model, y, u)
    u = held_inputs(u, inputs, model.m)
    y3, u3, batch = as_batch_record(y, u, model.p, model.m, required=model.inputs_required)
    if not all_finite(y3):
        where = np.argwhere(np.isnan(y3))[0]
        series = f" of series {int(where[0])}" if batch else ""
        raise DataError(f"y: missing measurement (NaN) at sample {int(where[1])} (output "
                        f"{int(where[2])}){series}; ALS needs a complete record (the stationary "
                        "autocovariances of a fixed-gain filter's innovations do not hold across "
                        "a gap): use xhat.fit_noise(method='em') for records with gaps")
    return y3, u3, batch


def _prior(model: LinearModel, P0: Any) -> np.ndarray | None:
    """P0 as a matrix; None for a diffuse prior."""
    if isinstance(P0, str):
        kind = as_choice(P0, "P0", ("stationary", "diffuse"))
        if kind == "diffuse":
            return None
        radius = float(np.max(np.abs(np.linalg.eigvals(model.A))))
        if not radius < 1.0 - UNIT_CIRCLE_TOL:
            raise ShapeError(f"P0: 'stationary' needs a stable A, got spectral radius "
                             f"{radius:.6g}; give P0 as a matrix or 'diffuse'")
        P = scipy.linalg.solve_discrete_lyapunov(model.A, model.Qx)
        return 0.5 * (P + P.T)
    return as_covariance(P0, "P0", model.n)


def _horizons(model: LinearModel, L: np.ndarray, Abar: np.ndarray, P0: np.ndarray | None,
              N: int) -> tuple[int, int]:
    """The lag horizon and the burn-in, in samples, both judged on the whitened innovations
    ``Re^-1/2 eps`` so that neither depends on the units of the states or the outputs: the lags
    until the stationary error's part of them, ``Re^-1/2 C Abar^k P^1/2``, has decayed to
    ``LAG_DECAY`` of its start, and the burn-in until the prior's, ``Re^-1/2 C Abar^k P0^1/2``,
    has a squared norm below ``BURN_RTOL`` (a diffuse prior: until the stationary part has
    decayed to ``DIFFUSE_DECAY``)."""
    Qx, Ry, Sxy = (M[None] for M in (model.Qx, model.Ry, model.Sxy))
    P = _lyapunov(Abar, Qx - L @ np.swapaxes(Sxy, 1, 2) - Sxy @ L.T[None] + L @ Ry @ L.T)[0]
    Re = model.C @ P @ model.C.T + model.Ry
    Re = 0.5 * (Re + Re.T)
    white = scipy.linalg.solve_triangular(np.linalg.cholesky(Re), model.C, lower=True)
    Pf = _factor(P)
    start = float(np.linalg.norm(white @ Pf, 2))
    F = None if P0 is None else _factor(P0)
    power = np.eye(model.n)
    decay = burn = None
    for k in range(N + 1):
        size = float(np.linalg.norm(white @ power @ Pf, 2))
        if decay is None and k >= 1 and size <= LAG_DECAY * start:
            decay = k
        if burn is None:
            if F is None:
                done = size <= DIFFUSE_DECAY * start
            else:
                done = float(np.linalg.norm(white @ power @ F, 2)) ** 2 <= BURN_RTOL
            if done:
                burn = k
        if decay is not None and burn is not None:
            break
        power = Abar @ power
    return (N if decay is None else decay), (N if burn is None else burn)


def _factor(M: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(M)
    return V * np.sqrt(np.clip(w, 0.0, None))


def _lags(lags: Any, decay: int, n: int, least: int, available: int) -> int:
    if lags is None:
        wanted = max(decay, n + 1, least)
        top = available // 4
        if top < max(n + 1, least):
            raise DataError(f"y: {available} samples after the burn-in are too few for ALS: the "
                            f"default needs at least {4 * max(n + 1, least)} (four times "
                            f"{max(n + 1, least)} lags); give a longer record")
        return min(wanted, top)
    value = as_positive_int(lags, "lags")
    if value < least:
        raise ShapeError(f"lags: expected at least {least} lags for the parameters fitted "
                         f"(each lag gives p^2 equations), got {value}")
    if value > available // 2:
        raise DataError(f"y: {available} samples after the burn-in are too few for lags="
                        f"{value}: expected at least {2 * value}")
    return value


# ---------------------------------------------------------------------------------------------
# the parameters and the linear map


@dataclass(frozen=True)
class _Param:
    matrix: str  # "Q", "R" or "S"
    label: str   # what an error message calls it
    unit: np.ndarray  # the matrix this parameter multiplies


def _parameters(model: LinearModel, fitted: tuple[str, ...], structures: dict[str, str]
                ) -> list[_Param]:
    q, p = model.q, model.p
    out: list[_Param] = []
    for name in fitted:
        shape = {"Q": (q, q), "R": (p, p), "S": (q, p)}[name]
        kind = structures[name]
        given = getattr(model, name)
        if kind == "scalar":
            if not given.any():
                raise ShapeError(f"structure: 'scalar' fits a multiple of the given {name}, "
                                 f"which is zero; give a nonzero {name} or another structure")
            out.append(_Param(name, f"the scale of {name}", np.array(given)))
            continue
        rows, cols = shape
        for i in range(rows):
            for j in range(cols):
                if kind == "diagonal" and i != j:
                    continue
                if name != "S" and j < i:
                    continue
                E = np.zeros(shape)
                E[i, j] = 1.0
                if name != "S":
                    E[j, i] = 1.0
                out.append(_Param(name, f"{name}[{i}, {j}]", E))
    return out


def _basis_arrays(model: LinearModel, params: list[_Param]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q, p, k = model.q, model.p, len(params)
    dQ, dR, dS = np.zeros((k, q, q)), np.zeros((k, p, p)), np.zeros((k, q, p))
    for i, par in enumerate(params):
        {"Q": dQ, "R": dR, "S": dS}[par.matrix][i] = par.unit
    return dQ, dR, dS


def _fixed(model: LinearModel, fitted: tuple[str, ...]
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return tuple(np.zeros((1, *getattr(model, n).shape)) if n in fitted
                 else np.array(getattr(model, n))[None] for n in FITTABLE)


def _map(model: LinearModel, L: np.ndarray, noise: tuple[np.ndarray, np.ndarray, np.ndarray],
         lags: int) -> np.ndarray:
    """Autocovariances (k, lags, p, p) of the innovations for k noise triples (Q, R, S)."""
    dQ, dR, dS = noise
    G, H = model.G, model.H
    HS = H @ dS
    Qx = G @ dQ @ G.T
    Ry = dR + H @ dQ @ H.T + HS + np.swapaxes(HS, 1, 2)
    Sxy = G @ dQ @ H.T + G @ dS
    return _autocovariances(model.A, model.C, L, Qx, Ry, Sxy, lags)


def _autocovariances(A: np.ndarray, C: np.ndarray, L: np.ndarray, Qx: np.ndarray,
                     Ry: np.ndarray, Sxy: np.ndarray, lags: int) -> np.ndarray:
    """The stationary autocovariances (k, lags, p, p) for k stacked (Qx, Ry, Sxy)."""
    Abar = A - L @ C
    LSt = L @ np.swapaxes(Sxy, 1, 2)
    drive = Qx - LSt - np.swapaxes(LSt, 1, 2) + L @ Ry @ L.T
    P = _lyapunov(Abar, drive)
    n, p = C.shape[1], C.shape[0]
    obs = np.empty((lags, p, n))  # C Abar^j
    obs[0] = C
    for j in range(1, lags):
        obs[j] = obs[j - 1] @ Abar
    PC = P @ C.T  # (k, n, p)
    out = np.einsum("jan,knb->kjab", obs, PC)
    out[:, 0] += Ry
    if lags > 1:
        out[:, 1:] += np.einsum("jan,knb->kjab", obs[:-1], Sxy - L @ Ry)
    out[:, 0] = 0.5 * (out[:, 0] + np.swapaxes(out[:, 0], 1, 2))
    return out


def _lyapunov(Abar: np.ndarray, drive: np.ndarray) -> np.ndarray:
    """``P = Abar P Abar' + drive`` for each of the k stacked drives (Abar stable)."""
    n = Abar.shape[0]
    if n <= 16:  # one factorization of the n^2 system serves every drive
        K = np.eye(n * n) - np.kron(Abar, Abar)
        sol = scipy.linalg.lu_solve(scipy.linalg.lu_factor(K), drive.reshape(-1, n * n).T)
        P = sol.T.reshape(-1, n, n)
    else:
        P = np.stack([scipy.linalg.solve_discrete_lyapunov(Abar, D) for D in drive])
    return 0.5 * (P + np.swapaxes(P, 1, 2))


# ---------------------------------------------------------------------------------------------
# the data


def _innovations(model: LinearModel, L: np.ndarray, y: np.ndarray, u: np.ndarray,
                 x0: np.ndarray) -> np.ndarray:
    """``eps[k] = y[k] - C xe[k] - D u[k]`` of the fixed-gain predictor, (S, N, p), in one
    compiled pass over every series."""
    from .steady import estimator_from_gain

    Qx, Ry, Sxy = (M[None] for M in (model.Qx, model.Ry, model.Sxy))
    P = _lyapunov(model.A - L @ model.C, Qx - L @ np.swapaxes(Sxy, 1, 2)
                  - Sxy @ L.T[None] + L @ Ry @ L.T)[0]
    est = estimator_from_gain(model, L, P, "predicted")
    out = est.simulate(u[0] if len(u) == 1 else u, y, x0[0] if len(x0) == 1 else x0)
    return y - out[..., :model.p]


def _sample_autocovariances(eps: np.ndarray, lags: int) -> np.ndarray:
    """``[j] = sum_k eps[k+j] eps[k]' / (N - j)`` for ``j < lags``, by FFT: O(N log N). A
    batch (S, N, p) is pooled: the lag products of every series summed, over ``S (N - j)``."""
    eps3 = eps.reshape(-1, *eps.shape[-2:])
    S, N, p = eps3.shape
    size = scipy.fft.next_fast_len(N + lags, real=True)  # no wrap-around for lags < size - N
    F = scipy.fft.rfft(eps3, n=size, axis=1)
    out = np.empty((lags, p, p))
    for b in range(p):  # one output at a time keeps the memory at one record's
        corr = scipy.fft.irfft(F * np.conj(F[:, :, b:b + 1]), n=size, axis=1)[:, :lags]
        out[:, :, b] = corr.sum(axis=0)
    out /= (S * (N - np.arange(lags)))[:, None, None]
    out[0] = 0.5 * (out[0] + out[0].T)
    return out


# ---------------------------------------------------------------------------------------------
# the least-squares problem


def _solve(model: LinearModel, params: list[_Param], fitted: tuple[str, ...], M: np.ndarray,
           b: np.ndarray, L: np.ndarray, lags: int, weight: np.ndarray
           ) -> tuple[np.ndarray, float, str]:
    norms = np.linalg.norm(M, axis=0)
    dead = [par.label for par, c in zip(params, norms, strict=True) if not c > 0]
    if dead:
        raise ShapeError(f"fit: {_join(dead)} {'does' if len(dead) == 1 else 'do'} not affect "
                         "the innovations at all (the noise does not reach the outputs); "
                         "they cannot be estimated from y: hold them fixed")
    Ms = M / norms
    U, sv, Vt = np.linalg.svd(Ms, full_matrices=False)
    small = sv < RANK_RTOL * sv[0]
    if small.any():
        raise ShapeError("fit: " + _unidentifiable(params, Vt[small], model))
    phi = Vt.T @ ((U.T @ b) / sv)
    theta = phi / norms
    scale = _scales(model, fitted, L, lags, weight)
    base = _joint(model, fitted, params, np.zeros(len(params)))
    units = [_joint_unit(model, par) for par in params]
    if _lowest(base, units, theta, scale) >= 0.0:
        return theta, float(np.linalg.norm(Ms @ phi - b)), "lstsq"
    # Q, R from the triangular factor: the same minimizer, and a problem of k rows, not L p^2
    Rfac = sv[:, None] * Vt
    rhs = U.T @ b
    outside = float(np.linalg.norm(b - U @ rhs))
    phi, solver = _semidefinite(Rfac, rhs, base, units, norms, scale)
    theta = _feasible(phi / norms, model, fitted, params, base, units, scale)
    phi = theta * norms
    inside = float(np.linalg.norm(Rfac @ phi - rhs))
    return theta, float(np.hypot(inside, outside)), solver


def _unidentifiable(params: list[_Param], null: np.ndarray, model: LinearModel) -> str:
    parts = []
    for v in null:
        big = np.abs(v) >= NAMED_RTOL * np.max(np.abs(v))
        names = [par.label for par, keep in zip(params, big, strict=True) if keep]
        parts.append(_join(names))
    return (f"{'; '.join(parts)} cannot be told apart from the innovations of y "
            f"(a combination of them leaves every autocovariance unchanged; p = {model.p} "
            f"output{'s' if model.p > 1 else ''}, n = {model.n} states): fit fewer parameters, "
            "hold some fixed, or choose a 'diagonal' or 'scalar' structure")


def _join(names: list[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _joint(model: LinearModel, fitted: tuple[str, ...], params: list[_Param],
           theta: np.ndarray) -> np.ndarray:
    """``[[Q, S], [S', R]]`` with the fitted matrices at ``theta``, the others as given."""
    mats = {n: (np.zeros(getattr(model, n).shape) if n in fitted
                else np.array(getattr(model, n))) for n in FITTABLE}
    for par, t in zip(params, theta, strict=True):
        mats[par.matrix] = mats[par.matrix] + t * par.unit
    return np.block([[mats["Q"], mats["S"]], [mats["S"].T, mats["R"]]])


def _joint_unit(model: LinearModel, par: _Param) -> np.ndarray:
    q, p = model.q, model.p
    J = np.zeros((q + p, q + p))
    if par.matrix == "Q":
        J[:q, :q] = par.unit
    elif par.matrix == "R":
        J[q:, q:] = par.unit
    else:
        J[:q, q:] = par.unit
        J[q:, :q] = par.unit.T
    return J


def _scales(model: LinearModel, fitted: tuple[str, ...], L: np.ndarray, lags: int,
            weight: np.ndarray) -> np.ndarray:
    """A congruence ``t`` for ``[[Q, S], [S', R]]``: ``t_i^2`` is the size of the weighted
    autocovariances that a unit variance of noise component i causes, so that the scaled
    matrix's entries are in the data's units and the semidefinite constraint is well scaled."""
    q, p = model.q, model.p
    dQ = np.zeros((q + p, q, q))
    dR = np.zeros((q + p, p, p))
    for i in range(q):
        dQ[i, i, i] = 1.0
    for j in range(p):
        dR[q + j, j, j] = 1.0
    dS = np.zeros((q + p, q, p))
    size = np.linalg.norm((_map(model, L, (dQ, dR, dS), lags) * weight)
                          .reshape(q + p, -1), axis=1)
    # a component the outputs never see keeps the unit scale (compared with nothing else: the
    # components' sizes are in different units)
    return np.sqrt(np.where(size > 0, size, 1.0))


def _scaled(base: np.ndarray, units: list[np.ndarray], theta: np.ndarray, t: np.ndarray
            ) -> np.ndarray:
    J = base + sum((th * U for th, U in zip(theta, units, strict=True)),
                   np.zeros_like(base))
    return J * np.outer(t, t)


def _lowest(base: np.ndarray, units: list[np.ndarray], theta: np.ndarray, t: np.ndarray
            ) -> float:
    return float(np.linalg.eigvalsh(_scaled(base, units, theta, t))[0])


def _semidefinite(Rfac: np.ndarray, rhs: np.ndarray, base: np.ndarray,
                  units: list[np.ndarray], norms: np.ndarray, t: np.ndarray
                  ) -> tuple[np.ndarray, str]:
    import cvxpy as cp

    from ._sdp import _as_solver, _psd
    from ._sdp import _solve as solve_sdp

    k, d = len(units), base.shape[0]
    T = np.outer(t, t)
    stack = np.stack([U * T / c for U, c in zip(units, norms, strict=True)])
    phi = cp.Variable(k)
    J = base * T + cp.reshape(stack.reshape(k, d * d).T @ phi, (d, d), order="C")
    problem = cp.Problem(cp.Minimize(cp.sum_squares(Rfac @ phi - rhs)), [_psd(J)])
    installed = cp.installed_solvers()
    first = "CLARABEL" if "CLARABEL" in installed else "SCS"
    stats = solve_sdp(problem, _as_solver(first), "ALS least-squares problem")
    if phi.value is None:
        from .exceptions import SolverError

        raise SolverError(f"solver: {stats['solver']} returned no solution for the ALS "
                          "least-squares problem")
    return np.array(phi.value), str(stats["solver"])


def _feasible(theta: np.ndarray, model: LinearModel, fitted: tuple[str, ...],
              params: list[_Param], base: np.ndarray, units: list[np.ndarray], t: np.ndarray
              ) -> np.ndarray:
    """The solver's point made exactly positive semi-definite: the structures' own projections
    first (eigenvalues, in the scaled units, below ``SNAP_RTOL`` of the largest are the
    interior-point solver's rendering of a zero on the boundary, and become zero), then, if a
    coupling S still leaves it outside, the last feasible point on the segment to the model's
    own matrices (which are PSD, so the segment starts inside)."""
    theta = theta.copy()
    top = float(np.linalg.norm(_scaled(base, units, theta, t), 2))
    for name in ("Q", "R"):
        idx = [i for i, par in enumerate(params) if par.matrix == name]
        if not idx:
            continue
        n0 = params[idx[0]].unit.shape[0]
        off = 0 if name == "Q" else model.q
        tt = t[off:off + n0]
        if len(idx) == 1 and params[idx[0]].label.startswith("the scale"):
            size = theta[idx[0]] * float(np.linalg.norm(params[idx[0]].unit * np.outer(tt, tt)))
            theta[idx[0]] = theta[idx[0]] if size > SNAP_RTOL * top else 0.0
            continue
        block = sum((theta[i] * params[i].unit for i in idx), np.zeros((n0, n0)))
        w, V = np.linalg.eigh(block * np.outer(tt, tt))
        w = np.where(w > SNAP_RTOL * top, w, 0.0)
        clipped = (V * w) @ V.T / np.outer(tt, tt)
        for i in idx:
            a, c = np.argwhere(params[i].unit)[0]
            theta[i] = clipped[a, c]
    if _lowest(base, units, theta, t) >= 0.0:
        return theta
    start = np.array([_coordinate(model, par, params) for par in params])
    if _lowest(base, units, start, t) < 0.0:
        return theta
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _lowest(base, units, start + mid * (theta - start), t) >= 0.0:
            lo = mid
        else:
            hi = mid
    return start + lo * (theta - start)


def _coordinate(model: LinearModel, par: _Param, params: list[_Param]) -> float:
    """The parameter's value at the model's own matrices (projected on the structure)."""
    if par.label.startswith("the scale"):
        return 1.0
    a, c = np.argwhere(par.unit)[0]
    return float(getattr(model, par.matrix)[a, c])


def _result(model: LinearModel, fitted: tuple[str, ...], params: list[_Param],
            theta: np.ndarray, residual: float, solver: str, lags: int, sample: np.ndarray,
            L: np.ndarray, burn: int) -> ALSFit:
    J = _joint(model, fitted, params, theta)
    q = model.q
    Q, S, R = J[:q, :q], J[:q, q:], J[q:, q:]
    Q, R = 0.5 * (Q + Q.T), 0.5 * (R + R.T)
    changes: dict[str, Any] = {n: v for n, v in (("Q", Q), ("R", R), ("S", S)) if n in fitted}
    try:
        fitted_model = model.replace(**changes)
    except XhatError as exc:
        raise DataError(f"y: the covariances that best explain the innovations do not make a "
                        f"valid model ({exc}); the record says the measurement noise is "
                        f"negligible next to the process noise: hold R fixed at the sensor's known "
                        f"variance (fit=('Q',)). Fitted: "
                        f"{_summary(changes)}") from None
    for arr in (sample, L):
        arr.setflags(write=False)
    return ALSFit(fitted_model, fitted_model.Q, fitted_model.R,
                  fitted_model.S if "S" in fitted else None, lags, residual, sample, solver,
                  L, burn)


def _summary(changes: dict[str, np.ndarray]) -> str:
    return ", ".join(f"{k} = {np.array2string(v, precision=4)}" for k, v in changes.items())
