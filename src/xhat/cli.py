"""The command line: parses, calls the library, reports. ``xhat --help`` lists the commands.

Every failure prints one line to stderr and exits non-zero; no traceback reaches the user.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .exceptions import XhatError

__all__ = ["main"]

EXIT_USAGE = 2
EXIT_FAILURE = 1


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not argparse's usage block
        raise _UsageError(f"{self.prog}: {message}")


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def _parser() -> _Parser:
    parser = _Parser(prog="xhat", description="Optimal state estimation of linear systems.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    lab = sub.add_parser("lab", help="run the whole optimal-estimation lab on the tank")
    lab.add_argument("--out", default="xhat-lab", help="output folder (default xhat-lab)")
    lab.add_argument("--seed", type=_nonnegative_int, default=5, help="seed of the data")
    lab.add_argument("--samples", type=_positive_int, default=100, help="number of samples N")
    lab.add_argument("--level", type=_probability, default=0.95, help="confidence level")
    lab.add_argument("--no-plots", action="store_true", help="do not draw the pictures")
    return parser


def _lab(args: argparse.Namespace) -> None:
    from .lab import format_report, run_lab, write_lab

    report = run_lab(seed=args.seed, samples=args.samples, level=args.level)
    print(format_report(report))
    written = write_lab(report, args.out, plots=not args.no_plots)
    print(f"\nwrote {', '.join(p.name for p in written)} to {args.out}/")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``xhat`` command; returns the exit code."""
    try:
        args = _parser().parse_args(argv)
        {"lab": _lab}[args.command](args)
    except _UsageError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_USAGE
    except XhatError as exc:
        print(f"xhat: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except OSError as exc:
        print(f"xhat: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print("xhat: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
