"""``python -m xhat``: the ``xhat`` command (see :func:`xhat.cli.main`)."""

from __future__ import annotations

import sys

from ._launch import main

if __name__ == "__main__":
    sys.exit(main())
