"""The machinery of the consistency tests of :mod:`xhat.diagnostics`: samples whitened by the
Cholesky factors of their covariances (on their observed components), pooled over axes into a
statistic with exact or replicate bounds, and the decision over a set of statistics.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.stats import binom, chi2
from scipy.stats import t as student_t

from ._validate import SYMMETRY_RTOL, as_choice, as_probability, as_real_array, describe
from .exceptions import DataError, ShapeError

if TYPE_CHECKING:
    from .diagnostics import ConsistencyTest

_METHODS = ("exact", "replicates")


def _without_rejected(innovations: Any, rejected: Any) -> tuple[Any, int]:
    """``innovations`` with the entries a gate rejected set to NaN (missing), and how many
    observed entries that left out; unchanged (and 0) without ``rejected``."""
    if rejected is None:
        return innovations, 0
    e = as_real_array(innovations, "innovations", allow_nan=True)
    mask = np.asarray(rejected)
    if mask.dtype != bool:
        raise ShapeError(f"rejected: expected a boolean array (a gated filter's "
                         f"result.rejected), got {describe(rejected)}")
    if mask.shape != e.shape:
        if mask.size != e.size or mask.squeeze().shape != e.squeeze().shape:
            raise ShapeError(f"Incompatible dimensions of rejected: expected {e.shape} (the "
                             f"shape of innovations) but found {mask.shape}")
        mask = mask.reshape(e.shape)
    left_out = mask & ~np.isnan(e)
    return np.where(mask, np.nan, e), int(left_out.sum())


def _counted(test: ConsistencyTest, rejected: int) -> ConsistencyTest:
    """``test`` saying how many entries a gate rejected."""
    return replace(test, rejected=rejected) if rejected else test



def _marginals(innovations: Any, covariances: Any) -> tuple[np.ndarray, np.ndarray]:
    """Each output's innovation and variance as a one-component sample: (..., p, 1) values and
    (..., p, 1, 1) variances, the outputs becoming a last sample axis."""
    e = as_real_array(innovations, "innovations", allow_nan=True)
    S = as_real_array(covariances, "innovation_covariances")
    if S.ndim < 2:
        S = S[..., None, None]
    p = S.shape[-1]
    if S.shape[-2] != p or p == 0:
        raise ShapeError(f"Incompatible dimensions of innovation_covariances: expected "
                         f"(..., p, p) but found {S.shape}")
    if p == 1 and (e.ndim == 0 or e.shape[-1] != 1):
        e = e[..., None]
    if e.ndim < 2 or e.shape[-1] != p:
        raise ShapeError(f"Incompatible dimensions of innovations: expected (N, {p}) or "
                         f"(..., N, {p}) to match innovation_covariances of shape {S.shape} "
                         f"but found {np.shape(innovations)}")
    return e[..., None], np.diagonal(S, axis1=-2, axis2=-1)[..., None, None]


def _diagonal(covariances: Any) -> Any:
    """The covariances with their off-diagonal entries zeroed (each output on its own)."""
    S = as_real_array(covariances, "innovation_covariances")
    if S.ndim < 2 or S.shape[-2] != S.shape[-1]:
        return S  # variances of one output, or a shape _whiten reports
    return S * np.eye(S.shape[-1])



def _whiten(values: Any, covariances: Any, vname: str, cname: str) -> tuple[np.ndarray, int]:
    """``L^-1 e`` per sample with ``L L' = P`` on the observed components; NaN stays NaN.

    Returns the whitened array, shape (..., n), and n.
    """
    v = as_real_array(values, vname, allow_nan=True)
    S = as_real_array(covariances, cname)
    if S.ndim < 2:  # variances of a scalar state
        S = S.reshape((*S.shape, 1, 1))
    n = S.shape[-1]
    if S.shape[-2] != n or n == 0:
        raise ShapeError(f"Incompatible dimensions of {cname}: expected (..., n, n) but found "
                         f"{S.shape}")
    if n == 1 and (v.ndim == 0 or v.shape[-1] != 1):
        v = v[..., None]
    if v.ndim < 2 or v.shape[-1] != n:
        raise ShapeError(f"Incompatible dimensions of {vname}: expected (N, {n}) or "
                         f"(..., N, {n}) to match {cname} of shape {S.shape} but found "
                         f"{np.shape(values)}")
    lead = v.shape[:-1]
    try:
        fits = np.broadcast_shapes(S.shape[:-2], lead) == lead
    except ValueError:
        fits = False
    if not fits:
        raise ShapeError(f"Incompatible dimensions of {cname}: its leading shape "
                         f"{S.shape[:-2]} does not broadcast to the samples {lead} of {vname}")
    chol = _cholesky(S, cname)
    flat_v = v.reshape(-1, n)
    flat_S = np.broadcast_to(S, (*lead, n, n)).reshape(-1, n, n)
    flat_L = np.broadcast_to(chol, (*lead, n, n)).reshape(-1, n, n)
    observed = ~np.isnan(flat_v)
    z = np.full(flat_v.shape, np.nan)
    full = observed.all(axis=1)
    if full.any():
        z[full] = np.linalg.solve(flat_L[full], flat_v[full][..., None])[..., 0]
    partial = observed.any(axis=1) & ~full
    if partial.any():
        rows = np.flatnonzero(partial)
        patterns, which = np.unique(observed[rows], axis=0, return_inverse=True)
        which = which.reshape(-1)
        for j, pattern in enumerate(patterns):
            r = rows[which == j]
            k = np.flatnonzero(pattern)
            sub = flat_S[r][:, k][:, :, k]
            sub_L = np.linalg.cholesky(sub)  # a principal sub-matrix of a definite matrix
            z[np.ix_(r, k)] = np.linalg.solve(sub_L, flat_v[np.ix_(r, k)][..., None])[..., 0]
    if np.isinf(z).any():
        where = tuple(int(i) for i in np.argwhere(np.isinf(z.reshape(v.shape)))[0])
        raise DataError(f"{vname}: the whitened value L^-1 e overflows float64 at index {where} "
                        f"(L L' = {cname}); the values are far outside their covariances")
    return z.reshape(v.shape), n


def _cholesky(S: np.ndarray, name: str) -> np.ndarray:
    """Cholesky factors of a stack of symmetric matrices, naming the first bad one."""
    scale = np.max(np.abs(S), axis=(-2, -1))
    with np.errstate(over="ignore"):  # an infinite asymmetry is reported as such
        asym = np.max(np.abs(S - np.swapaxes(S, -1, -2)), axis=(-2, -1))
    bad = asym > SYMMETRY_RTOL * np.maximum(scale, np.finfo(float).tiny)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ShapeError(f"{name}{_index(idx)}: expected a symmetric matrix, got one with "
                         f"asymmetry {asym[idx]:.3g} (largest entry {scale[idx]:.3g})")
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        pass
    for idx in np.ndindex(S.shape[:-2]):
        try:
            np.linalg.cholesky(S[idx])
        except np.linalg.LinAlgError:
            eig = float(np.linalg.eigvalsh(S[idx])[0])
            raise ShapeError(f"{name}{_index(idx)}: expected a positive definite matrix, got "
                             f"smallest eigenvalue {eig:.3g}") from None
    raise ShapeError(f"{name}: expected positive definite matrices")  # pragma: no cover


def _index(idx: tuple[int, ...]) -> str:
    return "[" + ", ".join(map(str, idx)) + "]" if idx else ""


def _axes(axis: Any, ndim: int, name: str) -> tuple[int, ...]:
    """Normalize ``axis`` (int, tuple or None) over the ``ndim`` sample axes of ``name``."""
    if axis is None:
        return tuple(range(ndim))
    items = axis if isinstance(axis, tuple | list) else (axis,)
    out: list[int] = []
    for a in items:
        if isinstance(a, bool) or not isinstance(a, int | np.integer) or not -ndim <= a < ndim:
            raise ShapeError(f"axis: expected None or integers in [{-ndim}, {ndim}) ({name} has "
                             f"{ndim} sample axes), got {axis!r}")
        a = int(a) % ndim
        if a in out:
            raise ShapeError(f"axis: repeated axis {a} in {axis!r}")
        out.append(a)
    return tuple(sorted(out))


def _quadratic_test(name: str, z: np.ndarray, vname: str, axis: Any, method: str,
                    confidence: float) -> ConsistencyTest:
    confidence = as_probability(confidence, "confidence")
    method = as_choice(method, "method", _METHODS)
    observed = ~np.isnan(z)
    with np.errstate(over="ignore"):
        values = np.sum(np.where(observed, z * z, 0.0), axis=-1)
    if np.isinf(values).any():
        where = tuple(int(i) for i in np.argwhere(np.isinf(values))[0])
        raise DataError(f"{vname}: the normalized square e' inv(P) e overflows float64 at "
                        f"sample {where}; the values are far outside their covariances")
    dof = observed.sum(axis=-1).astype(np.float64)
    counts = (dof > 0).astype(np.float64)
    axes = _axes(axis, values.ndim, vname)

    def exact(_c: np.ndarray, total_dof: np.ndarray, a: float) -> tuple[np.ndarray, np.ndarray]:
        return chi2.ppf(a / 2, total_dof) / _c, chi2.isf(a / 2, total_dof) / _c

    return _pooled(name, vname, values, dof, counts, axes, method, confidence, exact,
                   trials_as_dof=False, clip=(0.0, np.inf))


def _pooled(
    name: str,
    vname: str,
    values: np.ndarray,
    means: np.ndarray,
    counts: np.ndarray,
    axes: tuple[int, ...],
    method: str,
    confidence: float,
    exact: Callable[[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray]],
    *,
    trials_as_dof: bool,
    clip: tuple[float, float],
) -> ConsistencyTest:
    """Average ``values`` over ``axes`` and bound the average.

    Per sample: ``values`` (0 where unused), ``means`` its expectation under the model, and
    ``counts`` 1 when used. ``exact(count, mean, a)`` gives the bounds for independent samples.
    """
    a = 1.0 - confidence
    with np.errstate(over="ignore"):
        total = np.asarray(np.sum(values, axis=axes))
    if np.isinf(total).any():
        raise DataError(f"{vname}: the sum of the {name} values overflows float64; the values "
                        "are far outside their covariances")
    mean = np.asarray(np.sum(means, axis=axes))
    count = np.asarray(np.sum(counts, axis=axes))
    ok = count > 0
    safe = np.where(ok, count, 1.0)
    statistic = np.where(ok, total / safe, np.nan)
    expected = np.where(ok, mean / safe, np.nan)
    if method == "exact":
        lo, hi = exact(safe, np.where(ok, mean, 1.0), a)
    else:
        if 0 not in axes:
            raise ShapeError(f"method: 'replicates' takes axis 0 of {vname} as the independent "
                             f"runs, so axis must include 0; got axis {axes}")
        within = tuple(ax for ax in axes if ax != 0)
        dev = np.sum(values - means, axis=within)  # (runs, ...): deviation of each run's sum
        used = np.sum(counts, axis=within) > 0
        runs = used.sum(axis=0)
        if not (runs >= 2).any():
            raise ShapeError(f"method: 'replicates' needs at least 2 runs with data along axis "
                             f"0 of {vname}, got shape {values.shape}")
        n_runs = np.maximum(runs, 2)
        # the spread in units of the largest deviation, so that its squares cannot overflow
        dev = np.where(used, dev, 0.0)
        top = np.max(np.abs(dev), axis=0)
        top = np.where(top > 0, top, 1.0)
        d = dev / top
        centre = np.sum(d, axis=0) / np.maximum(runs, 1)
        spread = np.sum(np.where(used, (d - centre) ** 2, 0.0), axis=0) / (n_runs - 1)
        half = student_t.isf(a / 2, n_runs - 1) * np.sqrt(n_runs * spread) * (top / safe)
        lo, hi = mean / safe - half, mean / safe + half
        ok = ok & (runs >= 2)
    lo = np.where(ok, np.clip(lo, *clip), np.nan)
    hi = np.where(ok, np.clip(hi, *clip), np.nan)
    statistic = np.where(ok, statistic, np.nan)
    if not ok.any():
        raise DataError(f"{vname}: no observed samples to test")
    dof = np.rint(count if trials_as_dof else mean * ok).astype(np.int64)
    return _result(name, statistic, lo, hi, expected, dof, confidence, ok)


def _result(name: str, statistic: np.ndarray, lower: np.ndarray, upper: np.ndarray,
            expected: np.ndarray, dof: np.ndarray, confidence: float,
            tested: np.ndarray) -> ConsistencyTest:
    """The decision over the ``tested`` entries (those with data behind them): a NaN among them,
    in the statistic or its bounds, counts as outside and fails the test."""
    from .diagnostics import ConsistencyTest  # the public module imports this one

    tested = np.asarray(tested, dtype=bool)
    inside = (statistic >= lower) & (statistic <= upper)  # False where anything is NaN
    outside = int(np.sum(tested & ~inside))
    allowed = _allowed(int(tested.sum()), confidence)
    undecided = bool(np.any(tested & (np.isnan(statistic) | np.isnan(lower) | np.isnan(upper))))

    def out(arr: np.ndarray, kind: type) -> Any:
        arr = np.asarray(arr)
        if arr.ndim == 0:
            return kind(arr)
        arr = np.array(arr)
        arr.setflags(write=False)
        return arr

    return ConsistencyTest(
        name=name,
        statistic=out(statistic, float),
        lower=out(lower, float),
        upper=out(upper, float),
        expected=out(expected, float),
        dof=out(dof, int),
        confidence=confidence,
        outside=outside,
        allowed=allowed,
        passed=outside <= allowed and not undecided,
    )


def _allowed(tested: int, confidence: float) -> int:
    """Smallest k with P(Binomial(tested, 1 - confidence) <= k) >= confidence."""
    if tested <= 1:
        return 0
    a = 1.0 - confidence
    k = int(binom.ppf(confidence, tested, a))
    # ppf can land one too high when the cdf equals the target up to round-off
    while k > 0 and binom.cdf(k - 1, tested, a) >= confidence * (1.0 - 1e-12):
        k -= 1
    return k
