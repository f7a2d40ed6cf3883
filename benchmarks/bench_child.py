"""Child process for the memory case: runs only one long filter and reports its peak RSS.

    python benchmarks/bench_child.py memory N STORE

prints one JSON object. ``ru_maxrss`` is the maximum resident set size of this process, so
nothing else the suite does can pollute it.
"""

from __future__ import annotations

import json
import resource
import sys
import time


def peak_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux


def current_bytes() -> int:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    import os

    return pages * os.sysconf("SC_PAGE_SIZE")


def memory(N: int, store: str) -> dict:
    import numpy as np

    import xhat

    model = xhat.tank()
    # load the compiled kernels on a tiny record first, so compilation is not in the peak
    xhat.kalman_filter(model, np.full(10, 2.0), np.ones(10), x0=10.0, P0=0.2, store=store)
    base_peak, base_rss = peak_bytes(), current_bytes()
    y = np.empty(N)
    rng = np.random.default_rng(1)
    chunk = 1 << 22
    for i in range(0, N, chunk):
        rng.standard_normal(out=y[i:i + chunk])
    y *= 0.3
    y += 2.0
    u = np.ones(N)
    inputs_rss = current_bytes()
    t0 = time.perf_counter()
    r = xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2, store=store)
    seconds = time.perf_counter() - t0
    fields = (r.predicted_means, r.filtered_means, r.predicted_covariances,
              r.filtered_covariances, r.gains, r.innovations, r.innovation_covariances)
    # arrays the result really holds (a broadcast view, stride 0, costs no memory)
    out_bytes = sum(a.nbytes for a in fields if a is not None and 0 not in a.strides)
    peak = peak_bytes()
    finite = bool(np.isfinite(r.predicted_means[-1, 0]))
    del r  # a second call reuses memory the process has already touched (after the peak)
    t0 = time.perf_counter()
    xhat.kalman_filter(model, y, u, x0=10.0, P0=0.2, store=store)
    second = time.perf_counter() - t0
    return dict(N=N, store=store, seconds=seconds, second_seconds=second, peak=peak,
                base_peak=base_peak,
                base_rss=base_rss, inputs_rss=inputs_rss, input_bytes=y.nbytes + u.nbytes,
                output_bytes=out_bytes, finite=finite)


def main(argv: list[str]) -> int:
    if argv[:1] == ["memory"]:
        print(json.dumps(memory(int(float(argv[1])), argv[2])))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
