"""Estimates of Dask arrays: each chunk of series is one in-memory batched call, run lazily.

``y`` of shape ``(..., N, p)`` chunked along its batch axes (the leading ones) is a batch of
batches: every chunk goes through the estimator exactly as a NumPy batch would (one compiled
call per chunk, through ``dask.array.apply_gufunc``), and every array field of the result is a
Dask array with ``y``'s batch chunks. Nothing is computed, and nothing gathered on the client,
until the caller computes a field (or the whole result: ``dask.compute(result)`` gives the
in-memory result, since Dask traverses dataclasses).

Dask itself is imported only here, and only once a Dask array has arrived: :func:`is_dask`
looks at the type's module, never at the package, so ``import xhat`` and every NumPy call stay
free of it.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import numpy as np

from . import per_series
from ._validate import check_model
from .exceptions import ShapeError

__all__ = ["is_dask", "run"]

_RECHUNK = "{name}.rechunk({fix})"


def is_dask(*values: Any) -> bool:
    """Whether any of ``values`` is a Dask collection, decided without importing Dask.

    Examples
    --------
    >>> import numpy as np
    >>> is_dask(np.zeros(3), None, 1.0)
    False
    """
    return any(type(v).__module__.partition(".")[0] == "dask" for v in values)


@dataclasses.dataclass(frozen=True, eq=False)
class _Call:
    """What every chunk's task needs: the estimator, its arguments other than the chunk's own
    blocks, and which result fields (paths into nested results) the task hands back."""

    func: Callable[..., Any]
    model: Any  # the one LinearModel, or None when the models come per series, as a block
    options: dict[str, Any]
    u: Any  # shared inputs, or None when u comes as a block
    x0: Any  # shared prior mean, or None when it comes as a block
    u_block: bool
    x0_block: bool
    paths: tuple[tuple[str, ...], ...]
    P0_block: bool = False  # per-series models' per-series prior covariances, as a block


_STATUS = ("status",)  # a constrained batch's solver status, known only once it has run


def run(func: Callable[..., Any], model: Any, y: Any, u: Any = None, *, x0: Any,
        **options: Any) -> Any:
    """``func(model, y, u, x0=x0, **options)`` for Dask ``y`` (or ``u``, ``x0``), lazily.

    Each chunk of ``y``'s batch axes runs as one in-memory call of ``func`` (one of
    :func:`xhat.kalman_filter`, :func:`xhat.rts_smoother`, :func:`xhat.batch_estimate`,
    :func:`xhat.steady_state_filter`) on that chunk's series; the result is ``func``'s own
    result type whose array fields are Dask arrays with ``y``'s batch chunks, equal to the
    in-memory run's. Per-series scalars (``log_likelihood``, ``cost``) are Dask arrays of the
    batch shape (0-d for a single series); a constrained batch's ``status`` is a
    ``dask.delayed`` string.

    Covariances shared by the series of a chunk (no gaps) are read-only broadcast views in
    every block: the data-independent recursion runs once per chunk, inside its call, and no
    block holds a copy per series (``dask.distributed`` ships such a block as its one
    sequence). ``r.predicted_covariances[i].compute()`` reads series ``i`` at the cost of its
    chunk; computing the whole field of a large batch concatenates the blocks, one sequence
    per series. Series with gaps have their own covariances, chunked like ``y``.

    One model per series: ``model`` a sequence of S LinearModels of equal dimensions for the S
    series of ``y``'s batch (row-major, as :mod:`xhat.per_series` reads them). The models go
    with their series as an object Dask array chunked like ``y`` (a task ships only its own
    chunk's models), and each chunk runs :func:`xhat.per_series.run` on its series: the
    numbers are the in-memory per-series run's, bit for bit. A per-series ``P0`` (``y``'s
    batch shape in front of ``(n, n)``) is chunked like ``y`` too.

    Why a shared covariance is one sequence per chunk and not one for the whole field: the
    field has the in-memory shape ``(..., N+1, n, n)``, and a Dask array computed whole is
    its blocks concatenated, so no Dask field can hand back one broadcast array for several
    chunks; nor is sharing known when the graph is built, since a gap (seen only when the
    chunk runs) gives its series its own covariances. A second, unbatched field would say
    more than the in-memory result does, so the views stop at the chunk, where they are
    honest. Per-series models are the other case: their covariances are genuinely per series
    (each model has its own recursion), so their blocks hold one sequence per series, as the
    in-memory per-series run stacks them; a sequence that repeats one model is still S
    models (give the one LinearModel to share its covariances).

    Chunking: ``y`` must be in one chunk along time and outputs (axes -2, -1); a Dask ``u`` in
    one chunk along time and inputs, a Dask ``x0`` along the states: else a ShapeError names
    the argument and the ``rechunk`` that fixes it. The batch axes of a Dask ``u`` or ``x0``
    (or of per-series NumPy ones) are rechunked to ``y``'s for the caller. A NumPy ``y`` with
    a Dask ``u`` or ``x0`` is one chunk.

    Arguments that do not depend on the data (the model, ``P0``, ``method``, shared NumPy
    inputs ...) are checked now, by running ``func`` on one series of zeros; the data are
    checked as each chunk runs, so an error in them surfaces when the result is computed.
    Per-series models are checked now for their type, dimensions and count, and the probe
    runs one of them (one that needs inputs, if any does); what only another model could
    refuse (a time-varying one of another length, say) surfaces when its chunk runs.

    Examples
    --------
    >>> import numpy as np, dask.array as da, xhat
    >>> y = da.from_array(np.full((4, 50, 1), 2.0), chunks=(2, 50, 1))
    >>> r = xhat.kalman_filter(xhat.tank(), y, np.ones(50), x0=10.0, P0=0.2)
    >>> r.predicted_means.chunks[0], r.log_likelihood.shape
    ((2, 2), (4,))
    >>> fleet = [xhat.tank(R=q) for q in (0.1, 0.2, 0.3, 0.4)]  # one model per series
    >>> f = xhat.kalman_filter(fleet, y, np.ones(50), x0=10.0, P0=0.2)
    >>> f.gains.chunks[0], bool(f.gains[0, -1, 0, 0] > f.gains[3, -1, 0, 0])  # R per series
    ((2, 2), True)
    """
    import dask
    import dask.array as da

    models = per_series.checked(model) if per_series.is_sequence_of_models(model) else None
    if models is None:
        check_model(model)
    first = model if models is None else models[0]
    yd = _outputs(y, first.p, da)
    single = yd.ndim == 2
    if single:
        yd = yd[None]
    batch, (N, p) = yd.shape[:-2], yd.shape[-2:]
    chunks = yd.chunks[:-2]
    u_const, u_probe, u_block = _inputs(u, batch, N, chunks, da, single)
    x0_const, x0_probe, x0_block = _prior(x0, batch, chunks, da, single)
    blocks, core = [yd], ["(t,p)"]
    for arr, name, width in ((u_block, "u", 2), (x0_block, "x", 1)):
        if arr is not None:  # per series: the last ``width`` axes are the record's
            ndim = arr.ndim if arr.ndim <= width else width
            blocks.append(arr)
            core.append("(" + ",".join(f"{name}{j}" for j in range(ndim)) + ")")
    P0_block = None
    if models is not None:
        blocks.append(_models(models, batch, chunks, da))
        core.append("()")
        P0_block = _covariances(options.get("P0"), first.n, batch, chunks, da)
        if P0_block is not None:
            blocks.append(P0_block)
            core.append("(P0a,P0b)")

    constrained = _constrained(options.get("constraints"))
    probe_options = dict(options, constraints=None) if constrained else dict(options)
    if models is None:
        probe_model = model
    else:  # models are refused or taken as the in-memory per-series run takes them
        probe_model = [next((m for m in models if m.inputs_required), first)]
        if P0_block is not None:  # a Dask P0 is not computed here: its chunks check it
            P0 = options["P0"]
            probe_options["P0"] = np.eye(first.n) if is_dask(P0) else \
                np.asarray(P0)[(0,) * len(batch)]
    probe = func(probe_model, np.zeros((1, N, p)), u_probe, x0=x0_probe, **probe_options)
    fields = dict(_arrays(probe))
    if constrained:  # the QP's estimate has no covariances, and its status is the chunks'
        fields.pop(("covariances",), None)
        fields[_STATUS] = np.empty((1,), dtype=object)

    if P0_block is not None:  # each task gets its own chunk's, not the whole array
        options = dict(options, P0=None)
    call = _Call(func, model if models is None else None, options, u_const, x0_const,
                 u_block is not None, x0_block is not None, tuple(fields),
                 P0_block is not None)
    sizes = {f"o{i}_{j}": s for i, arr in enumerate(fields.values())
             for j, s in enumerate(arr.shape[1:])}
    outs = ",".join("(" + ",".join(f"o{i}_{j}" for j in range(arr.ndim - 1)) + ")"
                    for i, arr in enumerate(fields.values()))
    lazy = da.apply_gufunc(
        functools.partial(_chunk, call), ",".join(core) + "->" + outs, *blocks,
        output_dtypes=[arr.dtype for arr in fields.values()], output_sizes=sizes,
        token=f"xhat_{getattr(func, '__name__', 'estimate')}")
    values = {path: arr[0] if single else arr for path, arr in zip(fields, lazy, strict=True)}
    if constrained:
        values[("covariances",)] = None
        values[_STATUS] = dask.delayed(_joined_status, pure=True)(values[_STATUS])
    return _rebuilt(probe, values)


def _outputs(y: Any, p: int, da: Any) -> Any:
    """``y`` as a Dask array (N, p) or (..., N, p) in one chunk along its last two axes."""
    yd = y if is_dask(y) else da.from_array(np.asarray(y))
    if not hasattr(yd, "chunks"):
        raise ShapeError(f"y: expected a Dask array, got {type(yd).__name__} (a Dask DataFrame "
                         "goes in as an array: df.to_dask_array(lengths=True))")
    if yd.ndim == 1 and p == 1:
        yd = yd[:, None]
    if yd.ndim < 2 or yd.shape[-1] != p:
        raise ShapeError(f"Incompatible dimensions of y: expected (N, {p}) or (..., N, {p}) for "
                         f"a model with {p} output(s) but found {yd.shape}")
    if yd.dtype.kind not in "biuf":
        raise ShapeError(f"y: expected real numbers, got a Dask array of dtype {yd.dtype}")
    _known(yd, "y")
    _one_chunk(yd, "y", 2, ("time", "outputs"))
    return yd


def _models(models: tuple[Any, ...], batch: tuple[int, ...], chunks: Any, da: Any) -> Any:
    """The models, one per series, as an object Dask array of ``batch`` with ``y``'s chunks."""
    S = int(np.prod(batch, dtype=int))
    if len(models) != S:
        raise ShapeError(f"model: expected one model per series, {S} for y's batch shape "
                         f"{batch} (row-major), got {len(models)} models")
    grid = np.empty(S, dtype=object)
    grid[:] = models  # element by element: a model is never read as a nested sequence
    return da.from_array(grid.reshape(batch), chunks=chunks, name=False)


def _covariances(P0: Any, n: int, batch: tuple[int, ...], chunks: Any, da: Any) -> Any:
    """A per-series ``P0`` of per-series models as a Dask array with ``y``'s batch chunks, or
    None when it is shared (and goes to every chunk as it is)."""
    if P0 is None or np.ndim(P0) <= 2:
        return None
    return _per_series(P0, "P0", batch, 2, chunks, da, ("states", "states"))


def _known(arr: Any, name: str) -> None:
    if any(np.isnan(s) for s in arr.shape):
        raise ShapeError(f"{name}: a Dask array of unknown chunk sizes {arr.chunks}; call "
                         f"{name}.compute_chunk_sizes() first")


def _one_chunk(arr: Any, name: str, core: int, what: tuple[str, ...]) -> None:
    """Refuse a Dask array split along its last ``core`` axes, naming the fix."""
    split = [f"{w} (axis {ax})" for ax, w in zip(range(-core, 0), what, strict=True)
             if len(arr.chunks[ax]) > 1]
    if split:
        fix = "-1" if core == 1 else "{" + ", ".join(f"{ax}: -1" for ax in range(-core, 0)) + "}"
        raise ShapeError(
            f"{name}: a Dask array must be chunked along its batch axes only (the series), got "
            f"chunks {arr.chunks} that split {' and '.join(split)}; each chunk must hold whole "
            f"records: rechunk it, " + _RECHUNK.format(name=name, fix=fix))


def _per_series(arr: Any, name: str, batch: tuple[int, ...], core: int, chunks: Any, da: Any,
                what: tuple[str, ...]) -> Any:
    """A per-series ``u`` or ``x0`` as a Dask array with ``y``'s batch chunks."""
    if tuple(arr.shape[:-core]) != batch:
        raise ShapeError(f"Incompatible dimensions of {name}: expected the batch shape {batch} "
                         f"of y in front of its last {core} axes, but found {arr.shape}")
    arr = arr if is_dask(arr) else da.from_array(np.asarray(arr), chunks=-1)
    _known(arr, name)
    _one_chunk(arr, name, core, what)
    return arr.rechunk((*chunks, *arr.chunks[-core:]))


def _inputs(u: Any, batch: tuple[int, ...], N: int, chunks: Any, da: Any, single: bool
            ) -> tuple[Any, Any, Any]:
    """``u`` as (shared constant, what the probe runs on, per-chunk Dask blocks)."""
    if u is None or (not is_dask(u) and (np.ndim(u) <= 2 or single)):
        return u, u, None
    if np.ndim(u) <= 2:  # shared, but lazy: every chunk reads the one block
        _known(u, "u")
        _one_chunk(u, "u", u.ndim, ("time", "inputs")[:u.ndim])
        _samples(u, N)
        return None, np.zeros(u.shape), u
    blocks = _per_series(u, "u", batch, 2, chunks, da, ("time", "inputs"))
    _samples(blocks, N)
    first = np.asarray(u[(0,) * len(batch)]) if not is_dask(u) else np.zeros(u.shape[-2:])
    return None, first, blocks


def _samples(u: Any, N: int) -> None:
    if u.shape[-2 if u.ndim > 1 else -1] != N:
        raise ShapeError(f"Incompatible dimensions of u: expected {N} samples, as y has, but "
                         f"found {u.shape}")


def _prior(x0: Any, batch: tuple[int, ...], chunks: Any, da: Any, single: bool
           ) -> tuple[Any, Any, Any]:
    """``x0`` as (shared constant, what the probe runs on, per-chunk Dask blocks)."""
    if not is_dask(x0) and (np.ndim(x0) <= 1 or single):
        return x0, x0, None
    if np.ndim(x0) <= 1:
        _one_chunk(x0, "x0", x0.ndim, ("states",)[:x0.ndim])
        return None, np.zeros(x0.shape), x0
    blocks = _per_series(x0, "x0", batch, 1, chunks, da, ("states",))
    first = np.asarray(x0[(0,) * len(batch)]) if not is_dask(x0) else np.zeros(x0.shape[-1:])
    return None, first, blocks


def _constrained(constraints: Any) -> bool:
    from .constraints import Constraints

    return isinstance(constraints, Constraints) and not constraints.is_empty


def _arrays(result: Any, path: tuple[str, ...] = ()) -> Any:
    """(path, array) of every array field of a (nested) result of one series: the per-series
    fields a chunk's task hands back."""
    for f in dataclasses.fields(result):
        value = getattr(result, f.name)
        if f.name == "labels":  # how the data were labelled: the result's, as it is
            continue
        if dataclasses.is_dataclass(value):
            yield from _arrays(value, (*path, f.name))
        elif isinstance(value, np.ndarray):
            yield (*path, f.name), value


def _chunk(call: _Call, y: np.ndarray, *blocks: np.ndarray) -> tuple[np.ndarray, ...]:
    """One chunk of series through the in-memory estimator: its fields, as ``call.paths``
    lists them (broadcast views stay views)."""
    rest = iter(blocks)
    u = next(rest) if call.u_block else call.u
    x0 = next(rest) if call.x0_block else call.x0
    model = call.model if call.model is not None else list(next(rest).ravel())
    options = dict(call.options, P0=next(rest)) if call.P0_block else call.options
    result = call.func(model, y, u, x0=x0, **options)
    out = []
    for path in call.paths:
        if path == _STATUS:
            out.append(np.full(y.shape[:-2], result.status, dtype=object))
            continue
        value = result
        for name in path:
            value = getattr(value, name)
        out.append(np.asarray(value))
    return tuple(out)


def _joined_status(statuses: np.ndarray) -> str:
    """The batch's status as the in-memory batch joins it: each distinct one, sorted."""
    return ", ".join(sorted({s for joined in statuses.ravel() for s in joined.split(", ")}))


def _rebuilt(result: Any, values: dict[tuple[str, ...], Any], path: tuple[str, ...] = ()
             ) -> Any:
    """``result`` with the lazy ``values`` in place of its fields at their paths."""
    changes = {}
    for f in dataclasses.fields(result):
        here = (*path, f.name)
        value = getattr(result, f.name)
        if here in values:
            changes[f.name] = values[here]
        elif dataclasses.is_dataclass(value) and f.name != "labels":
            changes[f.name] = _rebuilt(value, values, here)
    return dataclasses.replace(result, **changes)
