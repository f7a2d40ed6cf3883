"""The xhat benchmark suite: xhat against C, filterpy, pykalman, cvxpy, OSQP, python-control,
statsmodels and dynamax.

    python benchmarks/run.py            # full run (under 10 minutes on 2 cores)
    python benchmarks/run.py --quick    # smaller N, fewer repeats, slow peers on tiny N

Prints one table and writes it as Markdown and JSON to benchmarks/out/ (and, unless
``--no-commit-copy``, to benchmarks/RESULTS.md and benchmarks/results.json). Ratios are measured
side by side in one run; nothing here is a test and no timing is asserted.
"""

from __future__ import annotations

import os

# One thread for every row that compares with a serial peer (a C loop, filterpy, ...), so that
# "one core" is unambiguous; the rows against peers that use every core (dynamax) and the
# all-cores case set their own.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("XHAT_WORKERS", "1")

import argparse
import datetime
import sys
import time
import traceback
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent

FULL = dict(
    reps=7, reps_slow=3, reps_fast=21,
    N_scalar=10**6, N_filterpy=2 * 10**4, N_pykalman=2 * 10**4,
    N_multi=10**5, N_multi_filterpy=10**4, N_multi_pykalman=10**4,
    N_batch=10**4, N_batch_long=10**6, N_pykalman_smooth=10**4,
    mhe_reps=7, mhe_updates=2000, mhe_cvxpy=500, mhe_osqp=2000, mhe_control=20,
    S_many=10**4, N_many=10**3, S_loop=1000,
    memory_runs=[(10**8, "means"), (10**7, "all")],
    scale_reps=5, scale_kf_n=(16, 32, 64), scale_kf_N=2000,
    dx_S_scalar=2000, dx_S_4x2=500, dx_N=1000, dx_reps=5, single_N=10**6,
    varying_N=10**5, singular_N=10**4,
    mhe_scale_horizons=(10, 30, 60), mhe_scale_updates=1000, mhe_scale_peer_horizon=30,
    mhe_scale_cvxpy=150, mhe_scale_osqp=500, cores_S=2000, cores_N=1000, cores_reps=9,
    dask_S=2000, dask_N=1000, dask_reps=5,
    fit_N=5000, fit_em_iterations=20, fit_reps=3,
)
QUICK = dict(
    reps=3, reps_slow=1, reps_fast=7,
    N_scalar=10**6, N_filterpy=4000, N_pykalman=2000,
    N_multi=10**5, N_multi_filterpy=2000, N_multi_pykalman=1000,
    N_batch=10**4, N_batch_long=10**6, N_pykalman_smooth=1000,
    mhe_reps=3, mhe_updates=2000, mhe_cvxpy=100, mhe_osqp=500, mhe_control=3,
    S_many=2000, N_many=10**3, S_loop=200,
    memory_runs=[(10**7, "means")],
    scale_reps=1, scale_kf_n=(16, 32, 64), scale_kf_N=2000,
    dx_S_scalar=2000, dx_S_4x2=500, dx_N=1000, dx_reps=2, single_N=10**6,
    varying_N=10**4, singular_N=10**4,
    mhe_scale_horizons=(10, 30, 60), mhe_scale_updates=200, mhe_scale_peer_horizon=30,
    mhe_scale_cvxpy=30, mhe_scale_osqp=150, cores_S=2000, cores_N=1000, cores_reps=2,
    dask_S=2000, dask_N=1000, dask_reps=2,
    fit_N=2000, fit_em_iterations=10, fit_reps=1,
)
CASES = ("scalar", "multi", "batch", "mhe", "mhe_constrained", "many", "memory", "compile",
         "scale_kf", "scale_dynamax", "scale_single", "scale_varying", "scale_singular",
         "scale_mhe", "scale_cold", "scale_cores", "dask", "fit_em", "fit_mle")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller N and fewer repeats")
    parser.add_argument("--only", nargs="+", choices=CASES, help="run only these cases")
    parser.add_argument("--out", type=Path, default=HERE / "out", help="output directory")
    parser.add_argument("--no-commit-copy", action="store_true",
                        help="do not write benchmarks/RESULTS.md and benchmarks/results.json")
    args = parser.parse_args(argv)
    cfg = QUICK if args.quick else FULL
    cases = args.only or list(CASES)

    warnings.simplefilter("ignore")  # peers' deprecation chatter would bury the table
    import bench_batch
    import bench_dask
    import bench_fit
    import bench_kalman
    import bench_mhe
    import bench_process
    import bench_report
    import bench_scale
    from bench_common import Row
    from bench_cref import CReference, compiler_version

    t_start = time.perf_counter()
    load_start = os.getloadavg()
    cpu_start = bench_report.cpu_times()
    probe_start = bench_report.speed_probe()
    rows: list[Row] = []
    cref, c_error = None, ""
    if "scalar" in cases:
        try:
            cref = CReference(args.out)
        except Exception as exc:  # no compiler: the C rows say so
            c_error = f"C reference not built: {exc}"[:200]

    runners = {
        "scalar": lambda: bench_kalman.scalar_case(cfg, cref, c_error),
        "multi": lambda: bench_kalman.multi_case(cfg),
        "batch": lambda: bench_batch.batch_case(cfg),
        "mhe": lambda: bench_mhe.mhe_case(cfg, constrained=False),
        "mhe_constrained": lambda: bench_mhe.mhe_case(cfg, constrained=True),
        "many": lambda: bench_kalman.many_series_case(cfg),
        "memory": lambda: bench_process.memory_case(cfg),
        "compile": lambda: bench_process.compile_case(cfg),
        "scale_kf": lambda: bench_scale.kf_case(cfg),
        "scale_dynamax": lambda: bench_scale.dynamax_case(cfg),
        "scale_single": lambda: bench_scale.single_case(cfg),
        "scale_varying": lambda: bench_scale.varying_case(cfg),
        "scale_singular": lambda: bench_scale.singular_case(cfg),
        "scale_mhe": lambda: bench_scale.mhe_case(cfg),
        "scale_cold": lambda: bench_scale.cold_case(cfg),
        "scale_cores": lambda: bench_scale.cores_case(cfg),
        "dask": lambda: bench_dask.dask_case(cfg),
        "fit_em": lambda: bench_fit.em_case(cfg),
        "fit_mle": lambda: bench_fit.mle_case(cfg),
    }
    for name in cases:
        t0 = time.perf_counter()
        try:
            new = runners[name]()
        except Exception as exc:
            traceback.print_exc()
            new = [Row(name, "(case failed)", status="error",
                       note=f"{type(exc).__name__}: {exc}"[:200])]
        rows += new
        print(f"[{name}: {time.perf_counter() - t0:.1f} s]", file=sys.stderr, flush=True)

    probe_end = bench_report.speed_probe()
    busy, steal = bench_report.busy_and_steal(cpu_start, bench_report.cpu_times())
    meta = dict(
        date=datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        command=" ".join(["python", "benchmarks/run.py", *(argv if argv is not None
                                                            else sys.argv[1:])]),
        quick=bool(args.quick),
        config={k: v for k, v in cfg.items()},
        cases=cases,
        machine=bench_report.machine_info(compiler_version()),
        git=bench_report.git_state(HERE.parent),
        wall_seconds=time.perf_counter() - t_start,
        load_start=load_start,
        load_end=os.getloadavg(),
        cpu_busy=busy,
        cpu_steal=steal,
        probe_start=probe_start,
        probe_end=probe_end,
    )
    print(bench_report.render_markdown(meta, rows))
    commit_dir = None if (args.no_commit_copy or args.only) else HERE
    for path in bench_report.write_outputs(meta, rows, args.out, commit_dir):
        print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
