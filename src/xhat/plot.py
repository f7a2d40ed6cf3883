"""The lab's pictures (section 9), drawn with matplotlib's object API (no global pyplot state)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .io import atomic_write

__all__ = ["Band", "Line", "Panel", "save_figure"]


@dataclass(frozen=True)
class Line:
    """A curve ``y`` against time."""

    label: str
    y: np.ndarray
    color: str
    style: str = "-"


@dataclass(frozen=True)
class Band:
    """A shaded region between ``lower`` and ``upper``."""

    label: str
    lower: np.ndarray
    upper: np.ndarray
    color: str


@dataclass(frozen=True)
class Panel:
    """One set of axes."""

    title: str
    lines: list[Line] = field(default_factory=list)
    bands: list[Band] = field(default_factory=list)
    ylabel: str = "volume"


def save_figure(path: str | os.PathLike[str], panels: list[Panel], *,
                xlabel: str = "time", columns: int = 3) -> Path:
    """Draw panels in a grid, ``columns`` to a row, and write a PNG atomically.

    Examples
    --------
    >>> import numpy as np, tempfile, os
    >>> from xhat.plot import Line, Panel, save_figure
    >>> p = save_figure(os.path.join(tempfile.mkdtemp(), "a.png"),
    ...                 [Panel("x", [Line("x", np.arange(3.0), "tab:blue")])])
    >>> p.suffix
    '.png'
    """
    cols = min(columns, len(panels))
    rows = -(-len(panels) // cols)
    fig = Figure(figsize=(6.0 * cols, 4.0 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    for ax, panel in zip(axes, panels, strict=False):
        for band in panel.bands:
            t = np.arange(len(band.lower))
            ax.fill_between(t, band.lower, band.upper, color=band.color, alpha=0.25,
                            label=band.label, linewidth=0)
        for line in panel.lines:
            ax.plot(np.arange(len(line.y)), line.y, line.style, color=line.color,
                    label=line.label, linewidth=1.2)
        ax.set_title(panel.title)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(panel.ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    return atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=110), binary=True)
