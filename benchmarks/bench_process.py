"""Cases that need a fresh process: peak memory of long records, and compile-once start-up."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_common import Row, sci

HERE = Path(__file__).resolve().parent
GB = 1e9

SMALL_FILTER = ("import numpy as np, xhat; m = xhat.tank(); "
                "r = xhat.kalman_filter(m, np.full(100, 2.0), np.ones(100), x0=10.0, P0=0.2); "
                "assert r.predicted_means.shape == (101, 1)")


def _child_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update(extra)
    return env


def memory_case(cfg: dict) -> list[Row]:
    rows = []
    for N, store in cfg["memory_runs"]:
        case = f"long record, N={sci(N)}, store='{store}'"
        cmd = [sys.executable, str(HERE / "bench_child.py"), "memory", str(N), store]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=_child_env(),
                              check=False)
        if proc.returncode != 0:
            rows.append(Row(case, "xhat.kalman_filter peak RSS", N, status="error",
                            note=(proc.stderr.strip().splitlines() or ["?"])[-1][:200]))
            continue
        info = json.loads(proc.stdout.strip().splitlines()[-1])
        peak, inp, out = info["peak"], info["input_bytes"], info["output_bytes"]
        base = info["base_rss"]
        extra = peak - base - inp - out
        extra_arrays = extra / (8 * N)
        best = min(info["seconds"], info["second_seconds"])
        rows.append(Row(
            case, "xhat.kalman_filter, peak RSS of a child process", N, "step",
            best, best / N, None,
            target="report: peak/outputs, peak/inputs",
            max_diff=None,
            note=(f"peak {peak / GB:.2f} GB; outputs {out / GB:.2f} GB -> peak/outputs "
                  f"{peak / out:.2f}; inputs (y, u) {inp / GB:.2f} GB -> peak/inputs "
                  f"{peak / inp:.2f}; interpreter+imports {base / GB:.2f} GB; beyond "
                  f"inputs+outputs+interpreter {extra / GB:+.2f} GB = {extra_arrays:+.2f} "
                  f"arrays of N float64; time: the faster of two calls in the child "
                  f"({info['seconds']:.2f} s on fresh pages, then {info['second_seconds']:.2f} "
                  f"s)"),
            extra=info))
    return rows


def _wall(cmd: list[str], env: dict[str, str], cwd: str | None = None) -> tuple[float, str]:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, check=False)
    dt = time.perf_counter() - t0
    err = "" if proc.returncode == 0 else (proc.stderr.strip().splitlines() or ["?"])[-1][:200]
    return dt, err


def compile_case(cfg: dict) -> list[Row]:
    case = "compile once (fresh processes)"
    rows = []
    xhat_cli = Path(sys.executable).with_name("xhat")
    with tempfile.TemporaryDirectory(prefix="xhat-bench-cache-") as cache, \
            tempfile.TemporaryDirectory(prefix="xhat-bench-lab-") as lab_out:
        env = _child_env(NUMBA_CACHE_DIR=cache)
        t_imp, err0 = _wall([sys.executable, "-c", "import xhat"], env)
        t_cold, err1 = _wall([sys.executable, "-c", SMALL_FILTER], env)
        t_warm, err2 = _wall([sys.executable, "-c", SMALL_FILTER], env)
        rows.append(Row(case, "python -c 'import xhat' (empty numba cache)", 1, "call", t_imp,
                        t_imp, None, status="error" if err0 else "ok",
                        note=err0 or "interpreter start + import"))
        rows.append(Row(case, "python -c 'import xhat; small kalman_filter', cold cache", 1,
                        "call", t_cold, t_cold, None, status="error" if err1 else "ok",
                        note=err1 or "fresh NUMBA_CACHE_DIR: compiles the kernels"))
        rows.append(Row(case, "same, second run (warm numba cache)", 1, "call", t_warm, t_warm,
                        None, status="error" if err2 else "ok",
                        note=err2 or f"{t_cold / t_warm:.1f}x faster than cold"))
        lab = [str(xhat_cli), "lab", "--no-plots", "--out", lab_out]
        t_lab1, err3 = _wall(lab, env)
        t_lab2, err4 = _wall(lab, env)
        rows.append(Row(case, "xhat lab --no-plots, first run on this cache", 1, "call", t_lab1,
                        t_lab1, None, status="error" if err3 else "ok",
                        note=err3 or "compiles the kernels the filter run did not"))
        rows.append(Row(case, "xhat lab --no-plots, warm cache", 1, "call", t_lab2, t_lab2,
                        None, target="< 5 s", passed=(t_lab2 < 5.0) if not err4 else False,
                        status="error" if err4 else "ok", note=err4 or "wall time, fresh process"))
    return rows
