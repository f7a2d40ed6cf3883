"""The ``xhat`` command's entry point: imports nothing heavy itself, so that an interrupt while
numpy, scipy and the compiled kernels load is one line and exit code 130, not a traceback."""

from __future__ import annotations

import sys


def main() -> int:
    """Load the command line and run it (see :func:`xhat.cli.main`)."""
    try:
        from .cli import main as run
    except KeyboardInterrupt:
        print("xhat: interrupted", file=sys.stderr)
        return 130
    return run()
