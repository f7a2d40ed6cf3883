"""The command line: parses, calls the library, reports. ``xhat --help`` lists the commands.

    xhat lab       [--data DATA] [--model M.json | --kv --kb --T --Q --R] [--x0 V] [--P0 V]
                   [--horizon N] [--out DIR] [--seed S] [--samples N] [--level L]
                   [--no-plots] [--report [FILE.html]]
    xhat simulate  --model M.json (--samples N | --inputs U.csv) [--input V] [--x0 V]
                   [--seed S] --out DATA.csv
    xhat estimate  --model M.json --data DATA.csv|DATA.mat --out EST.csv|.mat|.json|.parquet|-
                   [--method kalman|current|steady|estimator|smoother|batch|mhe|lmi]
                   [--columns gains,covariances,innovations] [--horizon N]
                   [--arrival kalman|steady|fixed] [--x-min V] [--x-max V] [--level L]
                   [--time-column NAME [--period SECONDS]] [--hold-inputs] [--check]
                   [--plots DIR] [--report FILE.html]
    xhat check     --model M.json --data DATA [--level L]
    xhat fit       --model M.json --data DATA --out FITTED.json [...]

Each command's parts are modules of their own: ``xhat._cli_lab``, ``xhat._cli_estimate``,
``xhat._cli_check``, ``xhat._cli_fit``; this one holds what they share (the option types, the
checks of outputs, the error handling) and ``simulate``.

Every failure prints one line to stderr and exits non-zero: ``xhat: error: ...`` and exit code 1
for bad input (an :class:`~xhat.XhatError` or an unreadable or unwritable file), one line naming
the command (``xhat estimate: error: ...``) and exit code 2 for a bad command line, and ``xhat:
error: internal error: ...`` with exit code 3 for anything else, which is a bug. Ctrl-C (SIGINT)
exits with 130 and SIGTERM with 143, each after one line. No traceback reaches the user. Inputs
are never written to and must be regular files; an output is written to a temporary file beside
it and renamed, only after the computation succeeded, so a failed or interrupted run leaves no
output and no temporary file. An output that is a character device or a FIFO (``--out
/dev/stdout``) is written through instead, and the summary line then goes to stderr. Numbers in
options are ASCII decimal.
"""

from __future__ import annotations

import argparse
import math
import os
import secrets
import signal
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .exceptions import DataError, NumericalError, ShapeError, XhatError
from .io import _decimal, _hint

__all__ = ["main"]

EXIT_USAGE = 2
EXIT_FAILURE = 1
EXIT_INTERNAL = 3
EXIT_INTERRUPTED = 128 + signal.SIGINT
EXIT_TERMINATED = 128 + signal.SIGTERM

# The names error messages start with, by the file they concern.
_MODEL_NAMES = {"A", "B", "C", "D", "Q", "R", "S", "G", "H", "T", "x0", "P0", "model",
                "[[Q, S], [S', R]]",
                "R + H Q H' + H S + S' H' (the covariance of the output noise H w + v)"}
_DATA_NAMES = {"y", "u", "y_k", "u_k"}


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not argparse's usage block
        raise _UsageError(f"{self.prog}: error: {message}")


def _option(convert: Callable[[str], Any], accept: Callable[[Any], bool],
            expected: str) -> Callable[[str], Any]:
    """An argparse type: ``convert`` the text and check it, or say what was expected."""
    def parse(text: str) -> Any:
        hint = ""
        try:
            value = convert(text)
        except ValueError as exc:
            value, hint = None, _hint(exc)
        if value is None or not accept(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}{hint}")
        return value

    return parse


def _integer(text: str) -> int:
    return int(_decimal(text, integer=True))


def _is_level(value: float) -> bool:
    # The bounds use the normal quantile of (1 + level) / 2, infinite once that rounds to 1.
    return 0.0 < value < 1.0 and 0.5 + 0.5 * value < 1.0


_probability = _option(_decimal, _is_level, "a number in (0, 1), not 1 to within round-off")
_number = _option(_decimal, math.isfinite, "a finite number")
_any_int = _option(_integer, lambda v: True, "an integer")  # its range is the command's to check
_positive_int = _option(_integer, lambda v: v >= 1, "a positive integer")
_nonnegative_int = _option(_integer, lambda v: v >= 0, "an integer >= 0")
_period = _option(_decimal, lambda v: math.isfinite(v) and v > 0, "a positive number of seconds")


def _numbers(text: str) -> np.ndarray:
    """One finite number, or several separated by commas (one per component)."""
    try:
        values = np.array([_decimal(part) for part in text.split(",")])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number or comma-separated numbers, got "
                                         f"{text!r}{_hint(exc)}") from None
    if not np.isfinite(values).all():
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return values


_NUMBER_OPTIONS = ("--x-min", "--x-max", "--x0", "--input", "--P0", "--kv", "--kb", "--T", "--Q",
                   "--R")

MODEL_HELP = """model file (M.json), a JSON object:
  A, C, Q, R     required: x[k+1] = A x[k] + B u[k] + w[k], y[k] = C x[k] + D u[k] + v[k],
                 cov(w) = Q, cov(v) = R (matrices as lists of rows; a scalar system may use
                 numbers)
  B, D, S        optional: inputs (absent: none), feedthrough, cross-covariance cov(w, v)
  G, H           optional: noise inputs (x[k+1] = .. + G w[k], y[k] = .. + H w[k] + v[k])
  T              optional: sample time; A and B are then continuous-time, discretized exactly
  x0, P0         the prior mean and covariance of x[0] (the estimators start from them)
  e.g. {"A": -0.1, "B": 2, "C": 0.1, "Q": 0.1, "R": 0.1, "T": 1, "x0": 10, "P0": 0.2}"""

DATA_HELP = """record (DATA): a CSV file with a header naming its columns, one line per sample:
  y1..yp   measurements (an empty cell or nan: missing)
  u1..um   inputs (needed when the model has inputs)
  x1..xn   true states, optional (simulated data): the rmse is computed against them
or a MATLAB .mat file with variables y, u (and x), or the lab's data = [u x y]."""


def _is_numbers(text: str) -> bool:
    try:
        _numbers(text)
    except argparse.ArgumentTypeError:
        return False
    return True


def _attach_negative_values(argv: Sequence[str]) -> list[str]:
    """``--x-min -1e3`` as ``--x-min=-1e3``: argparse takes a value such as ``-1e3`` or
    ``-1,2`` for an option unless it is attached."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if (arg in _NUMBER_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-")
                and _is_numbers(argv[i + 1])):
            out.append(f"{arg}={argv[i + 1]}")
            i += 2
        else:
            out.append(arg)
            i += 1
    return out


def _parser() -> _Parser:
    from . import __version__

    parser = _Parser(prog="xhat", description="Optimal state estimation of linear systems.",
                     epilog="example:\n  xhat lab --R 1\n\n'xhat COMMAND --help' explains a "
                            "command, the model file's keys and the data columns.",
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"xhat {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser,
                                metavar="{lab,simulate,estimate,check,fit}")
    from . import _cli_check, _cli_estimate, _cli_fit, _cli_lab

    _cli_lab.add_parser(sub)
    sim = sub.add_parser("simulate", help="simulate a model file, writing u, x, y columns",
                         description="Simulate the model from its x0 (or --x0) and write the "
                                     "inputs, the true states and the measurements.",
                         epilog="example:\n  xhat simulate --model tank.json --samples 100 "
                                "--seed 1 --out record.csv\n\n" + MODEL_HELP,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    sim.add_argument("--model", required=True, metavar="M.json", help="model file")
    sim.add_argument("--samples", type=_positive_int, metavar="N",
                     help="number of samples (default: the length of --inputs)")
    sim.add_argument("--seed", type=_nonnegative_int, metavar="S",
                     help="seed of the noise (default: a fresh one, which is printed)")
    given = sim.add_mutually_exclusive_group()
    given.add_argument("--input", type=_numbers, metavar="V[,V...]",
                       help="constant input: one value, or one per input")
    given.add_argument("--inputs", metavar="FILE", help="input sequence: a CSV with u1..um "
                       "columns, or a .mat file with a variable u")
    sim.add_argument("--x0", type=_numbers, metavar="V[,V...]",
                     help="initial state (default: the model file's x0)")
    sim.add_argument("--out", required=True, metavar="DATA.csv",
                     help="output record (.csv, or .mat for MATLAB variables u, x, y)")

    _cli_estimate.add_parser(sub)
    _cli_check.add_parser(sub)
    _cli_fit.add_parser(sub, _positive_int, _probability)
    return parser


# ------------------------------------------------------------------------------- helpers
def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.resolve() == b.resolve():
            return True
    except (OSError, RuntimeError, ValueError):  # a symlink loop, a NUL in the name
        pass
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def _output(out: str, inputs: dict[str, str | None]) -> Path:
    """The output path, refused when it is one of the inputs, a folder or another file that is
    neither a regular file, a character device nor a FIFO."""
    from .io import _output_target

    target = Path(out)
    for option, value in inputs.items():
        if value is not None and _same_file(target, Path(value)):
            raise XhatError(f"--out {out}: the same file as {option} {value}; xhat never "
                            "overwrites an input")
    try:
        _output_target(target)
    except DataError as exc:
        raise DataError(f"--out {exc}") from None
    return target


def _is_stdout(path: Path) -> bool:
    """Whether ``path`` is the standard output (``/dev/stdout``, or what it is redirected to)."""
    try:
        return os.path.samestat(os.fstat(sys.stdout.fileno()), os.stat(path))
    except (OSError, ValueError, AttributeError):  # no real stdout (captured), no such file
        return False


def _report(line: str, out: Path) -> None:
    """The summary line, on stderr when the output itself went to stdout."""
    print(line, file=sys.stderr if _is_stdout(out) else sys.stdout)


def _write(target: Path, write: Callable[[Path], object]) -> None:
    try:
        write(target)
    except OSError as exc:
        raise XhatError(f"{target}: cannot write the output ({exc.strerror or exc})") from None


def _blame(exc: XhatError, model: str, data: str) -> XhatError:
    """The library's error with the file it concerns in front."""
    text = str(exc)
    head = text.split(":", 1)[0]
    name = head.removeprefix("Incompatible dimensions of ")
    if name in _MODEL_NAMES:
        where = model
        if head == "model":
            text = text.split(":", 1)[1].lstrip()
    elif name in _DATA_NAMES:
        where = data
    else:
        where = f"{data} with {model}"
    return type(exc)(f"{where}: {text}")


def _span(prefix: str, count: int) -> str:
    """``x1`` or ``x1..x3``."""
    return f"{prefix}1" if count == 1 else f"{prefix}1..{prefix}{count}"


def _vector(values: np.ndarray, option: str, n: int) -> np.ndarray:
    if len(values) not in (1, n):
        raise ShapeError(f"{option}: expected 1 value or n = {n} (one per state), got "
                         f"{len(values)}")
    return np.broadcast_to(values, (n,)).copy()


# ------------------------------------------------------------------------------ commands
def _simulate(args: argparse.Namespace) -> None:
    from .io import Record, read_inputs, write_record
    from .modelfile import read_model
    from .simulate import simulate

    if args.samples is None and args.inputs is None:
        raise _UsageError("xhat simulate: error: the following arguments are required: --samples "
                          "(or --inputs)")
    out = _output(args.out, {"--model": args.model, "--inputs": args.inputs})
    model, prior = read_model(args.model)
    n, m = model.n, model.m
    if args.x0 is not None:
        if len(args.x0) != n:
            raise ShapeError(f"--x0: expected n = {n} value(s), one per state, got "
                             f"{len(args.x0)}")
        x0 = args.x0
    elif "x0" in prior:
        x0 = prior["x0"]
    else:
        raise DataError(f"{args.model}: no key 'x0'; simulate starts from the model's x0 "
                        "(or give --x0)")
    if args.inputs is not None:
        if m == 0:
            raise ShapeError(f"--inputs: {args.model} has no inputs (m = 0)")
        u = read_inputs(args.inputs, m=m)
        if args.samples is not None and args.samples != len(u):
            raise ShapeError(f"--samples {args.samples}: {args.inputs} has {len(u)} samples")
    elif args.input is not None:
        if m == 0:
            raise ShapeError(f"--input: {args.model} has no inputs (m = 0)")
        if len(args.input) not in (1, m):
            raise ShapeError(f"--input: expected 1 value or m = {m} (one per input), got "
                             f"{len(args.input)}")
        u = np.tile(np.broadcast_to(args.input, (m,)), (args.samples, 1))
    elif model.inputs_required:
        raise ShapeError(f"--input or --inputs is required: {args.model} has m = {m} input(s) "
                         "and a nonzero B or D")
    else:
        u = np.zeros((args.samples, m))
    seed = secrets.randbelow(2**32) if args.seed is None else args.seed
    traj = simulate(model, u, x0, seed=seed)
    if not (np.isfinite(traj.x).all() and np.isfinite(traj.y).all()):
        raise NumericalError(f"{args.model}: the simulation overflows (the model is unstable "
                             f"over {len(u)} samples); use fewer samples")
    _write(out, lambda t: write_record(t, Record(u=traj.u, y=traj.y, x=traj.x[:-1])))
    _report(f"xhat: simulated {len(u)} samples of {args.model} (n={n}, m={m}, p={model.p}, "
            f"seed {seed}); wrote {out}", out)


def _record_inputs(record, model, data: str, model_file: str) -> np.ndarray | None:
    """Check the record's columns against the model; the inputs to pass (None: zero)."""
    is_csv = record.lines is not None
    head = f"{data}: line 1: " if is_csv else f"{data}: "
    y_cols, u_cols = record.y.shape[1], record.u.shape[1]
    if y_cols != model.p:
        raise ShapeError(f"{head}{y_cols} measurement column(s) {_span('y', y_cols)}, but "
                         f"{model_file} has p = {model.p} output(s)")
    if record.x is not None and record.x.shape[1] != model.n:
        raise ShapeError(f"{head}{record.x.shape[1]} true-state column(s) "
                         f"{_span('x', record.x.shape[1])}, but {model_file} has n = "
                         f"{model.n} state(s)")
    if u_cols == 0 and model.m:
        if model.inputs_required:
            raise ShapeError(f"{head}no input columns, but {model_file} has m = {model.m} "
                             f"input(s) and a nonzero B or D; expected {_span('u', model.m)}")
        return None
    if u_cols != model.m:
        raise ShapeError(f"{head}{u_cols} input column(s) {_span('u', u_cols)}, but "
                         f"{model_file} has m = {model.m} input(s)")
    return record.u


COMPILING = ("xhat: compiling the numerical kernels (first run after install; later runs start "
             "at once)")
_WATCHED: set[int] = set()  # numba caches whose misses are announced (ids; once per process)
_SAID: list[bool] = []


def _announce_compiling() -> None:
    """Print :data:`COMPILING` once on stderr when a kernel is about to be compiled.

    A kernel is compiled exactly when numba's cache has no machine code for it (the first run
    after an install or an upgrade, or a new ``NUMBA_CACHE_DIR``): its cache's lookup comes
    back empty. Watching that lookup, rather than guessing from a clock, says it on every cold
    run and never on a warm one, whatever the load of the machine.
    """
    from numba.core.caching import Cache

    from . import (
        _batch_kernels,
        _filter_kernels,
        _kernels,
        _large_kernels,
        _mhe_kernels,
        _steady_tail,
        _varying_kernels,
    )

    def watch(cache: Cache) -> None:
        load = cache.load_overload

        def load_or_say(sig: Any, target_context: Any) -> Any:
            found = load(sig, target_context)
            if found is None and not _SAID:
                _SAID.append(True)
                print(COMPILING, file=sys.stderr, flush=True)
            return found

        cache.load_overload = load_or_say  # type: ignore[method-assign]

    for module in (_filter_kernels, _kernels, _batch_kernels, _large_kernels, _mhe_kernels,
                   _steady_tail, _varying_kernels):
        for value in vars(module).values():
            cache = getattr(value, "_cache", None)  # a numba dispatcher's (NullCache: no cache)
            if isinstance(cache, Cache) and id(cache) not in _WATCHED:
                _WATCHED.add(id(cache))
                watch(cache)


def _fit(args: argparse.Namespace) -> None:
    from . import _cli_fit

    _cli_fit.run(args)


def _lab(args: argparse.Namespace) -> None:
    from . import _cli_lab

    _cli_lab.run(args)


def _estimate(args: argparse.Namespace) -> None:
    from . import _cli_estimate

    _cli_estimate.run(args)


def _check(args: argparse.Namespace) -> None:
    from . import _cli_check

    _cli_check.run(args)


_COMMANDS: dict[str, Callable[[argparse.Namespace], None]] = {
    "lab": _lab,
    "simulate": _simulate,
    "estimate": _estimate,
    "check": _check,
    "fit": _fit,
}


def _one_line(text: str) -> str:
    return " ".join(text.split())


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it unwinds like Ctrl-C: every temporary file
    is removed on the way out (``atomic_write`` cleans up on any exception)."""


def _terminate(signum: int, frame: object) -> None:
    raise _Terminated


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``xhat`` command; returns the exit code.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments after the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 1 for bad input, 2 for a bad command line, 3 for an internal error,
        130 when interrupted (SIGINT, Ctrl-C), 143 when terminated (SIGTERM).

    Examples
    --------
    >>> from xhat.cli import main
    >>> main(["lab", "--samples", "1"])
    2
    """
    try:
        previous = signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread: signals cannot be handled here
        return _main(argv)
    try:
        return _main(argv)
    finally:  # None: a handler not set from Python, which cannot be put back but as the default
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _main(argv: Sequence[str] | None) -> int:
    try:
        with warnings.catch_warnings():
            # Floating-point trouble is an error, not a second line on stderr; other warnings
            # (deprecations in dependencies) are not the user's business.
            warnings.simplefilter("ignore")
            warnings.simplefilter("error", RuntimeWarning)
            argv = sys.argv[1:] if argv is None else argv
            argv = [str(a) for a in argv]
            args = _parser().parse_args(_attach_negative_values(argv))
            args.argv = argv  # for the command line a report records
            try:
                _announce_compiling()
            except (ImportError, AttributeError):  # numba's internals moved: only the notice
                pass
            _COMMANDS[args.command](args)
    except _UsageError as exc:
        print(_one_line(str(exc)), file=sys.stderr)
        return EXIT_USAGE
    except XhatError as exc:
        print(f"xhat: error: {_one_line(str(exc))}", file=sys.stderr)
        return EXIT_FAILURE
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"xhat: error: {where}{_one_line(exc.strerror or str(exc))}", file=sys.stderr)
        return EXIT_FAILURE
    except MemoryError:
        print("xhat: error: not enough memory; use fewer samples or a smaller model",
              file=sys.stderr)
        return EXIT_FAILURE
    except RuntimeWarning as exc:
        print(f"xhat: error: numerical failure ({_one_line(str(exc))}); rescale the model or "
              "the data", file=sys.stderr)
        return EXIT_FAILURE
    except _Terminated:
        print("xhat: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("xhat: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit as exc:  # --help, --version
        return exc.code if isinstance(exc.code, int) else 0
    except Exception as exc:
        print(f"xhat: error: internal error: {type(exc).__name__}: {_one_line(str(exc))} "
              "(this is a bug in xhat; please report it)", file=sys.stderr)
        return EXIT_INTERNAL
    return 0


if __name__ == "__main__":
    sys.exit(main())
