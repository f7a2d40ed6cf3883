"""Property tests: random models and data give a result or an XhatError, never anything else."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import xhat

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
SPECIAL = [np.nan, np.inf, -np.inf, 0.0, 1e6, -1e6]


@st.composite
def arrays(draw, shape):
    """An array of the given shape, usually well-behaved, sometimes with special values."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    a = rng.standard_normal(shape)
    if draw(st.integers(0, 29)) == 0 and a.size:
        idx = tuple(int(rng.integers(0, s)) for s in shape)
        a[idx] = draw(st.sampled_from(SPECIAL))
    return a


@st.composite
def maybe_wrong(draw, n):
    """A size that is usually ``n`` and sometimes not."""
    return draw(st.sampled_from([n] * 18 + [max(n - 1, 0), n + 1]))


@st.composite
def problems(draw):
    n, p, m = draw(st.integers(1, 4)), draw(st.integers(1, 3)), draw(st.integers(0, 2))
    N = draw(st.integers(1, 12))
    A = draw(arrays((n, draw(maybe_wrong(n)))))
    G = draw(arrays((n + p, n + p)))
    J = G @ G.T + draw(st.sampled_from([0.0, 1e-3, 1.0])) * np.eye(n + p)
    if draw(st.integers(0, 5)) == 0:
        J = J + draw(arrays((n + p, n + p)))  # most likely no longer a covariance
    kwargs = dict(
        A=A * draw(st.sampled_from([0.5, 1.0, 2.0])),
        B=draw(arrays((draw(maybe_wrong(n)), m))) if m else None,
        C=draw(arrays((p, draw(maybe_wrong(n))))),
        D=draw(st.one_of(st.none(), arrays((p, m)))) if m else None,
        Q=J[:n, :n], R=J[n:, n:],
        S=J[:n, n:] if draw(st.booleans()) else None,
    )
    y = draw(arrays((N, draw(maybe_wrong(p)))))
    if draw(st.booleans()):
        y[draw(arrays((N, y.shape[1]))) > 1.0] = np.nan
    u = draw(arrays((draw(maybe_wrong(N)), m))) if m and draw(st.integers(0, 5)) else None
    x0 = draw(arrays((draw(maybe_wrong(n)),)))
    F = draw(arrays((n, n)))
    P0 = F @ F.T + draw(st.sampled_from([0.0, 1e-2, 1.0])) * np.eye(n)
    if draw(st.integers(0, 4)) == 0:
        P0 = P0 + draw(arrays((n, n)))
    return kwargs, y, u, x0, P0


def _outcome(call):
    try:
        call()
    except xhat.XhatError:
        return "error"
    return "ok"


@SETTINGS
@given(problems())
def test_every_estimator_gives_a_result_or_an_xhat_error(problem):
    kwargs, y, u, x0, P0 = problem
    try:
        model = xhat.LinearModel(kwargs.pop("A"), kwargs.pop("B"), kwargs.pop("C"),
                                 kwargs.pop("D"), **kwargs)
    except xhat.XhatError:
        return
    calls = [
        lambda: xhat.kalman_filter(model, y, u, x0=x0, P0=P0),
        lambda: xhat.kalman_filter(model, y, u, x0=x0, P0=P0, method="square_root"),
        lambda: xhat.rts_smoother(model, y, u, x0=x0, P0=P0),
        lambda: xhat.batch_estimate(model, y, u, x0=x0, P0=P0),
        lambda: xhat.steady_state(model),
        lambda: xhat.steady_state_filter(model, y, u, x0=x0),
        lambda: xhat.kalman(model, "current").simulate(u, y, x0),
        lambda: xhat.MovingHorizonEstimator(model, 3, x0=x0, P0=P0).run(y, u),
        lambda: xhat.MovingHorizonEstimator(
            model, 2, x0=x0, P0=P0, constraints=xhat.Constraints(x_min=-5.0)).run(y, u),
        lambda: xhat.simulate(model, u if u is not None else len(y), x0, seed=1),
    ]
    outcomes = [_outcome(call) for call in calls]
    assert set(outcomes) <= {"ok", "error"}


@SETTINGS
@given(problems())
def test_results_are_finite_when_the_input_is(problem):
    """Whatever passes validation with finite data yields finite estimates."""
    kwargs, y, u, x0, P0 = problem
    try:
        model = xhat.LinearModel(kwargs.pop("A"), kwargs.pop("B"), kwargs.pop("C"),
                                 kwargs.pop("D"), **kwargs)
        r = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    except xhat.XhatError:
        return
    assert np.all(np.isfinite(r.predicted_means))
    assert np.all(np.isfinite(r.predicted_covariances))
    assert np.isfinite(r.log_likelihood)
