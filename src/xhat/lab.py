"""The whole lab on the tank: data, every estimator, the comparison, the pictures.

``run_lab`` computes (pure, no files); ``write_lab`` writes ``summary.json``, the data and the
pictures; ``format_report`` renders the tables the command line prints.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .batch import batch_estimate
from .constraints import Constraints
from .io import Record, atomic_write, write_json, write_record
from .kalman import KalmanResult, confidence_bounds, kalman_filter
from .mhe import MovingHorizonEstimator
from .model import LinearModel, tank
from .simulate import Trajectory, simulate
from .steady import SteadyState, estimator_from_gain, kalman, steady_state, steady_state_filter

__all__ = ["LabReport", "MethodResult", "format_report", "run_lab", "write_lab"]

X1, P1 = 10.0, 0.2  # the lab's initial condition and its prior variance
HORIZON = 10  # the lab's MHE window Nw


@dataclass(frozen=True, eq=False)
class MethodResult:
    """One estimator's estimates of ``x[0..N-1]`` and its confidence bounds."""

    name: str
    description: str
    means: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    seconds: float

    def rmse(self, truth: np.ndarray) -> float:
        """Root-mean-square error against the true states."""
        return float(np.sqrt(np.mean((self.means - truth) ** 2)))

    def coverage(self, truth: np.ndarray) -> float:
        """Fraction of true state components inside the bounds."""
        return float(np.mean((truth >= self.lower) & (truth <= self.upper)))


@dataclass(frozen=True, eq=False)
class LabReport:
    """Everything the lab computes."""

    model: LinearModel
    data: Trajectory
    filter: KalmanResult
    steady: SteadyState
    methods: list[MethodResult]
    level: float
    seed: int
    drain_truth: np.ndarray
    drain_methods: list[MethodResult]

    @property
    def truth(self) -> np.ndarray:
        """The true states ``x[0..N-1]``, the lab's recorded column."""
        return self.data.x[:-1]


Method = Callable[[LinearModel, Trajectory, float], tuple[np.ndarray, np.ndarray, np.ndarray]]


def _kalman(model: LinearModel, data: Trajectory, level: float):
    r = kalman_filter(model, data.y, data.u, x0=X1, P0=P1)
    lo, hi = r.interval(level)
    return r.predicted_means[:-1], lo[:-1], hi[:-1]


def _steady(model: LinearModel, data: Trajectory, level: float):
    r = steady_state_filter(model, data.y, data.u, x0=X1)
    lo, hi = r.interval(level)
    return r.predicted_means[:-1], lo[:-1], hi[:-1]


def _estimator(model: LinearModel, data: Trajectory, level: float):
    est = kalman(model, "delayed")
    means = est.simulate(data.u, data.y, X1)[:, model.p:]
    return (means, *_fixed_gain_bounds(est, means, model.n, level))


def _fixed_gain_bounds(est, means: np.ndarray, n: int, level: float):
    return confidence_bounds(means, np.broadcast_to(est.P, (len(means), n, n)), level)


def _batch(model: LinearModel, data: Trajectory, level: float):
    b = batch_estimate(model, data.y, data.u, x0=X1, P0=P1)
    lo, hi = confidence_bounds(b.means, b.covariances, level)
    return b.means[:-1], lo[:-1], hi[:-1]


def _lmi(model: LinearModel, data: Trajectory, level: float):
    from .lmi import lmi_gain

    design = lmi_gain(model)
    est = estimator_from_gain(model, design.L, design.P)
    means = est.simulate(data.u, data.y, X1)[:, model.p:]
    return (means, *_fixed_gain_bounds(est, means, model.n, level))


def _mhe(model: LinearModel, data: Trajectory, level: float):
    r = MovingHorizonEstimator(model, HORIZON, x0=X1, P0=P1).run(data.y, data.u)
    # Unconstrained with the Kalman arrival cost, MHE's error covariance is the filter's.
    P = kalman_filter(model, data.y, data.u, x0=X1, P0=P1).predicted_covariances
    lo, hi = confidence_bounds(r.means, P, level)
    return r.means[:-1], lo[:-1], hi[:-1]


# name, description, function; later sections append here and nowhere else.
METHODS: list[tuple[str, str, Method]] = [
    ("kalman", "time-varying Kalman filter, x(k|k-1) (section 4)", _kalman),
    ("steady", "steady-state Kalman filter, L_ss and P_ss (section 5)", _steady),
    ("estimator", "estimator system kalman(sys), lsim (section 6)", _estimator),
    ("batch", "full-information estimate, smoothed x(k|N) (section 3)", _batch),
    ("lmi", "steady-state gain designed by LMIs (section 7)", _lmi),
    ("mhe", f"moving horizon estimation, Nw = {HORIZON} (section 8)", _mhe),
]


def drain_scenario(seed: int = 1, samples: int = 100
                   ) -> tuple[LinearModel, np.ndarray, np.ndarray, np.ndarray]:
    """The tank draining towards empty (u = 0 from V = 2), measured so noisily (R = 0.2, so
    y / kv has a standard deviation of 4.5 volume units) that the Kalman estimate goes negative.

    Returns the model the estimators use, the true volume ``x`` (N+1,), ``y`` (N,), ``u`` (N,).
    """
    model = tank(Q=0.05, R=0.2)
    rng = np.random.default_rng(seed)
    x = 2.0 * model.A[0, 0] ** np.arange(samples + 1)
    y = model.C[0, 0] * x[:-1] + np.sqrt(0.2) * rng.standard_normal(samples)
    return model, x, y, np.zeros(samples)


def _drain_methods(level: float) -> tuple[np.ndarray, list[MethodResult]]:
    model, x, y, u = drain_scenario()
    x0, P0 = 2.0, 1.0
    volume = Constraints(x_min=0.0)

    def kalman_run():
        r = kalman_filter(model, y, u, x0=x0, P0=P0)
        return (r.predicted_means[:-1], *[b[:-1] for b in r.interval(level)])

    def mhe_run():
        r = MovingHorizonEstimator(model, HORIZON, x0=x0, P0=P0, constraints=volume).run(y, u)
        return r.means[:-1], np.full_like(r.means[:-1], np.nan), np.full_like(r.means[:-1],
                                                                            np.nan)

    def batch_run():
        b = batch_estimate(model, y, u, x0=x0, P0=P0, constraints=volume)
        return b.means[:-1], np.full_like(b.means[:-1], np.nan), np.full_like(b.means[:-1],
                                                                            np.nan)

    runs = [("kalman", "unconstrained Kalman filter", kalman_run),
            ("mhe", f"MHE, Nw = {HORIZON}, x >= 0 (DAQP)", mhe_run),
            ("batch", "full information, x >= 0 (Clarabel)", batch_run)]
    out = []
    for name, description, fn in runs:
        (means, lo, hi), seconds = _timed(fn, repeats=3)
        out.append(MethodResult(name, description, means, lo, hi, seconds))
    return x[:-1, None], out


def _timed(fn: Callable[[], tuple], repeats: int = 5) -> tuple[tuple, float]:
    out = fn()  # first call compiles (or loads the compiled cache)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def run_lab(*, seed: int = 5, samples: int = 100, level: float = 0.95) -> LabReport:
    """Run every estimator of the lab on simulated tank data.

    Parameters
    ----------
    seed : int
        Seed of the data.
    samples : int
        N, number of samples.
    level : float
        Confidence level of the bounds.

    Examples
    --------
    >>> from xhat.lab import run_lab
    >>> report = run_lab(samples=50)
    >>> [m.name for m in report.methods][:3]
    ['kalman', 'steady', 'estimator']
    """
    model = tank()
    data = simulate(model, np.ones(samples), X1, seed=seed)
    filt = kalman_filter(model, data.y, data.u, x0=X1, P0=P1)
    methods = []
    for name, description, fn in METHODS:
        (means, lo, hi), seconds = _timed(lambda fn=fn: fn(model, data, level))
        methods.append(MethodResult(name, description, means, lo, hi, seconds))
    drain_truth, drain = _drain_methods(level)
    return LabReport(model, data, filt, steady_state(model), methods, level, seed, drain_truth,
                     drain)


def riccati_rows(report: LabReport, digits: int = 4, max_rows: int = 40) -> list[list[float]]:
    """Rows ``[L[k], P[k]]`` (first state, first output) until P has converged to ``digits``."""
    L = report.filter.gains[:, 0, 0]
    P = report.filter.predicted_covariances[:, 0, 0]
    P_ss = report.steady.P[0, 0]
    rows = []
    for k in range(min(len(L), max_rows)):
        rows.append([float(L[k]), float(P[k])])
        if abs(P[k] - P_ss) < 0.5 * 10.0 ** (-digits):
            break
    return rows


def format_report(report: LabReport) -> str:
    """The tables ``xhat lab`` prints."""
    out = ["Riccati recursion of the tank, k = 0, 1, ...", "    k      L[k]      P[k]"]
    for k, (L, P) in enumerate(riccati_rows(report)):
        out.append(f"  {k:3d}  {L:8.4f}  {P:8.4f}")
    out.append(f"steady state  L = {report.steady.L[0, 0]:.4f}  P = {report.steady.P[0, 0]:.4f}"
               f"  pole of A - L C = {report.steady.poles[0].real:.4f}")
    out.append("")
    pct = f"{100 * report.level:g} %"
    out.append(f"{'method':<11}{'rmse':>9}{'coverage':>10}{'seconds':>11}  ({pct} bounds)")
    truth = report.truth
    for m in report.methods:
        out.append(f"{m.name:<11}{m.rmse(truth):9.4f}{m.coverage(truth):10.3f}"
                   f"{m.seconds:11.2e}  {m.description}")
    out += ["", "Constraints: the tank draining to empty (true volume >= 0)",
            f"{'method':<11}{'rmse':>9}{'min est':>10}{'seconds':>11}"]
    for m in report.drain_methods:
        out.append(f"{m.name:<11}{m.rmse(report.drain_truth):9.4f}{m.means.min():10.4f}"
                   f"{m.seconds:11.2e}  {m.description}")
    return "\n".join(out)


def summary(report: LabReport) -> dict:
    """The content of ``summary.json``."""
    truth = report.truth
    return {
        "model": {"A": report.model.A.tolist(), "B": report.model.B.tolist(),
                  "C": report.model.C.tolist(), "Q": report.model.Q.tolist(),
                  "R": report.model.R.tolist()},
        "seed": report.seed,
        "samples": len(truth),
        "level": report.level,
        "riccati": riccati_rows(report),
        "steady_state": {"L": report.steady.L.tolist(), "P": report.steady.P.tolist()},
        "methods": {
            m.name: {"rmse": m.rmse(truth), "coverage": m.coverage(truth), "seconds": m.seconds}
            for m in report.methods
        },
        "drain": {
            m.name: {"rmse": m.rmse(report.drain_truth), "min_estimate": float(m.means.min()),
                     "seconds": m.seconds}
            for m in report.drain_methods
        },
    }


def write_lab(report: LabReport, out: str | os.PathLike[str], *, plots: bool = True
              ) -> list[Path]:
    """Write ``summary.json``, ``data.csv``, ``data.mat`` and (optionally) the pictures."""
    import scipy.io

    from .plot import Band, Line, Panel, save_figure

    out = Path(out)
    d = report.data
    truth = report.truth
    written = [
        write_record(out / "data.csv", Record(u=d.u, y=d.y, x=truth)),
        atomic_write(out / "data.mat",
                     lambda fh: scipy.io.savemat(fh, {"data": np.hstack([d.u, truth, d.y])}),
                     binary=True),
        write_json(out / "summary.json", summary(report)),
    ]
    if not plots:
        return written
    kv = float(report.model.C[0, 0])
    by_name = {m.name: m for m in report.methods}
    true_line = Line("true state", truth[:, 0], "tab:blue")
    written.append(save_figure(out / "data.png", [Panel("simulated tank", [true_line])]))
    panels = [
        Panel(f"{m.name}: {m.description}",
              [true_line, Line("estimate", m.means[:, 0], "tab:red"),
               Line("y / kv", d.y[:, 0] / kv, "tab:green", ":")])
        for m in report.methods
    ]
    written.append(save_figure(out / "estimates.png", panels))
    pct = f"{100 * report.level:g} %"
    bound_panels = [
        Panel(f"{name}: estimate and {pct} bounds",
              [true_line, Line("estimate", by_name[name].means[:, 0], "tab:red")],
              [Band(f"{pct} bounds", by_name[name].lower[:, 0], by_name[name].upper[:, 0],
                    "tab:red")])
        for name in ("kalman", "steady") if name in by_name
    ]
    written.append(save_figure(out / "bounds.png", bound_panels))
    drain_lines = [Line("true volume", report.drain_truth[:, 0], "tab:blue")] + [
        Line(m.name, m.means[:, 0], color, style)
        for m, color, style in zip(report.drain_methods, ("tab:red", "tab:green", "tab:purple"),
                                   ("-", "-", "--"), strict=True)
    ]
    written.append(save_figure(out / "drain.png",
                               [Panel("draining tank: estimates with x >= 0", drain_lines)]))
    return written
