"""Notebook display: short reprs, HTML tables, KalmanResult.summary, diagnostics of a result."""

from __future__ import annotations

import dataclasses
from html.parser import HTMLParser

import numpy as np
import pytest

import xhat
from xhat import diagnostics
from xhat.exceptions import ShapeError

VOID = {"br", "hr", "img", "meta", "link", "input", "col", "wbr"}


class _Checker(HTMLParser):
    """Collects the text and checks that every tag is closed in order."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.text: list[str] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag: str, attrs: list) -> None:
        self.tags.append(tag)
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag: str) -> None:
        assert self.stack and self.stack[-1] == tag, (tag, self.stack)
        self.stack.pop()

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def parse(html: str) -> _Checker:
    checker = _Checker()
    checker.feed(html)
    checker.close()
    assert not checker.stack, checker.stack
    return checker


def _check_repr(obj: object, *, lines: int = 8) -> str:
    text = repr(obj)
    assert text.startswith(type(obj).__name__), text
    rows = text.splitlines()
    assert len(rows) <= lines, text
    assert max(len(r) for r in rows) <= 100, text
    return text


def _check_html(obj: object) -> _Checker:
    html = obj._repr_html_()
    assert len(html) < 20_000
    checker = parse(html)
    assert "table" in checker.tags
    assert type(obj).__name__ in "".join(checker.text)
    return checker


@pytest.fixture(scope="module")
def tank_run():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(300), 10.0, seed=7)
    return model, data, xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)


@pytest.fixture(scope="module")
def two_sensor_run():
    model = xhat.LinearModel([[1.0, 0.1], [0.0, 0.95]], None, [[1.0, 0.0], [0.0, 1.0]],
                             Q=np.diag([0.01, 0.02]), R=np.diag([0.5, 0.1]))
    data = xhat.simulate(model, 400, [0.0, 0.0], seed=3)
    y = data.y.copy()
    y[::7, 1] = np.nan  # the second sensor misses samples
    y[5, :] = np.nan
    return model, data, y, xhat.kalman_filter(model, y, x0=[0.0, 0.0], P0=np.eye(2))


def test_a_long_result_prints_in_a_few_lines_with_its_shapes_and_numbers():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(100_000), 10.0, seed=1)
    r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    text = _check_repr(r, lines=3)
    assert len(text) < 300
    assert "N=100000" in text and "n=1" in text and "p=1" in text
    assert f"log_likelihood={r.log_likelihood:.6g}" in text
    assert f"x_next=[{r.predicted_means[-1, 0]:.4g}]" in text
    assert len(r._repr_html_()) < 3000
    parse(r._repr_html_())
    assert len(repr(data)) < 200 and "N=100000" in repr(data)


@pytest.fixture(scope="module")
def everything(tank_run):
    model, data, r = tank_run
    y, u = data.y[:40], data.u[:40]
    mhe = xhat.MovingHorizonEstimator(model, 4, x0=10.0, P0=0.2)
    fit = xhat.fit_noise(model, data.y, data.u, x0=10.0, P0=0.2, iterations=200,
                         tol=1e-3, standard_errors=False)
    return [
        r, xhat.rts_smoother(model, y, u, x0=10.0, P0=0.2),
        xhat.batch_estimate(model, y, u, x0=10.0, P0=0.2), mhe.run(y, u), data,
        xhat.steady_state(model), xhat.kalman(model), xhat.forecast(model, r, 3, np.ones(3)),
        fit, xhat.lmi_gain(model), model, xhat.KalmanFilter(model, x0=10.0, P0=0.2), mhe,
        diagnostics.nis(r), diagnostics.whiteness(r), r.summary(data),
    ]


def test_every_result_model_estimator_and_test_has_a_short_repr_and_an_html_table(everything):
    for obj in everything:
        _check_repr(obj)
        _check_html(obj)


def test_frozen_results_stay_frozen_with_identity_equality(everything):
    for obj in everything:
        if dataclasses.is_dataclass(obj):
            field = dataclasses.fields(obj)[0].name
            with pytest.raises(dataclasses.FrozenInstanceError):
                setattr(obj, field, None)
            assert obj == obj
            assert obj != dataclasses.replace(obj) if field != "A" else True


def test_repr_shows_the_key_numbers(tank_run):
    model, _, r = tank_run
    ss = xhat.steady_state(model)
    text = repr(ss)
    assert f"L=[[{ss.L[0, 0]:.4g}]]" in text and f"P=[[{ss.P[0, 0]:.4g}]]" in text
    assert "A=[[0.9048]]" in repr(model) and "output_names=('q_out',)" in repr(model)
    kf = xhat.KalmanFilter(model, x0=10.0, P0=0.2)
    assert "count=0" in repr(kf) and "steps" not in repr(kf)
    t = diagnostics.nis(r)
    assert f"statistic={t.statistic:.6g}" in repr(t) and f"passed={t.passed}" in repr(t)
    big = diagnostics.whiteness(r)
    assert "statistic=<(20, 1) array" in repr(big)  # large arrays by shape, not digits


def test_html_escapes_every_name():
    hostile = "<script>alert('x')</script>&"
    model = xhat.LinearModel(0.9, 1.0, 1.0, Q=0.1, R=0.1, state_names=[hostile])
    html = model._repr_html_()
    assert "<script>" not in html
    assert "&lt;script&gt;" in html
    assert hostile in "".join(parse(html).text)


def test_nis_and_whiteness_of_a_result_equal_those_of_its_arrays(tank_run, two_sensor_run):
    _, _, r = tank_run
    _, _, _, r2 = two_sensor_run
    for res in (r, r2):
        for kw in ({}, {"axis": None, "confidence": 0.9}, {"per": "sensor"}):
            a = diagnostics.nis(res, **kw)
            b = diagnostics.nis(res.innovations, res.innovation_covariances, **kw)
            for f in ("statistic", "lower", "upper", "dof", "passed", "outside"):
                assert np.array_equal(getattr(a, f), getattr(b, f)), f
        for kw in ({}, {"lags": 5}, {"per": "sensor"}):
            a = diagnostics.whiteness(res, **kw)
            b = diagnostics.whiteness(res.innovations, res.innovation_covariances, **kw)
            assert np.array_equal(a.statistic, b.statistic, equal_nan=True)
            assert a.passed == b.passed


def test_a_gated_result_brings_its_rejected_measurements(tank_run):
    model, data, _ = tank_run
    y = data.y.copy()
    y[[20, 90]] += 30.0
    r = xhat.kalman_filter(model, y, data.u, x0=10.0, P0=0.2, gate=0.999)
    assert r.rejected.sum() >= 2
    a = diagnostics.nis(r)
    b = diagnostics.nis(r.innovations, r.innovation_covariances, rejected=r.rejected)
    assert a.statistic == b.statistic and a.rejected == b.rejected >= 2
    assert diagnostics.whiteness(r).rejected == a.rejected


def test_nis_per_sensor_is_each_output_alone(two_sensor_run):
    _, _, _, r = two_sensor_run
    t = diagnostics.nis(r, per="sensor")
    assert t.statistic.shape == (2,)
    for j in range(2):
        one = diagnostics.nis(r.innovations[:, j:j + 1],
                              r.innovation_covariances[:, j:j + 1, j:j + 1])
        assert t.statistic[j] == pytest.approx(one.statistic, rel=1e-14)
        assert t.lower[j] == one.lower and t.upper[j] == one.upper and t.dof[j] == one.dof
    assert t.dof[1] < t.dof[0]  # the second sensor misses samples
    w = diagnostics.whiteness(r, per="sensor")
    for j in range(2):
        one = diagnostics.whiteness(r.innovations[:, j], r.innovation_covariances[:, j, j])
        np.testing.assert_allclose(w.statistic[:, j], one.statistic[:, 0], rtol=1e-12)


def test_nees_of_a_result_and_its_truth(tank_run, two_sensor_run):
    _, data, r = tank_run
    a = diagnostics.nees(r, data)
    b = diagnostics.nees(data.x - r.predicted_means, r.predicted_covariances)
    assert a.statistic == b.statistic and np.array_equal(a.dof, b.dof)
    f = diagnostics.nees(r, data.x, which="filtered", axis=None)
    g = diagnostics.nees(data.x[:-1] - r.filtered_means, r.filtered_covariances, axis=None)
    assert f.statistic == g.statistic
    s = xhat.rts_smoother(xhat.tank(), data.y, data.u, x0=10.0, P0=0.2)
    h = diagnostics.nees(s, data.x[:-1], axis=None)  # N rows: the samples of the record
    k = diagnostics.nees(data.x[:-1] - s.means[:-1], s.covariances[:-1], axis=None)
    assert h.statistic == k.statistic
    assert diagnostics.nis(s).statistic == diagnostics.nis(s.filter).statistic


def test_summary_numbers_are_the_diagnostics_own(two_sensor_run):
    _, data, _, r = two_sensor_run
    s = r.summary(data, level=0.9)
    err = data.x - r.predicted_means
    np.testing.assert_allclose(s.rmse, np.sqrt(np.mean(err**2, axis=0)), rtol=1e-13)
    joint = diagnostics.nis(r, axis=None)
    assert s.nis.statistic == joint.statistic and s.nis.passed == joint.passed
    per = diagnostics.nis(r, axis=None, per="sensor")
    assert np.array_equal(s.sensor_nis.statistic, per.statistic)
    for j in range(2):
        w = diagnostics.whiteness(r.innovations[:, j:j + 1],
                                  r.innovation_covariances[:, j:j + 1, j:j + 1])
        assert np.array_equal(s.sensor_whiteness[j].statistic, w.statistic, equal_nan=True)
    lo, hi = r.interval(0.9)
    cov = diagnostics.coverage(data.x, lo, hi, level=0.9)
    np.testing.assert_allclose(s.coverage.statistic, cov.statistic, rtol=1e-14)
    nees = diagnostics.nees(r, data, axis=None)
    assert s.nees.statistic == pytest.approx(nees.statistic, rel=1e-13)
    # one run: bounds from batch means, wider than the (invalid) chi-square ones
    assert s.nees.upper - s.nees.lower > nees.upper - nees.lower
    tests = [s.coverage, s.nees, s.nis, s.sensor_nis, *s.sensor_whiteness]
    assert s.passed == all(t.passed for t in tests)
    assert len(s.verdicts) == 1 + 2 + 1 + 2 * 2  # NEES, coverage x2, NIS, y1 and y2 twice
    assert s.samples == 400 and s.states == ("x1", "x2") and s.sensors == ("y1", "y2")


def test_summary_of_runs_uses_the_runs_as_replicates():
    model = xhat.tank()
    runs = [xhat.simulate(model, np.ones(60), 10.0, seed=k) for k in range(8)]
    y = np.stack([d.y for d in runs])
    x = np.stack([d.x for d in runs])
    r = xhat.kalman_filter(model, y, np.ones(60), x0=10.0, P0=0.2)
    s = r.summary(x)
    t = diagnostics.nees(r, x, axis=(0, 1), method="replicates")
    assert (s.nees.statistic, s.nees.lower, s.nees.upper) == (t.statistic, t.lower, t.upper)
    assert "series=(8,)" in repr(r)


def test_summary_says_which_sensor_looks_wrong(two_sensor_run):
    model, data, y, _ = two_sensor_run
    wrong = model.replace(R=np.diag([0.5, 2.0]))  # y2's noise claimed 20 times too large
    s = xhat.kalman_filter(wrong, y, x0=[0.0, 0.0], P0=np.eye(2)).summary(data)
    assert not s.passed
    assert any("R looks too large for y2" in v for v in s.verdicts)
    assert not any("for y1" in v for v in s.verdicts)
    text = _check_repr(s, lines=10)
    assert "too small" in text
    assert "R looks too large for y2" in "".join(_check_html(s).text)


def test_refusals_name_the_argument(tank_run):
    model, data, r = tank_run
    means_only = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2, store="means")
    with pytest.raises(ShapeError, match="store='all'"):
        diagnostics.nis(means_only)
    with pytest.raises(ShapeError, match="innovation_covariances"):
        diagnostics.nis(r.innovations)
    with pytest.raises(ShapeError, match="innovation_covariances: expected none"):
        diagnostics.nis(r, r.innovation_covariances)
    with pytest.raises(ShapeError, match="per: expected one of"):
        diagnostics.nis(r, per="output")
    with pytest.raises(ShapeError, match="truth"):
        diagnostics.nees(r, data.x[:10])
    with pytest.raises(ShapeError, match="result: expected a KalmanResult"):
        diagnostics.summary(data)
    with pytest.raises(ShapeError, match="store='all'"):
        means_only.summary()
