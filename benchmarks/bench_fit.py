"""Noise identification (issue 11): ``xhat.fit_noise`` against pykalman's ``em`` and
statsmodels' maximum-likelihood ``fit`` on the same record.

The same iterations where the algorithm is the same: EM from the same start for the same number
of iterations gives the same iterate (pykalman's ``em`` over the transition and observation
covariances only), so the rows compare the fitted Q, R and the time of that many iterations.
Maximum likelihood runs each tool to its own convergence from the same start; the rows compare
the optimum (log-likelihood and parameters) and the time to reach it.
"""

from __future__ import annotations

import numpy as np
from bench_common import Row, failed_row, optional_import, rel_diff, timed, unavailable, version_of

import xhat


def fit_model() -> tuple[xhat.LinearModel, xhat.LinearModel]:
    """A 2-state, 2-output model (the truth) and the start every tool is given (Q, R off by
    factors of 3 to 10)."""
    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    C = np.array([[1.0, 0.0], [0.5, 1.0]])
    Q = np.array([[0.3, 0.05], [0.05, 0.2]])
    R = np.array([[0.5, 0.1], [0.1, 0.4]])
    truth = xhat.LinearModel(A, None, C, Q=Q, R=R)
    start = xhat.LinearModel(A, None, C, Q=np.eye(2), R=0.1 * np.eye(2))
    return truth, start


def em_case(cfg: dict) -> list[Row]:
    N, iters = cfg["fit_N"], cfg["fit_em_iterations"]
    truth, start = fit_model()
    y = xhat.simulate(truth, N, np.zeros(2), seed=71).y
    x0, P0 = np.zeros(2), np.eye(2)
    case = f"EM, 2x2 model, N={N}, {iters} iterations, Q and R full"

    def run_xhat():
        return xhat.fit_noise(start, y, x0=x0, P0=P0, method="em", iterations=iters,
                              tol=1e-300)

    try:
        t_x, fx, _ = timed(lambda: _quiet(run_xhat), cfg["fit_reps"])
    except Exception as exc:
        return [failed_row(case, "xhat.fit_noise(method='em')", exc)]
    rows = [Row(case, "xhat.fit_noise(method='em')", iters, "iteration", t_x, t_x / iters, 1.0,
                note=f"loglik {fx.log_likelihood:.6f}")]
    pykalman, why = optional_import("pykalman")
    tool = "pykalman KalmanFilter.em (transition and observation covariances)"
    if pykalman is None:
        return [*rows, unavailable(case, tool, why, "xhat >= 20x faster")]

    def run_pk():
        kf = pykalman.KalmanFilter(transition_matrices=start.A, observation_matrices=start.C,
                                   transition_covariance=start.Q,
                                   observation_covariance=start.R,
                                   initial_state_mean=x0, initial_state_covariance=P0,
                                   em_vars=["transition_covariance", "observation_covariance"])
        return kf.em(y, n_iter=iters)

    t_p, kp, _ = timed(run_pk, 1, warmup=0)
    diff = max(rel_diff(fx.model.Q, kp.transition_covariance),
               rel_diff(fx.model.R, kp.observation_covariance))
    speed = t_p / t_x
    rows.append(Row(case, tool, iters, "iteration", t_p, t_p / iters, speed,
                    target="xhat >= 20x faster, same iterate", passed=speed >= 20 and diff < 1e-6,
                    max_diff=diff, diff_what="Q, R rel",
                    note=f"xhat {speed:.0f}x faster; pykalman {version_of('pykalman')}"))
    return rows


def mle_case(cfg: dict) -> list[Row]:
    N = cfg["fit_N"]
    truth, start = fit_model()
    y = xhat.simulate(truth, N, np.zeros(2), seed=72).y
    x0, P0 = np.zeros(2), np.eye(2)
    case = f"MLE, 2x2 model, N={N}, Q and R full, to convergence"
    try:
        t_x, fx, _ = timed(lambda: _quiet(lambda: xhat.fit_noise(
            start, y, x0=x0, P0=P0, method="mle")), cfg["fit_reps"])
    except Exception as exc:
        return [failed_row(case, "xhat.fit_noise(method='mle')", exc)]
    rows = [Row(case, "xhat.fit_noise(method='mle')", 1, "fit", t_x, t_x, 1.0,
                note=f"loglik {fx.log_likelihood:.6f}, {fx.iterations} iterations")]
    mlemodel, why = optional_import("statsmodels.tsa.statespace.mlemodel")
    tool = "statsmodels MLEModel.fit (L-BFGS, Q and R full by Cholesky factors)"
    if mlemodel is None:
        return [*rows, unavailable(case, tool, why, "xhat >= 20x faster")]
    Model = _statsmodels_model(mlemodel)

    def run_sm():
        mod = Model(y, start, x0, P0)
        return mod, mod.fit(start_params=mod.start_params, disp=False, maxiter=1000)

    t_s, (mod, res), _ = timed(run_sm, cfg["fit_reps"])
    Qs, Rs = mod.covariances(res.params)
    diff = max(rel_diff(fx.model.Q, Qs), rel_diff(fx.model.R, Rs))
    dll = abs(float(res.llf) - fx.log_likelihood)
    speed = t_s / t_x
    rows.append(Row(case, tool, 1, "fit", t_s, t_s, speed,
                    target="xhat >= 20x faster, same optimum",
                    passed=speed >= 20 and dll <= 1e-6 * abs(fx.log_likelihood),
                    max_diff=diff, diff_what="Q, R rel",
                    note=f"xhat {speed:.0f}x faster; loglik abs diff {dll:.1e}; statsmodels "
                         f"{version_of('statsmodels')}"))
    return rows


def _statsmodels_model(mlemodel):
    class Model(mlemodel.MLEModel):
        """Q and R full, each as L L' with L lower triangular (the diagonal by its log)."""

        def __init__(self, y, model, x0, P0):
            super().__init__(y, k_states=model.n)
            self.n, self.p = model.n, model.p
            self.ssm["design"] = model.C
            self.ssm["transition"] = model.A
            self.ssm["selection"] = np.eye(model.n)
            self.ssm.initialize_known(x0, P0)
            self._start = np.r_[_chol_params(model.Q), _chol_params(model.R)]

        @property
        def start_params(self):
            return self._start

        def covariances(self, params):
            k = self.n * (self.n + 1) // 2
            return _from_chol(params[:k], self.n), _from_chol(params[k:], self.p)

        def update(self, params, **kwargs):
            params = super().update(params, **kwargs)
            Q, R = self.covariances(params)
            self.ssm["state_cov"] = Q
            self.ssm["obs_cov"] = R

    return Model


def _chol_params(S: np.ndarray) -> np.ndarray:
    L = np.linalg.cholesky(S)
    i, j = np.tril_indices(len(S))
    v = L[i, j].copy()
    v[i == j] = np.log(v[i == j])
    return v


def _from_chol(v: np.ndarray, n: int) -> np.ndarray:
    L = np.zeros((n, n))
    i, j = np.tril_indices(n)
    L[i, j] = v
    L[np.diag_indices(n)] = np.exp(np.diag(L))
    return L @ L.T


def _quiet(fn):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn()
