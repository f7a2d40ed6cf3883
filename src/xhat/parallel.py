"""Batched work split across the machine's cores.

The compiled kernels release the GIL, so a batch of series runs in threads, each thread taking a
contiguous block of series through the same kernel: the results are identical, bit for bit, to
a run on one core. The number of threads is :func:`get_workers` (all usable cores unless
:func:`set_workers` or the environment variable ``XHAT_WORKERS`` says otherwise); a batch too
small to pay for the threads runs on the calling thread.
"""

from __future__ import annotations

import itertools
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

from .exceptions import ShapeError

__all__ = ["get_workers", "set_workers", "workers"]

# Below this many series-steps a batch runs on one thread: handing blocks to threads costs tens
# of microseconds, what a few thousand steps of the mean recursion take.
MIN_WORK = 20_000

_setting: int | None = None
_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_pool_size = 0


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def get_workers() -> int:
    """The number of threads batched work uses.

    :func:`set_workers`' value, else ``XHAT_WORKERS`` from the environment, else every usable
    core.

    Examples
    --------
    >>> import xhat
    >>> xhat.get_workers() >= 1
    True
    """
    if _setting is not None:
        return _setting
    env = os.environ.get("XHAT_WORKERS", "").strip()
    if env:
        try:
            value = int(env)
        except ValueError:
            raise ShapeError(f"XHAT_WORKERS: expected a positive integer, got {env!r}") from None
        if value < 1:
            raise ShapeError(f"XHAT_WORKERS: expected a positive integer, got {env!r}")
        return value
    return available_cores()


def set_workers(count: int | None) -> int | None:
    """Set the number of threads batched work uses (None: back to the default); returns the
    previous setting. The setting is the process's, shared by its threads.

    Parameters
    ----------
    count : int >= 1 or None

    Examples
    --------
    >>> import xhat
    >>> previous = xhat.set_workers(1)
    >>> xhat.get_workers()
    1
    >>> _ = xhat.set_workers(previous)
    """
    global _setting
    if count is not None and (isinstance(count, bool) or not isinstance(count, int)
                              or count < 1):
        raise ShapeError(f"count: expected a positive integer or None, got {count!r}")
    previous, _setting = _setting, count
    return previous


@contextmanager
def workers(count: int | None) -> Iterator[None]:
    """Use ``count`` threads inside a ``with`` block.

    Parameters
    ----------
    count : int or None
        Threads for batched work inside the block, as for :func:`xhat.set_workers` (None: the
        default, every usable core or ``XHAT_WORKERS``); the count before is restored on exit.

    Yields
    ------
    None

    Examples
    --------
    >>> import numpy as np, xhat
    >>> with xhat.workers(1):
    ...     r = xhat.kalman_filter(xhat.tank(), np.full((3, 5), 2.0)[..., None], np.ones(5),
    ...                            x0=10.0, P0=0.2)
    >>> r.predicted_means.shape
    (3, 6, 1)
    """
    previous = set_workers(count)
    try:
        yield
    finally:
        set_workers(previous)


def blocks(series: int, steps: int) -> list[slice]:
    """Contiguous blocks of ``series`` series (of ``steps`` steps each), one per thread."""
    count = min(get_workers(), series)
    if count <= 1 or series * steps < MIN_WORK:
        return [slice(0, series)]
    edges = [series * i // count for i in range(count + 1)]
    return [slice(a, b) for a, b in itertools.pairwise(edges)]


def run_blocks(work: Callable[[slice], object], parts: list[slice]) -> list[object]:
    """``work(block)`` for every block, on threads when there are several; the first error
    raised by a block is raised here.

    Each thread faults in the fresh pages of its own block as it writes them. (Touching every
    output on the calling thread first, so that the threads only compute, measured slower:
    the 4x2 batch of 2000 x 1000 steps, medians of 15 calls in three fresh processes, 58-64 ms
    on two threads against 40-45 ms without it, 69 ms on one.)
    """
    if len(parts) == 1:
        return [work(parts[0])]
    futures = _submit(work, parts)
    return [f.result() for f in futures]


def _submit(work: Callable[[slice], object], parts: list[slice]) -> list[Any]:
    """Submit the blocks to the process's pool, under its lock: a call that needs more threads
    starts a larger pool but never shuts one down that another call may still be using (the
    old pool's threads finish their work and idle)."""
    global _pool, _pool_size
    with _lock:
        if _pool is None or _pool_size < len(parts):
            _pool = ThreadPoolExecutor(max_workers=max(len(parts), available_cores()),
                                       thread_name_prefix="xhat")
            _pool_size = max(len(parts), available_cores())
        return [_pool.submit(work, part) for part in parts]
