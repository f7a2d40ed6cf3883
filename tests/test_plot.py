"""xhat.plot: each picture is a Figure with the expected panels, curves and words, drawn into
given axes when asked; save_figure writes the format its extension names."""

import inspect
import re

import numpy as np
import pytest
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

import xhat
from xhat import plot
from xhat.plot import (
    lab_figures,
    plot_bound_widths,
    plot_bounds,
    plot_data,
    plot_drain,
    plot_estimates,
    plot_innovations,
    plot_riccati,
    record_figures,
    save_figure,
    svg_text,
)

N = 30


@pytest.fixture(scope="module")
def run():
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(N), 10.0, seed=3)
    kalman = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    steady = xhat.steady_state_filter(model, data.y, data.u, x0=10.0)
    smoother = xhat.rts_smoother(model, data.y, data.u, x0=10.0, P0=0.2)
    mhe = xhat.MovingHorizonEstimator(model, 5, x0=10.0, P0=0.2).run(data.y, data.u)
    return model, data, {"kalman": kalman, "steady": steady, "smoother": smoother, "mhe": mhe}


def _labelled(ax):
    return {line.get_label(): line for line in ax.get_lines()}


def test_estimates_overlaid_and_their_differences(run):
    model, data, results = run
    fig = plot_estimates(results, model=model, truth=data.x)
    assert isinstance(fig, Figure)
    top, low = fig.axes
    assert top.get_title() == "V: estimates of 4 methods overlaid"
    assert low.get_title() == "V: difference from the time-varying Kalman filter"
    assert top.get_xlabel() == "time (s)"
    lines = _labelled(top)
    assert set(lines) == {"true state", "time-varying Kalman filter", "steady-state Kalman filter",
                          "RTS smoother", "moving horizon estimation"}
    # N + 1 rows of every result: drawn over the N + 1 samples they all cover
    np.testing.assert_array_equal(lines["true state"].get_ydata(), data.x[:, 0])
    diffs = _labelled(low)
    assert "time-varying Kalman filter" not in diffs  # the reference itself
    ref = results["kalman"].predicted_means[:, 0]
    np.testing.assert_allclose(diffs["RTS smoother"].get_ydata(),
                               results["smoother"].means[:, 0] - ref)
    np.testing.assert_allclose(diffs["steady-state Kalman filter"].get_ydata(),
                               results["steady"].predicted_means[:, 0] - ref)
    # the overlay fits the estimates (no measurement can squash it)
    lo = top.get_ylim()[0]
    assert lo >= min(data.x.min(), ref.min()) - 0.2 * np.ptp(data.x)


def test_differences_from_the_truth_and_a_chosen_reference():
    a, b = np.zeros((6, 1)), np.arange(6.0)[:, None]
    truth = np.ones(6)
    fig = plot_estimates({"kalman": a, "mine": b}, truth=truth, reference="truth")
    diffs = _labelled(fig.axes[1])
    np.testing.assert_array_equal(diffs["mine"].get_ydata(), b[:, 0] - 1.0)
    np.testing.assert_array_equal(diffs["time-varying Kalman filter"].get_ydata(), -truth)
    assert fig.axes[1].get_title() == "x1: difference from the true state"
    fig = plot_estimates({"kalman": a, "mine": b}, reference="mine")
    np.testing.assert_array_equal(_labelled(fig.axes[1])["time-varying Kalman filter"]
                                  .get_ydata(), -b[:, 0])
    assert len(plot_estimates({"only": a}).axes) == 1  # nothing to compare with
    with pytest.raises(xhat.ShapeError, match=r"^reference: expected one of"):
        plot_estimates({"kalman": a}, reference="nope")
    with pytest.raises(xhat.ShapeError, match=r"^reference: 'truth' needs the truth="):
        plot_estimates({"kalman": a, "mine": b}, reference="truth")


def test_axes_in_samples_without_T_and_in_seconds_with_it():
    est = {"kalman": np.zeros((4, 1)), "mhe": np.ones((4, 1))}
    fig = plot_estimates(est)
    assert fig.axes[0].get_xlabel() == "sample k"
    np.testing.assert_array_equal(fig.axes[0].get_lines()[0].get_xdata(), np.arange(4))
    model = xhat.tank(T=0.5)
    fig = plot_estimates(est, model=model)
    assert fig.axes[1].get_xlabel() == "time (s)"
    np.testing.assert_array_equal(fig.axes[0].get_lines()[0].get_xdata(), 0.5 * np.arange(4))
    untimed = xhat.LinearModel(0.9, 1.0, 0.5, Q=0.1, R=0.1)
    assert plot_estimates(est, model=untimed).axes[0].get_xlabel() == "sample k"


def test_several_states_get_a_pair_of_panels_each():
    model = xhat.LinearModel([[0.9, 0.1], [0, 0.8]], None, [[1, 0]], Q=np.eye(2), R=1.0,
                             state_names=("pos", "vel"), T=0.1)
    est = {"kalman": np.zeros((5, 2)), "batch": np.ones((5, 2))}
    fig = plot_estimates(est, model=model)
    assert [a.get_title() for a in fig.axes] == [
        "pos: estimates of 2 methods overlaid", "pos: difference from the time-varying Kalman "
        "filter", "vel: estimates of 2 methods overlaid", "vel: difference from the "
        "time-varying Kalman filter"]


def test_ax_is_respected_and_its_count_checked():
    host = Figure()
    axes = host.subplots(2, 1)
    est = {"kalman": np.zeros((4, 1)), "mhe": np.ones((4, 1))}
    assert plot_estimates(est, ax=axes) is host
    assert len(axes[0].get_lines()) == 2 and len(axes[1].get_lines()) == 2  # zero line + mhe
    one = Figure().subplots()
    assert plot_drain(np.ones(4), est, ax=one) is one.figure
    with pytest.raises(xhat.ShapeError, match=r"^ax: expected 2 matplotlib Axes .* got 1"):
        plot_estimates(est, ax=one)
    with pytest.raises(xhat.ShapeError, match=r"^ax: expected 1 matplotlib Axes"):
        plot_drain(np.ones(4), est, ax="axes")
    sub = Figure().subfigures(1, 2)[1]  # drawn into a subfigure: the saved figure is the root
    assert plot_drain(np.ones(4), est, ax=sub.subplots()) is sub.figure


def test_bounds_with_truth_and_y_over_C(run):
    model, data, results = run
    fig = plot_bounds(results["kalman"], model=model, y=data.y, truth=data.x[:-1], level=0.9)
    (ax,) = fig.axes
    assert ax.get_title() == "V: time-varying Kalman filter with its 90 % bounds"
    lines = _labelled(ax)
    np.testing.assert_allclose(lines["y / C"].get_ydata(), data.y[:, 0] / model.C[0, 0])
    np.testing.assert_array_equal(lines["estimate"].get_ydata(),
                                  results["kalman"].predicted_means[:N, 0])
    np.testing.assert_array_equal(lines["true state"].get_ydata(), data.x[:N, 0])
    band = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert [c.get_label() for c in band] == ["90 % bounds"]
    lo, hi = results["kalman"].interval(0.9)
    assert ax.get_ylim()[0] < lo[:N].min() and ax.get_ylim()[1] > hi[:N].max()
    mhe = plot_bounds(results["mhe"], model=model, name="mhe").axes[0]
    assert mhe.get_title() == "V: moving horizon estimation (no covariances: no bounds)"


def test_bound_widths_time_varying_against_steady(run):
    model, _, results = run
    fig = plot_bound_widths(results, model=model, level=0.95)
    (ax,) = fig.axes
    assert ax.get_title() == "V: width of the 95 % bounds over time"
    lines = _labelled(ax)
    assert "moving horizon estimation" not in lines  # no covariances
    P_ss = xhat.steady_state(model).P[0, 0]
    steady = 2 * 1.959963984540054 * np.sqrt(P_ss)
    np.testing.assert_allclose(lines["steady state, 2 z sqrt(P_ss)"].get_ydata(), steady)
    np.testing.assert_allclose(lines["steady-state Kalman filter"].get_ydata(), steady)
    lo, hi = results["kalman"].interval(0.95)
    np.testing.assert_allclose(lines["time-varying Kalman filter"].get_ydata(), (hi - lo)[:, 0])
    with pytest.raises(xhat.ShapeError, match=r"^results: none of .* has covariances"):
        plot_bound_widths({"mhe": results["mhe"]})


def test_riccati_converges_to_the_steady_state(run):
    model, _, results = run
    r = results["kalman"]
    fig = plot_riccati(r, model)
    gain, cov, dist = fig.axes
    ss = xhat.steady_state(model)
    lines = _labelled(gain)
    np.testing.assert_array_equal(lines["L[k]"].get_ydata(), r.gains[:, 0, 0])
    np.testing.assert_allclose(lines["L_ss"].get_ydata(), ss.L[0, 0])
    np.testing.assert_array_equal(_labelled(cov)["P[k]"].get_ydata(),
                                  r.predicted_covariances[:, 0, 0])
    assert dist.get_yscale() == "log"
    d = _labelled(dist)["|P[k] - P_ss| / |P_ss|"].get_ydata()
    assert d[-1] < 1e-3 * d[0]
    assert cov.get_title() == "covariance P[k] = P(k|k-1) and its steady state P_ss"
    with pytest.raises(xhat.ShapeError, match=r"^result: expected a Kalman filter run"):
        plot_riccati(results["mhe"], model)
    tv = xhat.LinearModel(0.9, 1.0, np.full((N, 1, 1), 0.5), Q=0.1, R=0.1)
    with pytest.raises(xhat.ShapeError, match=r"^model: has no steady state"):
        plot_riccati(r, tv)


def test_innovations_with_bounds_and_nis_band(run):
    model, _, results = run
    r = results["kalman"]
    fig = plot_innovations(r, model=model, level=0.95)
    inn, nis = fig.axes
    assert inn.get_title().startswith("innovation of q_out with its 95 % bounds: ")
    np.testing.assert_array_equal(_labelled(inn)["innovation"].get_ydata(), r.innovations[:, 0])
    expected = r.innovations[:, 0] ** 2 / r.innovation_covariances[:, 0, 0]
    np.testing.assert_allclose(_labelled(nis)["NIS"].get_ydata(), expected)
    outside = int(np.sum(expected > 3.841458820694124))
    assert f": {outside} of {N} outside the 95 % band" in nis.get_title()
    # a smoother's forward pass is drawn; a missing measurement leaves a gap
    assert len(plot_innovations(results["smoother"]).axes) == 2
    y = np.full((6, 2), 1.0)
    y[2, 1] = np.nan
    two = xhat.LinearModel(0.9, None, [[1.0], [2.0]], Q=0.1, R=np.eye(2))
    f2 = xhat.kalman_filter(two, y, x0=0.0, P0=1.0)
    got = _labelled(plot_innovations(f2, model=two).axes[2])["NIS"].get_ydata()
    e, S = f2.innovations[2, :1], f2.innovation_covariances[2, :1, :1]
    np.testing.assert_allclose(got[2], e @ np.linalg.solve(S, e))
    assert np.isfinite(got).all()
    with pytest.raises(xhat.ShapeError, match=r"^result: expected a Kalman filter run with its "
                       r"innovations"):
        plot_innovations(results["mhe"])


def test_drain_and_data():
    x = 2.0 * 0.9 ** np.arange(8)
    fig = plot_drain(x, {"kalman": x - 0.5, "mhe": np.maximum(x - 0.5, 0.0)},
                     model=xhat.tank())
    ax = fig.axes[0]
    assert "constraint V >= 0" in _labelled(ax)
    assert ax.get_title().startswith("draining tank")
    fig = plot_data(xhat.tank(), np.ones(5), u=np.ones(5), truth=np.ones(5))
    assert [a.get_title() for a in fig.axes] == ["measurements y", "inputs u", "true states x"]
    assert [a.get_ylabel() for a in fig.axes] == ["q_out", "q_in", "V"]


def test_record_figures(run):
    model, data, results = run
    figs = record_figures(model, data.y, results, u=data.u, truth=data.x)
    assert sorted(figs) == ["bounds", "data", "estimates", "innovations", "riccati", "widths"]
    assert all(isinstance(f, Figure) for f in figs.values())
    assert len(figs["bounds"].axes) == 4  # kalman, steady, smoother (and one hidden)
    titles = [a.get_title() for a in figs["bounds"].axes if a.get_visible()]
    assert titles[2] == "V: RTS smoother with its 95 % bounds"
    # MHE only: no bounds, no innovations
    assert sorted(record_figures(model, data.y, {"mhe": results["mhe"]})) == ["data",
                                                                             "estimates"]
    with pytest.raises(xhat.ShapeError, match=r"^results: expected at least one estimate"):
        record_figures(model, data.y, {})
    with pytest.raises(xhat.ShapeError, match=r"^results: expected a dict"):
        record_figures(model, data.y, [results["kalman"]])
    with pytest.raises(xhat.ShapeError, match=r"^results\['mine'\]: expected N = 30 or N \+ 1"):
        record_figures(model, data.y, {"mine": np.zeros((7, 1))})
    with pytest.raises(xhat.ShapeError, match=r"^y: expected an array of shape \(N, 1\)"):
        record_figures(model, np.ones((N, 2)), results)
    with pytest.raises(xhat.ShapeError, match=r"^level: "):
        record_figures(model, data.y, results, level=1.5)


def test_lab_figures():
    from xhat.lab import run_lab

    figs = lab_figures(run_lab(samples=20))
    assert sorted(figs) == ["bounds", "data", "drain", "estimates", "innovations", "riccati",
                            "widths"]
    assert len(figs["estimates"].axes[0].get_lines()) == 7  # truth + six methods, one panel


@pytest.mark.parametrize(("name", "magic"), [("a.png", b"\x89PNG\r\n\x1a\n"), ("a.svg", b"<?xml"),
                                             ("a.pdf", b"%PDF-"), ("A.PDF", b"%PDF-")])
def test_save_figure_format_by_extension(tmp_path, name, magic):
    fig = plot_estimates({"kalman": np.zeros((4, 1))})
    path = save_figure(tmp_path / "sub" / name, fig)
    assert path == tmp_path / "sub" / name
    content = path.read_bytes()
    assert content.startswith(magic)
    if name.endswith(".svg"):
        assert b"<svg" in content


def test_save_figure_refuses(tmp_path):
    fig = plot_estimates({"kalman": np.zeros((4, 1))})
    for name in ("a.jpg", "a", "a.png.txt"):
        with pytest.raises(xhat.ShapeError, match=r"^path: expected a file name ending in \.png, "
                           r"\.svg or \.pdf"):
            save_figure(tmp_path / name, fig)
    assert not list(tmp_path.iterdir())
    with pytest.raises(xhat.ShapeError, match=r"^fig: expected a matplotlib Figure, got list"):
        save_figure(tmp_path / "a.png", [fig])


def test_svg_text_is_an_element_with_ids_of_its_own():
    a = svg_text(plot_estimates({"kalman": np.zeros((4, 1))}))
    b = svg_text(plot_estimates({"mhe": np.ones((4, 1))}))
    for text in (a, b):
        assert text.startswith("<svg") and text.rstrip().endswith("</svg>")
        assert "<?xml" not in text and "<!DOCTYPE" not in text
        assert "http" not in text  # nothing outside the page, not even a namespace address
        ids = re.findall(r'\bid="([^"]+)"', text)
        refs = set(re.findall(r'(?:href="|url\()#([^")]+)', text))
        assert ids and refs <= set(ids)  # every reference still resolves
    ids_a = set(re.findall(r'\bid="([^"]+)"', a))
    ids_b = set(re.findall(r'\bid="([^"]+)"', b))
    assert not ids_a & ids_b  # two pictures on one page never share an id
    with pytest.raises(xhat.ShapeError, match=r"^fig: expected a matplotlib Figure"):
        svg_text("figure")


def test_no_pyplot():
    for module in (plot, plot.F):
        assert "pyplot" not in inspect.getsource(module).replace("no pyplot state", "")
