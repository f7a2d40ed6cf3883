"""``xhat estimate``: every estimator of the library on a record, written in the format of the
output's extension, with optional gains, covariances and innovations, pictures, an HTML report
and the consistency verdicts.
"""

from __future__ import annotations

import argparse
import inspect
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import cli
from .exceptions import DataError, NumericalError, ShapeError, XhatError

METHODS = ("kalman", "current", "steady", "estimator", "smoother", "batch", "mhe", "lmi")
ARRIVALS = ("kalman", "steady", "fixed")
COLUMNS = ("gains", "covariances", "innovations")
_CONSTRAINED = ("batch", "mhe")
# Which methods have what, for --columns: gains L[k], and innovations y - C x(k|k-1) - D u.
_GAINS = ("kalman", "current", "steady", "estimator", "lmi")
_PREDICTORS = ("kalman", "current", "steady", "estimator", "lmi", "mhe")

METHOD_HELP = """methods (--method):
  kalman     time-varying Kalman filter, predictions x(k|k-1), k = 0..N (default)
  current    the same filter's filtered estimates x(k|k), k = 0..N-1 (MATLAB's "current")
  steady     Kalman filter with the steady-state gain L_ss, P_ss; x(k|k-1)
  estimator  the steady-state estimator system kalman(sys), run like lsim; x(k|k-1), k < N
  smoother   Rauch-Tung-Striebel smoother x(k|N-1), k = 0..N
  batch      full-information estimate (the smoother unconstrained; a QP with --x-min/--x-max)
  mhe        moving horizon estimation (--horizon, --arrival, --x-min/--x-max); no bounds
  lmi        the steady-state gain designed by LMIs, run as an estimator system; x(k|k-1), k < N

output (--out, by its extension): .csv (one column each: k, xhat1..n, lower1..n, upper1..n,
then L1_1.., P1_1.., e1..), .mat (MATLAB's load: variables k, xhat, lower, upper, L, P, e),
.json (columns and the same arrays), .parquet (needs pyarrow); - writes CSV to stdout.
--columns adds gains (L[k], n x p, "Li_j" state i, output j), covariances (P[k] of the
estimates, n x n) and innovations (e[k] = y[k] - C x(k|k-1) - D u[k], predictors only)."""

EXAMPLE = """examples:
  xhat estimate --model tank.json --data record.csv --out est.csv
  xhat estimate --model tank.json --data record.mat --method current --out est.mat \\
                --columns gains,covariances,innovations
  xhat estimate --model tank.json --data record.csv --method mhe --x-min 0 --out - --check
  xhat estimate --model tank.json --data record.csv --plots pics --report est.html --out est.json
"""


def add_parser(sub: Any) -> None:
    """The ``estimate`` sub-command on the command line's sub-parsers."""
    est = sub.add_parser(
        "estimate", help="estimate the states of a record",
        description="Estimate the states of a record with the prior x0, P0 of the model file "
                    "and write k, xhat1..n and, where the method has covariances, lower1..n, "
                    "upper1..n (after the time of each row with --time-column).",
        epilog="\n\n".join([METHOD_HELP, cli.MODEL_HELP, cli.DATA_HELP, EXAMPLE]),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    est.add_argument("--model", required=True, metavar="M.json", help="model file")
    est.add_argument("--data", required=True, metavar="DATA", help="record (.csv or .mat)")
    est.add_argument("--out", required=True, metavar="EST",
                     help="output: .csv, .mat, .json or .parquet; - for CSV on stdout")
    est.add_argument("--method", choices=METHODS, default="kalman",
                     help="estimator (default kalman; see below)")
    est.add_argument("--columns", metavar="NAMES",
                     help=f"more columns, comma-separated, of {', '.join(COLUMNS)}")
    est.add_argument("--horizon", type=cli._positive_int, metavar="N",
                     help="MHE window length (default 10; mhe only)")
    est.add_argument("--arrival", choices=ARRIVALS,
                     help="MHE arrival-cost weight (default kalman; mhe only)")
    est.add_argument("--x-min", type=cli._numbers, metavar="V[,V...]",
                     help="lower bound on the estimates (batch and mhe)")
    est.add_argument("--x-max", type=cli._numbers, metavar="V[,V...]",
                     help="upper bound on the estimates (batch and mhe)")
    est.add_argument("--level", type=cli._probability,
                     help="confidence level of the bounds (default 0.95)")
    est.add_argument("--check", action="store_true",
                     help="also print the consistency of the Kalman filter on the record "
                          "(NIS and whiteness per sensor, as xhat check does)")
    est.add_argument("--plots", metavar="DIR",
                     help="draw the record and its estimates into DIR (PNG pictures)")
    est.add_argument("--report", metavar="FILE.html",
                     help="write one self-contained HTML page: pictures, tables, verdicts")
    est.add_argument("--time-column", metavar="NAME",
                     help="CSV column of time stamps (seconds or ISO 8601), put on the sample "
                          "grid: a missing stamp is a missing sample; the output starts with "
                          "the column NAME, the grid time of each row in the same notation")
    est.add_argument("--period", type=cli._period, metavar="SECONDS",
                     help="sample time of the grid (default: the model file's T; with "
                          "--time-column only)")
    est.add_argument("--hold-inputs", action="store_true",
                     help="a missing input (an empty or nan cell, NaN in a .mat file) keeps "
                          "the last value given for that input, and with --time-column a "
                          "missing time stamp the inputs of the line before it (a zero-order "
                          "hold); a missing input in the first sample is an error")


@dataclass(frozen=True, eq=False)
class Estimate:
    """What one method gives: estimates (K, n), their covariances (K, n, n) or None, the
    gains (N, n, p) and innovations (N, p) where the method has them, and the library's own
    result (for pictures and reports)."""

    means: np.ndarray
    covariances: np.ndarray | None
    gains: np.ndarray | None
    innovations: np.ndarray | None
    result: Any
    log_likelihood: float | None = None


@dataclass(frozen=True, eq=False)
class FixedGainRun:
    """A fixed-gain estimator's run as the pictures and the report read a result: its
    predictions ``means`` (N, n) and their constant covariances (N, n, n)."""

    means: np.ndarray
    covariances: np.ndarray


def _columns(text: str | None, method: str, has_covariances: bool) -> tuple[str, ...]:
    if text is None:
        return ()
    names = tuple(part.strip() for part in text.split(",") if part.strip())
    unknown = [n for n in names if n not in COLUMNS]
    if not names or unknown:
        raise cli._UsageError(f"xhat estimate: error: argument --columns: expected names from "
                              f"{', '.join(COLUMNS)}, comma-separated, got {text!r}")
    for name, methods in (("gains", _GAINS), ("innovations", _PREDICTORS)):
        if name in names and method not in methods:
            raise cli._UsageError(f"xhat estimate: error: argument --columns: {name} apply "
                                  f"only to --method {', '.join(methods)}, not {method}")
    if "covariances" in names and not has_covariances:
        raise cli._UsageError(f"xhat estimate: error: argument --columns: --method {method}"
                              f"{' with bounds' if method == 'batch' else ''} has no "
                              "covariances")
    return names


def _has_covariances(args: argparse.Namespace) -> bool:
    constrained = args.x_min is not None or args.x_max is not None
    return not (args.method == "mhe" or (args.method == "batch" and constrained))


def _estimate_options(args: argparse.Namespace) -> None:
    """Options that only some methods take."""
    method = args.method
    for option, value, methods in (("--x-min", args.x_min, _CONSTRAINED),
                                   ("--x-max", args.x_max, _CONSTRAINED),
                                   ("--horizon", args.horizon, ("mhe",)),
                                   ("--arrival", args.arrival, ("mhe",))):
        if value is not None and method not in methods:
            raise cli._UsageError(f"xhat estimate: error: argument {option}: applies only to "
                                  f"--method {' or '.join(methods)}, not {method}")
    if args.period is not None and args.time_column is None:
        raise cli._UsageError("xhat estimate: error: argument --period: applies only with "
                              "--time-column")
    if args.level is not None and not _has_covariances(args):
        raise cli._UsageError(f"xhat estimate: error: argument --level: --method {method}"
                              f"{' with bounds' if method == 'batch' else ''} has no "
                              "covariances, so no confidence bounds")


def _constraints(args: argparse.Namespace, n: int) -> Any:
    from .constraints import Constraints

    if args.x_min is None and args.x_max is None:
        return None
    lo = None if args.x_min is None else cli._vector(args.x_min, "--x-min", n)
    hi = None if args.x_max is None else cli._vector(args.x_max, "--x-max", n)
    if lo is not None and hi is not None and (lo > hi).any():
        i = int(np.argmax(lo > hi))
        raise ShapeError(f"--x-min, --x-max: infeasible bounds: --x-min {lo[i]:g} exceeds "
                         f"--x-max {hi[i]:g} for state {i + 1}")
    return Constraints(x_min=lo, x_max=hi)


def _innovations(model: Any, means: np.ndarray, y: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``y[k] - C x(k|k-1) - D u[k]`` of a predictor's estimates (NaN where y is missing)."""
    N = len(y)
    return y - means[:N] @ model.C.T - u @ model.D.T


def run_method(method: str, model: Any, y: np.ndarray, u: np.ndarray | None, prior: dict,
               *, horizon: int | None = None, arrival: str | None = None,
               constraints: Any = None) -> Estimate:
    """Run one estimator as the library's own call does; ``u`` None means zero inputs."""
    import xhat

    from .steady import estimator_from_gain

    N = len(y)
    u0 = np.zeros((N, model.m)) if u is None else u
    if method in ("kalman", "current", "steady"):
        if method == "steady":
            r = xhat.steady_state_filter(model, y, u, x0=prior["x0"])
        else:
            r = xhat.kalman_filter(model, y, u, x0=prior["x0"], P0=prior["P0"])
        if method == "current":
            means, cov = r.filtered_means, r.filtered_covariances
        else:
            means, cov = r.predicted_means, r.predicted_covariances
        return Estimate(means, cov, r.gains, r.innovations, r, float(r.log_likelihood))
    if method in ("estimator", "lmi"):
        if method == "estimator":
            est = xhat.kalman(model, "predicted")
        else:
            design = xhat.lmi_gain(model)
            est = estimator_from_gain(model, design.L, design.P)
        means = est.simulate(u0, y, prior["x0"])[:, model.p:]
        cov = np.broadcast_to(est.P, (N, model.n, model.n))
        gains = np.broadcast_to(est.L, (N, model.n, model.p))
        return Estimate(means, cov, gains, _innovations(model, means, y, u0),
                        FixedGainRun(means, cov))
    if method == "smoother":
        s = xhat.rts_smoother(model, y, u, x0=prior["x0"], P0=prior["P0"])
        return Estimate(s.means, s.covariances, None, None, s)
    if method == "batch":
        b = xhat.batch_estimate(model, y, u, x0=prior["x0"], P0=prior["P0"],
                                constraints=constraints)
        return Estimate(b.means, b.covariances, None, None, b)
    # a horizon longer than the record is the record (no window can be longer)
    window = min(10 if horizon is None else horizon, N)
    mhe = xhat.MovingHorizonEstimator(model, window, x0=prior["x0"], P0=prior["P0"],
                                      arrival=arrival or "kalman", constraints=constraints)
    r = mhe.run(y, u)
    return Estimate(r.means, None, None, _innovations(model, r.means, y, u0), r)


def _time_column(args: argparse.Namespace, n: int, names: tuple[str, ...]) -> None:
    """The time column may not take the name of another column of the output, nor of an array
    of the .mat and .json outputs (where it would replace the estimates or be replaced)."""
    from .io import _estimate_columns

    name = args.time_column
    columns = _estimate_columns(n, _has_covariances(args))
    arrays = ["xhat"] + (["lower", "upper"] if _has_covariances(args) else []) + [
        {"gains": "L", "covariances": "P", "innovations": "e"}[c] for c in names]
    if name in arrays:
        raise DataError(f"--time-column {name}: the output has an array {name!r} of its own "
                        f"({', '.join(arrays)}); rename the time column of {args.data}")
    if name in columns:
        raise DataError(f"--time-column {name}: the output has a column {name!r} of its own "
                        f"({', '.join(columns)}); rename the time column of {args.data}")


def _padded(arr: np.ndarray, rows: int) -> np.ndarray:
    """``arr`` with NaN rows after it up to ``rows`` (a gain or innovation has none for the
    prediction past the record)."""
    if len(arr) >= rows:
        return np.asarray(arr)
    pad = np.full((rows - len(arr), *arr.shape[1:]), np.nan)
    return np.concatenate([arr, pad])


def _extra(result: Estimate, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    K = len(result.means)
    out = {}
    if "gains" in names and result.gains is not None:
        out["L"] = _padded(result.gains, K)
    if "covariances" in names and result.covariances is not None:
        out["P"] = np.asarray(result.covariances)
    if "innovations" in names and result.innovations is not None:
        out["e"] = _padded(result.innovations, K)
    return out


def _optional_module(name: str, what: str, option: str) -> Any:
    """``xhat.plot`` or ``xhat.report`` with the function ``what``, or a clear error."""
    import importlib
    import importlib.util

    if importlib.util.find_spec(f"xhat.{name}") is not None:
        module = importlib.import_module(f"xhat.{name}")
        if hasattr(module, what):
            return module
    raise DataError(f"{option}: this installation of xhat has no xhat.{name}.{what}, which "
                    f"{option} needs")


def _call(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """``fn`` with the keyword arguments it takes (the optional ones it does not are left)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return fn(*args, **kwargs)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return fn(*args, **kwargs)
    return fn(*args, **{k: v for k, v in kwargs.items() if k in params})


def _outputs(args: argparse.Namespace) -> tuple[Path | None, Path | None, Path | None]:
    inputs = {"--model": args.model, "--data": args.data}
    out = None if args.out == "-" else cli._output(args.out, inputs)
    if out is not None:
        from .io import estimate_format

        try:
            estimate_format(out)
        except DataError as exc:
            raise DataError(f"--out {exc}") from None
    report = None
    if args.report is not None:
        report = cli._output(args.report, inputs | {"--out": None if out is None else args.out})
        if out is not None and cli._same_file(report, out):
            raise DataError(f"--report {args.report}: the same file as --out {args.out}")
        if report.suffix.lower() not in (".html", ".htm"):
            raise DataError(f"--report {args.report}: the report is HTML; give a .html name")
    plots = None
    if args.plots is not None:
        plots = Path(args.plots)
        if plots.exists() and not plots.is_dir():
            raise DataError(f"--plots {args.plots}: not a folder; expected a folder for the "
                            "pictures")
    return out, report, plots


def run(args: argparse.Namespace) -> None:
    """Read, estimate, write the estimates whole (or nothing), then pictures and report."""
    from .io import (
        _estimate_table,
        read_record,
        write_csv_table,
        write_estimates,
    )
    from .modelfile import read_model_period

    _estimate_options(args)
    method = args.method
    names = _columns(args.columns, method, _has_covariances(args))
    out, report_path, plots = _outputs(args)
    plot_module = None if plots is None else _optional_module("plot", "record_figures",
                                                              "--plots")
    report_module = None if report_path is None else _optional_module(
        "report", "estimate_report", "--report")
    model, prior, T = read_model_period(args.model)
    period = args.period if args.period is not None else T
    if args.time_column is not None and period is None:
        raise DataError(f"{args.model}: no sample time T; --time-column puts the record on the "
                        "sample grid, so give its period with --period SECONDS")
    needed = ("x0",) if method in ("steady", "estimator", "lmi") else ("x0", "P0")
    if args.check or report_path is not None:
        needed = ("x0", "P0")  # the consistency tests run the Kalman filter
    for key in needed:
        if key not in prior:
            raise DataError(f"{args.model}: no key {key!r}; --method {method} takes the prior "
                            f"{' and '.join(needed)} from the model file")
    if args.time_column is not None:
        _time_column(args, model.n, names)
    constraints = _constraints(args, model.n)
    record = read_record(args.data, n=model.n, m=model.m, p=model.p, time=args.time_column,
                         period=period, hold_inputs=args.hold_inputs)
    u = cli._record_inputs(record, model, args.data, args.model)
    fixed = ("steady", "estimator", "lmi")
    if method in fixed and np.isnan(record.y).any():
        k, j = (int(i) for i in np.argwhere(np.isnan(record.y))[0])
        raise DataError(f"{args.data}: {record.locate(k)}, column 'y{j + 1}': missing "
                        f"measurement; --method {method} has a fixed gain and cannot skip one "
                        "(use --method kalman)")
    level = 0.95 if args.level is None else args.level
    from ._progress import Progress

    stages = 2 + (plots is not None) + (report_path is not None)
    with Progress(stages, f"xhat estimate ({method})") as bar:
        try:
            result = run_method(method, model, record.y, u, prior, horizon=args.horizon,
                                arrival=args.arrival, constraints=constraints)
            bar.step("checking")
            verdicts = [] if not (args.check or report_path is not None) else _verdicts(
                model, record.y, u, prior, level)
        except XhatError as exc:
            raise cli._blame(exc, args.model, args.data) from None
        except np.linalg.LinAlgError as exc:  # a solve the library left unguarded
            raise NumericalError(f"{args.data} with {args.model}: --method {method} failed "
                                 f"numerically ({exc}); the model is too ill-conditioned"
                                 ) from None
        lower = upper = None
        if result.covariances is not None:
            from .kalman import confidence_bounds

            lower, upper = confidence_bounds(result.means, result.covariances, level)
        parts = [result.means] + ([] if lower is None else [lower, upper])
        if not all(np.isfinite(a).all() for a in parts):
            raise NumericalError(f"{args.data} with {args.model}: --method {method} gave "
                                 "non-finite estimates (overflow); rescale the model or the "
                                 "data")
        K = len(result.means)
        times = None if record.times is None else record.times[:K]
        extra = _extra(result, names)
        truth = record.x
        figures = None
        if plot_module is not None:
            figures = _call(plot_module.record_figures, model, record.y, {method: result.result},
                            u=u, truth=truth, level=level)
        bar.step("writing")
        # With a time column every row carries its grid time, the gaps' and the prediction's.
        options = dict(times=times, time_column=args.time_column or "t", extra=extra)
        if out is None:
            header, stamps, groups = _estimate_table(result.means, lower, upper, times,
                                                     args.time_column or "t", extra)
            write_csv_table(sys.stdout, header, groups, stamps)
            sys.stdout.flush()
        else:
            cli._write(out, lambda t: write_estimates(t, result.means, lower, upper, **options))
        written = [] if out is None else [str(out)]
        if figures is not None:
            assert plots is not None
            written += _save_figures(plot_module, plots, figures)
            bar.step("report" if report_module is not None else "")
        if report_module is not None:
            assert report_path is not None
            command = "xhat " + " ".join(_quote(a) for a in getattr(args, "argv", []))
            cli._write(report_path, lambda t: _call(
                report_module.estimate_report, t, model=model, y=record.y,
                results={method: result.result}, command=command, u=u, truth=truth,
                level=level, verdicts=[v.advice for v in verdicts]))
            written.append(str(report_path))
            bar.step()
    N = record.y.shape[0]
    summary = [f"xhat: {method}: {N} samples, n = {model.n}"]
    if args.time_column is not None and record.lines is not None:
        gaps = int(np.count_nonzero(record.lines == 0))
        summary[0] += f", {gaps} missing time stamp(s)"
    if result.log_likelihood is not None and method != "steady":
        summary.append(f"log-likelihood {result.log_likelihood:.6g}")
    if truth is not None:
        rows = min(len(truth), K)
        rmse = float(np.sqrt(np.nanmean((result.means[:rows] - truth[:rows]) ** 2)))
        summary.append(f"rmse {rmse:.6g} against {cli._span('x', model.n)}")
    line = "; ".join(summary) + (f"; wrote {', '.join(written)}" if written else "")
    lines = [line] + [v.advice for v in verdicts if args.check]
    text = "\n".join(lines)
    if out is None:
        print(text, file=sys.stderr)
    else:
        cli._report(text, out)


def _quote(arg: str) -> str:
    import shlex

    return shlex.quote(str(arg))


def _save_figures(module: Any, folder: Path, figures: dict[str, Any]) -> list[str]:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"--plots {folder}: cannot make the folder ({exc.strerror or exc})"
                        ) from None
    written = []
    for stem, fig in figures.items():
        target = folder / f"{stem}.png"
        cli._write(target, lambda t, fig=fig: module.save_figure(t, fig))
        written.append(str(target))
    return written


def _verdicts(model: Any, y: np.ndarray, u: np.ndarray | None, prior: dict,
              level: float) -> list[Any]:
    import xhat

    from ._consistency import sensor_verdicts

    r = xhat.kalman_filter(model, y, u, x0=prior["x0"], P0=prior["P0"])
    return sensor_verdicts(r, level, tuple(model.output_names))
