"""Child process for the dynamax rows of the scale case; runs in its own venv (.venv-dynamax).

    .venv-dynamax/bin/python benchmarks/bench_dynamax_child.py IN.npz OUT.npz REPS

``IN.npz`` holds one model (A, C, Q, R, m0, P0) and a batch of measurements ``Y`` (S, N, p).
The child filters the batch with ``jax.jit(jax.vmap(lgssm_filter))`` on the CPU in float64,
and writes the compile time, the time of each repeat and the answers to ``OUT.npz``
(filtered means, log-likelihoods and the first series' filtered covariances; its
``lgssm_filter`` returns no predictions). jax keeps its own thread pool over every CPU it is
given (xhat's side runs on one thread): a pass is conservative. It imports neither xhat nor
anything of the parent's venv: dynamax pins its own jax and numpy.
"""

from __future__ import annotations

import os
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    src, dst, reps = argv[0], argv[1], int(argv[2])
    import jax

    jax.config.update("jax_enable_x64", True)
    import importlib.metadata

    import jax.numpy as jnp
    import numpy as np
    from dynamax.linear_gaussian_ssm import LinearGaussianSSM, lgssm_filter

    data = np.load(src)
    A, C, Q, R = (jnp.asarray(data[k]) for k in ("A", "C", "Q", "R"))
    m0, P0 = jnp.asarray(data["m0"]), jnp.asarray(data["P0"])
    Y = jnp.asarray(data["Y"])
    n, p = A.shape[0], C.shape[0]
    params, _ = LinearGaussianSSM(n, p).initialize(
        jax.random.PRNGKey(0), initial_mean=m0, initial_covariance=P0, dynamics_weights=A,
        dynamics_bias=jnp.zeros(n), dynamics_covariance=Q, emission_weights=C,
        emission_bias=jnp.zeros(p), emission_covariance=R)
    run = jax.jit(jax.vmap(lambda e: lgssm_filter(params, e)))
    t0 = time.perf_counter()
    post = jax.block_until_ready(run(Y))
    compile_seconds = time.perf_counter() - t0
    times = []
    for _ in range(max(1, reps)):
        t0 = time.perf_counter()
        post = jax.block_until_ready(run(Y))
        times.append(time.perf_counter() - t0)
    versions = ", ".join(f"{d} {importlib.metadata.version(d)}"
                         for d in ("dynamax", "jax", "jaxlib"))
    np.savez(dst, times=np.array(times), compile_seconds=compile_seconds,
             filtered_means=np.asarray(post.filtered_means),
             loglik=np.asarray(post.marginal_loglik),
             filtered_cov0=np.asarray(post.filtered_covariances[0]),
             versions=np.array(versions), cpus=np.array(len(os.sched_getaffinity(0))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
