"""Scale (issue 10): larger models with gaps, batches against dynamax, a long converged series,
MHE at longer horizons, cold start, and one core against two.

Nothing here changes the library; every row measures xhat as it is today against the issue's
targets, and peers' answers are compared with xhat's (max diff).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from bench_common import (
    Row,
    abs_diff,
    failed_row,
    optional_import,
    quiet_c_stdout,
    rel_diff,
    sci,
    timed,
    timed_group,
    unavailable,
    version_of,
)
from bench_kalman import random_model
from bench_mhe import WindowQP

import xhat
from xhat.parallel import available_cores

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DYNAMAX_PYTHON = ROOT / ".venv-dynamax" / "bin" / "python"
DYNAMAX_LOG = ROOT / ".venv-dynamax" / "install.log"
DYNAMAX_DONE = ROOT / ".venv-dynamax" / ".installed"  # written by `make .venv-dynamax`


def stable_model(n: int, p: int, seed: int) -> xhat.LinearModel:
    """A seeded stable model without inputs (spectral radius 0.95), Q and R SPD, S = 0: the
    form every peer here can take as it is."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= 0.95 / max(abs(np.linalg.eigvals(A)))
    C = rng.standard_normal((p, n))
    G = rng.standard_normal((n, n))
    H = rng.standard_normal((p, p))
    return xhat.LinearModel(A, None, C, Q=G @ G.T / n + 0.2 * np.eye(n),
                            R=H @ H.T / p + 0.2 * np.eye(p))


def with_gaps(y: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """``y`` with each component of each sample missing (NaN) with probability ``fraction``."""
    out = y.copy()
    out[np.random.default_rng(seed).random(y.shape) < fraction] = np.nan
    return out


# ------------------------------------------------------------------ 1. KF against statsmodels
def statsmodels_filter(mlemodel, model: xhat.LinearModel, y: np.ndarray, x0: np.ndarray,
                       P0: np.ndarray):
    """statsmodels' state space filter with xhat's model: the conventional (exact) recursion,
    its steady-state shortcut off (``tolerance = 0``), everything stored."""
    from statsmodels.tsa.statespace.kalman_filter import FILTER_CONVENTIONAL

    mod = mlemodel.MLEModel(y, k_states=model.n)
    ssm = mod.ssm
    ssm["design"] = model.C
    ssm["transition"] = model.A
    ssm["selection"] = np.eye(model.n)
    ssm["state_cov"] = model.Q
    ssm["obs_cov"] = model.R
    ssm.initialize_known(x0, P0)
    ssm.set_filter_method(FILTER_CONVENTIONAL)
    ssm.tolerance = 0.0

    def run():
        fr = ssm.filter()
        return (fr.predicted_state.T, np.moveaxis(fr.predicted_state_cov, -1, 0),
                fr.filtered_state.T, np.moveaxis(fr.filtered_state_cov, -1, 0), float(fr.llf))

    return run


def kf_case(cfg: dict) -> list[Row]:
    """n = 16, 32, 64, p = n/2, N = 2000, without gaps and with 20 % missing."""
    N = cfg["scale_kf_N"]
    mlemodel, why = optional_import("statsmodels.tsa.statespace.mlemodel")
    rows: list[Row] = []
    for n in cfg["scale_kf_n"]:
        model = stable_model(n, n // 2, seed=100 + n)
        data = xhat.simulate(model, N, np.zeros(n), seed=n)
        x0, P0 = np.zeros(n), np.eye(n)
        for fraction, target in ((0.0, 5.0), (0.2, 3.0)):
            gaps = f"{fraction:.0%} missing" if fraction else "no gaps"
            case = f"KF n={n}, p={n // 2}, N={sci(N)}, {gaps}"
            y = with_gaps(data.y, fraction, seed=n + 1) if fraction else data.y
            tgt = f"xhat >= {target:g}x faster"
            fns = {"xhat": lambda y=y, model=model, x0=x0, P0=P0:
                   xhat.kalman_filter(model, y, x0=x0, P0=P0)}
            if mlemodel is not None:
                fns["sm"] = statsmodels_filter(mlemodel, model, y, x0, P0)
            tg = timed_group(fns, cfg["scale_reps"])
            t_x, res, _ = tg["xhat"]
            rows.append(Row(case, "xhat.kalman_filter (store='all')", N, "step", t_x, t_x / N,
                            1.0, note=f"{np.isnan(y).mean():.1%} of y missing"))
            if mlemodel is None:
                rows.append(unavailable(case, "statsmodels MLEModel.ssm.filter()", why, tgt))
                continue
            t_s, (xp, Pp, xf, Pf, llf), _ = tg["sm"]
            diffs = {"xp": rel_diff(res.predicted_means, xp),
                     "Pp": rel_diff(res.predicted_covariances, Pp),
                     "xf": rel_diff(res.filtered_means, xf),
                     "Pf": rel_diff(res.filtered_covariances, Pf)}
            speed = t_s / t_x
            rows.append(Row(case, "statsmodels MLEModel.ssm.filter() (conventional, exact)", N,
                            "step", t_s, t_s / N, speed, target=tgt, passed=speed >= target,
                            max_diff=max(diffs.values()), diff_what="xp, Pp, xf, Pf rel",
                            note=(f"xhat {speed:.2f}x faster; "
                                  + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items())
                                  + f"; loglik abs {abs(llf - float(res.log_likelihood)):.1e};"
                                  f" statsmodels {version_of('statsmodels')}, "
                                  "FILTER_CONVENTIONAL, tolerance=0 (no steady-state "
                                  "shortcut)")))
            if fraction and mlemodel is not None:
                rows += smoother_rows(mlemodel, model, y, x0, P0, cfg["scale_reps"], case)
    return rows


def smoother_rows(mlemodel, model: xhat.LinearModel, y: np.ndarray, x0: np.ndarray,
                  P0: np.ndarray, reps: int, case: str) -> list[Row]:
    """The RTS smoother on the same record with gaps against statsmodels' ``smooth()`` (the
    issue sets no target here: a side-by-side measurement)."""
    from statsmodels.tsa.statespace.kalman_filter import FILTER_CONVENTIONAL

    mod = mlemodel.MLEModel(y, k_states=model.n)
    ssm = mod.ssm
    for key, value in (("design", model.C), ("transition", model.A),
                       ("selection", np.eye(model.n)), ("state_cov", model.Q),
                       ("obs_cov", model.R)):
        ssm[key] = value
    ssm.initialize_known(x0, P0)
    ssm.set_filter_method(FILTER_CONVENTIONAL)
    ssm.tolerance = 0.0

    def peer():
        r = ssm.smooth()
        return r.smoothed_state.T, np.moveaxis(r.smoothed_state_cov, -1, 0)

    tg = timed_group({"xhat": lambda: xhat.rts_smoother(model, y, x0=x0, P0=P0), "sm": peer},
                     reps)
    t_x, res, _ = tg["xhat"]
    t_s, (xs, Ps), _ = tg["sm"]
    N = len(y)
    diffs = {"xs": rel_diff(res.means[:N], xs), "Ps": rel_diff(res.covariances[:N], Ps)}
    speed = t_s / t_x
    label = case.replace("KF", "RTS smoother")
    return [Row(label, "xhat.rts_smoother", N, "step", t_x, t_x / N, 1.0),
            Row(label, "statsmodels MLEModel.ssm.smooth() (conventional, exact)", N, "step",
                t_s, t_s / N, speed, max_diff=max(diffs.values()), diff_what="xs, Ps rel",
                note=f"xhat {speed:.2f}x faster (no target); "
                + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()))]


# ------------------------------------------------------------------ 2. batches against dynamax
def dynamax_unavailable() -> str:
    """Why the dynamax venv is not there, from its install log when there is one."""
    if DYNAMAX_LOG.exists():
        lines = [line for line in DYNAMAX_LOG.read_text(errors="replace").splitlines()
                 if line.strip() and not line.startswith("WARNING: Location")]
        if lines:
            return f"cannot install: {lines[-1].strip()}"[:200]
    return "cannot install: .venv-dynamax not built (make .venv-dynamax)"


def run_dynamax(model: xhat.LinearModel, Y: np.ndarray, x0: np.ndarray, P0: np.ndarray,
                reps: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="xhat-bench-dynamax-") as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, A=model.A, C=model.C, Q=model.Q, R=model.R, m0=x0, P0=P0, Y=Y)
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        proc = subprocess.run([str(DYNAMAX_PYTHON), str(HERE / "bench_dynamax_child.py"),
                               str(src), str(dst), str(reps)], capture_output=True, text=True,
                              env=env, check=False)
        if proc.returncode != 0:
            raise RuntimeError((proc.stderr.strip().splitlines() or ["?"])[-1][:200])
        with np.load(dst) as out:
            return {k: out[k] for k in out.files}


def dynamax_case(cfg: dict) -> list[Row]:
    """jit(vmap(lgssm_filter)) against one batched kalman_filter call, same data."""
    rows: list[Row] = []
    rng = np.random.default_rng(31)
    a44 = random_model()[0]
    shapes = (("scalar", xhat.LinearModel([[0.95]], None, [[1.0]], Q=[[0.1]], R=[[0.5]]),
               cfg["dx_S_scalar"]),
              ("4x2", xhat.LinearModel(a44.A, None, a44.C, Q=a44.Q, R=a44.R), cfg["dx_S_4x2"]))
    N = cfg["dx_N"]
    have = DYNAMAX_DONE.exists() and DYNAMAX_PYTHON.exists()
    for label, model, S in shapes:
        case = f"batch {label}, {S} series x {N} steps"
        n = model.n
        x0, P0 = np.zeros(n), np.eye(n)
        Y = np.stack([xhat.simulate(model, N, rng.standard_normal(n), seed=rng).y
                      for _ in range(S)])
        steps = S * N
        cores = available_cores()  # jax uses every core: so does xhat here

        def run(Y=Y, model=model, x0=x0, P0=P0, cores=cores):
            with xhat.workers(cores):
                return xhat.kalman_filter(model, Y, x0=x0, P0=P0)

        t_x, res, _ = timed(run, cfg["scale_reps"], warmup=2)
        rows.append(Row(case, f"xhat.kalman_filter batch (store='all', {cores} threads)", steps,
                        "series-step", t_x, t_x / steps, 1.0,
                        note=f"{steps / t_x:.3g} series-steps/s"))
        tool = "dynamax jit(vmap(lgssm_filter)), CPU, float64"
        if not have:
            rows.append(unavailable(case, tool, dynamax_unavailable(), "xhat >= 5x faster"))
            continue
        try:
            out = run_dynamax(model, Y, x0, P0, cfg["dx_reps"])
        except Exception as exc:
            rows.append(failed_row(case, tool, exc, "xhat >= 5x faster"))
            continue
        t_d = float(np.median(out["times"]))
        speed = t_d / t_x
        diffs = {"xf": rel_diff(out["filtered_means"], res.filtered_means),
                 "Pf[0]": rel_diff(out["filtered_cov0"], res.filtered_covariances[0]),
                 "loglik": rel_diff(out["loglik"], res.log_likelihood)}
        rows.append(Row(case, tool, steps, "series-step", t_d, t_d / steps, speed,
                        target="xhat >= 5x faster", passed=speed >= 5.0,
                        max_diff=max(diffs.values()), diff_what="xf, Pf of series 0, loglik rel",
                        note=(f"xhat {speed:.2f}x faster; compile "
                              f"{float(out['compile_seconds']):.2f} s (not timed); jax's own "
                              f"threads on {int(out['cpus'])} CPUs; its psd_solve adds 1e-9 to "
                              "the innovation covariance's diagonal; "
                              f"{out['versions']}; "
                              + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()))))
    return rows


# ------------------------------------------------------------------ 3. one long converged series
def single_case(cfg: dict) -> list[Row]:
    N = cfg["single_N"]
    case = f"single 4x2 series, N={sci(N)}, once converged"
    model, x0, P0 = random_model()
    rng = np.random.default_rng(41)
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, x0, seed=42).y
    tg = timed_group({"all": lambda: xhat.kalman_filter(model, y, u, x0=x0, P0=P0),
                      "means": lambda: xhat.kalman_filter(model, y, u, x0=x0, P0=P0,
                                                          store="means")},
                     cfg["scale_reps"], warmup=2)
    t_a, res, _ = tg["all"]
    t_m, res_m, _ = tg["means"]
    per_a, per_m = t_a / N, t_m / N
    return [Row(case, "xhat.kalman_filter (store='all')", N, "step", t_a, per_a, 1.0,
                target="<= 30 ns/step", passed=per_a <= 30e-9,
                note=f"{per_a * 1e9:.1f} ns/step; the covariance converges within ~40 steps"),
            Row(case, "xhat.kalman_filter (store='means')", N, "step", t_m, per_m,
                t_m / t_a, target="<= 30 ns/step", passed=per_m <= 30e-9,
                max_diff=rel_diff(res_m.predicted_means, res.predicted_means),
                diff_what="xp vs store='all'", note=f"{per_m * 1e9:.1f} ns/step")]


def varying_case(cfg: dict) -> list[Row]:
    """A time-varying 4x2 model (A per step) against the same constant model run without the
    convergence shortcut (a gap at the last sample keeps the covariance recursion going to the
    end): every estimator, side by side, the issue's 2x cost target on each."""
    N = cfg["varying_N"]
    case = f"time-varying 4x2+input, N={sci(N)}"
    model, x0, P0 = random_model()
    rng = np.random.default_rng(43)
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(model, u, x0, seed=44).y
    y[-1, 0] = np.nan
    wobble = 1.0 + 0.01 * np.sin(np.arange(N) / 50.0)
    varying = xhat.LinearModel(model.A[None] * wobble[:, None, None], model.B, model.C,
                               Q=model.Q, R=model.R)
    estimators = (
        ("kalman_filter", lambda m: xhat.kalman_filter(m, y, u, x0=x0, P0=P0)),
        ("kalman_filter(method='square_root')",
         lambda m: xhat.kalman_filter(m, y, u, x0=x0, P0=P0, method="square_root")),
        ("rts_smoother", lambda m: xhat.rts_smoother(m, y, u, x0=x0, P0=P0)),
        ("batch_estimate", lambda m: xhat.batch_estimate(m, y, u, x0=x0, P0=P0)),
    )
    rows: list[Row] = []
    for name, run in estimators:
        tg = timed_group({"constant": lambda run=run: run(model),
                          "varying": lambda run=run: run(varying)}, cfg["scale_reps"])
        t_c, t_v = tg["constant"][0], tg["varying"][0]
        ratio = t_v / t_c
        rows.append(Row(case, f"xhat.{name}, constant model, no shortcut", N, "step", t_c,
                        t_c / N, 1.0, note="the same model with A fixed; a gap at the last "
                        "sample"))
        rows.append(Row(case, f"xhat.{name}, A per step", N, "step", t_v, t_v / N, ratio,
                        target="<= 2x the constant model", passed=ratio <= 2.0,
                        note=f"{ratio:.2f}x the constant model"))
    return rows


def singular_case(cfg: dict) -> list[Row]:
    """Process noise through one input (Q of rank 1) and a known initial state (P0 = 0), the
    usual singular model, against the same model with a definite Q and prior: the smoother and
    full information, side by side (no target: the issue asks for no Python per step, which
    these times show)."""
    N = cfg["singular_N"]
    case = f"singular noise 4x2+input, N={sci(N)}"
    model, x0, P0 = random_model()
    rng = np.random.default_rng(45)
    g = rng.standard_normal((4, 1))
    singular = xhat.LinearModel(model.A, model.B, model.C, Q=g @ g.T, R=model.R)
    u = rng.standard_normal((N, 1))
    y = xhat.simulate(singular, u, x0, seed=46).y
    rows: list[Row] = []
    for name, run in (("rts_smoother", xhat.rts_smoother),
                      ("batch_estimate", xhat.batch_estimate)):
        tg = timed_group({"definite": lambda run=run: run(model, y, u, x0=x0, P0=P0),
                          "singular": lambda run=run: run(singular, y, u, x0=x0,
                                                          P0=np.zeros((4, 4)))},
                         cfg["scale_reps"])
        t_d, t_s = tg["definite"][0], tg["singular"][0]
        rows.append(Row(case, f"xhat.{name}, Q and P0 definite", N, "step", t_d, t_d / N, 1.0))
        rows.append(Row(case, f"xhat.{name}, Q of rank 1 and P0 = 0", N, "step", t_s, t_s / N,
                        t_s / t_d, note=f"{t_s / t_d:.2f}x the definite model"))
    return rows


# ------------------------------------------------------------------ 4. MHE at longer horizons
BOX_QUANTILE = 0.99


def box_for(x_true: np.ndarray) -> xhat.Constraints:
    """A box on x that the estimates touch some of the time (a window holds Nw + 1 states, so
    a looser bound than the states' own spread): a high percentile of |x| per component."""
    b = np.quantile(np.abs(x_true), BOX_QUANTILE, axis=0)
    return xhat.Constraints(x_min=-b, x_max=b)


def xhat_mhe_times(model, horizon, x0, P0, cons, Y, U, warm, n_upd):
    """Per-update wall times of ``n_upd`` updates after ``warm`` untimed ones, the estimates
    (warm + n_upd + 1, n) and whether a constraint was active in each timed update."""
    mhe = xhat.MovingHorizonEstimator(model, horizon, x0=x0, P0=P0, constraints=cons)
    T = warm + n_upd
    est = np.empty((T + 1, model.n))
    est[0] = x0
    per = np.empty(n_upd)
    active = np.zeros(n_upd, dtype=bool)
    clock = time.perf_counter_ns
    ys, us = list(Y[:T]), list(U[:T])
    for k in range(T):
        t0 = clock()
        est[k + 1] = mhe.update(ys[k], us[k])
        dt = clock() - t0
        if k >= warm:
            per[k - warm] = dt * 1e-9
            active[k - warm] = mhe.last_active
    return per, est, active


class _Stream:
    """A peer's own estimates, seeded with xhat's warm-up history (as in bench_mhe)."""

    def __init__(self, n: int, T: int, history: np.ndarray, horizon: int, Y, U) -> None:
        self.est = np.full((T + 1, n), np.nan)
        self.est[:len(history)] = history
        self.horizon, self.Y, self.U = horizon, Y, U

    def window(self, t: int):
        s = t - self.horizon + 1
        return self.est[s], self.Y[s:t + 1], self.U[s:t + 1]


def cvxpy_box_peer(cp, model, Parr, horizon, lo, hi, stream):
    n, m, p = model.n, model.m, model.p
    X = cp.Variable((horizon + 1, n))
    xbar, yw, uw = cp.Parameter(n), cp.Parameter((horizon, p)), cp.Parameter((horizon, m))
    Wa, Wq, Wr = (np.linalg.cholesky(np.linalg.inv(M)).T for M in (Parr, model.Q, model.R))
    cost = (cp.sum_squares(Wa @ (X[0] - xbar))
            + cp.sum_squares((X[1:] - X[:-1] @ model.A.T - uw @ model.B.T) @ Wq.T)
            + cp.sum_squares((yw - X[:-1] @ model.C.T - uw @ model.D.T) @ Wr.T))
    prob = cp.Problem(cp.Minimize(cost), [X >= lo[None], X <= hi[None]])
    assert prob.is_dpp()

    def step(t):
        xbar.value, yw.value, uw.value = stream.window(t)
        prob.solve(solver="OSQP", warm_start=True, eps_abs=1e-9, eps_rel=1e-9, max_iter=20000)
        return X.value[-1].copy()

    return step


def osqp_box_peer(osqp, model, Parr, horizon, lo, hi, stream):
    qp = WindowQP(model, horizon, Parr)
    n, K = qp.n, qp.K
    P = sp.triu(sp.csc_matrix(2.0 * qp.H), format="csc")
    solver = osqp.OSQP()
    solver.setup(P, np.zeros(K * n), sp.identity(K * n, format="csc"), np.tile(lo, K),
                 np.tile(hi, K), verbose=False, eps_abs=1e-9, eps_rel=1e-9, polishing=True,
                 warm_starting=True, max_iter=20000)

    def step(t):
        xb, Yw, Uw = stream.window(t)
        solver.update(q=-2.0 * qp.rhs(xb, Yw, Uw))
        x = solver.solve().x
        # warm start of the next window: shift by one state, predict the new last one
        solver.warm_start(x=np.concatenate([x[n:], model.A @ x[-n:] + model.B @ Uw[-1]]))
        return x[-n:].copy()

    return step


def mhe_case(cfg: dict) -> list[Row]:
    """n = 4, p = 2, box on x: median and p99 per update at horizons 10, 30, 60."""
    model, x0, P0 = random_model()
    n_upd = cfg["mhe_scale_updates"]
    rows: list[Row] = []
    for horizon in cfg["mhe_scale_horizons"]:
        warm = 2 * horizon + 60
        T = warm + n_upd
        rng = np.random.default_rng(51)
        U = rng.standard_normal((T + 10, 1))
        data = xhat.simulate(model, U, x0, seed=52)
        Y = np.ascontiguousarray(data.y)
        cons = box_for(data.x)
        case = f"MHE n=4 p=2, Nw={horizon}"
        limit = {30: 50e-6, 60: 100e-6}.get(horizon)
        ref = None
        for label, c in (("box on x", cons), ("unconstrained", None)):
            per, est, active = xhat_mhe_times(model, horizon, x0, P0, c, Y, U, warm, n_upd)
            med, p99 = float(np.median(per)), float(np.quantile(per, 0.99))
            boxed = c is not None
            tgt = "p99 <= 3x median"
            ok = p99 <= 3.0 * med
            if boxed and limit is not None:
                # a box that is rarely active would let the unconstrained path set the median
                tgt = f"median <= {limit * 1e6:.0f} us (all and active updates), " + tgt
                ok = ok and med <= limit and (not active.any()
                                              or float(np.median(per[active])) <= limit)
            if ref is None:
                ref = (med, est, per.sum())
            note = (f"median {med * 1e6:.1f} us, p99 {p99 * 1e6:.1f} us "
                    f"({p99 / med:.1f}x median), max {per.max() * 1e6:.0f} us; "
                    f"{warm} untimed updates first")
            if boxed:
                split = "; ".join(f"median {np.median(per[sel]) * 1e6:.1f} us on {what}"
                                  for what, sel in (("active", active), ("inactive", ~active))
                                  if sel.any())
                note += (f"; a constraint active on {int(active.sum())}/{n_upd} timed "
                         f"updates ({split}); box |x_i| <= {100 * BOX_QUANTILE:g}th "
                         f"percentile of the simulated |x_i|")
            rows.append(Row(case, f"xhat MovingHorizonEstimator.update, {label}", n_upd,
                            "update", float(per.sum()), med, med / ref[0], target=tgt,
                            passed=ok, note=note))
            if boxed and horizon == cfg["mhe_scale_peer_horizon"]:
                rows += mhe_peers(cfg, case, model, cons, horizon, Y, U, est, warm, med)
    return rows


def mhe_peers(cfg, case, model, cons, horizon, Y, U, est, warm, t_x) -> list[Row]:
    rows = []
    Parr = xhat.steady_state(model).P
    lo, hi = np.asarray(cons.x_min, float), np.asarray(cons.x_max, float)
    cp, why_cp = optional_import("cvxpy")
    osqp, why_osqp = optional_import("osqp")
    T = len(est) - 1
    peers = (("cvxpy DPP + OSQP (warm start), same windows", cp, why_cp, cfg["mhe_scale_cvxpy"],
              lambda s: cvxpy_box_peer(cp, model, Parr, horizon, lo, hi, s)),
             ("OSQP direct (update q, warm start), same windows", osqp, why_osqp,
              cfg["mhe_scale_osqp"], lambda s: osqp_box_peer(osqp, model, Parr, horizon, lo,
                                                             hi, s)))
    for label, mod, why, n_steps, make in peers:
        if mod is None:
            rows.append(unavailable(case, label, why))
            continue
        try:
            stream = _Stream(model.n, T, est[:warm + 1], horizon, Y, U)
            step = make(stream)
            n_warm = 5
            n_steps = min(n_steps, T - warm - n_warm)
            per = np.empty(n_steps)
            with quiet_c_stdout():
                for t in range(warm, warm + n_warm):
                    stream.est[t + 1] = step(t)
                for i, t in enumerate(range(warm + n_warm, warm + n_warm + n_steps)):
                    t0 = time.perf_counter_ns()
                    stream.est[t + 1] = step(t)
                    per[i] = (time.perf_counter_ns() - t0) * 1e-9
            lo_t, hi_t = warm + n_warm + 1, warm + n_warm + n_steps + 1
            med, p99 = float(np.median(per)), float(np.quantile(per, 0.99))
            rows.append(Row(case, label, n_steps, "update", float(per.sum()), med, med / t_x,
                            max_diff=abs_diff(stream.est[lo_t:hi_t], est[lo_t:hi_t]),
                            diff_what="abs vs xhat estimates",
                            note=(f"median {med * 1e6:.1f} us, p99 {p99 * 1e6:.1f} us; arrival "
                                  f"weight P_ss, seeded with xhat's first {warm} estimates, "
                                  f"then its own; {n_warm} untimed")))
        except Exception as exc:
            rows.append(failed_row(case, label, exc))
    return rows


# ------------------------------------------------------------------ 5, 6. fresh processes
def _child(args: list[str], **env: str) -> tuple[float, dict | None, str]:
    """Run bench_scale_child.py (or a command) in a fresh process: wall time, its JSON, error."""
    cmd = args if args[0] != "child" else [sys.executable, str(HERE / "bench_scale_child.py"),
                                           *args[1:]]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, **env),
                          check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return wall, None, (proc.stderr.strip().splitlines() or ["?"])[-1][:200]
    lines = proc.stdout.strip().splitlines()
    info = json.loads(lines[-1]) if lines and lines[-1].startswith("{") else None
    return wall, info, ""


def cold_case(cfg: dict) -> list[Row]:
    case = "cold start (fresh process, empty numba cache)"
    rows = []
    xhat_cli = Path(sys.executable).with_name("xhat")
    with tempfile.TemporaryDirectory(prefix="xhat-bench-cold-") as tmp:
        wall, info, err = _child(["child", "first_call"], NUMBA_CACHE_DIR=str(Path(tmp) / "a"))
        if err or info is None:
            rows.append(Row(case, "first kalman_filter call", 1, "call", status="error",
                            target="<= 2 s", note=err or "no output"))
        else:
            t = info["first_call"]
            rows.append(Row(case, "first kalman_filter call", 1, "call", t, t, None,
                            target="<= 2 s", passed=t <= 2.0,
                            note=(f"inside the child: the call alone; the whole process "
                                  f"(interpreter, import xhat {info['import']:.2f} s, call) "
                                  f"{wall:.2f} s; a second call {info['second_call'] * 1e3:.2f}"
                                  f" ms")))
        lab = [str(xhat_cli), "lab", "--no-plots", "--out", str(Path(tmp) / "lab")]
        wall, _, err = _child(lab, NUMBA_CACHE_DIR=str(Path(tmp) / "b"))
        rows.append(Row(case, "xhat lab --no-plots, cold", 1, "call", wall, wall, None,
                        target="<= 6 s", passed=(wall <= 6.0) if not err else False,
                        status="error" if err else "ok",
                        note=err or "wall time of the process, its own empty cache"))
    return rows


def cores_case(cfg: dict) -> list[Row]:
    S, N = cfg["cores_S"], cfg["cores_N"]
    case = f"all cores, batch 4x2, {S} series x {N} steps"
    rows = []
    runs = {}
    with tempfile.TemporaryDirectory(prefix="xhat-bench-cores-") as tmp:
        for threads in (1, 2):
            dst = str(Path(tmp) / f"xp{threads}.npy")
            _, info, err = _child(["child", "batch", str(S), str(N), str(cfg["cores_reps"]),
                                   dst], XHAT_WORKERS=str(threads))
            if err or info is None:
                rows.append(Row(case, f"xhat.kalman_filter batch, XHAT_WORKERS={threads}",
                                S * N, "series-step", status="error", note=err or "no output"))
                return rows
            runs[threads] = (info, np.load(dst))
    (i1, xp1), (i2, xp2) = runs[1], runs[2]
    steps = S * N
    t1, t2 = i1["seconds"], i2["seconds"]
    speed = t1 / t2
    rows.append(Row(case, "xhat.kalman_filter batch, XHAT_WORKERS=1", steps, "series-step",
                    t1, t1 / steps, 1.0, note=f"{steps / t1:.3g} series-steps/s (child process)"))
    rows.append(Row(case, "xhat.kalman_filter batch, XHAT_WORKERS=2", steps, "series-step",
                    t2, t2 / steps, t2 / t1, target=">= 1.7x faster on 2 threads",
                    passed=speed >= 1.7, max_diff=abs_diff(xp2, xp1),
                    diff_what="xp abs vs 1 thread",
                    note=(f"{speed:.2f}x the 1-thread speed; threads seen by the child "
                          f"{i2['threads']}; {os.cpu_count()} CPUs, shared with whatever else "
                          "runs")))
    return rows
