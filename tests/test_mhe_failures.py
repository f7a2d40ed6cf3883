"""MHE when things go wrong: failed updates change nothing, infeasible windows are
InfeasibleErrors, a solver's failure falls back to another, and bad input is an XhatError."""

import inspect

import numpy as np
import pytest

import xhat
import xhat._mhe_window
import xhat._window_qp
from xhat.lab import drain_scenario

# A measurement 50 with |v| <= 1 needs C x >= 49, x >= 490: impossible under x <= 100.
BOXED = xhat.Constraints(x_max=100.0, v_min=-1.0, v_max=1.0)
OUTLIER = 50.0


def _tank(N=200, seed=6):
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(N), 10.0, seed=seed)
    return model, data.y[:, 0], data.u[:, 0]


def _pair(model, arrival="kalman", constraints=BOXED, horizon=10):
    return [xhat.MovingHorizonEstimator(model, horizon, x0=10.0, P0=0.2, arrival=arrival,
                                        constraints=constraints) for _ in range(2)]


# before the window is full; full but the arrival covariance still moving; on the compiled
# fast path (Kalman arrival converged, and fixed and steady weights)
@pytest.mark.parametrize(("arrival", "bad_at"), [("kalman", 3), ("kalman", 60),
                                                 ("kalman", 170), ("fixed", 30),
                                                 ("steady", 9)])
def test_an_infeasible_sample_changes_nothing(arrival, bad_at):
    model, y, u = _tank()
    hit, clean = _pair(model, arrival)
    est_hit, est_clean = [], []
    for k in range(len(y)):
        if k == bad_at:
            on_fast_path = hit._fast is not None
            with pytest.raises(xhat.InfeasibleError, match=rf"sample {k}\b"):
                hit.update(OUTLIER, u[k])
        est_hit.append((hit.update(y[k], u[k]), hit.last_active))
        est_clean.append((clean.update(y[k], u[k]), clean.last_active))
    assert on_fast_path == (bad_at in (170, 30))
    np.testing.assert_array_equal(np.array([e for e, _ in est_hit]),
                                  np.array([e for e, _ in est_clean]))
    assert [a for _, a in est_hit] == [a for _, a in est_clean]


@pytest.mark.parametrize("bad", [([1.0, 2.0], 1.0), (np.inf, 1.0), (1.0, np.nan),
                                 (10**400, 1.0), ("x", 1.0), (1.0, None), ([[1.0], [2, 3]], 1.0)])
@pytest.mark.parametrize("bad_at", [4, 40, 170])
def test_a_bad_sample_changes_nothing(bad, bad_at):
    model, y, u = _tank()
    y = y.copy()
    y[bad_at - 1] = np.nan  # the failure comes right after a gap too
    hit, clean = _pair(model, constraints=None)
    a, b = [], []
    for k in range(len(y)):
        if k == bad_at:
            with pytest.raises(xhat.XhatError):
                hit.update(*bad)
        a.append(hit.update(y[k], u[k]))
        b.append(clean.update(y[k], u[k]))
    np.testing.assert_array_equal(np.array(a), np.array(b))


def test_infeasible_is_a_value_error_naming_the_sample():
    model, y, u = _tank(20)
    mhe = xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2, constraints=BOXED)
    for k in range(7):
        mhe.update(y[k], u[k])
    with pytest.raises(xhat.InfeasibleError, match="constraints: the MHE window at sample 7 "
                                                   "is infeasible") as info:
        mhe.update(OUTLIER, u[7])
    assert isinstance(info.value, ValueError) and not isinstance(info.value, RuntimeError)
    y_bad = y.copy()
    y_bad[12] = OUTLIER
    with pytest.raises(xhat.InfeasibleError, match="sample 12"):
        mhe.run(y_bad, u)
    # constraints that contradict each other: infeasible at the first sample
    contradictory = xhat.Constraints(x_min=0.0, G=[[1.0]], h=[-1.0])
    with pytest.raises(xhat.InfeasibleError, match="sample 0"):
        xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2,
                                    constraints=contradictory).update(1.0, 1.0)


def _drain_reference(horizon=10, N=80):
    model, _, y, u = drain_scenario(seed=1, samples=N)
    c = xhat.Constraints(x_min=0.0)
    make = lambda: xhat.MovingHorizonEstimator(model, horizon, x0=2.0, P0=1.0,  # noqa: E731
                                               constraints=c)
    return make, y, u, make().run(y, u)


def _failing_daqp(flag):
    def solve(H, f, A, hi, lo, sense):
        return np.zeros(len(f)), flag, np.zeros(len(lo))
    return solve


@pytest.mark.parametrize("flag", [-4, -2, -1])  # iteration limit, cycling, a false verdict
def test_when_daqp_fails_the_sparse_solvers_take_over(monkeypatch, flag):
    make, y, u, ref = _drain_reference()
    assert ref.active.sum() > 20
    monkeypatch.setattr(xhat._window_qp, "daqp_solve", _failing_daqp(flag))
    r = make().run(y, u)
    np.testing.assert_allclose(r.means, ref.means, atol=1e-9)
    np.testing.assert_array_equal(r.active, ref.active)


def _osqp_gives_up(*args):
    return None, "maximum iterations reached"


def test_when_osqp_fails_too_clarabel_solves_it(monkeypatch):
    make, y, u, ref = _drain_reference(N=40)
    monkeypatch.setattr(xhat._window_qp, "daqp_solve", _failing_daqp(-4))
    monkeypatch.setattr(xhat._window_qp, "osqp_solve", _osqp_gives_up)
    r = make().run(y, u)
    np.testing.assert_allclose(r.means, ref.means, atol=1e-5)


def test_large_windows_are_solved_sparse_with_the_same_answer(monkeypatch):
    make, y, u, ref = _drain_reference(horizon=12, N=60)
    monkeypatch.setattr(xhat._mhe_window, "_DENSE_VARS", 0)
    mhe = make()
    r = mhe.run(y, u)
    assert mhe._fast is None
    np.testing.assert_allclose(r.means, ref.means, atol=1e-9)
    np.testing.assert_array_equal(r.active, ref.active)


def test_every_solver_failing_on_a_feasible_window_is_a_solver_error(monkeypatch):
    make, y, u, ref = _drain_reference(N=40)
    mhe = make()
    first = int(np.argmax(ref.active))
    for k in range(first):
        mhe.update(y[k], u[k])
    with monkeypatch.context() as patch:
        patch.setattr(xhat._window_qp, "daqp_solve", _failing_daqp(-4))
        patch.setattr(xhat._window_qp, "osqp_solve", _osqp_gives_up)
        patch.setattr(xhat._window_qp, "clarabel_solve", lambda *a: (None, "NumericalError"))
        with pytest.raises(xhat.SolverError, match=rf"sample {first}\b.*DAQP: iteration limit; "
                                                   "OSQP: maximum iterations reached; "
                                                   "Clarabel: NumericalError"):
            mhe.update(y[first], u[first])
    rest = [mhe.update(y[k], u[k]) for k in range(first, len(y))]
    np.testing.assert_array_equal(np.array(rest), ref.means[first + 1:])


BAD_CONSTRUCTION = [
    (dict(horizon=0), "horizon"), (dict(horizon=-1), "horizon"), (dict(horizon=1.5), "horizon"),
    (dict(horizon=True), "horizon"), (dict(horizon=10**400), "horizon"),
    (dict(horizon="10"), "horizon"), (dict(horizon=None), "horizon"),
    (dict(horizon=np.float64(3.0)), "horizon"),
    (dict(x0=10**400), "x0"), (dict(P0=10**400), "P0"), (dict(x0=[[1.0], [1.0, 2.0]]), "x0"),
    (dict(x0="ten"), "x0"), (dict(x0=np.array([])), "x0"), (dict(P0=[]), "P0"),
    (dict(arrival="smoothed"), "arrival"), (dict(constraints="x >= 0"), "constraints"),
    (dict(constraints=xhat.Constraints(x_min=[0.0, 1.0])), "x_min"),
    (dict(constraints=xhat.Constraints(G=[[1.0, 2.0]], h=[1.0])), "G"),
]


@pytest.mark.parametrize(("change", "name"), BAD_CONSTRUCTION)
def test_bad_construction_is_an_xhat_error_naming_the_argument(change, name):
    args = dict(horizon=5, x0=10.0, P0=0.2) | change
    with pytest.raises(xhat.XhatError, match=rf"(?<!\w){name}(?!\w)"):
        xhat.MovingHorizonEstimator(xhat.tank(), args.pop("horizon"), **args)


BAD_SAMPLES = [
    ((10**400, 1.0), "y_k"), (([10**400], 1.0), "y_k"), (([[1.0], [1.0, 2.0]], 1.0), "y_k"),
    (("abc", 1.0), "y_k"), ((np.array([]), 1.0), "y_k"), (([], 1.0), "y_k"),
    ((None, 1.0), "y_k"), (([None], 1.0), "y_k"), ((object(), 1.0), "y_k"), ((b"1", 1.0), "y_k"),
    ((True, 1.0), "y_k"), ((1 + 2j, 1.0), "y_k"), ((np.inf, 1.0), "y_k"),
    ((np.ones(2), 1.0), "y_k"), ((1.0, 10**400), "u_k"), ((1.0, [[1.0], [1.0, 2.0]]), "u_k"),
    ((1.0, "x"), "u_k"), ((1.0, np.array([])), "u_k"), ((1.0, np.nan), "u_k"), ((1.0,), "u_k"),
]


@pytest.mark.parametrize(("args", "name"), BAD_SAMPLES)
@pytest.mark.parametrize("constrained", [False, True])
def test_bad_samples_are_xhat_errors_naming_the_argument(args, name, constrained):
    c = xhat.Constraints(x_min=0.0) if constrained else None
    mhe = xhat.MovingHorizonEstimator(xhat.tank(), 3, x0=10.0, P0=0.2, constraints=c)
    fresh = xhat.MovingHorizonEstimator(xhat.tank(), 3, x0=10.0, P0=0.2, constraints=c)
    with pytest.raises(xhat.XhatError, match=rf"(?<!\w){name}(?!\w)"):
        mhe.update(*args)
    np.testing.assert_array_equal(mhe.update(1.5, 1.0), fresh.update(1.5, 1.0))


BAD_RECORDS = [
    ((np.zeros((0, 10, 1)), np.ones(10)), "y"), ((np.zeros((2, 0, 1)), None), "y"),
    ((np.zeros(0), None), "y"), (([[1.0], [1.0, 2.0]], np.ones(2)), "y"), (("abc", None), "y"),
    ((10**400, None), "y"), (([10**400, 1.0], np.ones(2)), "y"), ((np.ones((3, 2)), None), "y"),
    ((np.ones(3), [[1.0], [1.0, 2.0], [1.0]]), "u"), ((np.ones(3), None), "u"),
    ((np.ones(3), 10**400), "u"), ((np.ones(3), "abc"), "u"), ((np.ones(3), np.ones(4)), "u"),
    ((np.ones(3), [1.0, np.nan, 1.0]), "u"),
]


@pytest.mark.parametrize(("args", "name"), BAD_RECORDS)
def test_bad_records_are_xhat_errors_naming_the_argument(args, name):
    mhe = xhat.MovingHorizonEstimator(xhat.tank(), 3, x0=10.0, P0=0.2)
    with pytest.raises(xhat.XhatError, match=rf"(?<!\w){name}(?!\w)"):
        mhe.run(*args)


def test_the_documentation_says_what_each_error_means():
    cls = xhat.MovingHorizonEstimator
    for doc in (inspect.getdoc(cls), inspect.getdoc(cls.update), inspect.getdoc(cls.run)):
        assert "Raises" in doc
        for name in ("ShapeError", "DataError", "InfeasibleError", "NumericalError",
                     "SolverError"):
            assert name in doc
    assert "exactly as before the call" in " ".join(inspect.getdoc(cls.update).split())


@pytest.mark.parametrize("warm", [0, 12])  # while the window fills, and on the fast path
def test_masked_and_huge_samples(warm):
    model = xhat.tank()

    def fresh():
        mhe = xhat.MovingHorizonEstimator(model, 3, x0=10.0, P0=0.2)
        for _ in range(warm):
            mhe.update(2.0, 1.0)
        return mhe

    # a masked measurement is a missing one, never its placeholder
    a, b = fresh(), fresh()
    np.testing.assert_array_equal(a.update(np.ma.masked_array([2.0], mask=[True]), 1.0),
                                  b.update(np.nan, 1.0))
    # a masked input, or values whose squares overflow, are refused, and change nothing
    mhe, twin = fresh(), fresh()
    for y, u, name in ((2.0, np.ma.masked_array([1.0], mask=[True]), "u_k"),
                       (1e308, 1.0, "y_k"), (2.0, 1e200, "u_k")):
        with pytest.raises(xhat.DataError, match=name):
            mhe.update(y, u)
    np.testing.assert_array_equal(mhe.update(2.0, 1.0), twin.update(2.0, 1.0))


def test_an_estimate_at_the_stand_in_for_an_absent_bound_is_an_error():
    # measurements 1e150 standard deviations from the prior: the window solution would reach
    # the solvers' 1e30 stand-in for "no upper bound" and be capped there, silently
    model = xhat.LinearModel(np.diag([10.0, 10.0]), None, [[1.0, 0.0]], Q=np.eye(2), R=1.0)
    mhe = xhat.MovingHorizonEstimator(model, 3, x0=[0.0, 0.0], P0=np.eye(2), arrival="fixed",
                                      constraints=xhat.Constraints(x_min=[-1e300, -1e300]))
    with pytest.raises(xhat.NumericalError, match="stand-in for an absent bound"):
        for _ in range(10):
            mhe.update(1e150)
