"""``xhat check``: the consistency of the model file's Kalman filter on a record.

NIS and whiteness of each sensor's innovations, one line each with what the numbers suggest.
The exit code is 0 whether the record is consistent or not (it is a report) and 1 on bad input.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from . import cli
from .exceptions import XhatError

EXAMPLE = """reading the verdicts:
  NIS above its band    the innovations are larger than the filter claims: R (or Q) too small
  NIS below its band    they are smaller: R looks too large for that sensor
  not white             the innovations are correlated: Q may be too small (the filter trusts
                        the model too much), or the model misses dynamics

example:
  xhat check --model tank.json --data record.csv
  xhat fit --model tank.json --data record.csv --out fitted.json   # then check fitted.json"""


def add_parser(sub: Any) -> None:
    """The ``check`` sub-command on the command line's sub-parsers."""
    check = sub.add_parser(
        "check", help="test the model's Kalman filter on a record (NIS, whiteness per sensor)",
        description="Run the Kalman filter of the model file (its x0, P0) on a record and test "
                    "its innovations per sensor: NIS (their size against the claimed "
                    "covariance) and whiteness (their correlation in time). Exit code 0 "
                    "whether consistent or not, 1 on bad input.",
        epilog="\n\n".join([EXAMPLE, cli.MODEL_HELP, cli.DATA_HELP]),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    check.add_argument("--model", required=True, metavar="M.json", help="model file")
    check.add_argument("--data", required=True, metavar="DATA", help="record (.csv or .mat)")
    check.add_argument("--level", type=cli._probability, default=0.95,
                       help="confidence of the tests (default 0.95)")
    check.add_argument("--hold-inputs", action="store_true",
                       help="a missing input keeps the last value given for it")


def run(args: argparse.Namespace) -> None:
    """Read, filter, test; print one line per sensor and a summary line."""
    import xhat

    from ._consistency import sensor_verdicts
    from .io import read_record
    from .modelfile import read_model

    model, prior = read_model(args.model)
    for key in ("x0", "P0"):
        if key not in prior:
            raise xhat.DataError(f"{args.model}: no key {key!r}; check runs the Kalman filter "
                                 "from the prior x0 and P0 of the model file")
    record = read_record(args.data, n=model.n, m=model.m, p=model.p,
                         hold_inputs=args.hold_inputs)
    u = cli._record_inputs(record, model, args.data, args.model)
    try:
        r = xhat.kalman_filter(model, record.y, u, x0=prior["x0"], P0=prior["P0"])
        verdicts = sensor_verdicts(r, args.level, tuple(model.output_names))
    except XhatError as exc:
        raise cli._blame(exc, args.model, args.data) from None
    ok = all(v.consistent for v in verdicts)
    N = record.y.shape[0]
    print(f"xhat: check: {N} samples, p = {model.p}, {args.level:g} confidence; "
          f"{'consistent' if ok else 'NOT consistent'} (log-likelihood "
          f"{float(np.asarray(r.log_likelihood)):.6g})")
    for v in verdicts:
        print(f"  {v.advice}")
