"""Moving horizon estimation (LAB.md section 8), horizon 10, on the tank.

Every estimator here streams: at sample t it solves the window of the last Nw samples with the
arrival cost ``|x_w[0] - xbar|^2_{P^-1}``, where ``xbar`` is its *own* earlier estimate of the
window's first state, and returns the window's last state, the estimate of ``x[t+1]``. The
peers start from xhat's estimates after the warm-up and from then on use only their own, with
the converged arrival weight ``P = P_ss`` (the Kalman covariance xhat's default
``arrival="kalman"`` has converged to after the warm-up), so they solve the same problems.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.optimize
import scipy.sparse as sp
from bench_common import Row, abs_diff, failed_row, optional_import, quiet_c_stdout, unavailable

import xhat
from xhat.lab import drain_scenario

NW = 10
WARMUP = 200


class WindowQP:
    """Dense normal equations of one full window (S = 0): ``H X = Mx xbar + My y_w + Mu u_w``.

    ``X = (x_w[0], ..., x_w[Nw])`` stacked; the cost is ``X' H X - 2 rhs' X + const``.
    """

    def __init__(self, model: xhat.LinearModel, L: int, Parr: np.ndarray) -> None:
        A, B, C, D = model.A, model.B, model.C, model.D
        n, m, p = model.n, model.m, model.p
        K = L + 1
        inv_sqrt = [np.linalg.cholesky(np.linalg.inv(M)).T for M in (Parr, model.Q, model.R)]
        Wa, Wq, Wr = inv_sqrt
        rows = n + L * (n + p)
        F = np.zeros((rows, K * n))
        Gx = np.zeros((rows, n))
        Gy = np.zeros((rows, L * p))
        Gu = np.zeros((rows, L * m))
        F[:n, :n] = Wa
        Gx[:n] = Wa
        o = n
        for j in range(L):
            F[o:o + n, j * n:(j + 1) * n] = -Wq @ A
            F[o:o + n, (j + 1) * n:(j + 2) * n] = Wq
            Gu[o:o + n, j * m:(j + 1) * m] = Wq @ B
            o += n
            F[o:o + p, j * n:(j + 1) * n] = Wr @ C
            Gy[o:o + p, j * p:(j + 1) * p] = Wr
            Gu[o:o + p, j * m:(j + 1) * m] = -Wr @ D
            o += p
        self.H = F.T @ F
        self.Mx, self.My, self.Mu = F.T @ Gx, F.T @ Gy, F.T @ Gu
        self.n, self.K = n, K

    def rhs(self, xbar: np.ndarray, yw: np.ndarray, uw: np.ndarray) -> np.ndarray:
        return self.Mx @ xbar + self.My @ yw.reshape(-1) + self.Mu @ uw.reshape(-1)


def xhat_run(model, x0, P0, constraints, Y, U, reps, n_upd):
    """Warm up, then time ``reps`` blocks of ``n_upd`` updates; returns the time per update of
    each block, the estimates ``est`` (T+1, n), per-step ``active`` flags and the difference
    from a second identical estimator."""
    mhe = xhat.MovingHorizonEstimator(model, NW, x0=x0, P0=P0, constraints=constraints)
    T = WARMUP + reps * n_upd
    est = np.empty((T + 1, model.n))
    est[0] = x0
    active = np.zeros(T, dtype=bool)
    upd = mhe.update
    ys, us = list(Y[:T]), list(U[:T])
    for k in range(WARMUP):
        est[k + 1] = upd(ys[k], us[k])
        active[k] = mhe.last_active
    per = []
    for r in range(reps):
        lo, hi = WARMUP + r * n_upd, WARMUP + (r + 1) * n_upd
        out = []
        t0 = time.perf_counter()
        for k in range(lo, hi):
            out.append(upd(ys[k], us[k]))
        per.append((time.perf_counter() - t0) / n_upd)
        est[lo + 1:hi + 1] = out
    # last_active of every step, from an identical estimator run untimed
    twin = xhat.MovingHorizonEstimator(model, NW, x0=x0, P0=P0, constraints=constraints)
    twin_est = np.empty_like(est)
    twin_est[0] = x0
    for k in range(T):
        twin_est[k + 1] = twin.update(ys[k], us[k])
        active[k] = twin.last_active
    return per, est, active, abs_diff(twin_est, est)


class _Stream:
    """Bookkeeping shared by the peers: own estimates, seeded with xhat's warm-up history."""

    def __init__(self, model, Y, U, history: np.ndarray) -> None:
        self.model, self.Y, self.U = model, Y, U
        self.est = np.full((len(Y) + 1, model.n), np.nan)
        self.est[:len(history)] = history

    def window(self, t: int):
        s = t - NW + 1
        return s, self.est[s], self.Y[s:t + 1], self.U[s:t + 1]


def run_peer(step, stream: _Stream, start: int, n_warm: int, n_steps: int):
    """Call ``step(t)`` for ``n_warm`` untimed then ``n_steps`` timed samples from ``start``."""
    for t in range(start, start + n_warm):
        stream.est[t + 1] = step(t)
    t0 = time.perf_counter()
    for t in range(start + n_warm, start + n_warm + n_steps):
        stream.est[t + 1] = step(t)
    return (time.perf_counter() - t0) / n_steps, start + n_warm, start + n_warm + n_steps


def cvxpy_peer(cp, model, Parr, constrained, solver, stream):
    n, m, p = model.n, model.m, model.p
    X = cp.Variable((NW + 1, n))
    xbar = cp.Parameter(n)
    yw = cp.Parameter((NW, p))
    uw = cp.Parameter((NW, m))
    Wa, Wq, Wr = (np.linalg.cholesky(np.linalg.inv(M)).T for M in (Parr, model.Q, model.R))
    cost = (cp.sum_squares(Wa @ (X[0] - xbar))
            + cp.sum_squares((X[1:] - X[:-1] @ model.A.T - uw @ model.B.T) @ Wq.T)
            + cp.sum_squares((yw - X[:-1] @ model.C.T - uw @ model.D.T) @ Wr.T))
    prob = cp.Problem(cp.Minimize(cost), [X >= 0.0] if constrained else [])
    assert prob.is_dpp()
    opts = (dict(warm_start=True, eps_abs=1e-9, eps_rel=1e-9, max_iter=20000)
            if solver == "OSQP" else {})

    def step(t):
        _, xb, Yw, Uw = stream.window(t)
        xbar.value = xb
        yw.value = Yw
        uw.value = Uw
        prob.solve(solver=solver, **opts)
        return X.value[-1].copy()

    return step


def osqp_peer(osqp, model, Parr, constrained, stream):
    qp = WindowQP(model, NW, Parr)
    N = qp.K * qp.n
    P = sp.triu(sp.csc_matrix(2.0 * qp.H), format="csc")
    if constrained:
        A = sp.identity(N, format="csc")
        lo, hi = np.zeros(N), np.full(N, np.inf)
    else:
        A = sp.csc_matrix((0, N))
        lo, hi = np.zeros(0), np.zeros(0)
    solver = osqp.OSQP()
    solver.setup(P, np.zeros(N), A, lo, hi, verbose=False, eps_abs=1e-9, eps_rel=1e-9,
                 polishing=constrained, warm_starting=True, max_iter=20000)
    A_, B_ = model.A, model.B
    n = qp.n

    def step(t):
        _, xb, Yw, Uw = stream.window(t)
        solver.update(q=-2.0 * qp.rhs(xb, Yw, Uw))
        res = solver.solve()
        x = res.x
        # warm start of the next window: shift by one state, predict the new last one
        guess = np.concatenate([x[n:], A_ @ x[-n:] + B_ @ Uw[-1]])
        solver.warm_start(x=guess)
        return x[-n:].copy()

    return step


def control_peer(ct, model, Parr, constrained, stream):
    opt = ct.optimal
    n, m = model.n, model.m
    sys = ct.ss(model.A, np.hstack([model.B, np.eye(n)]), model.C,
                np.hstack([model.D, np.zeros((model.p, n))]), dt=1)
    Pinv = np.linalg.inv(Parr)
    cost = opt.gaussian_likelihood_cost(sys, model.Q, model.R)
    cons = []
    if constrained:
        # the OEP's linear constraints act on [xhat, u, v (disturbance), w (sensor noise)]
        width = n + m + n + model.p
        Acon = np.zeros((n, width))
        Acon[:, :n] = np.eye(n)
        cons = [scipy.optimize.LinearConstraint(Acon, np.zeros(n), np.full(n, np.inf))]
    oep = opt.OptimalEstimationProblem(
        sys, np.arange(NW), cost,
        terminal_cost=lambda x, x0: float((x - x0) @ Pinv @ (x - x0)),
        trajectory_constraints=cons, control_indices=list(range(m)),
        disturbance_indices=list(range(m, m + n)))
    guess = {"x": None, "v": None}

    def step(t):
        _, xb, Yw, Uw = stream.window(t)
        init = None
        if guess["x"] is not None:
            init = (np.hstack([guess["x"][:, 1:], guess["x"][:, -1:]]),
                    np.hstack([guess["v"][:, 1:], np.zeros((n, 1))]))
        res = oep.compute_estimate(Yw.T, Uw.T, initial_state=xb, initial_guess=init,
                                   print_summary=False)
        guess["x"], guess["v"] = res.states, res.inputs
        return model.A @ res.states[:, -1] + model.B @ Uw[-1] + res.inputs[:, -1]

    return step


def mhe_case(cfg: dict, constrained: bool) -> list[Row]:
    reps, n_upd = cfg["mhe_reps"], cfg["mhe_updates"]
    T = WARMUP + reps * n_upd
    if constrained:
        model, _, y, u = drain_scenario(seed=1, samples=T + 50)
        x0, P0 = 2.0, 1.0
        cons = xhat.Constraints(x_min=0.0)
        case = "MHE Nw=10, drain, x >= 0"
        target = "<= 15 us"
        limit = 15e-6
    else:
        model = xhat.tank()
        data = xhat.simulate(model, np.ones(T + 50), 10.0, seed=4)
        y, u = data.y[:, 0], data.u[:, 0]
        x0, P0 = 10.0, 0.2
        cons = None
        case = "MHE Nw=10, tank, unconstrained"
        target = "<= 5 us"
        limit = 5e-6
    Y = np.ascontiguousarray(y.reshape(-1, 1))
    U = np.ascontiguousarray(u.reshape(-1, 1))
    per, est, active, twin_diff = xhat_run(model, x0, P0, cons, Y, U, reps, n_upd)
    t_x = float(np.median(per))
    timed_active = active[WARMUP:T]
    row = Row(case, "xhat MovingHorizonEstimator.update", n_upd, "update", t_x * n_upd, t_x,
              1.0, target=target, passed=t_x <= limit)
    if constrained:
        row.note = (f"last_active true on {int(timed_active.sum())}/{len(timed_active)} timed "
                    f"steps ({int(active[:WARMUP].sum())}/{WARMUP} in warm-up); min estimate "
                    f"{est[1:T + 1].min():.3g}; repeats {', '.join(f'{p * 1e6:.1f}' for p in per)}"
                    f" us")
    else:
        kf = xhat.kalman_filter(model, Y[:T], U[:T], x0=x0, P0=P0)
        row.max_diff = abs_diff(est[:T + 1], kf.predicted_means)
        row.diff_what = "abs vs kalman_filter x(k|k-1)"
        row.note = f"repeats {', '.join(f'{p * 1e6:.1f}' for p in per)} us"
    if twin_diff > 0:
        row.note += f"; a second identical estimator differed by {twin_diff:.1e}"
    rows = [row]
    Parr = xhat.steady_state(model).P
    peers = []
    cp, why_cp = optional_import("cvxpy")
    osqp, why_osqp = optional_import("osqp")
    ct, why_ct = optional_import("control")
    if ct is not None:
        _, why = optional_import("control.optimal")
        if why:
            ct, why_ct = None, why
    cv_target, ct_target = ">= 50x slower", ">= 3000x slower"
    peers.append(("cvxpy DPP + OSQP (warm start)", cp, why_cp, cv_target, cfg["mhe_cvxpy"],
                  lambda s: cvxpy_peer(cp, model, Parr, constrained, "OSQP", s)))
    peers.append(("cvxpy DPP + Clarabel", cp, why_cp, cv_target, cfg["mhe_cvxpy"],
                  lambda s: cvxpy_peer(cp, model, Parr, constrained, "CLARABEL", s)))
    peers.append(("OSQP direct (update q, warm start)", osqp, why_osqp, "", cfg["mhe_osqp"],
                  lambda s: osqp_peer(osqp, model, Parr, constrained, s)))
    peers.append(("python-control OptimalEstimationProblem (SLSQP)", ct, why_ct, ct_target,
                  cfg["mhe_control"], lambda s: control_peer(ct, model, Parr, constrained, s)))
    for label, mod, why, tgt, n_steps, make in peers:
        if mod is None:
            rows.append(unavailable(case, label, why, tgt))
            continue
        try:
            stream = _Stream(model, Y, U, est[:WARMUP + 1])
            step = make(stream)
            n_warm = 3 if "control" in label else 5
            n_steps = min(n_steps, T - WARMUP - n_warm)
            with quiet_c_stdout():
                per_p, lo, hi = run_peer(step, stream, WARMUP, n_warm, n_steps)
            ratio = per_p / t_x
            d = abs_diff(stream.est[lo + 1:hi + 1], est[lo + 1:hi + 1])
            lim = 3000 if "control" in label else 50
            rows.append(Row(case, label, n_steps, "update", per_p * n_steps, per_p, ratio,
                            target=tgt, passed=(ratio >= lim) if tgt else None, max_diff=d,
                            diff_what="abs vs xhat estimates",
                            note=(f"steps {lo}..{hi - 1} after {n_warm} untimed" +
                                  ("; scipy SLSQP tolerance" if "control" in label else ""))))
        except Exception as exc:
            rows.append(failed_row(case, label, exc, tgt))
    for label in ("filterpy", "pykalman"):
        rows.append(Row(case, label, status="cannot",
                        note="no moving horizon estimator" +
                             (" and no constraints" if constrained else "")))
    return rows
