"""Child process for the scale case's fresh-process rows; prints one JSON object.

    python benchmarks/bench_scale_child.py first_call
    python benchmarks/bench_scale_child.py batch S N REPS OUT.npy

``first_call`` times ``import xhat`` and the first and second ``kalman_filter`` calls of this
process (run it with an empty ``NUMBA_CACHE_DIR``). ``batch`` filters a seeded batch of S
series x N steps of the suite's 4x2 model, reports the median of REPS calls and the numba
threads it saw (set ``XHAT_WORKERS`` from outside), and saves the predictions to OUT.npy
so the parent can check that the thread count changes nothing.
"""

from __future__ import annotations

import json
import sys
import time


def first_call() -> dict:
    t0 = time.perf_counter()
    import numpy as np

    import xhat

    t_import = time.perf_counter() - t0
    model = xhat.tank()
    y, u = np.full(100, 2.0), np.ones(100)
    t0 = time.perf_counter()
    xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2)
    return {"import": t_import, "first_call": t_first,
            "second_call": time.perf_counter() - t0}


def batch(S: int, N: int, reps: int, out: str) -> dict:
    import numpy as np
    from bench_kalman import random_model

    import xhat

    model, x0, P0 = random_model()
    rng = np.random.default_rng(61)
    u = rng.standard_normal((N, 1))
    one = xhat.simulate(model, u, x0, seed=62).y
    y = one[None] + 0.3 * rng.standard_normal((S, N, model.p))
    xhat.kalman_filter(model, y, u, x0=x0, P0=P0)  # compile and touch the output memory
    times = []
    res = None
    for _ in range(max(1, reps)):
        t0 = time.perf_counter()
        res = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
        times.append(time.perf_counter() - t0)
    np.save(out, res.predicted_means)
    return dict(seconds=float(np.median(times)), times=times,
                threads=xhat.get_workers())


def main(argv: list[str]) -> int:
    if argv[:1] == ["first_call"]:
        print(json.dumps(first_call()))
        return 0
    if argv[:1] == ["batch"] and len(argv) == 5:
        print(json.dumps(batch(int(argv[1]), int(argv[2]), int(argv[3]), argv[4])))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
