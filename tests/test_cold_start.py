"""The first run after an install: what it compiles, and that the command line says so.

The subprocesses get an empty ``NUMBA_CACHE_DIR`` of their own, so that "cold" means what it
means after an install: every kernel a run needs is compiled, none is loaded.
"""

import json
import os
import subprocess
import sys

import numpy as np

import xhat
from xhat import _filter_kernels
from xhat.cli import COMPILING

TANK = {"A": [[0.9048374180359595]], "B": [[1.9032516392808083]], "C": [[0.1]], "Q": [[0.1]],
        "R": [[0.1]], "x0": [10.0], "P0": [[0.2]]}


def _run(args, cache, cwd):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def _said(proc):
    return [line for line in proc.stderr.splitlines() if line == COMPILING]


def test_a_cold_run_says_once_that_it_compiles_and_a_warm_run_says_nothing(tmp_path):
    cache = tmp_path / "numba-cache"
    model = tmp_path / "tank.json"
    model.write_text(json.dumps(TANK))
    simulate = ["-m", "xhat.cli", "simulate", "--model", "tank.json", "--samples", "40",
                "--seed", "3", "--input", "1", "--out", "data.csv"]
    estimate = ["-m", "xhat.cli", "estimate", "--model", "tank.json", "--data", "data.csv",
                "--out", "est.csv"]
    for args in (simulate, estimate):  # the estimate's kernels are not the simulation's
        cold = _run(args, cache, tmp_path)
        assert cold.returncode == 0, cold.stderr
        assert len(_said(cold)) == 1, cold.stderr  # one line, however many kernels compile
        warm = _run(args, cache, tmp_path)
        assert warm.returncode == 0, warm.stderr
        assert _said(warm) == [] and "compiling" not in warm.stderr, warm.stderr
    assert (tmp_path / "est.csv").stat().st_size > 0


def test_the_first_filter_call_compiles_no_literal_copies_of_the_helpers(tmp_path):
    # ``no = 0`` counted up in a loop was typed Literal[int](0) first: every helper it was
    # passed to (spd_inverse) was compiled twice
    code = (
        "import json, numpy as np, xhat\n"
        "from xhat import _kernels\n"
        "m = xhat.LinearModel([[0.9, 0.1], [0.0, 0.8]], [[0.0], [1.0]], [[1.0, 0.0]],"
        " Q=0.1 * np.eye(2), R=[[0.2]])\n"
        "y = np.ones((30, 1)); y[5] = np.nan\n"
        "xhat.kalman_filter(m, y, np.ones((30, 1)), x0=[0.0, 0.0], P0=np.eye(2))\n"
        "print(json.dumps([str(s) for s in _kernels.spd_inverse.signatures]))\n"
    )
    proc = _run(["-c", code], tmp_path / "numba-cache", tmp_path)
    assert proc.returncode == 0, proc.stderr
    signatures = json.loads(proc.stdout)
    assert len(signatures) == 1 and "Literal" not in signatures[0], signatures


def test_batch_passes_read_only_weights_as_the_mhe_does(monkeypatch):
    # numba compiles a kernel once per flag set: writable here and read-only in the MHE was
    # two compiles of information_assemble in one lab run
    from xhat import batch

    seen = []
    kernel = batch._kernels.information_assemble

    def spy(*args):
        seen.append([a.flags.writeable for a in args[1:8]])
        return kernel(*args)

    monkeypatch.setattr(batch._kernels, "information_assemble", spy)
    xhat.batch_estimate(xhat.tank(), np.full(20, 2.0), np.ones(20), x0=10.0, P0=0.2,
                        constraints=xhat.Constraints(x_min=[0.0]))
    assert seen and not any(any(flags) for flags in seen)


def _loop_and_scalar(A, C, Q, R, S, P0, observed, last, N, cap):
    outs = []
    for kernel in (_filter_kernels.covariance_pass_loops,
                   _filter_kernels.covariance_pass_scalar):
        bufs = [np.full((cap + 1, 1, 1), 7.0)] + [np.full((cap, 1, 1), 7.0) for _ in range(5)]
        bufs.append(np.full(cap, 7.0))
        outs.append((kernel(A, C, Q, R, S, P0, observed, last, N, *bufs), bufs))
    return outs


def test_the_scalar_covariance_pass_is_the_loop_kernel_bit_for_bit():
    # converged, not converged within cap, gaps, a correlated S, -0.0 and zeros, and every
    # failure (a singular innovation, a variance lost to cancellation): the same bits,
    # partial outputs included
    rng = np.random.default_rng(10)
    outcomes = set()
    for _ in range(600):
        scale = 10.0 ** rng.uniform(-8, 8, 4)
        a = rng.choice([rng.uniform(-1.5, 1.5), 0.0, 1.0, 0.999999])
        c = rng.choice([rng.standard_normal() * scale[0], 0.0, -0.0, 1.0])
        q = rng.choice([abs(rng.standard_normal()) * scale[1], 0.0])
        r = rng.choice([abs(rng.standard_normal()) * scale[2], 0.0, 1e-300])
        s = rng.choice([0.0, rng.standard_normal() * np.sqrt(q * r)])
        p0 = rng.choice([abs(rng.standard_normal()) * scale[3], 0.0, 1e300])
        A, C, Q, R, S, P0 = (np.array([[v]]) for v in (a, c, q, r, s, p0))
        N = int(rng.integers(1, 200))
        if rng.random() < 0.5:
            observed, last, cap = np.ones((0, 1), bool), -1, min(N, int(rng.integers(1, 400)))
        else:
            observed = rng.random((N, 1)) < rng.uniform(0.2, 1.0)
            gaps = np.flatnonzero(~observed[:, 0])
            last, cap = (int(gaps[-1]) if gaps.size else -1), N
        (ret1, bufs1), (ret2, bufs2) = _loop_and_scalar(A, C, Q, R, S, P0, observed, last, N,
                                                        cap)
        assert ret1 == ret2, (a, c, q, r, s, p0, N, cap)
        for b1, b2 in zip(bufs1, bufs2, strict=True):
            assert np.array_equal(b1.view(np.int64), b2.view(np.int64)), (a, c, q, r, s, p0)
        K, failed = ret1
        outcomes.add("singular" if failed >= 0 else "lost" if failed <= -2 else
                     "room" if K == -1 else "ok")
    assert outcomes == {"ok", "singular", "lost", "room"}


def test_covariance_pass_takes_the_scalar_kernel_for_one_state_and_one_output(monkeypatch):
    calls = []
    scalar = _filter_kernels.covariance_pass_scalar

    def spy(*args):
        calls.append(args[0].shape)
        return scalar(*args)

    monkeypatch.setattr(_filter_kernels, "covariance_pass_scalar", spy)
    r = xhat.kalman_filter(xhat.tank(), np.full(100, 2.0), np.ones(100), x0=10.0, P0=0.2)
    assert calls == [(1, 1)]
    assert round(float(r.gains[0, 0, 0]), 4) == 0.1774


def test_the_scalar_factor_is_the_loop_kernel_bit_for_bit():
    # the full-information Hessian's block LDL' of one state: converged, not converged, a
    # singular block, several observation patterns, zeros and -0.0
    from xhat import _batch_kernels

    rng = np.random.default_rng(11)
    outcomes = set()
    for _ in range(600):
        N, npat = int(rng.integers(0, 120)), int(rng.integers(1, 4))
        scale = 10.0 ** rng.uniform(-6, 6, 3)
        Hkk = np.abs(rng.standard_normal((npat, 1, 1))) * scale[0] \
            * rng.choice([1.0, 0.0], (npat, 1, 1), p=[0.8, 0.2])
        Hnn = np.abs(rng.standard_normal((npat, 1, 1))) * scale[1]
        Hoff = rng.standard_normal((npat, 1, 1)) * scale[2] * rng.choice([1.0, -0.0], (npat, 1, 1))
        if rng.random() < 0.7:  # mostly definite Hessians, so that most runs converge
            Hoff = np.sign(Hoff) * np.minimum(abs(Hoff), 0.9 * np.sqrt(Hkk * Hnn))
        P0inv = np.array([[rng.choice([abs(rng.standard_normal()) * scale[0], 0.0])]])
        pattern = rng.integers(0, npat, N).astype(np.int64)
        last = int(rng.integers(-1, max(N, 1)))
        runs = []
        for kernel in (_batch_kernels.factor_loops, _batch_kernels.factor_scalar):
            Dinv, Mk = np.full((N + 2, 1, 1), 7.0), np.full((N, 1, 1), 7.0)
            kept = np.full(1, 7.0)
            runs.append((kernel(pattern, Hkk, Hnn, Hoff, P0inv, last, Dinv, Mk, kept), Dinv,
                         Mk, kept))
        (ret1, D1, M1, k1), (ret2, D2, M2, k2) = runs
        assert ret1 == ret2
        assert np.array_equal(k1, k2, equal_nan=True)
        if ret1[1] < 0:  # factored: each pivot keeps part of its diagonal
            assert 0.0 <= k1[0] <= 1.0
        assert np.array_equal(D1.view(np.int64), D2.view(np.int64))
        assert np.array_equal(M1.view(np.int64), M2.view(np.int64))
        Kc, failed = ret1
        outcomes.add("singular" if failed >= 0 else "converged" if Kc < N else "every block")
    assert outcomes == {"singular", "converged", "every block"}


def test_the_scalar_information_solve_is_the_loop_kernel_bit_for_bit():
    # the MHE window's block-tridiagonal solve of one state, with and without covariances,
    # definite and not (a pivot that is zero, negative or lost on the way)
    from xhat import _kernels

    rng = np.random.default_rng(12)
    outcomes = set()
    for _ in range(600):
        N = int(rng.integers(1, 100))
        scale = 10.0 ** rng.uniform(-6, 6, 3)
        Hd = np.abs(rng.standard_normal((N, 1, 1))) * scale[0] + scale[1]
        Hs = rng.standard_normal((N - 1, 1, 1)) * np.sqrt(Hd[:-1] * Hd[1:]) * rng.uniform(0, 0.6)
        Hd[rng.random(N) < 0.005] = rng.choice([0.0, -1.0, np.inf])
        Hs[rng.random(N - 1) < 0.1] = -0.0
        rhs = rng.standard_normal((N, 1)) * scale[2]
        want = bool(rng.random() < 0.5)
        runs = []
        for kernel in (_kernels.information_solve_loops, _kernels.information_solve_scalar):
            D, S = Hd.copy(), Hs.copy()
            x, cov = np.full((N, 1), 7.0), np.full((N if want else 0, 1, 1), 7.0)
            runs.append((kernel(D, S, rhs, x, cov, want), D, S, x, cov))
        assert runs[0][0] == runs[1][0]
        for a, b in zip(runs[0][1:], runs[1][1:], strict=True):
            assert np.array_equal(a.view(np.int64), b.view(np.int64))
        outcomes.add("singular" if runs[0][0] >= 0 else "solved")
    assert outcomes == {"singular", "solved"}
