"""What a request needs in memory, and refusing it up front when the machine cannot hold it.

A record of 10^9 samples with every covariance kept, or a horizon of 10^9 samples, would
otherwise allocate for minutes and end in a MemoryError (or the kernel's OOM killer) with nothing
said about why. Requests are sized before anything is allocated and compared with the memory
the machine has available now.
"""

from __future__ import annotations

import os

from .exceptions import ShapeError

__all__ = ["available_bytes", "format_bytes", "format_count", "require"]

# Requests below this are not sized against the machine (reading /proc/meminfo costs more than
# the small problems it would guard): any machine that runs Python has this much.
SMALL = 1 << 26


def available_bytes() -> int:
    """Memory available to this process now: ``MemAvailable`` of ``/proc/meminfo`` where there
    is one, else the physical memory."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):  # pragma: no cover - not a POSIX system
        return 1 << 62


def format_count(count: int) -> str:
    """An integer for a message: digits, or a power of ten when it is long (10**400)."""
    return str(count) if count < 10**15 else f"about 10^{len(str(int(count))) - 1}"


def format_bytes(nbytes: float) -> str:
    """``1.5 GB`` and the like (powers of 1000)."""
    if nbytes >= 10**18:
        return f"{format_count(int(nbytes))} bytes"
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(nbytes) < 1000 or unit == "PB":
            return f"{nbytes:.3g} {unit}"
        nbytes /= 1000
    raise AssertionError("unreachable")  # pragma: no cover


def require(nbytes: float, name: str, what: str, advice: str) -> None:
    """Refuse, naming the argument ``name``, a request for ``nbytes`` that this machine cannot
    hold.

    Examples
    --------
    >>> require(1e3, "y", "the filter's outputs", "use store='means'")  # fits: no error
    """
    if nbytes < SMALL:
        return
    have = available_bytes()
    if nbytes > have:
        raise ShapeError(f"{name}: {what} would need {format_bytes(nbytes)} of memory, more than "
                         f"the {format_bytes(have)} available; {advice}")
