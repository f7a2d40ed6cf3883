"""Dask arrays in, Dask arrays out (xhat._dask): each chunk of series is one in-memory batched
call, the result is lazy, and it equals the in-memory run."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import dask
import dask.array as da
import numpy as np
import pytest
from dask.callbacks import Callback
from dask.delayed import Delayed
from dask.local import get_sync
from systems import random_model

import xhat

BATCH, N = (3, 4), 30
CHUNKS = (2, 2)  # four chunks of (2, 2), (2, 2), (1, 2), (1, 2) series


@pytest.fixture(scope="module")
def case():
    """A 3x2 model with B, D and S; a (3, 4) batch with gaps in two series (chunks (0, 0) and
    (1, 1)), the others complete; inputs and prior means per series."""
    rng = np.random.default_rng(11)
    model = random_model(rng, 3, 2, 1)
    u = rng.standard_normal((*BATCH, N, 1))
    x0 = rng.standard_normal((*BATCH, 3))
    y = rng.standard_normal((*BATCH, N, 2))
    y[0, 1, 5, 0] = np.nan
    y[2, 3, 10:12] = np.nan
    return model, y, u, x0, 0.5 * np.eye(3)


def lazy(arr: np.ndarray) -> da.Array:
    return da.from_array(arr, chunks=(*CHUNKS, *arr.shape[2:]))


def fields(result) -> dict[str, object]:
    """Every field of a (nested) result by dotted name."""
    out = {}
    for f in dataclasses.fields(result):
        value = getattr(result, f.name)
        if f.name == "labels":
            continue
        if dataclasses.is_dataclass(value):
            out.update({f"{f.name}.{k}": v for k, v in fields(value).items()})
        else:
            out[f.name] = value
    return out


def assert_same(lazy_result, eager, exact=()):
    """``lazy_result`` computes to ``eager``: the fields in ``exact`` bitwise, the others to
    round-off; array fields are Dask arrays with the batch chunks of y."""
    (computed,) = dask.compute(lazy_result)
    got, want = fields(computed), fields(eager)
    assert got.keys() == want.keys()
    for name, value in fields(lazy_result).items():
        if isinstance(want[name], np.ndarray):
            assert isinstance(value, da.Array), name
            assert value.chunks[:2] == ((2, 1), (2, 2)), name
        if want[name] is None:
            assert got[name] is None, name
        elif isinstance(want[name], str):
            assert got[name] == want[name], name
        elif name.split(".")[-1] in exact:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
        else:
            np.testing.assert_allclose(got[name], want[name], rtol=1e-13, atol=1e-13,
                                       err_msg=name)


def test_kalman_filter_equals_in_memory(case):
    model, y, u, x0, P0 = case
    eager = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    r = xhat.kalman_filter(model, lazy(y), u, x0=x0, P0=P0)
    assert_same(r, eager, exact=("predicted_means", "filtered_means", "log_likelihood",
                                 "predicted_covariances", "gains"))


@pytest.mark.parametrize("u_chunks", [(2, 2), (3, 1)])
def test_dask_inputs_and_prior_per_series(case, u_chunks):
    """A Dask u and x0, chunked like y or not (then rechunked to y's batch chunks)."""
    model, y, u, x0, P0 = case
    eager = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    r = xhat.kalman_filter(model, lazy(y), da.from_array(u, chunks=(*u_chunks, N, 1)),
                           x0=da.from_array(x0, chunks=(*u_chunks, 3)), P0=P0)
    assert_same(r, eager, exact=("predicted_means", "filtered_means", "log_likelihood"))


def test_shared_inputs_and_prior(case):
    """u shared by every series (NumPy or Dask) and x0 shared (NumPy or Dask)."""
    model, y, u, x0, P0 = case
    eager = xhat.kalman_filter(model, y, u[0, 0], x0=x0[0, 0], P0=P0)
    for uu, xx in ((u[0, 0], x0[0, 0]), (da.from_array(u[0, 0]), da.from_array(x0[0, 0]))):
        r = xhat.kalman_filter(model, lazy(y), uu, x0=xx, P0=P0)
        assert_same(r, eager, exact=("predicted_means", "filtered_means", "log_likelihood"))


def test_numpy_y_with_dask_prior_is_one_chunk(case):
    model, y, u, x0, P0 = case
    r = xhat.kalman_filter(model, y, u, x0=da.from_array(x0), P0=P0)
    assert r.predicted_means.chunks[:2] == ((3,), (4,))
    np.testing.assert_array_equal(r.predicted_means.compute(),
                                  xhat.kalman_filter(model, y, u, x0=x0, P0=P0).predicted_means)


@pytest.mark.parametrize("options", [dict(method="square_root"), dict(store="means"),
                                     dict(inputs="hold")])
def test_kalman_filter_options(case, options):
    model, y, u, x0, P0 = case
    u = u.copy()
    if options.get("inputs") == "hold":
        u[1, 2, 7:9] = np.nan  # held inside its own series, as in memory
    eager = xhat.kalman_filter(model, y, u, x0=x0, P0=P0, **options)
    r = xhat.kalman_filter(model, lazy(y), u, x0=x0, P0=P0, **options)
    assert_same(r, eager, exact=("predicted_means", "filtered_means", "log_likelihood"))


def test_rts_smoother_equals_in_memory(case):
    model, y, u, x0, P0 = case
    eager = xhat.rts_smoother(model, y, u, x0=x0, P0=P0)
    r = xhat.rts_smoother(model, lazy(y), u, x0=x0, P0=P0)
    assert_same(r, eager, exact=("means", "predicted_means", "filtered_means",
                                 "log_likelihood"))


def test_batch_estimate_equals_in_memory(case):
    model, y, u, x0, P0 = case
    eager = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    r = xhat.batch_estimate(model, lazy(y), u, x0=x0, P0=P0)
    assert r.status == "solved"  # the direct solve's, known before anything runs
    assert_same(r, eager, exact=("means", "cost"))


def test_constrained_batch_estimate_equals_in_memory(case):
    """The QP route: no covariances, and the status, known once the chunks ran, is lazy."""
    model, y, u, x0, P0 = case
    y, u, x0 = y[:, :2, :12], u[:, :2, :12], x0[:, :2]
    eager_free = xhat.batch_estimate(model, y, u, x0=x0, P0=P0)
    box = xhat.Constraints(x_min=np.quantile(eager_free.means, 0.4, axis=(0, 1, 2)))
    eager = xhat.batch_estimate(model, y, u, x0=x0, P0=P0, constraints=box)
    r = xhat.batch_estimate(model, da.from_array(y, chunks=(2, 1, 12, 2)), u, x0=x0, P0=P0,
                            constraints=box)
    assert r.covariances is None and isinstance(r.status, Delayed)
    (computed,) = dask.compute(r)
    assert computed.status == eager.status
    np.testing.assert_array_equal(computed.means, eager.means)
    np.testing.assert_array_equal(computed.cost, eager.cost)


def test_steady_state_filter_equals_in_memory(case):
    model, y, u, x0, _ = case
    y = np.nan_to_num(y, nan=0.5)  # the steady filter refuses gaps
    eager = xhat.steady_state_filter(model, y, u, x0=x0)
    r = xhat.steady_state_filter(model, lazy(y), u, x0=x0)
    assert_same(r, eager, exact=("predicted_means", "filtered_means", "log_likelihood",
                                 "predicted_covariances", "gains"))


def test_single_series():
    """No batch axes: one chunk, per-series scalars as 0-d Dask arrays; a 1-D y."""
    model = xhat.tank()
    data = xhat.simulate(model, np.ones(40), 10.0, seed=3)
    eager = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    for y in (da.from_array(data.y), da.from_array(data.y[:, 0])):
        r = xhat.kalman_filter(model, y, data.u, x0=10.0, P0=0.2)
        assert r.log_likelihood.shape == () and r.predicted_means.shape == (41, 1)
        (c,) = dask.compute(r)
        np.testing.assert_array_equal(c.predicted_means, eager.predicted_means)
        assert float(c.log_likelihood) == eager.log_likelihood


class Counter(Callback):
    """The keys of the tasks Dask runs while it is active."""

    def __init__(self):
        super().__init__()
        self.keys = []

    def _pretask(self, key, dsk, state):
        self.keys.append(key)


@pytest.mark.parametrize("estimator", [xhat.kalman_filter, xhat.rts_smoother,
                                       xhat.batch_estimate])
def test_nothing_runs_until_computed(case, estimator):
    model, y, u, x0, P0 = case
    with Counter() as counter:
        r = estimator(model, lazy(y), u, x0=x0, P0=P0)
    assert counter.keys == []
    for value in fields(r).values():
        assert value is None or isinstance(value, da.Array | str)
    with Counter() as counter:
        dask.compute(r)
    assert counter.keys


def test_one_task_per_chunk(case):
    """Each chunk is one call of the in-memory estimator on all its series, shared by every
    field computed together."""
    model, y, u, x0, P0 = case
    r = xhat.kalman_filter(model, lazy(y), u, x0=x0, P0=P0)
    with Counter() as counter:
        dask.compute(r.predicted_means, r.filtered_means, r.log_likelihood, r.gains,
                     scheduler="sync")
    runs = [k for k in counter.keys if k[0].startswith("xhat_kalman_filter-")]
    assert sorted(k[1:] for k in runs) == [(0, 0), (0, 1), (1, 0), (1, 1)]


def test_shared_covariances_are_views_in_every_block(case):
    """A chunk without gaps holds one covariance sequence, broadcast (no copy per series);
    a chunk with gaps its series' own."""
    model, y, u, x0, P0 = case
    r = xhat.kalman_filter(model, lazy(y), u, x0=x0, P0=P0)
    for field in (r.predicted_covariances, r.gains, r.innovation_covariances):
        blocks = get_sync(dict(field.__dask_graph__()), field.__dask_keys__())
        views = [[b[0][0][0].strides[:2] == (0, 0) for b in row] for row in blocks]
        assert views == [[False, True], [True, False]]  # gaps in chunks (0, 0) and (1, 1)
    s = xhat.rts_smoother(model, lazy(y), u, x0=x0, P0=P0)
    blocks = get_sync(dict(s.covariances.__dask_graph__()), s.covariances.__dask_keys__())
    assert blocks[0][1][0][0][0].strides[:2] == (0, 0)
    np.testing.assert_array_equal(r.predicted_covariances[0, 2].compute(),
                                  xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
                                  .predicted_covariances[0, 2])


@pytest.mark.parametrize("chunks, axis", [((2, 2, 10, 2), "time"), ((2, 2, N, 1), "outputs")])
def test_chunks_along_time_or_outputs_refused(case, chunks, axis):
    model, y, u, x0, P0 = case
    with pytest.raises(xhat.ShapeError, match=r"y: .*" + axis) as err:
        xhat.kalman_filter(model, da.from_array(y, chunks=chunks), u, x0=x0, P0=P0)
    assert "y.rechunk({-2: -1, -1: -1})" in str(err.value)


def test_inputs_and_prior_split_along_their_records_refused(case):
    model, y, u, x0, P0 = case
    with pytest.raises(xhat.ShapeError, match=r"u: .*time.*u\.rechunk\(\{-2: -1, -1: -1\}\)"):
        xhat.kalman_filter(model, lazy(y), da.from_array(u, chunks=(2, 2, 10, 1)), x0=x0,
                           P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"x0: .*states.*x0\.rechunk\(-1\)"):
        xhat.kalman_filter(model, lazy(y), u, x0=da.from_array(x0[0, 0], chunks=2), P0=P0)


def test_shape_errors_name_the_argument(case):
    model, y, u, x0, P0 = case
    with pytest.raises(xhat.ShapeError, match=r"u: expected 30 samples"):
        xhat.kalman_filter(model, lazy(y), da.from_array(u[0, 0, :20]), x0=x0, P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"dimensions of x0: expected the batch shape"):
        xhat.kalman_filter(model, lazy(y), u, x0=x0[:2], P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"dimensions of y"):
        xhat.kalman_filter(model, lazy(y[..., :1]), u, x0=x0, P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"P0"):  # checked now, not when computed
        xhat.kalman_filter(model, lazy(y), u, x0=x0, P0=np.eye(2))
    with pytest.raises(xhat.ShapeError, match=r"model: expected one model per series, 12 "):
        xhat.kalman_filter([model] * 11, lazy(y), u, x0=x0, P0=P0)


def test_time_varying_model():
    """A model given per step runs chunk by chunk like any other."""
    tank = xhat.tank()
    A = tank.A * np.linspace(0.9, 1.0, N)[:, None, None]
    model = xhat.LinearModel(A, tank.B, tank.C, Q=tank.Q, R=tank.R)
    y = 2.0 + 0.1 * np.random.default_rng(4).standard_normal((*BATCH, N, 1))
    eager = xhat.kalman_filter(model, y, np.ones(N), x0=10.0, P0=0.2)
    r = xhat.kalman_filter(model, lazy(y), np.ones(N), x0=10.0, P0=0.2)
    assert_same(r, eager, exact=("predicted_means", "filtered_means", "log_likelihood"))


@pytest.fixture(scope="module")
def fleet(case):
    """``case`` with one model per series (row-major over the (3, 4) batch: Q and R scaled
    per series) and one prior covariance per series."""
    model, y, u, x0, _ = case
    models = [xhat.LinearModel(model.A, model.B, model.C, model.D, Q=model.Q * (1 + i),
                               R=model.R * (0.5 + 0.25 * i), S=model.S * (1 + i) ** 0.5)
              for i in range(12)]
    P0 = np.stack([np.eye(3) * (0.5 + 0.1 * i) for i in range(12)]).reshape(*BATCH, 3, 3)
    return models, y, u, x0, P0


def assert_bitwise(lazy_result, eager):
    """Every field of ``lazy_result`` computes to ``eager``'s bit for bit; array fields are
    Dask arrays with y's batch chunks."""
    (computed,) = dask.compute(lazy_result, scheduler="sync")
    got, want = fields(computed), fields(eager)
    assert got.keys() == want.keys()
    for name, value in fields(lazy_result).items():
        if isinstance(want[name], np.ndarray):
            assert isinstance(value, da.Array), name
            assert value.chunks[:2] == ((2, 1), (2, 2)), name
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)
        else:
            assert got[name] == want[name], name


@pytest.mark.parametrize("estimator", [xhat.kalman_filter, xhat.rts_smoother,
                                       xhat.batch_estimate])
def test_per_series_models_equal_the_in_memory_per_series_run(fleet, estimator):
    models, y, u, x0, P0 = fleet
    eager = estimator(models, y, u, x0=x0, P0=P0)
    with Counter() as counter:
        r = estimator(models, lazy(y), u, x0=x0, P0=P0)
    assert counter.keys == []  # lazy: nothing ran
    assert_bitwise(r, eager)
    # each series has its own model: series 0 and 5 differ in their covariances
    cov = eager.predicted_covariances if hasattr(eager, "predicted_covariances") \
        else eager.covariances
    assert not np.array_equal(cov[0, 0], cov[1, 1])


def test_per_series_models_dask_inputs_prior_and_shared_P0(fleet):
    """u and x0 as Dask arrays chunked unlike y, a shared P0, tuple of models, other options."""
    models, y, u, x0, _ = fleet
    for options in (dict(), dict(method="square_root"), dict(store="means")):
        eager = xhat.kalman_filter(models, y, u, x0=x0, P0=np.eye(3), **options)
        r = xhat.kalman_filter(tuple(models), lazy(y), da.from_array(u, chunks=(3, 1, N, 1)),
                               x0=da.from_array(x0, chunks=(1, 4, 3)), P0=np.eye(3), **options)
        assert_bitwise(r, eager)


def test_per_series_models_with_a_dask_per_series_P0(fleet):
    """A per-series P0 as a Dask array (chunked unlike y) goes with its series' chunks, as a
    NumPy one does, instead of reaching the probe whole as if it were shared."""
    models, y, u, x0, P0 = fleet
    eager = xhat.kalman_filter(models, y, u, x0=x0, P0=P0)
    r = xhat.kalman_filter(models, lazy(y), u, x0=x0, P0=da.from_array(P0, chunks=(1, 4, 3, 3)))
    assert_bitwise(r, eager)


def test_per_series_models_constrained_batch_estimate(fleet):
    models, y, u, x0, P0 = fleet
    y, u, x0 = y[..., :12, :], u[..., :12, :], x0
    box = xhat.Constraints(x_min=-0.5)
    eager = xhat.batch_estimate(models, y, u, x0=x0, P0=P0, constraints=box)
    r = xhat.batch_estimate(models, da.from_array(y, chunks=(2, 2, 12, 2)), u, x0=x0, P0=P0,
                            constraints=box)
    assert r.covariances is None and isinstance(r.status, Delayed)
    (computed,) = dask.compute(r, scheduler="sync")
    assert computed.status == eager.status
    np.testing.assert_array_equal(computed.means, eager.means)
    np.testing.assert_array_equal(computed.cost, eager.cost)


def test_per_series_models_one_task_per_chunk_with_its_own_models(fleet):
    """Each chunk is one task, and it receives only its own chunk's models."""
    models, y, u, x0, P0 = fleet
    r = xhat.kalman_filter(models, lazy(y), u, x0=x0, P0=P0)
    graph = dict(r.predicted_means.__dask_graph__())
    values = [get_sync(graph, k) for k in graph if isinstance(k, tuple)]
    grids = [v for v in values if isinstance(v, np.ndarray) and v.dtype == object]
    assert sorted(g.shape for g in grids) == [(1, 2), (1, 2), (2, 2), (2, 2)]
    assert sorted(id(m) for g in grids for m in g.ravel()) == sorted(map(id, models))
    with Counter() as counter:
        dask.compute(r.predicted_means, r.log_likelihood, scheduler="sync")
    runs = [k for k in counter.keys if k[0].startswith("xhat_kalman_filter-")]
    assert sorted(k[1:] for k in runs) == [(0, 0), (0, 1), (1, 0), (1, 1)]


def test_per_series_models_single_series():
    model = xhat.tank(R=0.3)
    data = xhat.simulate(model, np.ones(40), 10.0, seed=3)
    eager = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
    r = xhat.kalman_filter([model], da.from_array(data.y), data.u, x0=10.0, P0=0.2)
    (c,) = dask.compute(r, scheduler="sync")
    assert c.predicted_means.shape == (41, 1) and np.shape(c.log_likelihood) == ()
    np.testing.assert_array_equal(c.predicted_means, eager.predicted_means)
    np.testing.assert_array_equal(c.log_likelihood, eager.log_likelihood)


def test_per_series_models_bad_input_refused_now(fleet):
    models, y, u, x0, P0 = fleet
    with pytest.raises(xhat.ShapeError, match=r"model: expected one model per series, 12 for "
                       r"y's batch shape \(3, 4\) \(row-major\), got 13 models"):
        xhat.kalman_filter([*models, models[0]], lazy(y), u, x0=x0, P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"model: expected one model per series, 4 for"):
        xhat.kalman_filter(models, da.from_array(y[0], chunks=(2, N, 2)), u[0], x0=x0[0],
                           P0=P0[0])
    with pytest.raises(xhat.ShapeError, match=r"model\[3\]: expected the dimensions of "
                       r"model\[0\] \(n, m, p\) = \(3, 1, 2\), got \(1, 1, 1\)"):
        xhat.kalman_filter([*models[:3], xhat.tank(), *models[4:]], lazy(y), u, x0=x0, P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"model\[1\]: expected a LinearModel"):
        xhat.kalman_filter([models[0], "tank"], lazy(y), u, x0=x0, P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"model: expected a LinearModel or a non-empty"):
        xhat.kalman_filter([], lazy(y), u, x0=x0, P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"y: .*time \(axis -2\).*"
                       r"y\.rechunk\(\{-2: -1, -1: -1\}\)"):
        xhat.kalman_filter(models, da.from_array(y, chunks=(2, 2, 10, 2)), u, x0=x0, P0=P0)
    with pytest.raises(xhat.ShapeError, match=r"dimensions of P0: expected the batch shape"):
        xhat.kalman_filter(models, lazy(y), u, x0=x0, P0=P0[:2])
    with pytest.raises(xhat.ShapeError, match=r"P0"):  # checked now, not when computed
        xhat.kalman_filter(models, lazy(y), u, x0=x0, P0=np.eye(2))
    with pytest.raises(xhat.ShapeError, match=r"u"):  # a model that needs inputs, none given
        xhat.kalman_filter(models, lazy(y), None, x0=x0, P0=P0)


def test_bad_data_raise_when_computed(case):
    model, y, u, x0, P0 = case
    y = y.copy()
    y[2, 0, 3, 1] = np.inf
    r = xhat.kalman_filter(model, lazy(y), u, x0=x0, P0=P0)
    with pytest.raises(xhat.DataError, match=r"y: infinite value at sample 3"):
        r.predicted_means.compute()


def test_import_and_numpy_calls_never_import_dask():
    code = ("import sys, numpy as np, xhat; "
            "xhat.kalman_filter(xhat.tank(), np.full(5, 2.0), np.ones(5), x0=10.0, P0=0.2); "
            "assert not [m for m in sys.modules if m.split('.')[0] == 'dask'], 'dask imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_local_cluster_two_worker_processes(case, fleet):
    """A LocalCluster of two worker processes computes the chunks: the same numbers, with one
    model or one per series (the models shipped to the workers with their chunks)."""
    from dask.distributed import Client, LocalCluster

    model, y, u, x0, P0 = case
    eager = xhat.kalman_filter(model, y, u, x0=x0, P0=P0)
    models, _, _, _, P0s = fleet
    eager_fleet = xhat.kalman_filter(models, y, u, x0=x0, P0=P0s)
    cluster = LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                           dashboard_address=":0")
    try:
        with Client(cluster) as client:
            r = xhat.kalman_filter(model, lazy(y), u, x0=x0, P0=P0)
            means, loglik, cov = client.compute([r.predicted_means, r.log_likelihood,
                                                 r.predicted_covariances], sync=True)
            f = xhat.kalman_filter(models, lazy(y), u, x0=x0, P0=P0s)
            fleet_means, fleet_cov = client.compute([f.filtered_means,
                                                     f.filtered_covariances], sync=True)
            ran = client.run(lambda: "xhat._dask" in sys.modules)
    finally:
        cluster.close()
    np.testing.assert_array_equal(fleet_means, eager_fleet.filtered_means)
    np.testing.assert_array_equal(fleet_cov, eager_fleet.filtered_covariances)
    assert len(ran) == 2
    np.testing.assert_array_equal(means, eager.predicted_means)
    np.testing.assert_array_equal(loglik, eager.log_likelihood)
    np.testing.assert_array_equal(cov, eager.predicted_covariances)
