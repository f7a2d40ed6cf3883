"""Bad input gets a clear error at every public entry: the type, and the argument's name."""

import dataclasses
import re
from decimal import Decimal
from fractions import Fraction

import numpy as np
import pytest

import xhat

A = np.array([[0.9, 0.1], [0.0, 0.8]])
B = np.array([[1.0], [0.5]])
C = np.eye(2)
MODEL = xhat.LinearModel(A, B, C, Q=0.1 * np.eye(2), R=0.2 * np.eye(2))
Y = np.ones((10, 2))
U = np.ones((10, 1))
X0 = np.zeros(2)
P0 = np.eye(2)

# Every public entry that takes a record, as f(model, y, u, x0, P0).
ENTRIES = {
    "kalman_filter": lambda m, y, u, x0, P0: xhat.kalman_filter(m, y, u, x0=x0, P0=P0),
    "kalman_filter_sqrt": lambda m, y, u, x0, P0: xhat.kalman_filter(
        m, y, u, x0=x0, P0=P0, method="square_root"),
    "steady_state_filter": lambda m, y, u, x0, P0: xhat.steady_state_filter(m, y, u, x0=x0),
    "estimator.simulate": lambda m, y, u, x0, P0: xhat.kalman(m).simulate(u, y, x0),
    "rts_smoother": lambda m, y, u, x0, P0: xhat.rts_smoother(m, y, u, x0=x0, P0=P0),
    "batch_estimate": lambda m, y, u, x0, P0: xhat.batch_estimate(m, y, u, x0=x0, P0=P0),
    "batch_constrained": lambda m, y, u, x0, P0: xhat.batch_estimate(
        m, y, u, x0=x0, P0=P0, constraints=xhat.Constraints(x_min=-100.0)),
    "batch_problem": lambda m, y, u, x0, P0: xhat.batch_problem(m, y, u, x0=x0, P0=P0),
    "mhe.run": lambda m, y, u, x0, P0: xhat.MovingHorizonEstimator(
        m, 3, x0=x0, P0=P0).run(y, u),
    "mhe.run_constrained": lambda m, y, u, x0, P0: xhat.MovingHorizonEstimator(
        m, 3, x0=x0, P0=P0, constraints=xhat.Constraints(x_max=100.0)).run(y, u),
}
USES_P0 = [k for k in ENTRIES if k not in ("steady_state_filter", "estimator.simulate")]


def _check(call, name, kind=xhat.XhatError):
    with pytest.raises(kind, match=rf"(?<!\w){name}(?!\w)") as info:
        call()
    assert isinstance(info.value, xhat.XhatError)
    assert isinstance(info.value, ValueError | np.linalg.LinAlgError | RuntimeError)
    return info.value


@pytest.mark.parametrize("entry", ENTRIES)
def test_good_input_works(entry):
    ENTRIES[entry](MODEL, Y, U, X0, P0)


@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize(
    ("change", "name"),
    [
        (dict(y=np.ones((10, 3))), "y"),
        (dict(y=np.ones(10)), "y"),
        (dict(y=np.ones((0, 2))), "y"),
        (dict(y=np.ones((10, 2)) + 1j), "y"),
        (dict(y=[["a", "b"]] * 10), "y"),
        (dict(u=None), "u"),
        (dict(u=np.ones((9, 1))), "u"),
        (dict(u=np.ones((10, 2))), "u"),
        (dict(u=np.ones((10, 1)) * 1j), "u"),
        (dict(x0=np.zeros(3)), "x0"),
        (dict(x0=[0.0, np.nan]), "x0"),
        (dict(x0=[0.0, 1j]), "x0"),
        (dict(x0=None), "x0"),
    ],
    ids=["y_p", "y_1d", "y_empty", "y_complex", "y_text", "u_missing", "u_length", "u_width",
         "u_complex", "x0_size", "x0_nan", "x0_complex", "x0_none"],
)
def test_bad_record_arguments(entry, change, name):
    args = dict(m=MODEL, y=Y, u=U, x0=X0, P0=P0) | change
    _check(lambda: ENTRIES[entry](**args), name, ValueError)


@pytest.mark.parametrize("entry", USES_P0)
@pytest.mark.parametrize(
    "bad",
    [np.eye(3), [[1.0, 0.5], [0.0, 1.0]], [[1.0, 0.0], [0.0, -1.0]], [[1.0, 0.0], [0.0, np.inf]],
     np.eye(2) * 1j, "eye"],
    ids=["size", "asymmetric", "indefinite", "inf", "complex", "text"],
)
def test_bad_prior_covariance(entry, bad):
    _check(lambda: ENTRIES[entry](MODEL, Y, U, X0, bad), "P0", ValueError)


@pytest.mark.parametrize("entry", USES_P0)
def test_round_off_asymmetry_in_P0_is_accepted(entry):
    P0_round = np.array([[1.0, 0.3], [0.3 * (1 + 1e-13), 1.0]])
    ENTRIES[entry](MODEL, Y, U, X0, P0_round)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(Q=[[0.1, 0.05], [0.0, 0.1]]), "Q"),
        (dict(Q=[[0.1, 0.0], [0.0, -0.1]]), "Q"),
        (dict(Q=[[0.1, 0.0], [0.0, np.nan]]), "Q"),
        (dict(R=[[0.2, 0.1], [0.0, 0.2]]), "R"),
        (dict(R=np.zeros((2, 2))), "R"),
        (dict(R=[[1.0, 1.0], [1.0, 1.0]]), "R"),
        (dict(R=np.eye(2) * 1j), "R"),
        (dict(S=np.ones((2, 2)) * 10), "S"),
        (dict(S=np.ones((3, 2))), "S"),
        (dict(A=[[np.inf, 0.0], [0.0, 1.0]]), "A"),
        (dict(B=[[np.nan], [0.0]]), "B"),
        (dict(C=[[1.0, 0.0], [0.0, 1j]]), "C"),
        (dict(D=np.ones((3, 1))), "D"),
        (dict(A=np.ones((2, 3))), "A"),
        (dict(C=np.ones((2, 3))), "C"),
    ],
)
def test_bad_models(kwargs, name):
    args = dict(A=A, B=B, C=C, D=None, Q=0.1 * np.eye(2), R=0.2 * np.eye(2), S=None) | kwargs
    _check(lambda: xhat.LinearModel(args.pop("A"), args.pop("B"), args.pop("C"),
                                    args.pop("D"), **args), name, ValueError)
    args = dict(A=A, B=B, C=C, D=None, Q=0.1 * np.eye(2), R=0.2 * np.eye(2), S=None) | kwargs
    _check(lambda: xhat.LinearModel.from_continuous(
        args.pop("A"), args.pop("B"), args.pop("C"), args.pop("D"), T=0.5, **args), name,
        ValueError)


@pytest.mark.parametrize(("kwargs", "name"), [(dict(kv=np.nan), "kv"), (dict(kb=np.inf), "kb"),
                                              (dict(T=0.0), "T"), (dict(T=-1.0), "T"),
                                              (dict(Q=-0.1), "Q"), (dict(R=0.0), "R"),
                                              (dict(kv=1j), "kv"), (dict(kv=-0.1), "kv")])
def test_bad_tank(kwargs, name):
    _check(lambda: xhat.tank(**kwargs), name, ValueError)


UNDETECTABLE = xhat.LinearModel(np.diag([1.2, 0.5]), B, [[0.0, 1.0]], Q=np.eye(2), R=1.0)
UNDRIVEN = xhat.LinearModel(np.diag([1.0, 0.5]), B, [[1.0, 1.0]], Q=np.diag([0.0, 1.0]), R=1.0)


@pytest.mark.parametrize("model", [UNDETECTABLE, UNDRIVEN], ids=["undetectable", "undriven"])
@pytest.mark.parametrize(
    "call",
    [lambda m: xhat.steady_state(m), lambda m: xhat.kalman(m),
     lambda m: xhat.kalman(m, "current"),
     lambda m: xhat.steady_state_filter(m, np.ones(5), np.ones(5), x0=np.zeros(2)),
     lambda m: xhat.lmi_gain(m)],
    ids=["steady_state", "kalman", "kalman_current", "steady_state_filter", "lmi_gain"],
)
def test_models_without_a_steady_state_are_refused(model, call):
    err = _check(lambda: call(model), "model", np.linalg.LinAlgError)
    assert isinstance(err, xhat.NotDetectableError)


def test_mhe_with_steady_arrival_refuses_them_too():
    err = _check(lambda: xhat.MovingHorizonEstimator(UNDETECTABLE, 3, x0=np.zeros(2),
                                                     P0=np.eye(2), arrival="steady"),
                 "model", np.linalg.LinAlgError)
    assert isinstance(err, xhat.NotDetectableError)
    # the undriven mode comes with a singular Q, which the window cost cannot weigh at all
    _check(lambda: xhat.MovingHorizonEstimator(UNDRIVEN, 3, x0=np.zeros(2), P0=np.eye(2),
                                               arrival="steady"), "Q", ValueError)


def test_non_models_are_refused_everywhere():
    for entry in ENTRIES.values():
        _check(lambda e=entry: e(np.eye(2), Y, U, X0, P0), "model", ValueError)
    for call in (xhat.steady_state, xhat.kalman, xhat.lmi_gain):
        _check(lambda c=call: c("tank"), "model", ValueError)
    _check(lambda: xhat.simulate(None, U, X0), "model", ValueError)
    _check(lambda: xhat.robust_gain([MODEL, "tank"]), r"models\[1\]", ValueError)


def test_options_are_checked():
    _check(lambda: xhat.kalman_filter(MODEL, Y, U, x0=X0, P0=P0, method="fast"), "method",
           ValueError)
    _check(lambda: xhat.kalman(MODEL, form="now"), "form", ValueError)
    _check(lambda: xhat.lmi_gain(MODEL, solver="NOPE"), "solver", ValueError)
    _check(lambda: xhat.robust_gain([MODEL], radius=1.5), "radius", ValueError)
    r = xhat.kalman_filter(MODEL, Y, U, x0=X0, P0=P0)
    _check(lambda: r.interval(0.0), "level", ValueError)
    _check(lambda: r.interval(0.95, which="both"), "which", ValueError)
    s = xhat.rts_smoother(MODEL, Y, U, x0=X0, P0=P0)
    _check(lambda: s.interval(2.0), "level", ValueError)
    for horizon in (0, -3, 1.5, None):
        _check(lambda h=horizon: xhat.MovingHorizonEstimator(MODEL, h, x0=X0, P0=P0), "horizon",
               ValueError)
    _check(lambda: xhat.simulate(MODEL, U, X0, seed="x"), "seed", ValueError)


def test_infeasible_constraints_are_named():
    infeasible = xhat.Constraints(x_min=1.0, G=[[1.0, 0.0]], h=[0.0])
    err = _check(lambda: xhat.batch_estimate(MODEL, Y, U, x0=X0, P0=P0, constraints=infeasible),
                 "constraints", ValueError)
    assert isinstance(err, xhat.InfeasibleError)
    mhe = xhat.MovingHorizonEstimator(MODEL, 3, x0=X0, P0=P0, constraints=infeasible)
    err = _check(lambda: mhe.update(Y[0], U[0]), "constraints", ValueError)
    assert isinstance(err, xhat.InfeasibleError)
    _check(lambda: xhat.Constraints(v_min=1.0, v_max=0.0), "v_min, v_max", ValueError)
    _check(lambda: xhat.Constraints(w_min=[0.0, 1.0], w_max=[1.0, 0.5]), "w_min, w_max",
           ValueError)


# -- hostile values: whatever the caller passes, an XhatError that names the argument -----------

class _RaisingArray:
    """An array-like whose conversion fails with the given exception."""

    def __init__(self, exc):
        self.exc = exc

    def __array__(self, dtype=None, copy=None):
        raise self.exc


def _replace_first(value, item):
    """``value`` as nested Python lists with its first entry replaced by ``item``."""
    rows = np.asarray(value, dtype=object).tolist()
    target = rows
    while isinstance(target[0], list):
        target = target[0]
    target[0] = item
    return rows


def _masked_first(value):
    data = np.array(value, dtype=float)
    data[(0,) * data.ndim] = 1e6  # the placeholder under the mask, far off
    mask = np.zeros(data.shape, bool)
    mask[(0,) * data.ndim] = True
    return np.ma.masked_array(data, mask=mask)


def _longdouble_first(value):
    arr = np.asarray(value, dtype=np.longdouble)
    arr[(0,) * arr.ndim] = np.longdouble("1e4000")
    return arr


# (make the hostile version of a good value, whether a measurement y may take it as missing)
HOSTILE = {
    "int_10**400": (lambda v: _replace_first(v, 10**400), False),
    "scalar_10**400": (lambda v: 10**400, False),
    "decimal_1e400": (lambda v: _replace_first(v, Decimal("1e400")), False),
    "longdouble_1e4000": (_longdouble_first, False),
    "float_1e308": (lambda v: _replace_first(v, 1e308), False),
    "string_entry": (lambda v: _replace_first(v, "1.0"), False),
    "complex_entry": (lambda v: _replace_first(v, 1 + 2j), False),
    "ragged": (lambda v: [[1.0, 2.0], [3.0]], False),
    "array_raises": (lambda v: _RaisingArray(RuntimeError("no array today")), False),
    "array_memory": (lambda v: _RaisingArray(MemoryError()), False),
    "too_large_to_convert": (lambda v: np.broadcast_to(np.True_, (10**14, *np.shape(v)[1:])),
                             False),
    "none_entry": (lambda v: _replace_first(v, None), True),
    "masked_entry": (_masked_first, True),
}
GOOD = dict(y=Y, u=U, x0=X0, P0=P0)


@pytest.mark.parametrize("entry", ENTRIES)
@pytest.mark.parametrize("slot", ["y", "u", "x0", "P0"])
@pytest.mark.parametrize("hostile", HOSTILE)
def test_hostile_values_give_an_xhat_error_naming_the_argument(entry, slot, hostile):
    if slot == "P0" and entry not in USES_P0:
        return
    make, missing = HOSTILE[hostile]
    args = dict(m=MODEL) | GOOD | {slot: make(GOOD[slot])}
    if slot == "y" and missing:  # a missing measurement, like NaN: same outcome as NaN
        nan = dict(m=MODEL) | GOOD | {"y": np.where(np.arange(10)[:, None] + np.arange(2) == 0,
                                                    np.nan, Y)}
        _same_outcome(lambda: ENTRIES[entry](**args), lambda: ENTRIES[entry](**nan))
        return
    err = _check(lambda: ENTRIES[entry](**args), slot, ValueError)
    if hostile == "too_large_to_convert":
        assert "memory" in str(err) and re.search(r"\((800 TB|1.6 PB)\)", str(err))


def _same_outcome(call, reference):
    try:
        expected = reference()
    except xhat.XhatError as exc:
        with pytest.raises(type(exc), match="y"):
            call()
        return
    _assert_same(call(), expected)


def _assert_same(a, b):
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            _assert_same(getattr(a, f.name), getattr(b, f.name))
    elif isinstance(a, tuple | list):
        for x, z in zip(a, b, strict=True):
            _assert_same(x, z)
    elif isinstance(a, np.ndarray | float | int | np.floating) or a is None:
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(A=[[10**400, 0.0], [0.0, 1.0]]), "A"),
        (dict(A=np.array([[np.longdouble("1e4000"), 0.0], [0.0, 1.0]])), "A"),
        (dict(B=[[Decimal("-1e400")], [0.0]]), "B"),
        (dict(C=np.ma.masked_array(np.eye(2), mask=[[0, 1], [0, 0]])), "C"),
        (dict(D=[[None], [1.0]]), "D"),
        (dict(Q=_RaisingArray(RuntimeError("broken"))), "Q"),
        (dict(R=_RaisingArray(MemoryError())), "R"),
        (dict(R=[[1.0, 0.0], [0.0]]), "R"),
        (dict(S=[[1.0, "x"], [0.0, 0.0]]), "S"),
        (dict(A=10**400), "A"),
        (dict(A=np.zeros((0, 0)), B=None, C=np.zeros((2, 0)), Q=np.zeros((0, 0))), "A"),
    ],
    ids=["A_int", "A_longdouble", "B_decimal", "C_masked", "D_none", "Q_raises", "R_memory",
         "R_ragged", "S_text", "A_scalar_int", "no_states"],
)
def test_hostile_model_matrices(kwargs, name):
    test_bad_models(kwargs, name)


@pytest.mark.parametrize("entry", ENTRIES)
def test_empty_batches_are_refused(entry):
    _check(lambda: ENTRIES[entry](MODEL, np.ones((0, 10, 2)), U, X0, P0), "y", ValueError)
    _check(lambda: ENTRIES[entry](MODEL, np.ones((3, 0, 10, 2)), U, X0, P0), "y", ValueError)


@pytest.mark.parametrize("entry", ENTRIES)
def test_a_huge_initial_state_is_blamed_on_x0(entry):
    err = _check(lambda: ENTRIES[entry](MODEL, Y, U, np.array([1e308, 0.0]), P0), "x0",
                 ValueError)
    assert "Q" not in str(err) and "ill-conditioned" not in str(err)


@pytest.mark.parametrize("entry", ENTRIES)
def test_huge_measurements_and_inputs_are_named(entry):
    y = Y.copy()
    y[4, 1] = -1e300
    assert "sample 4" in str(_check(lambda: ENTRIES[entry](MODEL, y, U, X0, P0), "y",
                                    ValueError))
    u = U.copy()
    u[2, 0] = 1e200
    assert "sample 2" in str(_check(lambda: ENTRIES[entry](MODEL, Y, u, X0, P0), "u",
                                    ValueError))


def test_shape_messages_list_each_shape_once():
    err = _check(lambda: xhat.kalman_filter(MODEL, Y, U, x0=np.zeros((3, 2)), P0=P0), "x0",
                 ValueError)
    assert "expected (2,) but" in str(err)
    err = _check(lambda: xhat.kalman_filter(MODEL, Y, np.ones((3, 10, 1)), x0=X0, P0=P0), "u",
                 ValueError)
    assert "expected (10, 1) to match" in str(err)
    # with a batch, both shapes are accepted and both are listed
    err = _check(lambda: xhat.kalman_filter(MODEL, np.ones((4, 10, 2)), U, x0=np.zeros((3, 2)),
                                            P0=P0), "x0", ValueError)
    assert "expected (2,) or (4, 2) but" in str(err)


@pytest.mark.parametrize("level", ["0.95", b"0.95", True, np.True_, 0.5 + 0j,
                                   np.complex128(0.5), None, [0.9], np.array([0.9]),
                                   float("nan")],
                         ids=["str", "bytes", "bool", "np_bool", "complex", "np_complex",
                              "none", "list", "array_1d", "nan"])
def test_a_level_is_a_real_number(level):
    r = xhat.kalman_filter(MODEL, Y, U, x0=X0, P0=P0)
    _check(lambda: r.interval(level), "level", ValueError)
    s = xhat.rts_smoother(MODEL, Y, U, x0=X0, P0=P0)
    _check(lambda: s.interval(level), "level", ValueError)


def test_real_number_levels_of_every_kind_are_accepted():
    r = xhat.kalman_filter(MODEL, Y, U, x0=X0, P0=P0)
    expected = r.interval(0.9)
    for level in (np.float32(0.9), np.array(0.9), Decimal("0.9"), Fraction(9, 10)):
        np.testing.assert_allclose(r.interval(level), expected, rtol=1e-6)


def test_options_must_be_strings():
    _check(lambda: xhat.kalman(MODEL, form=np.array(["delayed", "current"])), "form", ValueError)
    _check(lambda: xhat.kalman_filter(MODEL, Y, U, x0=X0, P0=P0, method=["standard"]), "method",
           ValueError)


@pytest.mark.parametrize("entry", ENTRIES)
def test_masked_inputs_and_states_are_refused_with_the_index(entry):
    u = np.ma.masked_array(U, mask=np.arange(10)[:, None] == 3)
    assert "(3, 0)" in str(_check(lambda: ENTRIES[entry](MODEL, Y, u, X0, P0), "u", ValueError))
    x0 = np.ma.masked_array(X0, mask=[False, True])
    err = _check(lambda: ENTRIES[entry](MODEL, Y, U, x0, P0), "x0", ValueError)
    assert isinstance(err, xhat.DataError) and "(1,)" in str(err)


@pytest.mark.parametrize("entry", ENTRIES)
def test_masked_measurements_are_missing(entry):
    rng = np.random.default_rng(4)
    mask = rng.random(Y.shape) < 0.2
    y = np.ma.masked_array(Y + rng.standard_normal(Y.shape), mask=mask)
    y_nan = np.where(mask, np.nan, y.data)
    y.data[mask] = 1e6  # the placeholders under the mask must not be used
    _same_outcome(lambda: ENTRIES[entry](MODEL, y, U, X0, P0),
                  lambda: ENTRIES[entry](MODEL, y_nan, U, X0, P0))
    # a mask with nothing masked is plain data
    _same_outcome(lambda: ENTRIES[entry](MODEL, np.ma.masked_array(Y), U, X0, P0),
                  lambda: ENTRIES[entry](MODEL, Y, U, X0, P0))


@pytest.mark.parametrize("u", [_RaisingArray(RuntimeError("no array today")),
                               _RaisingArray(MemoryError())], ids=["raises", "memory"])
def test_simulate_with_an_unconvertible_input_names_u(u):
    _check(lambda: xhat.simulate(MODEL, u, X0), "u", ValueError)


@pytest.mark.parametrize("hostile", ["int_10**400", "decimal_1e400", "float_1e308",
                                     "string_entry", "none_entry", "masked_entry"])
def test_simulate_refuses_hostile_states_and_inputs(hostile):
    make, _ = HOSTILE[hostile]
    _check(lambda: xhat.simulate(MODEL, U, make(X0)), "x0", ValueError)
    _check(lambda: xhat.simulate(MODEL, make(U), X0), "u", ValueError)
