"""``xhat lab``: the whole optimal-estimation lab, on the simulated tank or on a record of one's
own, with the tank's parameters or a model file, and the usual exercises one option away.
"""

from __future__ import annotations

import argparse
import os
import stat
from typing import Any

import numpy as np

from . import cli
from .exceptions import DataError, ShapeError, XhatError

_LAB_OPTIONS = {"seed": "--seed", "samples": "--samples", "level": "--level",
                "horizon": "--horizon"}
TANK_OPTIONS = ("kv", "kb", "T", "Q", "R")

EXAMPLE = """the tank (lab section 2): dV/dt = -kv V + kb u, measured q_out = kv V, sampled every
T with process and measurement noise variances Q, R (discrete time); the prior of V[0] is
N(x0, P0). Defaults: kv 0.1, kb 2, T 1, Q 0.1, R 0.1, x0 10, P0 0.2, horizon 10.

Without --data the lab simulates its tank (or the --model) with the inflow u = 1 from x0 and
runs every estimator on that record; with --data it runs them on the record given (its
columns y1.., u1.. and, when known, the true states x1.., which the rmse, coverage and NEES
need).

examples:
  xhat lab                                  # the lab as written: tank, seed 5, 100 samples
  xhat lab --R 1                            # "now try R = 1"
  xhat lab --data record.csv --R 1 --horizon 20 --out mylab --report
  xhat lab --data record.mat --model tank.json --level 0.99"""


def add_parser(sub: Any) -> None:
    """The ``lab`` sub-command on the command line's sub-parsers."""
    lab = sub.add_parser("lab", help="run the whole optimal-estimation lab (the tank, or a "
                                     "record of your own)",
                         description="Run every estimator of the lab (Kalman, steady-state, "
                                     "estimator system, full information, LMI, MHE), print "
                                     "the tables and write summary.json, the data and the "
                                     "pictures.",
                         epilog="\n\n".join([EXAMPLE, cli.MODEL_HELP, cli.DATA_HELP]),
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    lab.add_argument("--out", default="xhat-lab", help="output folder (default xhat-lab)")
    lab.add_argument("--data", metavar="DATA", help="a record of your own (.csv or .mat) "
                     "instead of the simulated tank")
    lab.add_argument("--model", metavar="M.json", help="model file instead of the tank "
                     "(its x0, P0 the prior unless --x0, --P0)")
    for name, meaning in (("kv", "outflow coefficient (default 0.1)"),
                          ("kb", "inflow gain (default 2)"),
                          ("T", "sample time (default 1)"),
                          ("Q", "process noise variance (default 0.1)"),
                          ("R", "measurement noise variance (default 0.1)")):
        lab.add_argument(f"--{name}", type=cli._number, metavar="V", help=f"tank: {meaning}")
    lab.add_argument("--x0", type=cli._numbers, metavar="V[,V...]",
                     help="prior mean of x[0] (default 10, or the model file's)")
    lab.add_argument("--P0", type=cli._numbers, metavar="V[,V...]",
                     help="prior variance of x[0]: one number (times I), or n (a diagonal) "
                          "(default 0.2, or the model file's)")
    lab.add_argument("--horizon", type=cli._any_int, default=10, metavar="N",
                     help="MHE window length (default 10)")
    lab.add_argument("--seed", type=cli._any_int, default=5, help="seed of the data")
    lab.add_argument("--samples", type=cli._any_int, default=100,
                     help="number of samples N (simulated data only)")
    lab.add_argument("--level", type=cli._probability, default=0.95, help="confidence level")
    lab.add_argument("--no-plots", action="store_true", help="do not draw the pictures")
    lab.add_argument("--report", nargs="?", const="", metavar="FILE.html",
                     help="also write one self-contained HTML page (default OUT/report.html)")


def _usage(name: str, rest: str) -> cli._UsageError:
    return cli._UsageError(f"xhat lab: error: argument {_LAB_OPTIONS.get(name, name)}: {rest}")


def _options(args: argparse.Namespace, argv: list[str]) -> None:
    from ._validate import as_positive_int
    from .lab import _check_arguments

    try:
        _check_arguments(args.seed, args.samples, args.level)
        as_positive_int(args.horizon, "horizon")
    except XhatError as exc:  # "samples: expected ...": the option, not the library, is wrong
        name, _, rest = str(exc).partition(": ")
        raise _usage(name, rest) from None
    tank_given = [f"--{k}" for k in TANK_OPTIONS if getattr(args, k) is not None]
    if args.model is not None and tank_given:
        raise cli._UsageError(f"xhat lab: error: argument {tank_given[0]}: not with --model "
                              "(the tank's parameters are for the tank)")
    if args.data is not None and any(a == "--samples" or a.startswith("--samples=")
                                     for a in argv):
        raise cli._UsageError("xhat lab: error: argument --samples: not with --data (the "
                              "record has its own length)")


def _model_and_prior(args: argparse.Namespace) -> tuple[Any, np.ndarray, np.ndarray]:
    from .lab import P1, X1
    from .model import tank

    if args.model is not None:
        from .modelfile import read_model

        model, prior = read_model(args.model)
        x0, P0 = prior.get("x0"), prior.get("P0")
    else:
        given = {k: getattr(args, k) for k in TANK_OPTIONS if getattr(args, k) is not None}
        try:
            model = tank(**given)
        except XhatError as exc:  # "kv: expected a positive number, got -1"
            name, _, rest = str(exc).partition(": ")
            raise cli._UsageError(f"xhat lab: error: argument --{name}: {rest}") from None
        x0, P0 = np.array([X1]), np.array([[P1]])
    n = model.n
    if args.x0 is not None:
        x0 = cli._vector(args.x0, "--x0", n)
    if args.P0 is not None:
        diag = cli._vector(args.P0, "--P0", n)
        if (diag < 0).any():
            raise ShapeError(f"--P0: expected variances >= 0, got {args.P0.tolist()}")
        P0 = np.diag(diag)
    for name, value in (("x0", x0), ("P0", P0)):
        if value is None:
            raise DataError(f"{args.model}: no key {name!r}; the lab takes the prior x0 and P0 "
                            f"from the model file (or give --{name})")
    if model.time_varying:
        raise DataError(f"{args.model}: a time-varying model; the lab's steady-state methods "
                        "need one constant model")
    return model, x0, P0


def _out_folder(out: str) -> None:
    from .io import _kind

    try:
        mode = os.stat(out).st_mode
    except (OSError, ValueError):
        mode = None  # a new folder, or one write_lab will fail to make and say why
    if mode is not None and not stat.S_ISDIR(mode):
        raise DataError(f"--out {out}: is {_kind(mode)}; expected a folder for the lab's "
                        "files")


def run(args: argparse.Namespace) -> None:
    """Check, compute, print the tables, write the files (and the report)."""
    from ._progress import Progress
    from .lab import METHODS, format_report, run_lab, run_lab_on, write_lab

    argv = [str(a) for a in getattr(args, "argv", [])]
    _options(args, argv)
    _out_folder(args.out)
    report_path = None
    if args.report is not None:
        report_path = args.report or os.path.join(args.out, "report.html")
        from ._cli_estimate import _optional_module

        report_module = _optional_module("report", "lab_report", "--report")
        inputs = {"--data": args.data, "--model": args.model}
        cli._output(report_path, inputs)
        # refused now, not after the lab has written its folder
        if os.path.splitext(report_path)[1].lower() not in (".html", ".htm"):
            raise DataError(f"--report {report_path}: the report is HTML; give a .html name")
    custom = (args.data is not None or args.model is not None or args.x0 is not None
              or args.P0 is not None or any(getattr(args, k) is not None for k in TANK_OPTIONS))
    stages = len(METHODS) + 2
    with Progress(stages, "xhat lab") as bar:
        if not custom:
            report = run_lab(seed=args.seed, samples=args.samples, level=args.level)
        else:
            model, x0, P0 = _model_and_prior(args)
            if args.data is not None:
                y, u, truth, source = _record(args, model)
            else:
                from .simulate import simulate

                u = np.ones((args.samples, model.m))
                traj = simulate(model, u, x0, seed=args.seed)
                y, truth = traj.y, traj.x[:-1]
                source = f"simulated {'tank' if args.model is None else args.model}, seed " \
                         f"{args.seed}"
            try:
                report = run_lab_on(model, y, u, x0=x0, P0=P0, truth=truth, level=args.level,
                                    horizon=args.horizon, seed=args.seed, source=source,
                                    progress=bar.step)
            except XhatError as exc:
                raise cli._blame(exc, args.model or "the tank", args.data or "the record"
                                 ) from None
    print(format_report(report))
    written = write_lab(report, args.out, plots=not args.no_plots)
    if report_path is not None:
        command = "xhat " + " ".join(_quote(a) for a in argv)
        cli._write(report_path,
                   lambda t: report_module.lab_report(report, t, command=command))
        written.append(report_path)
    print(f"\nwrote {', '.join(os.path.basename(str(p)) for p in written)} to {args.out}/")


def _quote(arg: str) -> str:
    import shlex

    return shlex.quote(arg)


def _record(args: argparse.Namespace, model: Any) -> tuple[Any, Any, Any, str]:
    from .io import read_record

    record = read_record(args.data, n=model.n, m=model.m, p=model.p)
    u = cli._record_inputs(record, model, args.data, args.model or "the tank")
    if record.y.shape[0] < 2:
        raise DataError(f"{args.data}: {record.y.shape[0]} sample(s); the lab needs at least 2")
    return record.y, u, record.x, str(args.data)
