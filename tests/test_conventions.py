"""One vocabulary for the two estimates of a filter: "predicted" x(k|k-1) and "filtered" x(k|k),
with MATLAB's "delayed" and "current" accepted as aliases wherever a form or an estimate is named.
"""

import numpy as np
import pytest
from systems import random_model

import xhat
from xhat.steady import estimator_from_gain

MODEL = random_model(np.random.default_rng(11), 3, 2, 1)
RNG = np.random.default_rng(12)
U, Y, X0 = RNG.standard_normal((20, 1)), RNG.standard_normal((20, 2)), RNG.standard_normal(3)
WORDS = ("'predicted'", "'filtered'", "'delayed'", "'current'")


def _same_estimator(a: xhat.Estimator, b: xhat.Estimator) -> None:
    for key in "ABCDLPMZ":
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    assert a.form == b.form


@pytest.mark.parametrize("word, alias", [("predicted", "delayed"), ("filtered", "current")])
def test_kalman_takes_the_library_word_and_matlabs_alike(word, alias):
    est, matlab = xhat.kalman(MODEL, word), xhat.kalman(MODEL, form=alias)
    _same_estimator(est, matlab)
    assert est.form == word  # the library's word, however the estimator was asked for
    np.testing.assert_array_equal(est.simulate(U, Y, X0), matlab.simulate(U, Y, X0))
    built = xhat.Estimator(est.A, est.B, est.C, est.D, est.L, est.P, est.M, est.Z, alias,
                           MODEL.m, MODEL.inputs_required)
    _same_estimator(built, est)


def test_the_default_form_is_predicted():
    _same_estimator(xhat.kalman(MODEL), xhat.kalman(MODEL, "predicted"))


@pytest.mark.parametrize("word", ["predicted", "filtered"])
def test_the_estimator_rows_are_the_filters_rows(word):
    # Documented: row k of simulate is sample k; started at P0 = P the filter has the same gain
    est = xhat.kalman(MODEL, word)
    r = xhat.kalman_filter(MODEL, Y, U, x0=X0, P0=est.P)
    means = r.predicted_means[:-1] if word == "predicted" else r.filtered_means
    out = est.simulate(U, Y, X0)
    np.testing.assert_allclose(out[:, MODEL.p:], means, rtol=1e-9, atol=1e-9 * np.abs(means).max())


@pytest.mark.parametrize("word, alias", [("predicted", "delayed"), ("filtered", "current")])
def test_interval_and_to_pandas_take_matlabs_words(word, alias):
    r = xhat.kalman_filter(MODEL, Y, U, x0=X0, P0=np.eye(3))
    for got, want in zip(r.interval(0.9, which=alias), r.interval(0.9, which=word), strict=True):
        np.testing.assert_array_equal(got, want)
    pytest.importorskip("pandas")
    a, b = r.to_pandas(which=alias, level=0.9), r.to_pandas(which=word, level=0.9)
    assert a.equals(b) and len(a) == (21 if word == "predicted" else 20)


@pytest.mark.parametrize("call", [
    lambda: xhat.kalman(MODEL, "now"),
    lambda: xhat.kalman(MODEL, form=None),
    lambda: xhat.kalman_filter(MODEL, Y, U, x0=X0, P0=np.eye(3)).interval(which="smoothed"),
    lambda: xhat.kalman_filter(MODEL, Y, U, x0=X0, P0=np.eye(3)).to_pandas(which="Current"),
    lambda: estimator_from_gain(MODEL, *(lambda s: (s.L, s.P))(xhat.steady_state(MODEL)),
                                "predictor"),
], ids=["kalman", "kalman-None", "interval", "to_pandas", "estimator_from_gain"])
def test_a_bad_word_lists_both_vocabularies(call):
    with pytest.raises(xhat.XhatError) as info:
        call()
    assert isinstance(info.value, ValueError)
    for word in WORDS:
        assert word in str(info.value)
