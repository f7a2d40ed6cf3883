"""Beyond one machine (issue 10): ``xhat.kalman_filter`` on a Dask array, run by a
``dask.distributed.LocalCluster`` of 1 and of 2 worker processes (one thread each), against the
same batch in memory in this process.

The batch (S series x N steps of the suite's 4x2 model) is put on the workers first
(``persist``), so the timed part is the filter: every chunk is one in-memory batched call on a
worker, and only the log-likelihoods and the last predictions come back to the client.
"""

from __future__ import annotations

import os

import numpy as np
from bench_common import Row, abs_diff, optional_import, timed, unavailable
from bench_kalman import random_model

import xhat

CHUNKS = 8  # chunks of series: a few per worker, so that two workers share them evenly


def dask_case(cfg: dict) -> list[Row]:
    S, N, reps = cfg["dask_S"], cfg["dask_N"], cfg["dask_reps"]
    case = f"Dask LocalCluster, batch 4x2, {S} series x {N} steps"
    distributed, why = optional_import("dask.distributed")
    if distributed is None:
        return [unavailable(case, "xhat.kalman_filter on dask.distributed", why)]
    import dask.array as da

    model, x0, P0 = random_model()
    rng = np.random.default_rng(61)
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, x0, seed=62).y[None] + 0.3 * rng.standard_normal((S, N, 2))
    steps = S * N

    t_mem, ref, _ = timed(lambda: xhat.kalman_filter(model, y, u, x0=x0, P0=P0, store="means"),
                          reps)
    rows = [Row(case, "xhat.kalman_filter in memory (this process)", steps, "series-step",
                t_mem, t_mem / steps, 1.0, note=f"{steps / t_mem:.3g} series-steps/s")]
    speeds = {}
    for workers in (1, 2):
        tool = f"xhat.kalman_filter on Dask, LocalCluster {workers} worker process(es)"
        cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1,
                                           processes=True, dashboard_address=":0")
        try:
            with distributed.Client(cluster) as client:
                yd = client.persist(da.from_array(y, chunks=(-(-S // CHUNKS), N, 2)))
                distributed.wait(yd)

                def run(yd=yd, client=client):
                    r = xhat.kalman_filter(model, yd, u, x0=x0, P0=P0, store="means")
                    return client.compute([r.log_likelihood, r.predicted_means[:, -1]],
                                          sync=True)

                seconds, (loglik, last), _ = timed(run, reps)
        except Exception as exc:
            rows.append(Row(case, tool, steps, "series-step", status="error",
                            note=f"{type(exc).__name__}: {exc}"[:200]))
            continue
        finally:
            cluster.close()
        speeds[workers] = seconds
        diff = max(abs_diff(loglik, ref.log_likelihood),
                   abs_diff(last, ref.predicted_means[:, -1]))
        note = f"{steps / seconds:.3g} series-steps/s; {CHUNKS} chunks"
        if workers == 2 and 1 in speeds:
            note += (f"; {speeds[1] / seconds:.2f}x the 1-worker speed on {os.cpu_count()} "
                     "CPUs shared with whatever else runs")
        rows.append(Row(case, tool, steps, "series-step", seconds, seconds / steps,
                        seconds / t_mem, max_diff=diff,
                        diff_what="log-likelihood and x(N|N-1) abs vs in memory", note=note))
    return rows
