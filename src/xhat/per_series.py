"""One model per series: a fleet whose units share a structure but not their parameters.

``kalman_filter``, ``rts_smoother`` and ``batch_estimate`` take a sequence of
:class:`~xhat.LinearModel` of equal dimensions in place of ``model`` (one R per sensor, say),
with ``y`` of shape ``(S, N, p)`` (or any batch ``(..., N, p)`` of S series, the models in
the batch's row-major order): series i is estimated with model i, exactly as a separate call
would (each series has its own covariance recursion, so nothing is shared to gain from running
them together), on the machine's cores (:mod:`xhat.parallel`), and the results are stacked as a
batch of y's batch shape. :mod:`xhat._dask` runs each chunk of a Dask ``y`` through :func:`run`
with the chunk's own slice of models.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from . import parallel
from ._validate import as_batch_record, as_real_array, describe, held_inputs
from .exceptions import ShapeError
from .frames import take_data, with_labels
from .model import LinearModel

__all__ = ["checked", "is_sequence_of_models", "run"]


def is_sequence_of_models(model: Any) -> bool:
    """Whether ``model`` is a list or tuple (of models, checked by :func:`run`)."""
    return isinstance(model, list | tuple)


def run(estimate: Callable[..., Any], models: Sequence[Any], y: Any, u: Any, *, x0: Any,
        P0: Any = None, series: str | None = None, **options: Any) -> Any:
    """``estimate(models[i], y[i], u[i], x0=x0[i], P0=P0[i], **options)`` for every series,
    stacked as one batch result.

    Parameters
    ----------
    estimate : callable
        ``kalman_filter``, ``rts_smoother`` or ``batch_estimate``.
    models : sequence of S LinearModel
        Equal n, m and p.
    y : (S, N, p) or (..., N, p) array_like
        One series per model, S in all, model i for series i of the batch in row-major order
        (a pandas frame with ``series=`` or a MultiIndex works too).
    u : (N, m) or (..., N, m) array_like, optional
    x0 : (n,) or (..., n) array_like
    P0 : (n, n) or (..., n, n) array_like
        Shared, or one per series with y's batch shape in front.
    options
        Passed on (``method=``, ``constraints=``, ``inputs=``, ...).

    Examples
    --------
    >>> import numpy as np, xhat
    >>> fleet = [xhat.tank(R=r) for r in (0.1, 0.5)]
    >>> r = xhat.kalman_filter(fleet, np.full((2, 5, 1), 2.0), np.ones(5), x0=10.0, P0=0.2)
    >>> r.predicted_means.shape, r.log_likelihood.shape
    ((2, 6, 1), (2,))
    """
    models = checked(models)
    first = models[0]
    y, u, labels = take_data(first, y, u, series)
    u = held_inputs(u, options.get("inputs", "complete"), first.m)
    y3, u3, batch = as_batch_record(y, u, first.p, first.m,
                                    required=any(m.inputs_required for m in models))
    S = len(models)
    if len(y3) != S:
        raise ShapeError(f"y: expected one series per model, shape ({S}, N, {first.p}) (or a "
                         f"batch of {S} series) for the {S} models, got "
                         f"{(*batch, *y3.shape[1:])}")
    x0s = _per_series(x0, "x0", (first.n,), batch)
    P0s = None if P0 is None else _per_series(P0, "P0", (first.n, first.n), batch)

    def one(i: int) -> Any:
        kw = dict(options, x0=x0s[i])
        if P0s is not None:
            kw["P0"] = P0s[i]
        return estimate(models[i], y3[i], u3[i if len(u3) > 1 else 0], **kw)

    parts = parallel.run_blocks(lambda b: [one(i) for i in range(b.start, b.stop)],
                                parallel.blocks(S, y3.shape[1] * max(1, first.n ** 2)))
    return with_labels(_stacked([r for part in parts for r in part], batch), labels)


def checked(models: Sequence[Any]) -> tuple[LinearModel, ...]:
    """``models`` as a tuple, or a ShapeError if it is empty, holds anything but LinearModels
    or models of different dimensions (naming the first one that differs).

    Examples
    --------
    >>> import xhat
    >>> len(checked([xhat.tank(R=0.1), xhat.tank(R=0.5)]))
    2
    """
    if not models:
        raise ShapeError("model: expected a LinearModel or a non-empty sequence of them, got an "
                         "empty sequence")
    for i, m in enumerate(models):
        if not isinstance(m, LinearModel):
            raise ShapeError(f"model[{i}]: expected a LinearModel, got {describe(m)}")
    first = models[0]
    for i, m in enumerate(models[1:], start=1):
        if (m.n, m.m, m.p) != (first.n, first.m, first.p):
            raise ShapeError(f"model[{i}]: expected the dimensions of model[0] (n, m, p) = "
                             f"{(first.n, first.m, first.p)}, got {(m.n, m.m, m.p)}")
    return tuple(models)


def _per_series(value: Any, name: str, shape: tuple[int, ...], batch: tuple[int, ...]
                ) -> list[Any]:
    """``value`` shared (``shape``, or a scalar for a one-state model) or one per series
    (``batch`` in front), as one value per series in row-major order. None and a prior given
    by name (``P0="diffuse"``, ``"stationary"``, a ``priors.Diffuse``) are shared as they are:
    each series' estimator resolves them against its own model."""
    from .priors import Diffuse

    S = int(np.prod(batch, dtype=int))
    if value is None or isinstance(value, str | Diffuse):
        return [value] * S
    arr = as_real_array(value, name)
    if arr.ndim > len(shape):
        if arr.shape != (*batch, *shape):
            raise ShapeError(f"{name}: expected {shape} shared or {(*batch, *shape)} one per "
                             f"model, got {arr.shape}")
        return list(arr.reshape(S, *shape))
    return [value] * S


def _stacked(results: list[Any], batch: tuple[int, ...]) -> Any:
    """Results of single series stacked as the batch result of those series (``batch``, the
    series in row-major order)."""
    first = results[0]
    fields = {}
    for f in dataclasses.fields(first):
        if f.name == "labels":
            continue
        values = [getattr(r, f.name) for r in results]
        if dataclasses.is_dataclass(values[0]):
            fields[f.name] = _stacked(values, batch)
        elif values[0] is None:
            fields[f.name] = None
        elif isinstance(values[0], str):
            fields[f.name] = ", ".join(sorted(set(values)))
        else:
            stacked = np.stack([np.asarray(v) for v in values])
            fields[f.name] = stacked.reshape(*batch, *stacked.shape[1:])
    return type(first)(**fields)
