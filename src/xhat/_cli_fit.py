"""``xhat fit``: the noise covariances of a model file fitted to a record.

Writes a model file that ``xhat estimate`` reads (the fitted Q, R, ... and the prior), and
prints the fitted values with their standard errors and the consistency verdicts (NIS per
sensor and whiteness) of the filter before and after the fit.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from .exceptions import DataError, XhatError

METHODS = ("em", "mle", "als")
STRUCTURES = ("full", "diagonal", "scalar")
FITTABLE = ("Q", "R", "S", "x0", "P0")
PRIORS = ("file", "diffuse", "stationary")

EXAMPLE = """example:
  xhat fit --model tank.json --data record.csv --method em --out fitted.json
  xhat estimate --model fitted.json --data record.csv --out est.csv

The model file gives A, B, C, D (and S, G, H) as they are, and Q, R (the start of the fit),
x0 and P0 (the prior of x[0]). The record has columns y1..yp (and u1..um, optionally x1..xn).
--fit names what is estimated (default Q,R); the rest of the model is held fixed."""


def add_parser(sub: Any, positive_int: Any, probability: Any) -> None:
    """The ``fit`` sub-command's options on the command line's sub-parsers."""
    fit = sub.add_parser("fit", help="fit the noise covariances Q, R of a model to a record",
                         description="Fit the noise covariances of a model file to a record "
                                     "and write the fitted model file.",
                         epilog=EXAMPLE, formatter_class=argparse.RawDescriptionHelpFormatter)
    fit.add_argument("--model", required=True, metavar="M.json",
                     help="model file: the start of the fit and the prior x0, P0")
    fit.add_argument("--data", required=True, metavar="DATA", help="record (.csv or .mat)")
    fit.add_argument("--out", required=True, metavar="FITTED.json",
                     help="the fitted model file (JSON; never one of the inputs)")
    fit.add_argument("--method", choices=METHODS, default="em",
                     help="em: expectation-maximization (default); mle: maximum likelihood; "
                          "als: autocovariance least squares")
    fit.add_argument("--fit", default="Q,R", metavar="NAMES",
                     help=f"what to estimate, comma-separated, of {', '.join(FITTABLE)} "
                          "(default Q,R)")
    fit.add_argument("--structure", choices=STRUCTURES, default="full",
                     help="full (default), diagonal, or scalar (a multiple of the file's "
                          "matrix) for every fitted covariance")
    fit.add_argument("--iterations", type=positive_int, metavar="N",
                     help="most iterations (default: the method's own)")
    fit.add_argument("--prior", choices=PRIORS, default="file",
                     help="the prior of x[0]: file (default: the model file's x0 and P0), "
                          "diffuse (uninformative; the file's x0 and P0 are not used, and "
                          "written back as they were), or stationary (the stationary "
                          "covariance of A and the fitted Q; the file's x0, else the "
                          "stationary mean)")
    fit.add_argument("--gate", type=probability, metavar="LEVEL",
                     help="an outlier gate of this level (say 0.999) in the filter and "
                          "smoother of the fit: a measurement beyond it is left out; the "
                          "report says how many")
    fit.add_argument("--level", type=probability, default=0.95,
                     help="confidence of the consistency tests (default 0.95)")
    fit.add_argument("--hold-inputs", action="store_true",
                     help="a missing input keeps the last value given for it")


def _names(text: str) -> tuple[str, ...]:
    names = tuple(part.strip() for part in text.split(",") if part.strip())
    unknown = [n for n in names if n not in FITTABLE]
    if not names or unknown:
        raise DataError(f"--fit {text}: expected names from {', '.join(FITTABLE)}, "
                        "comma-separated" + (f"; unknown {', '.join(unknown)}" if unknown
                                             else ""))
    return names


def run(args: argparse.Namespace) -> None:
    """Read, fit, write the fitted model file whole (or nothing), print the report."""
    from . import cli
    from ._progress import Progress
    from .fit import fit_noise
    from .io import read_record
    from .modelfile import read_model_period, write_model

    names = _names(args.fit)
    out = cli._output(args.out, {"--model": args.model, "--data": args.data})
    if out.suffix.lower() != ".json":
        raise DataError(f"--out {args.out}: fit writes a model file; give a .json file name")
    model, prior, _ = read_model_period(args.model)
    kind = getattr(args, "prior", "file")
    gate = getattr(args, "gate", None)
    for key in ("x0", "P0") if kind == "file" else ():
        if key not in prior:
            raise DataError(f"{args.model}: no key {key!r}; fit takes the prior x0 and P0 "
                            "from the model file (or give --prior diffuse or stationary)")
    x0 = None if kind == "diffuse" else prior.get("x0")
    P0 = prior.get("P0") if kind == "file" else kind
    record = read_record(args.data, n=model.n, m=model.m, p=model.p,
                         hold_inputs=args.hold_inputs)
    u = cli._record_inputs(record, model, args.data, args.model)
    y = record.y
    try:
        before = _verdicts(model, y, u, x0, P0, args.level, gate)
        options: dict[str, Any] = dict(method=args.method, fit=names,
                                       structure=args.structure, gate=gate)
        if args.iterations is not None:
            options["iterations"] = args.iterations
        # the bar counts log-likelihood evaluations against the most iterations allowed: EM
        # evaluates once an iteration, and a converging fit ends short of the total
        with Progress(options.get("iterations", 500), f"xhat fit ({args.method})") as bar:
            options["callback"] = lambda ll: bar.step(f"log-likelihood {ll:.8g}")
            result = fit_noise(model, y, u, x0=x0, P0=P0, **options)
        after = _verdicts(result.model, y, u, result.x0, result.P0, args.level, gate)
    except XhatError as exc:
        raise cli._blame(exc, args.model, args.data) from None
    if kind == "diffuse":  # the fit used no x0, P0: the file's are written back as they were
        written = dict(x0=prior.get("x0"), P0=prior.get("P0"))
    else:
        written = dict(x0=result.x0, P0=result.P0)
    cli._write(out, lambda t: write_model(t, result.model, **written))
    lines = [f"xhat: fit ({args.method}): {y.shape[0]} samples, "
             f"{'converged' if result.converged else 'NOT converged'} after "
             f"{result.iterations} iteration(s), log-likelihood {result.log_likelihood:.6g}"]
    if kind != "file":
        lines.append(f"prior: {kind}" + (" (the model file's x0 and P0 not used)"
                                         if kind == "diffuse" else
                                         " (P0 the stationary covariance of the fitted model)"))
    if result.rejected is not None:
        count, total = int(result.rejected.sum()), int(np.sum(~np.isnan(y)))
        lines.append(f"gate {gate:g}: rejected {count} of {total} measurements "
                     "(left out of the fit)")
    lines += _fitted_lines(result, names)
    lines.append(f"consistency at {args.level:g} (before -> after):")
    lines += [f"  {name}: {b} -> {a}" for (name, b), (_, a) in zip(before, after, strict=True)]
    lines.append(f"wrote {out}")
    cli._report("\n".join(lines), out)


def _fitted_lines(result: Any, names: tuple[str, ...]) -> list[str]:
    """One line per fitted entry: ``Q[1,1] = 0.301 +- 0.0051`` (standard error when known)."""
    values = {"Q": result.model.Q, "R": result.model.R, "S": result.model.S,
              "x0": result.x0, "P0": result.P0}
    errors = result.standard_errors or {}
    lines = []
    for name in names:
        value = np.asarray(values[name], dtype=float)
        se = errors.get(name)
        se = None if se is None else np.asarray(se, dtype=float)
        for idx in np.ndindex(value.shape):
            if value.ndim == 2 and name != "S" and idx[1] < idx[0]:
                continue  # a covariance's lower triangle repeats its upper one
            if se is not None and se[idx] == 0.0 and value[idx] == 0.0:
                continue  # held at zero by the structure (diagonal, scalar): nothing fitted
            where = ",".join(str(i + 1) for i in idx)
            text = f"  {name}[{where}] = {value[idx]:.6g}"
            if se is not None and np.isfinite(se[idx]):
                text += f" +- {se[idx]:.2g}"
            lines.append(text)
    return lines


def _verdicts(model: Any, y: np.ndarray, u: Any, x0: Any, P0: Any,
              level: float, gate: float | None = None) -> list[tuple[str, str]]:
    """(test, verdict) of the filter of ``model`` on the record: NIS per sensor, then the
    whiteness of the whitened innovations (the measurements a gate rejected left out, and
    the steps of a diffuse prior whose innovation covariance is infinite)."""
    from . import diagnostics
    from .kalman import kalman_filter

    r = kalman_filter(model, y, u, x0=x0, P0=P0, gate=gate)
    e, S = np.array(r.innovations), np.array(r.innovation_covariances)
    diffuse = ~np.isfinite(S).all(axis=(1, 2))
    if diffuse.any():  # the diffuse steps carry no innovation to test
        e[diffuse] = np.nan
        S[diffuse] = np.eye(model.p)
    if r.rejected is not None:
        e = np.where(r.rejected, np.nan, e)
    out = []
    for j in range(model.p):
        t = diagnostics.nis(e[:, j:j + 1], S[:, j:j + 1, j:j + 1], confidence=level)
        verdict = "consistent" if t.passed else (
            "too large (the noise looks larger than the model says)" if t.statistic > t.upper
            else "too small (the noise looks smaller than the model says)")
        out.append((f"NIS y{j + 1}", f"{float(t.statistic):.3g} {verdict}"))
    w = diagnostics.whiteness(e, S, confidence=level)
    out.append(("whiteness", f"{w.outside} of {np.size(w.statistic)} lags outside, "
                             f"{'white' if w.passed else 'not white'}"))
    return out
