"""Full-information estimation (LAB.md section 3), unconstrained, scalar tank."""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg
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
from bench_kalman import P0, X0, tank_data

import xhat


def banded_solve(a: float, b: float, c: float, q: float, r: float, x0: float, p0: float,
                 y: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Normal equations of the lab's cost J for a scalar model, solved by banded Cholesky.

    J = (X0 - x0)^2 / p0 + sum_k (X[k+1] - a X[k] - b u[k])^2 / q + (y[k] - c X[k])^2 / r.
    Hessian / 2: diagonal ``1/p0 + a^2/q + c^2/r`` at k = 0, ``1/q + a^2/q + c^2/r`` inside,
    ``1/q`` at k = N; off-diagonal ``-a/q``.
    """
    N = y.shape[0]
    iq, ir = 1.0 / q, 1.0 / r
    ab = np.empty((2, N + 1))
    ab[0, 0] = 0.0
    ab[0, 1:] = -a * iq
    diag = ab[1]
    diag[:N] = (1.0 + a * a) * iq + c * c * ir
    diag[0] += 1.0 / p0 - iq
    diag[N] = iq
    bu = b * u
    rhs = np.empty(N + 1)
    rhs[:N] = c * ir * y - a * iq * bu
    rhs[N] = 0.0
    rhs[1:] += iq * bu
    rhs[0] += x0 / p0
    return scipy.linalg.solveh_banded(ab, rhs, lower=False, check_finite=False)


def cvxpy_problem(cp, a, b, c, q, r, x0, p0, y, u):
    N = y.shape[0]
    X = cp.Variable(N + 1)
    cost = (cp.sum_squares(X[1:] - a * X[:-1] - b * u) / q
            + cp.sum_squares(y - c * X[:-1]) / r + cp.square(X[0] - x0) / p0)
    return cp.Problem(cp.Minimize(cost)), X


def batch_case(cfg: dict) -> list[Row]:
    N, reps = cfg["N_batch"], cfg["reps"]
    case = f"full information, tank, N={sci(N)}"
    model, y, u = tank_data(max(N, cfg["N_batch_long"]), seed=21)
    yN, uN = y[:N].copy(), u[:N].copy()
    a, b, c = float(model.A[0, 0]), float(model.B[0, 0]), float(model.C[0, 0])
    q, r = float(model.Q[0, 0]), float(model.R[0, 0])
    rows: list[Row] = []
    tg = timed_group({"xhat": lambda: xhat.batch_estimate(model, yN, uN, x0=X0, P0=P0),
                      "banded": lambda: banded_solve(a, b, c, q, r, X0, P0, yN, uN)},
                     cfg["reps_fast"])
    t_x, res, _ = tg["xhat"]
    t_b, xb, _ = tg["banded"]
    kf = xhat.kalman_filter(model, yN, uN, x0=X0, P0=P0)
    rows.append(Row(case, "xhat.batch_estimate", N, "call", t_x, t_x, 1.0,
                    max_diff=abs(float(res.means[-1, 0] - kf.predicted_means[-1, 0])),
                    diff_what="last state vs KF prediction (abs)",
                    note="means, residuals, cost and smoothed covariances"))
    d = rel_diff(res.means[:, 0], xb)
    rows.append(Row(case, "scipy.linalg.solveh_banded (build + solve)", N, "call", t_b, t_b,
                    t_b / t_x, target="xhat <= 2x banded; agree <= 1e-9",
                    passed=t_x <= 2.0 * t_b and d <= 1e-9, max_diff=d, diff_what="means rel",
                    note=f"xhat = {t_x / t_b:.2f}x banded (banded gives means only)"))
    cp, why = optional_import("cvxpy")
    if cp is None:
        rows.append(unavailable(case, "cvxpy + Clarabel", why, ">= 200x slower"))
    else:
        for label, build in (
            ("cvxpy + Clarabel, own vectorized problem (build + solve)",
             lambda: cvxpy_problem(cp, a, b, c, q, r, X0, P0, yN, uN)),
            ("cvxpy + Clarabel, xhat.batch_problem (build + solve)",
             lambda: xhat.batch_problem(model, yN, uN, x0=X0, P0=P0)),
        ):
            def solve(build=build):
                prob, X = build()
                prob.solve(solver="CLARABEL")
                return np.asarray(X.value).reshape(-1)

            try:
                t_c, xc, _ = timed(solve, cfg["reps_slow"], warmup=1)
                ratio = t_c / t_x
                own = "own" in label
                rows.append(Row(case, label, N, "call", t_c, t_c, ratio,
                                target=">= 200x slower" if own else "",
                                passed=(ratio >= 200) if own else None,
                                max_diff=rel_diff(xc, res.means[:, 0]), diff_what="means rel",
                                note="solver tolerance" if own else "for information"))
            except Exception as exc:
                rows.append(failed_row(case, label, exc))
    pk, why = optional_import("pykalman")
    Ns = min(N, cfg["N_pykalman_smooth"])
    if pk is None:
        rows.append(unavailable(case, "pykalman KalmanFilter.smooth (RTS)", why))
    else:
        try:
            kf_pk = pk.KalmanFilter(
                transition_matrices=model.A, observation_matrices=model.C,
                transition_covariance=model.Q, observation_covariance=model.R,
                transition_offsets=u[:Ns, None] @ model.B.T, observation_offsets=np.zeros(1),
                initial_state_mean=np.array([X0]), initial_state_covariance=np.array([[P0]]))
            t_s, (m_s, _), _ = timed(lambda: kf_pk.smooth(y[:Ns, None]), cfg["reps_slow"],
                                     warmup=0)
            ref = xhat.batch_estimate(model, y[:Ns], u[:Ns], x0=X0, P0=P0)
            rows.append(Row(case, "pykalman KalmanFilter.smooth (RTS)", Ns, "step", t_s,
                            t_s / Ns, (t_s / Ns) / (t_x / N),
                            max_diff=rel_diff(m_s[:, 0], ref.means[:Ns, 0]),
                            diff_what="means rel vs xhat on the same prefix",
                            note="the unconstrained full-information estimate is the RTS "
                                 "smoother; compared per step"))
        except Exception as exc:
            rows.append(failed_row(case, "pykalman KalmanFilter.smooth (RTS)", exc))
    rows.append(Row(case, "filterpy KalmanFilter.rts_smoother", status="cannot",
                    note="its backward pass predicts F x without B u, so it smooths a "
                         "different model whenever u != 0 (the tank has u = 1)"))
    NL = cfg["N_batch_long"]
    t0 = time.perf_counter()
    xhat.batch_estimate(model, y[:NL], u[:NL], x0=X0, P0=P0)
    t_first = time.perf_counter() - t0
    t_l, res_l, _ = timed(lambda: xhat.batch_estimate(model, y[:NL], u[:NL], x0=X0, P0=P0),
                          max(1, reps // 2), warmup=0)
    xb_l = banded_solve(a, b, c, q, r, X0, P0, y[:NL], u[:NL])
    t_bl, _, _ = timed(lambda: banded_solve(a, b, c, q, r, X0, P0, y[:NL], u[:NL]),
                       max(1, reps // 2))
    rows.append(Row(f"full information, tank, N={sci(NL)}", "xhat.batch_estimate", NL, "call",
                    t_l, t_l, None, target="< 1 s", passed=t_l < 1.0,
                    max_diff=rel_diff(res_l.means[:, 0], xb_l), diff_what="means rel vs banded",
                    note=f"first call at this size {t_first:.3f} s (fresh memory); banded "
                         f"solve {t_bl:.3f} s (xhat {t_l / t_bl:.2f}x)"))
    return rows
