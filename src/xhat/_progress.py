"""A progress bar for the command line's long work, on stderr when stderr is a terminal.

Redirected to a file or a pipe (a script, a CI log) it prints nothing: a bar redrawn with
carriage returns is noise there, and the summary lines say what was done.
"""

from __future__ import annotations

import sys
from typing import TextIO

__all__ = ["Progress"]

WIDTH = 30  # characters of the bar itself


class Progress:
    """A bar of ``total`` steps labelled ``label``, redrawn on ``stream`` at each :meth:`step`.

    A class because its state (the steps done, whether anything was drawn) is the point. Use it
    as a context manager: on leaving, a drawn bar is erased, so that the lines after it start
    on a clean line, whether the work finished or failed.

    Parameters
    ----------
    total : int
        Steps of the work (at least 1).
    label : str
        What is being done, such as ``"xhat lab"``.
    stream : text stream, optional
        Default ``sys.stderr`` (looked up when the bar is made, so tests may replace it).
    enabled : bool, optional
        Default: whether ``stream`` is a terminal.

    Examples
    --------
    >>> import io
    >>> from xhat._progress import Progress
    >>> out = io.StringIO()
    >>> with Progress(2, "work", stream=out, enabled=True) as bar:
    ...     bar.step("first")
    ...     bar.step("second")
    >>> "2/2" in out.getvalue()
    True
    >>> with Progress(2, "work", stream=out) as bar:  # a StringIO is no terminal: silent
    ...     bar.step()
    """

    def __init__(self, total: int, label: str, *, stream: TextIO | None = None,
                 enabled: bool | None = None) -> None:
        self.total = max(1, int(total))
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            try:
                enabled = bool(self.stream.isatty())
            except (AttributeError, ValueError, OSError):  # closed or not a real stream
                enabled = False
        self.enabled = enabled
        self.done = 0
        self._drawn = 0  # characters of the last line drawn

    def __enter__(self) -> Progress:
        self._draw("")
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def step(self, note: str = "") -> None:
        """One more step done; ``note`` says what comes next (or what was done)."""
        self.done = min(self.total, self.done + 1)
        self._draw(note)

    def _draw(self, note: str) -> None:
        if not self.enabled:
            return
        filled = WIDTH * self.done // self.total
        line = (f"{self.label} [{'#' * filled}{'.' * (WIDTH - filled)}] "
                f"{self.done}/{self.total}" + (f" {note}" if note else ""))
        pad = " " * max(0, self._drawn - len(line))
        try:
            self.stream.write(f"\r{line}{pad}")
            self.stream.flush()
        except (OSError, ValueError):  # the terminal went away: the work goes on
            self.enabled = False
        self._drawn = len(line)

    def close(self) -> None:
        """Erase the bar (nothing when none was drawn)."""
        if self.enabled and self._drawn:
            try:
                self.stream.write("\r" + " " * self._drawn + "\r")
                self.stream.flush()
            except (OSError, ValueError):
                pass
        self._drawn = 0
        self.enabled = False
