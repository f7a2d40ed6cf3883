"""The whole lab on the tank: data, every estimator, the comparison, the pictures.

``run_lab`` computes (pure, no files) on simulated tank data, ``run_lab_on`` on a record of
one's own (any model, measured or simulated, with or without the true states); ``write_lab``
writes ``summary.json``, the data and the pictures; ``format_report`` renders the tables the
command line prints.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import diagnostics
from ._validate import as_positive_int, as_probability
from .batch import batch_estimate
from .constraints import Constraints
from .diagnostics import ConsistencyTest
from .exceptions import ShapeError
from .io import Record, atomic_write, write_json, write_record
from .kalman import KalmanResult, confidence_bounds, kalman_filter
from .mhe import MovingHorizonEstimator
from .model import LinearModel, tank
from .simulate import Trajectory, simulate
from .steady import SteadyState, estimator_from_gain, kalman, steady_state, steady_state_filter

__all__ = ["LabReport", "MethodResult", "format_report", "run_lab", "run_lab_on", "write_lab"]

X1, P1 = 10.0, 0.2  # the lab's initial condition and its prior variance
HORIZON = 10  # the lab's MHE window Nw


@dataclass(frozen=True, eq=False)
class MethodResult:
    """One estimator's estimates of ``x[0..N-1]``, their covariances and its diagnostics.

    ``covariances`` is None for an estimator that reports none (the constrained ones);
    ``predictor`` says whether ``means[k]`` uses only ``y[0..k-1]``, so that
    ``y[k] - C means[k]`` is an innovation and NIS applies.
    """

    name: str
    description: str
    means: np.ndarray
    covariances: np.ndarray | None
    predictor: bool
    seconds: float
    level: float
    # why the method did not run on this record (its means are NaN), or None
    skipped: str | None = None

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The ``level`` confidence bounds (NaN when there are no covariances)."""
        if self.covariances is None:
            nan = np.full_like(self.means, np.nan)
            return nan, nan
        return confidence_bounds(self.means, self.covariances, self.level)

    def rmse(self, truth: np.ndarray | None) -> float | None:
        """Root-mean-square error against the true states (None when they are unknown, or
        when the method did not run)."""
        if truth is None or self.skipped is not None:
            return None
        return float(np.sqrt(np.mean((self.means - truth) ** 2)))

    def coverage(self, truth: np.ndarray | None) -> ConsistencyTest | None:
        """Fraction of true states inside the bounds, with its binomial acceptance region."""
        if self.covariances is None or truth is None:
            return None
        lo, hi = self.bounds()
        return diagnostics.coverage(truth, lo, hi, level=self.level, axis=None,
                                    confidence=0.99)

    def nees(self, truth: np.ndarray | None) -> ConsistencyTest | None:
        """Time-averaged NEES of this run (chi-square bounds that assume independent times)."""
        if self.covariances is None or truth is None:
            return None
        return diagnostics.nees(truth - self.means, self.covariances, axis=None,
                                confidence=0.99)

    def nis(self, model: LinearModel, data: Trajectory) -> ConsistencyTest | None:
        """Time-averaged NIS of a predictor's innovations ``y - C xhat - D u``."""
        if self.covariances is None or not self.predictor:
            return None
        e = data.y - self.means @ model.C.T - data.u @ model.D.T
        S = model.C @ self.covariances @ model.C.T + model.Ry
        return diagnostics.nis(e, S, axis=None, confidence=0.99)


@dataclass(frozen=True)
class Prior:
    """The estimators' settings: the prior ``x0`` (n,), ``P0`` (n, n) and the MHE window."""

    x0: np.ndarray
    P0: np.ndarray
    horizon: int = HORIZON


TANK_PRIOR = Prior(np.array([X1]), np.array([[P1]]), HORIZON)


@dataclass(frozen=True, eq=False)
class LabReport:
    """Everything the lab computes.

    ``data`` is the record the estimators ran on; its ``x`` is None when the true states are
    not known (a measured record), and ``truth`` then None. ``source`` says where the record
    came from ("simulated tank, seed 5" or the file's name); ``record_tests`` holds the
    consistency of the Kalman filter on this record (NIS per sensor, whiteness), which needs
    no truth.
    """

    model: LinearModel
    data: Trajectory
    filter: KalmanResult
    steady: SteadyState
    methods: list[MethodResult]
    level: float
    seed: int
    drain_truth: np.ndarray
    drain_methods: list[MethodResult]
    monte_carlo: dict[str, ConsistencyTest]
    prior: Prior = TANK_PRIOR
    source: str = "simulated tank"
    record_tests: dict[str, ConsistencyTest] = field(default_factory=dict)

    @property
    def truth(self) -> np.ndarray | None:
        """The true states ``x[0..N-1]``, the lab's recorded column (None when unknown)."""
        return None if self.data.x is None else self.data.x[:-1]


# A method maps (model, data, prior) to estimates of x[0..N-1] and their covariances (or None).
Method = Callable[[LinearModel, Trajectory, Prior], tuple[np.ndarray, np.ndarray | None]]


def _kalman(model: LinearModel, data: Trajectory, prior: Prior):
    r = kalman_filter(model, data.y, data.u, x0=prior.x0, P0=prior.P0)
    return r.predicted_means[:-1], r.predicted_covariances[:-1]


def _steady(model: LinearModel, data: Trajectory, prior: Prior):
    r = steady_state_filter(model, data.y, data.u, x0=prior.x0)
    return r.predicted_means[:-1], r.predicted_covariances[:-1]


def _fixed_gain(est, model: LinearModel, data: Trajectory, prior: Prior):
    means = est.simulate(data.u, data.y, prior.x0)[:, model.p:]
    return means, np.broadcast_to(est.P, (len(means), model.n, model.n))


def _estimator(model: LinearModel, data: Trajectory, prior: Prior):
    return _fixed_gain(kalman(model, "predicted"), model, data, prior)


def _batch(model: LinearModel, data: Trajectory, prior: Prior):
    b = batch_estimate(model, data.y, data.u, x0=prior.x0, P0=prior.P0)
    return b.means[:-1], b.covariances[:-1]


def _lmi(model: LinearModel, data: Trajectory, prior: Prior):
    from .lmi import lmi_gain

    design = lmi_gain(model)
    return _fixed_gain(estimator_from_gain(model, design.L, design.P), model, data, prior)


def _mhe(model: LinearModel, data: Trajectory, prior: Prior):
    # a window longer than the record is the record
    horizon = min(prior.horizon, len(data.y))
    r = MovingHorizonEstimator(model, horizon, x0=prior.x0, P0=prior.P0).run(data.y, data.u)
    # Unconstrained with the Kalman arrival cost, MHE's error covariance is the filter's.
    P = kalman_filter(model, data.y, data.u, x0=prior.x0, P0=prior.P0).predicted_covariances
    return r.means[:-1], P[:-1]


# the methods with a fixed gain, which cannot run on a record with missing measurements
FIXED_GAIN = frozenset({"steady", "estimator", "lmi"})

# name, description, predictor?, function; later sections append here and nowhere else.
METHODS: list[tuple[str, str, bool, Method]] = [
    ("kalman", "time-varying Kalman filter, x(k|k-1) (section 4)", True, _kalman),
    ("steady", "steady-state Kalman filter, L_ss and P_ss (section 5)", True, _steady),
    ("estimator", "estimator system kalman(sys), lsim (section 6)", True, _estimator),
    ("batch", "full-information estimate, smoothed x(k|N) (section 3)", False, _batch),
    ("lmi", "steady-state gain designed by LMIs (section 7)", True, _lmi),
    ("mhe", "moving horizon estimation, Nw = {horizon} (section 8)", True, _mhe),
]


def monte_carlo(model: LinearModel, samples: int, level: float, runs: int = 200,
                seed: int = 0, *, u: np.ndarray | None = None, prior: Prior = TANK_PRIOR,
                progress: Callable[[], None] | None = None) -> dict[str, ConsistencyTest]:
    """NEES, NIS and coverage of the Kalman filter over independent runs, by one batched call.

    The true ``x[0]`` is drawn from the prior N(x0, P0), so that the filter's claim holds from
    the first sample; the bounds are at 99 % (replicates for the time-averages). The inputs
    are ``u`` (samples, m), by default the tank's constant inflow 1; ``progress`` is called
    after each simulated run.
    """
    from .kalman import psd_factor

    rng = np.random.default_rng(seed)
    u = np.ones((samples, model.m)) if u is None else u
    x = np.empty((runs, samples + 1, model.n))
    y = np.empty((runs, samples, model.p))
    factor = psd_factor(prior.P0)
    for i in range(runs):
        x0 = prior.x0 + factor @ rng.standard_normal(model.n)
        t = simulate(model, u, x0, seed=rng)
        x[i], y[i] = t.x, t.y
        if progress is not None:
            progress()
    r = kalman_filter(model, y, u, x0=prior.x0, P0=prior.P0)
    lo, hi = r.interval(level)
    return {
        "nees": diagnostics.nees(x - r.predicted_means, r.predicted_covariances,
                                 axis=(0, 1), method="replicates", confidence=0.99),
        "nis": diagnostics.nis(r.innovations, r.innovation_covariances, axis=(0, 1),
                               confidence=0.99),
        "coverage": diagnostics.coverage(x, lo, hi, level=level, axis=None,
                                         method="replicates", confidence=0.99),
        "whiteness": diagnostics.whiteness(r.innovations, r.innovation_covariances,
                                           lags=min(20, samples - 1), confidence=0.99),
    }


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
        return r.predicted_means[:-1], r.predicted_covariances[:-1]

    def mhe_run():
        r = MovingHorizonEstimator(model, HORIZON, x0=x0, P0=P0, constraints=volume).run(y, u)
        return r.means[:-1], None

    def batch_run():
        return batch_estimate(model, y, u, x0=x0, P0=P0, constraints=volume).means[:-1], None

    runs = [("kalman", "unconstrained Kalman filter", True, kalman_run),
            ("mhe", f"MHE, Nw = {HORIZON}, x >= 0 (DAQP)", True, mhe_run),
            ("batch", "full information, x >= 0 (exact QP)", False, batch_run)]
    out = []
    for name, description, predictor, fn in runs:
        (means, cov), seconds = _timed(fn, repeats=3)
        out.append(MethodResult(name, description, means, cov, predictor, seconds, level))
    return x[:-1, None], out


def _timed(fn: Callable[[], tuple], repeats: int = 5) -> tuple[tuple, float]:
    out = fn()  # first call compiles (or loads the compiled cache)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def _check_arguments(seed: object, samples: object, level: object) -> tuple[int, int, float]:
    """The arguments of :func:`run_lab`, checked before anything runs, each error naming its
    argument: a seed >= 0, at least two samples (the whiteness test of the innovations needs
    one lag) and a level in (0, 1)."""
    return (as_positive_int(seed, "seed", minimum=0),
            as_positive_int(samples, "samples", minimum=2),
            as_probability(level, "level"))


def run_lab(*, seed: int = 5, samples: int = 100, level: float = 0.95) -> LabReport:
    """Run every estimator of the lab on simulated tank data.

    Parameters
    ----------
    seed : int
        Seed of the data.
    samples : int
        N, number of samples, at least 2.
    level : float
        Confidence level of the bounds.

    Raises
    ------
    ShapeError
        For a bad argument, naming it (``"samples: expected an integer >= 2, got 1"``).

    Examples
    --------
    >>> from xhat.lab import run_lab
    >>> report = run_lab(samples=50)
    >>> [m.name for m in report.methods][:3]
    ['kalman', 'steady', 'estimator']
    """
    seed, samples, level = _check_arguments(seed, samples, level)
    model = tank()
    data = simulate(model, np.ones(samples), X1, seed=seed)
    return _run(model, data, TANK_PRIOR, level, seed, f"simulated tank, seed {seed}", None)


def run_lab_on(model: LinearModel, y: np.ndarray, u: np.ndarray | None = None, *,
               x0: np.ndarray, P0: np.ndarray, truth: np.ndarray | None = None,
               level: float = 0.95, horizon: int = HORIZON, seed: int = 0,
               source: str = "record", progress: Callable[[str], None] | None = None
               ) -> LabReport:
    """Run every estimator of the lab on a record of one's own.

    The lab's methods, tables and consistency tests on ``y``, ``u`` with the given model and
    prior; the root-mean-square errors, coverages and NEES need ``truth`` and are left out
    without it. The Monte Carlo check simulates the model with the record's inputs.

    Parameters
    ----------
    model : LinearModel
        Time-invariant.
    y : (N, p) array
        Measurements (N >= 2); NaN marks a missing one, which the fixed-gain estimators
        (``estimator``, ``lmi``) refuse.
    u : (N, m) array, optional
        Inputs (zero when omitted).
    x0 : (n,) array
    P0 : (n, n) array
        The prior of ``x[0]``.
    truth : (N, n) array, optional
        The true states ``x[0..N-1]`` when known.
    level : float
        Confidence level of the bounds.
    horizon : int
        MHE window length.
    seed : int
        Seed of the Monte Carlo runs.
    source : str
        Where the record came from, for the report.
    progress : callable, optional
        Called with the name of each stage as it starts (a progress bar's hook).

    Returns
    -------
    LabReport

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat.lab import run_lab_on
    >>> model = xhat.tank(R=1.0)
    >>> data = xhat.simulate(model, np.ones(40), 10.0, seed=1)
    >>> report = run_lab_on(model, data.y, data.u, x0=np.array([10.0]), P0=np.array([[0.2]]))
    >>> report.truth is None, report.methods[0].name
    (True, 'kalman')
    """
    level = as_probability(level, "level")
    horizon = as_positive_int(horizon, "horizon")
    seed = as_positive_int(seed, "seed", minimum=0)
    y = np.asarray(y, dtype=float)
    if y.ndim != 2 or y.shape[1] != model.p or y.shape[0] < 2:
        raise ShapeError(f"y: expected (N, p) = (N >= 2, {model.p}) measurements, got shape "
                         f"{y.shape}")
    N = y.shape[0]
    u = np.zeros((N, model.m)) if u is None else np.asarray(u, dtype=float)
    if u.shape != (N, model.m):
        raise ShapeError(f"u: expected shape {(N, model.m)}, got {u.shape}")
    x = None
    if truth is not None:
        truth = np.asarray(truth, dtype=float)
        if truth.shape != (N, model.n):
            raise ShapeError(f"truth: expected shape {(N, model.n)}, got {truth.shape}")
        x = np.vstack([truth, np.full((1, model.n), np.nan)])  # x[N] is not recorded
    data = Trajectory(x=x, y=y, u=u, w=None, v=None)  # type: ignore[arg-type]
    prior = Prior(np.asarray(x0, dtype=float), np.asarray(P0, dtype=float), horizon)
    return _run(model, data, prior, level, seed, source, progress)


def _run(model: LinearModel, data: Trajectory, prior: Prior, level: float, seed: int,
         source: str, progress: Callable[[str], None] | None) -> LabReport:
    say = progress or (lambda stage: None)
    filt = kalman_filter(model, data.y, data.u, x0=prior.x0, P0=prior.P0)
    gaps = bool(np.isnan(data.y).any())
    methods = []
    for name, description, predictor, fn in METHODS:
        say(name)
        if gaps and name in FIXED_GAIN:
            # a fixed gain has no answer for a missing measurement: the other methods take
            # the record, these say why they did not run
            means = np.full((len(data.y), model.n), np.nan)
            methods.append(MethodResult(name, description.format(horizon=prior.horizon)
                                        + "; not run: a fixed gain cannot skip the record's "
                                        "missing measurements", means, None, predictor,
                                        float("nan"), level, skipped="missing measurements"))
            continue
        (means, cov), seconds = _timed(lambda fn=fn: fn(model, data, prior))
        methods.append(MethodResult(name, description.format(horizon=prior.horizon), means,
                                    cov, predictor, seconds, level))
    say("drain")
    drain_truth, drain = _drain_methods(level)
    say("monte carlo")
    mc = monte_carlo(model, len(data.y), level, seed=seed, u=data.u, prior=prior)
    from ._consistency import record_tests

    tests = record_tests(filt, level=0.99)
    return LabReport(model, data, filt, steady_state(model), methods, level, seed, drain_truth,
                     drain, mc, prior, source, tests)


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
    what = "the tank" if report.source.startswith("simulated tank") else "the model"
    out = [f"Record: {report.source}, {len(report.data.y)} samples"
           + ("" if report.truth is not None else " (no true states: no rmse, coverage, NEES)"),
           "", f"Riccati recursion of {what}, k = 0, 1, ...", "    k      L[k]      P[k]"]
    for k, (L, P) in enumerate(riccati_rows(report)):
        out.append(f"  {k:3d}  {L:8.4f}  {P:8.4f}")
    out.append(f"steady state  L = {report.steady.L[0, 0]:.4f}  P = {report.steady.P[0, 0]:.4f}"
               f"  pole of A - L C = {report.steady.poles[0].real:.4f}")
    out.append("")
    pct = f"{100 * report.level:g} %"
    # Unnormalized time-averages: the NEES of n states averages n, the NIS of p outputs p.
    n, p = report.model.n, report.model.p
    expected = "1" if n == p == 1 else f"n = {n} and p = {p}"
    out.append(f"{'method':<11}{'rmse':>8}{'coverage':>10}{'NEES':>8}{'NIS':>8}{'seconds':>11}"
               f"  (coverage of the {pct} bounds; NEES, NIS time-averages, expected {expected})")
    truth = report.truth
    for m in report.methods:
        out.append(f"{m.name:<11}{_number(m.rmse(truth), 8)}{_stat(m.coverage(truth), 10, 3)}"
                   f"{_stat(m.nees(truth), 8, 3)}{_stat(m.nis(report.model, report.data), 8, 3)}"
                   + (f"{'-':>11}" if m.skipped else f"{m.seconds:11.2e}")
                   + f"  {m.description}")
    if report.record_tests:
        out += ["", "Consistency of the Kalman filter on this record, 99 % bounds:"]
        out += [_test_line(key, test) for key, test in report.record_tests.items()]
    mc = report.monte_carlo
    out += ["", "Consistency of the Kalman filter over 200 runs (one batched call), 99 % bounds:"]
    out += [_test_line(key, test) for key, test in mc.items()]
    out += ["", "Constraints: the tank draining to empty (true volume >= 0)",
            f"{'method':<11}{'rmse':>9}{'min est':>10}{'seconds':>11}"]
    for m in report.drain_methods:
        out.append(f"{m.name:<11}{m.rmse(report.drain_truth):9.4f}{m.means.min():10.4f}"
                   + (f"{'-':>11}" if m.skipped else f"{m.seconds:11.2e}")
                   + f"  {m.description}")
    return "\n".join(out)


def _test_line(key: str, test: ConsistencyTest) -> str:
    verdict = "pass" if test.passed else "FAIL"
    if key.startswith("whiteness"):
        return (f"  {key:<13} {test.outside} of {np.size(test.statistic)} lags outside "
                f"+-{float(np.max(test.upper)):.3f} (allowed {test.allowed})  {verdict}")
    return (f"  {key:<13} {float(test.statistic):.4f} in [{float(test.lower):.4f}, "
            f"{float(test.upper):.4f}]  {verdict}")


def _number(value: float | None, width: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:{width}.4f}"


def _stat(test: ConsistencyTest | None, width: int, digits: int) -> str:
    if test is None:
        return f"{'-':>{width}}"
    return f"{float(test.statistic):{width}.{digits}f}"


def _test_json(test: ConsistencyTest | None) -> dict | None:
    if test is None:
        return None
    return {"statistic": np.asarray(test.statistic).tolist(),
            "lower": np.asarray(test.lower).tolist(), "upper": np.asarray(test.upper).tolist(),
            "passed": bool(test.passed)}


def _statistic(test: ConsistencyTest | None) -> float | None:
    return None if test is None else float(test.statistic)


def summary(report: LabReport) -> dict:
    """The content of ``summary.json``."""
    truth = report.truth
    return {
        "model": {"A": report.model.A.tolist(), "B": report.model.B.tolist(),
                  "C": report.model.C.tolist(), "Q": report.model.Q.tolist(),
                  "R": report.model.R.tolist()},
        "seed": report.seed,
        "source": report.source,
        "samples": len(report.data.y),
        "level": report.level,
        "prior": {"x0": report.prior.x0.tolist(), "P0": report.prior.P0.tolist(),
                  "horizon": report.prior.horizon},
        "riccati": riccati_rows(report),
        "steady_state": {"L": report.steady.L.tolist(), "P": report.steady.P.tolist()},
        "methods": {
            m.name: {"skipped": m.skipped} if m.skipped is not None else {
                     "rmse": m.rmse(truth),
                     "coverage": _statistic(m.coverage(truth)),
                     "seconds": m.seconds,
                     "nees": _test_json(m.nees(truth)),
                     "nis": _test_json(m.nis(report.model, report.data))}
            for m in report.methods
        },
        "monte_carlo": {k: _test_json(v) for k, v in report.monte_carlo.items()},
        "record": {k: _test_json(v) for k, v in report.record_tests.items()},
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

    out = Path(out)
    d = report.data
    truth = report.truth
    columns = [d.u, d.y] if truth is None else [d.u, truth, d.y]
    written = [
        write_record(out / "data.csv", Record(u=d.u, y=d.y, x=truth)),
        atomic_write(out / "data.mat",
                     lambda fh: scipy.io.savemat(fh, {"data": np.hstack(columns)}),
                     binary=True),
        write_json(out / "summary.json", summary(report)),
    ]
    if not plots:
        return written
    from .plot import lab_figures, save_figure  # matplotlib: only when drawing

    for stem, fig in lab_figures(report).items():
        written.append(save_figure(out / f"{stem}.png", fig))
    return written
