"""Property tests: random models and data give a result or an XhatError, never anything else."""

from decimal import Decimal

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


class _Unconvertible:
    """An array-like whose conversion fails."""

    def __init__(self, exc):
        self.exc = exc

    def __array__(self, dtype=None, copy=None):
        raise self.exc


def _at(a, rng):
    return tuple(int(rng.integers(0, s)) for s in a.shape)


@st.composite
def disguised(draw, a):
    """The same values as another type (lists, masked, object, long double), or a hostile one:
    a Python int or a Decimal beyond float64, a masked or None entry, an unconvertible object."""
    kind = draw(st.sampled_from(["array"] * 12 + ["list", "masked", "masked_none", "object",
                                                  "longdouble", "int_10**400", "decimal_1e400",
                                                  "none", "unconvertible", "memory"]))
    a = np.array(a, dtype=float)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind == "array" or (not a.size and kind not in ("unconvertible", "memory")):
        return a
    if kind == "list":
        return a.tolist()
    if kind == "masked":  # a mask with something masked, over a placeholder far off
        mask = np.zeros(a.shape, bool)
        mask[_at(a, rng)] = True
        return np.ma.masked_array(np.where(mask, 1e6, a), mask=mask)
    if kind == "masked_none":
        return np.ma.masked_array(a)
    if kind == "longdouble":
        out = a.astype(np.longdouble)
        out[_at(a, rng)] = np.longdouble("1e4000")
        return out
    if kind == "unconvertible":
        return _Unconvertible(RuntimeError("cannot convert"))
    if kind == "memory":
        return _Unconvertible(MemoryError())
    out = a.astype(object)
    if kind != "object":
        out[_at(a, rng)] = {"int_10**400": 10**400, "decimal_1e400": Decimal("-1e400"),
                            "none": None}[kind]
    return out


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
        with np.errstate(invalid="ignore"):  # inf - inf: a NaN entry, refused by name
            J = J + draw(arrays((n + p, n + p)))  # most likely no longer a covariance
    kwargs = dict(
        A=A * draw(st.sampled_from([0.5, 1.0, 2.0])),
        B=draw(arrays((draw(maybe_wrong(n)), m))) if m else None,
        C=draw(arrays((p, draw(maybe_wrong(n))))),
        D=draw(st.one_of(st.none(), arrays((p, m)))) if m else None,
        Q=J[:n, :n], R=J[n:, n:],
        S=J[:n, n:] if draw(st.booleans()) else None,
    )
    if draw(st.integers(0, 3)) == 0:
        key = draw(st.sampled_from(sorted(k for k, v in kwargs.items() if v is not None)))
        kwargs[key] = draw(disguised(kwargs[key]))
    y = draw(arrays((N, draw(maybe_wrong(p)))))
    if draw(st.booleans()):
        y[draw(arrays((N, y.shape[1]))) > 1.0] = np.nan
    u = draw(arrays((draw(maybe_wrong(N)), m))) if m and draw(st.integers(0, 5)) else None
    x0 = draw(arrays((draw(maybe_wrong(n)),)))
    F = draw(arrays((n, n)))
    P0 = F @ F.T + draw(st.sampled_from([0.0, 1e-2, 1.0])) * np.eye(n)
    if draw(st.integers(0, 4)) == 0:
        with np.errstate(invalid="ignore"):
            P0 = P0 + draw(arrays((n, n)))
    if draw(st.booleans()):
        y = draw(disguised(y))
    if u is not None and draw(st.booleans()):
        u = draw(disguised(u))
    if draw(st.integers(0, 3)) == 0:
        x0 = draw(disguised(x0))
    if draw(st.integers(0, 3)) == 0:
        P0 = draw(disguised(P0))
    return kwargs, y, u, x0, P0


def _outcome(call):
    try:
        call()
    except xhat.XhatError as exc:
        assert isinstance(exc, ValueError), exc  # caused by the input, so a ValueError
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
        lambda: xhat.simulate(model, 5 if u is None else u, x0, seed=1),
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
