"""Kalman filter cases: the scalar tank against C, and a 4-state model against the peers."""

from __future__ import annotations

import numpy as np
from bench_common import (
    Row,
    failed_row,
    optional_import,
    rel_diff,
    sci,
    timed,
    timed_group,
    unavailable,
)
from bench_cref import CReference
from bench_filters import filterpy_loop, numba_full_recursion, numpy_loop, pykalman_filter

import xhat
from xhat.kalman import covariance_sequence  # internal: the convergence step K

X0, P0 = 10.0, 0.2


def convergence_step(model: xhat.LinearModel, P0: np.ndarray, N: int) -> int:
    """The step at which xhat's data-independent covariance recursion stopped (internal)."""
    return covariance_sequence(model, np.atleast_2d(P0), np.ones((0, model.p), bool), N).K


def invariance_note(K: int, N: int, Pp_full: np.ndarray) -> str:
    """Where xhat stopped its covariance recursion, and where the plain one settles."""
    last = Pp_full[-1]
    scale = float(np.max(np.abs(last)))
    change = np.max(np.abs(Pp_full - last), axis=(1, 2))
    moving = np.flatnonzero(change > 8 * np.finfo(float).eps * scale)
    settle = int(moving[-1]) + 1 if moving.size else 0
    return (f"xhat's covariance recursion (internal covariance_sequence) stopped at step "
            f"K={K} of N={sci(N)}; the plain recursion is within 8 ulp of its final P from "
            f"step {settle} on; explicit loops in @njit, no shortcut")


def tank_data(N: int, seed: int = 11) -> tuple[xhat.LinearModel, np.ndarray, np.ndarray]:
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(N), X0, seed=seed)
    return model, np.ascontiguousarray(data.y[:, 0]), np.ascontiguousarray(data.u[:, 0])


def scalar_case(cfg: dict, cref: CReference | None, c_error: str) -> list[Row]:
    """Scalar tank, N = 10^6 (x0 = 10, P0 = 0.2, u = 1)."""
    N, Npeer, Npyk, reps = cfg["N_scalar"], cfg["N_filterpy"], cfg["N_pykalman"], cfg["reps"]
    case = f"tank KF, N={sci(N)}"
    model, y, u = tank_data(N)
    a, b, c, d = (float(model.A[0, 0]), float(model.B[0, 0]), float(model.C[0, 0]),
                  float(model.D[0, 0]))
    q, r = float(model.Q[0, 0]), float(model.R[0, 0])
    rows: list[Row] = []

    L_ss = float(xhat.steady_state(model).L[0, 0])
    est_sys = xhat.kalman(model)
    fns = {
        "kf": lambda: xhat.kalman_filter(model, y, u, x0=X0, P0=P0),
        "kf_means": lambda: xhat.kalman_filter(model, y, u, x0=X0, P0=P0, store="means"),
        "steady": lambda: xhat.steady_state_filter(model, y, u, x0=X0),
        "estimator": lambda: xhat.kalman(model).simulate(u, y, X0),
        "simulate": lambda: est_sys.simulate(u, y, X0),
    }
    if cref is not None:
        fns["c_kf"] = lambda: cref.kf(a, b, c, d, q, r, X0, P0, y, u)
        fns["c_ss"] = lambda: cref.steady(a, b, c, d, L_ss, X0, y, u)
    tg = timed_group(fns, cfg["reps_fast"])
    t_kf, res, _ = tg["kf"]
    t_means, res_m, _ = tg["kf_means"]
    t_ss, res_ss, _ = tg["steady"]
    t_est, out_est, _ = tg["estimator"]
    t_sim = tg["simulate"][0]
    K = convergence_step(model, np.array([[P0]]), N)
    rows.append(Row(case, "xhat.kalman_filter (store='all')", N, "step", t_kf, t_kf / N, 1.0,
                    note=f"full result: xp, P, xf, Pf, L, innovations, S, loglik; covariance "
                         f"recursion stopped at step K={K}"))
    rows.append(Row(case, "xhat.kalman_filter (store='means')", N, "step", t_means,
                    t_means / N, t_means / t_kf,
                    max_diff=rel_diff(res_m.predicted_means, res.predicted_means),
                    diff_what="xp vs store='all'", note="means and loglik only"))
    if cref is None:
        rows.append(unavailable(case, "C loop (time-varying)", c_error,
                                "xhat KF <= 3x C"))
        t_c = None
    else:
        t_c, (xp_c, pp_c), _ = tg["c_kf"]
        t_cs, xs_c, _ = tg["c_ss"]
        dx = rel_diff(res.predicted_means[:, 0], xp_c)
        dp = rel_diff(res.predicted_covariances[:, 0, 0], pp_c)
        rows.append(Row(case, f"C loop, time-varying ({cref.command})", N, "step", t_c,
                        t_c / N, t_c / t_kf, target="xhat KF <= 3x C",
                        passed=t_kf <= 3.0 * t_c, max_diff=max(dx, dp),
                        diff_what="xp, P rel", note=f"stores x(k|k-1) and P[k] (outputs "
                                                    f"allocated per call, as xhat does); "
                                                    f"xhat KF = {t_kf / t_c:.2f}x C"))
    for tool, t, xs in (("xhat.steady_state_filter", t_ss, res_ss.predicted_means[:, 0]),
                        ("xhat.kalman(model).simulate", t_est, out_est[:, 1])):
        row = Row(case, tool, N, "step", t, t / N, t / t_kf, target="<= 1x C TV loop")
        if cref is not None:
            row.passed = t <= t_c
            n_cmp = min(len(xs), len(xs_c))
            row.max_diff = rel_diff(xs[:n_cmp], xs_c[:n_cmp])
            row.diff_what = "xp vs C steady loop"
            row.note = f"{t / t_c:.2f}x C TV loop, {t / t_cs:.2f}x C steady loop"
        if tool.startswith("xhat.kalman("):
            row.note += (f"; incl. DARE + system build; .simulate alone {t_sim * 1e3:.2f} ms "
                         f"({t_sim / N * 1e9:.1f} ns/step)")
        else:
            row.note += "; also computes x(k|k), innovations, loglik"
        rows.append(row)
    if cref is not None:
        rows.append(Row(case, "C loop, steady-state gain", N, "step", t_cs, t_cs / N,
                        t_cs / t_kf, note="for information"))

    # numba plain recursion (identity of the convergence shortcut)
    A, B, C, Q, R = model.A, model.B, model.C, model.Q, model.R
    y2, u2 = y.reshape(-1, 1), u.reshape(-1, 1)
    x0v, P0m = np.array([X0]), np.array([[P0]])
    t_nb, (xp_n, Pp_n, xf_n, Pf_n), _ = timed(
        lambda: numba_full_recursion(A, B, C, Q, R, y2, u2, x0v, P0m), max(1, reps // 2))
    d_nb = max(rel_diff(res.predicted_means, xp_n), rel_diff(res.predicted_covariances, Pp_n),
               rel_diff(res.filtered_means, xf_n), rel_diff(res.filtered_covariances, Pf_n))
    rows.append(Row(case, "numba plain recursion, every step (time invariance)", N, "step",
                    t_nb, t_nb / N, t_nb / t_kf, target="identical <= 1e-12",
                    passed=d_nb <= 1e-12, max_diff=d_nb, diff_what="xp, Pp, xf, Pf rel",
                    note=invariance_note(K, N, Pp_n)))

    # per-step Python loops on a shorter record
    fp, why = optional_import("filterpy.kalman")
    if fp is None:
        rows.append(unavailable(case, "filterpy KalmanFilter loop", why, ">= 1000x slower"))
    else:
        try:
            t_fp, (xp_f, Pp_f, xf_f, Pf_f), _ = timed(
                lambda: filterpy_loop(fp, A, B, C, Q, R, y2[:Npeer], u2[:Npeer], x0v, P0m),
                cfg["reps_slow"], warmup=0)
            per = t_fp / Npeer
            d = max(rel_diff(xp_f, res.predicted_means[:Npeer + 1]),
                    rel_diff(Pp_f, res.predicted_covariances[:Npeer + 1]),
                    rel_diff(xf_f, res.filtered_means[:Npeer]),
                    rel_diff(Pf_f, res.filtered_covariances[:Npeer]))
            sp_kf, sp_ss = per / (t_kf / N), per / (t_ss / N)
            rows.append(Row(case, "filterpy KalmanFilter loop", Npeer, "step", t_fp, per,
                            sp_kf, target=">= 1000x slower (KF and steady)",
                            passed=sp_kf >= 1000 and sp_ss >= 1000, max_diff=d,
                            diff_what="xp, Pp, xf, Pf rel",
                            note=f"update+predict per step; {sp_kf:.0f}x xhat KF, "
                                 f"{sp_ss:.0f}x xhat steady"))
        except Exception as exc:
            rows.append(failed_row(case, "filterpy KalmanFilter loop", exc))

    t_np, (xp_p, Pp_p, _, _), _ = timed(
        lambda: numpy_loop(A, B, C, Q, R, y2[:Npeer], u2[:Npeer], x0v, P0m),
        cfg["reps_slow"], warmup=0)
    rows.append(Row(case, "numpy per-step Python loop", Npeer, "step", t_np, t_np / Npeer,
                    (t_np / Npeer) / (t_kf / N),
                    max_diff=max(rel_diff(xp_p, res.predicted_means[:Npeer + 1]),
                                 rel_diff(Pp_p, res.predicted_covariances[:Npeer + 1])),
                    diff_what="xp, Pp rel"))

    pk, why = optional_import("pykalman")
    if pk is None:
        rows.append(unavailable(case, "pykalman KalmanFilter.filter", why))
    else:
        try:
            t_pk, (m_pk, P_pk), _ = timed(
                lambda: pykalman_filter(pk, A, B, C, Q, R, y2[:Npyk], u2[:Npyk], x0v, P0m),
                cfg["reps_slow"], warmup=0)
            d = max(rel_diff(m_pk, res.filtered_means[:Npyk]),
                    rel_diff(P_pk, res.filtered_covariances[:Npyk]))
            rows.append(Row(case, "pykalman KalmanFilter.filter", Npyk, "step", t_pk,
                            t_pk / Npyk, (t_pk / Npyk) / (t_kf / N), max_diff=d,
                            diff_what="xf, Pf rel"))
        except Exception as exc:
            rows.append(failed_row(case, "pykalman KalmanFilter.filter", exc))
    return rows


def random_model(seed: int = 2024) -> tuple[xhat.LinearModel, np.ndarray, np.ndarray]:
    """A fixed stable 4-state, 2-output, 1-input model (spectral radius 0.95), Q and R SPD."""
    rng = np.random.default_rng(seed)
    n, p, m = 4, 2, 1
    A = rng.standard_normal((n, n))
    A *= 0.95 / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((p, n))
    G = rng.standard_normal((n, n))
    Q = 0.1 * (G @ G.T) + 0.05 * np.eye(n)
    H = rng.standard_normal((p, p))
    R = 0.2 * (H @ H.T) + 0.1 * np.eye(p)
    model = xhat.LinearModel(A, B, C, Q=Q, R=R)
    x0 = rng.standard_normal(n)
    P0m = np.eye(n)
    return model, x0, P0m


def multi_case(cfg: dict) -> list[Row]:
    """4 states, 2 outputs, N = 10^5: speed and identity against filterpy and pykalman."""
    N, Npeer, Npyk, reps = cfg["N_multi"], cfg["N_multi_filterpy"], cfg["N_multi_pykalman"], \
        cfg["reps"]
    case = f"4x2 KF, N={sci(N)}"
    model, x0, P0m = random_model()
    rng = np.random.default_rng(7)
    u = rng.standard_normal((N, 1))
    data = xhat.simulate(model, u, x0, seed=8)
    y = data.y
    A, B, C, Q, R = model.A, model.B, model.C, model.Q, model.R
    rows: list[Row] = []
    t_kf, res, _ = timed(lambda: xhat.kalman_filter(model, y, u, x0=x0, P0=P0m), reps)
    K = convergence_step(model, P0m, N)
    rows.append(Row(case, "xhat.kalman_filter (store='all')", N, "step", t_kf, t_kf / N, 1.0,
                    note=f"covariance recursion stopped at step K={K}"))

    t_nb, (xp_n, Pp_n, xf_n, Pf_n), _ = timed(
        lambda: numba_full_recursion(A, B, C, Q, R, y, u, x0, P0m), max(1, reps // 2))
    d_nb = max(rel_diff(res.predicted_means, xp_n), rel_diff(res.predicted_covariances, Pp_n),
               rel_diff(res.filtered_means, xf_n), rel_diff(res.filtered_covariances, Pf_n))
    rows.append(Row(case, "numba plain recursion, every step (time invariance)", N, "step",
                    t_nb, t_nb / N, t_nb / t_kf, target="identical <= 1e-12",
                    passed=d_nb <= 1e-12, max_diff=d_nb, diff_what="xp, Pp, xf, Pf rel",
                    note=invariance_note(K, N, Pp_n)))

    fp, why = optional_import("filterpy.kalman")
    if fp is None:
        rows.append(unavailable(case, "filterpy KalmanFilter loop", why,
                                ">= 50x slower, diff <= 1e-12"))
    else:
        try:
            t_fp, (xp_f, Pp_f, xf_f, Pf_f), _ = timed(
                lambda: filterpy_loop(fp, A, B, C, Q, R, y[:Npeer], u[:Npeer], x0, P0m),
                cfg["reps_slow"], warmup=0)
            diffs = {"xp": rel_diff(xp_f, res.predicted_means[:Npeer + 1]),
                     "Pp": rel_diff(Pp_f, res.predicted_covariances[:Npeer + 1]),
                     "xf": rel_diff(xf_f, res.filtered_means[:Npeer]),
                     "Pf": rel_diff(Pf_f, res.filtered_covariances[:Npeer])}
            d = max(diffs.values())
            ratio = (t_fp / Npeer) / (t_kf / N)
            rows.append(Row(case, "filterpy KalmanFilter loop", Npeer, "step", t_fp,
                            t_fp / Npeer, ratio, target=">= 50x slower, diff <= 1e-12",
                            passed=ratio >= 50 and d <= 1e-12, max_diff=d,
                            diff_what="xp, Pp, xf, Pf rel",
                            note=", ".join(f"{k} {v:.1e}" for k, v in diffs.items())))
        except Exception as exc:
            rows.append(failed_row(case, "filterpy KalmanFilter loop", exc))

    pk, why = optional_import("pykalman")
    if pk is None:
        rows.append(unavailable(case, "pykalman KalmanFilter.filter", why,
                                ">= 200x slower, diff <= 1e-12"))
    else:
        try:
            t_pk, (m_pk, P_pk), _ = timed(
                lambda: pykalman_filter(pk, A, B, C, Q, R, y[:Npyk], u[:Npyk], x0, P0m),
                cfg["reps_slow"], warmup=0)
            diffs = {"xf": rel_diff(m_pk, res.filtered_means[:Npyk]),
                     "Pf": rel_diff(P_pk, res.filtered_covariances[:Npyk])}
            d = max(diffs.values())
            ratio = (t_pk / Npyk) / (t_kf / N)
            rows.append(Row(case, "pykalman KalmanFilter.filter", Npyk, "step", t_pk,
                            t_pk / Npyk, ratio, target=">= 200x slower, diff <= 1e-12",
                            passed=ratio >= 200 and d <= 1e-12, max_diff=d,
                            diff_what="xf, Pf rel",
                            note=", ".join(f"{k} {v:.1e}" for k, v in diffs.items())))
        except Exception as exc:
            rows.append(failed_row(case, "pykalman KalmanFilter.filter", exc))

    t_np, (xp_p, Pp_p, _, _), _ = timed(
        lambda: numpy_loop(A, B, C, Q, R, y[:Npeer], u[:Npeer], x0, P0m), cfg["reps_slow"],
        warmup=0)
    rows.append(Row(case, "numpy per-step Python loop", Npeer, "step", t_np, t_np / Npeer,
                    (t_np / Npeer) / (t_kf / N),
                    max_diff=max(rel_diff(xp_p, res.predicted_means[:Npeer + 1]),
                                 rel_diff(Pp_p, res.predicted_covariances[:Npeer + 1])),
                    diff_what="xp, Pp rel"))
    return rows


def many_series_case(cfg: dict) -> list[Row]:
    """``y`` (S, N, 1) with a shared ``u`` (N, 1): throughput in series-steps per second."""
    S, N, reps = cfg["S_many"], cfg["N_many"], cfg["reps"]
    case = f"many series, y ({S}, {N}, 1)"
    model = xhat.tank()
    rng = np.random.default_rng(3)
    y = 2.0 + 0.4 * rng.standard_normal((S, N, 1))
    u = np.ones((N, 1))
    steps = S * N
    rows: list[Row] = []
    # two untimed runs: the first touches of fresh output memory are slow on some VMs
    reps = max(reps, 5)
    t_all, res, _ = timed(lambda: xhat.kalman_filter(model, y, u, x0=X0, P0=P0), reps, warmup=2)
    picks = [0, 1, S // 2, S - 1]
    diff = 0.0
    for i in picks:
        one = xhat.kalman_filter(model, y[i], u, x0=X0, P0=P0)
        diff = max(diff, float(np.max(np.abs(one.predicted_means - res.predicted_means[i]))),
                   float(np.max(np.abs(one.filtered_means - res.filtered_means[i]))),
                   abs(one.log_likelihood - float(res.log_likelihood[i])))
    thr = steps / t_all
    rows.append(Row(case, "xhat.kalman_filter batch (store='all')", steps, "series-step",
                    t_all, t_all / steps, 1.0, target=">= 5e7 series-steps/s",
                    passed=thr >= 5e7, max_diff=diff,
                    diff_what=f"abs vs separate calls, series {picks}",
                    note=f"{thr:.3g} series-steps/s, single thread (numba kernels are serial)"))
    t_m, _, _ = timed(lambda: xhat.kalman_filter(model, y, u, x0=X0, P0=P0, store="means"), reps,
                      warmup=2)
    rows.append(Row(case, "xhat.kalman_filter batch (store='means')", steps, "series-step",
                    t_m, t_m / steps, t_m / t_all, note=f"{steps / t_m:.3g} series-steps/s"))
    n_loop = min(S, cfg["S_loop"])

    def loop():
        for i in range(n_loop):
            xhat.kalman_filter(model, y[i], u, x0=X0, P0=P0)

    t_l, _, _ = timed(loop, max(1, reps // 2))
    rows.append(Row(case, f"loop of separate kalman_filter calls ({n_loop} series)",
                    n_loop * N, "series-step", t_l, t_l / (n_loop * N),
                    (t_l / (n_loop * N)) / (t_all / steps),
                    note=f"{n_loop * N / t_l:.3g} series-steps/s; "
                         f"{t_l / n_loop * 1e6:.0f} us per call"))
    return rows
