"""Contracts of the public types and of the argument converters: what a caller builds or passes
is checked where it enters, so that nothing later reads past an array or computes with a
placeholder."""

import dataclasses
from decimal import Decimal
from fractions import Fraction

import numpy as np
import pytest

import xhat
from xhat._validate import LARGEST, as_outputs, as_real_array, as_state, contiguous

EST = xhat.kalman(xhat.LinearModel([[0.9, 0.1], [0.0, 0.8]], [[1.0], [0.5]], np.eye(2),
                                   Q=0.1 * np.eye(2), R=0.2 * np.eye(2)))
U, Y, X0 = np.ones((6, 1)), np.ones((6, 2)), np.zeros(2)


# -- Estimator built directly --------------------------------------------------------------------

def _fields(**change):
    return {f.name: getattr(EST, f.name) for f in dataclasses.fields(EST)} | change


@pytest.mark.parametrize(
    ("change", "name"),
    [
        (dict(A=np.eye(3)), "B"),  # A sets n = 3, then B has the wrong number of rows
        (dict(A=np.ones((2, 3))), "A"),
        (dict(A=np.zeros((0, 0))), "A"),
        (dict(A=[[0.9, 0.1], [0.0, np.nan]]), "A"),
        (dict(B=np.ones((2, 2))), "C"),  # p = 1: C must have p + n = 3 rows
        (dict(B=np.ones((3, 3))), "B"),
        (dict(C=np.ones((5, 2))), "C"),
        (dict(C=np.ones((3, 2))), "C"),
        (dict(D=np.ones((5, 3))), "D"),
        (dict(D=np.ones((4, 2))), "D"),
        (dict(D=np.full((4, 3), np.inf)), "D"),
        (dict(L=np.ones((2, 1))), "L"),
        (dict(L=np.ones(2)), "L"),
        (dict(P=np.eye(3)), "P"),
        (dict(M=np.ones((3, 2))), "M"),
        (dict(Z=np.ones((2, 1))), "Z"),
        (dict(Z=[[1.0, 1j], [0.0, 1.0]]), "Z"),
        (dict(form="now"), "form"),
        (dict(form=None), "form"),
        (dict(n_inputs=3), "n_inputs"),
        (dict(n_inputs=-1), "n_inputs"),
        (dict(n_inputs=1.0), "n_inputs"),
        (dict(n_inputs=True), "n_inputs"),
        (dict(inputs_required="no"), "inputs_required"),
    ],
)
def test_a_mis_shaped_estimator_is_refused_when_built(change, name):
    with pytest.raises(xhat.XhatError, match=rf"(?<!\w){name}(?!\w)") as info:
        xhat.Estimator(**_fields(**change))
    assert isinstance(info.value, ValueError)


def test_an_estimator_built_directly_runs_like_the_one_kalman_returns():
    fields = _fields(**{k: np.array(getattr(EST, k)).tolist() for k in "ABCDLPMZ"})
    built = xhat.Estimator(**fields)
    np.testing.assert_array_equal(built.simulate(U, Y, X0), EST.simulate(U, Y, X0))
    assert built.n_inputs == 1 and type(built.n_inputs) is int


def test_an_estimator_keeps_read_only_copies_of_its_arrays():
    source = {k: np.array(getattr(EST, k)) for k in "ABCDLPMZ"}
    built = xhat.Estimator(**_fields(**source))
    expected = built.simulate(U, Y, X0)
    for arr in source.values():
        arr[...] = 7.0  # the caller's arrays change; the estimator does not
    np.testing.assert_array_equal(built.simulate(U, Y, X0), expected)
    for key in "ABCDLPMZ":
        assert not getattr(built, key).flags.writeable
    with pytest.raises(ValueError):
        built.A[0, 0] = 1.0


def test_an_estimator_without_inputs_may_be_built():
    est = xhat.kalman(xhat.LinearModel(0.5, None, 1.0, Q=1.0, R=1.0))
    built = xhat.Estimator(**{f.name: getattr(est, f.name) for f in dataclasses.fields(est)})
    np.testing.assert_array_equal(built.simulate(None, np.ones(4), 0.0),
                                  est.simulate(None, np.ones(4), 0.0))


# -- the converters --------------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("value", "match"),
    [
        (10**400, r"x: expected finite values, got int of about 10\*\*400, beyond the float64"),
        (-(10**400), r"-10\*\*400"),
        ([1.0, 10**309], r"at index \(1,\)"),
        ([Decimal("1"), Decimal("-1e400")], r"Decimal.*at index \(1,\), beyond the float64"),
        (np.array([1.0, np.longdouble("1e4000")]), r"got 1e\+4000 at index \(1,\)"),
    ],
    ids=["int", "negative_int", "int_in_list", "decimal", "longdouble"],
)
def test_numbers_beyond_float64_are_refused_not_rounded_to_infinity(value, match):
    with pytest.raises(xhat.DataError, match=match):
        as_real_array(value, "x", allow_inf=True)


def test_exact_numbers_within_range_convert():
    arr = as_real_array([Fraction(1, 4), Decimal("2.5"), 10**300, True, np.int8(3)], "x")
    np.testing.assert_array_equal(arr, [0.25, 2.5, 1e300, 1.0, 3.0])
    assert as_real_array([Decimal("Infinity")], "x", allow_inf=True)[0] == np.inf


def test_none_in_an_object_array_is_missing_where_nan_is_allowed():
    np.testing.assert_array_equal(as_real_array([1.0, None], "y", allow_nan=True), [1.0, np.nan])
    with pytest.raises(xhat.DataError, match=r"x: missing value \(NoneType None\) at index"):
        as_real_array([1.0, None], "x")


@pytest.mark.parametrize("item", ["1.0", b"1", 1j, [1.0], {}, object()],
                         ids=["str", "bytes", "complex", "list", "dict", "object"])
def test_non_numbers_in_an_object_array_are_refused_with_the_index(item):
    value = np.array([1.0, None], dtype=object)
    value[1] = item
    with pytest.raises(xhat.ShapeError, match=r"x: expected real numbers, got .* at index \(1,\)"):
        as_real_array(value, "x", allow_nan=True)


def test_running_out_of_memory_while_converting_gives_the_size():
    huge = np.broadcast_to(np.True_, (10**14, 8))  # no memory behind it; 6.4 PB as float64
    with pytest.raises(xhat.DataError, match=r"y: not enough memory .*\(100000000000000, 8\) "
                                             r"\(6.4 PB\)"):
        as_real_array(huge, "y", copy=False)
    with pytest.raises(xhat.DataError, match=r"x: not enough memory to copy .*6.4 PB"):
        as_real_array(np.broadcast_to(0.0, (10**14, 8)), "x")


def test_broken_objects_are_described_without_raising_again():
    class Broken:
        def __array__(self, dtype=None, copy=None):
            raise RuntimeError("nope")

        def __repr__(self):
            raise RuntimeError("no repr either")

    with pytest.raises(xhat.ShapeError, match=r"x: expected a real array, got Broken .*"
                                              r"\(nope\)"):
        as_real_array(Broken(), "x")


def test_masked_arrays():
    y = np.ma.masked_array([[1.0], [99.0], [3.0]], mask=[[False], [True], [False]])
    np.testing.assert_array_equal(as_outputs(y, 1), [[1.0], [np.nan], [3.0]])
    assert y.data[1, 0] == 99.0  # the caller's array is left alone
    with pytest.raises(xhat.DataError, match=r"x0: masked \(missing\) entry at index \(1,\)"):
        as_state(np.ma.masked_array([1.0, 2.0], mask=[False, True]), "x0", 2)
    with pytest.raises(xhat.DataError, match=r"A: masked"):
        xhat.LinearModel(np.ma.masked_array(np.eye(2), mask=np.eye(2, dtype=bool)), None,
                         np.ones((1, 2)), Q=np.eye(2), R=1.0)
    np.testing.assert_array_equal(as_state(np.ma.masked_array([1.0, 2.0]), "x0", 2), [1.0, 2.0])


def test_data_values_are_usable_up_to_the_square_root_of_the_float64_range():
    as_state([LARGEST, -LARGEST], "x0", 2)
    with pytest.raises(xhat.DataError, match=r"x0: value -1\.354e\+154 at index \(1,\) is too "
                                             r"large: its square overflows float64"):
        as_state([0.0, -LARGEST * 1.01], "x0", 2)
    y = np.ones((5, 2))
    y[3, 1] = 1e200
    with pytest.raises(xhat.DataError, match=r"y: value 1e\+200 at sample 3 \(component 1\)"):
        as_outputs(y, 2)
    y[3, 1] = np.nan  # missing values do not count as large
    assert np.isnan(as_outputs(y, 2)[3, 1])


def test_a_result_built_with_mismatched_shapes_gives_no_bounds():
    r = xhat.kalman_filter(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
    odd = xhat.KalmanResult(r.predicted_means, r.predicted_covariances[:3], r.filtered_means,
                            r.filtered_covariances, r.gains, r.innovations,
                            r.innovation_covariances, r.log_likelihood)
    with pytest.raises(xhat.ShapeError, match="covariances: expected the shape"):
        odd.interval(0.95)
    s = xhat.rts_smoother(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2)
    odd = xhat.SmootherResult(s.means[:, :0], s.covariances, s.filter)
    with pytest.raises(xhat.ShapeError, match="covariances: expected the shape"):
        odd.interval(0.95)


def test_a_strided_record_too_large_to_copy_is_a_data_error():
    # a broadcast view costs nothing until the kernels need it contiguous: 800 GB (the guard
    # every record passes through on its way to the kernels, called alone: validating 10^11
    # entries first would take a minute)
    y = np.broadcast_to(1.0, (10**6, 10**5, 1))
    with pytest.raises(xhat.DataError, match=r"y: not enough memory .*\(800 GB\)"):
        contiguous(y, "y")
