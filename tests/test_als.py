"""Autocovariance least squares: the linear map against an independent route, the estimates
against the truth over Monte Carlo runs, the semidefinite constraints, structures, bad input."""

import numpy as np
import pytest
import scipy.linalg

import xhat
from xhat.als import ALSFit, _sample_autocovariances, als_fit, innovation_autocovariances

SCALAR = xhat.LinearModel(0.9, 1.0, 1.0, Q=0.5, R=1.0)
TWO = xhat.LinearModel([[0.9, 0.2], [0.0, 0.7]], None, [[1.0, 0.0]], Q=np.diag([0.3, 0.6]),
                       R=0.5)
TWO_OUT = xhat.LinearModel([[0.9, 0.2], [0.0, 0.7]], None, np.eye(2),
                           Q=[[0.3, 0.1], [0.1, 0.6]], R=[[0.5, 0.2], [0.2, 0.4]])


def augmented_autocovariances(model, L, lags):
    """``E[eps[k+j] eps[k]']`` from the Lyapunov equation of the joint system of the plant and
    the predictor, z = [x; xe], driven by [w; v]: no error coordinates, no formula of xhat.als."""
    A, C, G, H = model.A, model.C, model.G, model.H
    n, p = model.n, model.p
    Az = np.block([[A, np.zeros((n, n))], [L @ C, A - L @ C]])
    Bz = np.block([[G, np.zeros((n, p))], [L @ H, L]])
    Cz = np.hstack([C, -C])
    Dz = np.hstack([H, np.eye(p)])
    J = np.block([[model.Q, model.S], [model.S.T, model.R]])
    Sigma = scipy.linalg.solve_discrete_lyapunov(Az, Bz @ J @ Bz.T)
    out = [Cz @ Sigma @ Cz.T + Dz @ J @ Dz.T]
    cross = Az @ Sigma @ Cz.T + Bz @ J @ Dz.T  # E[z[k+1] eps[k]']
    for _ in range(1, lags):
        out.append(Cz @ cross)
        cross = Az @ cross
    return np.array(out)


def record(model, u, noise):
    """y of the model from zero state by transfer functions (scipy's lfilter, compiled), an
    independent simulator fast enough for Monte Carlo runs of 10^5 samples."""
    import scipy.signal

    A, C = model.A, model.C
    drives = [(model.B, model.D, u), (model.G, model.H, noise[:, :model.q])]
    y = noise[:, model.q:].copy()
    for B, D, signal in drives:
        for j in range(B.shape[1]):
            num, den = scipy.signal.ss2tf(A, B[:, j:j + 1], C, D[:, j:j + 1])
            for i in range(model.p):
                y[:, i] += scipy.signal.lfilter(num[i], den, signal[:, j])
    return y


def monte_carlo(truth, guess, N, runs, **kw):
    J = np.block([[truth.Q, truth.S], [truth.S.T, truth.R]])
    F = np.linalg.cholesky(J)
    fits = []
    for seed in range(runs):
        rng = np.random.default_rng(seed)
        u = rng.normal(size=(N, truth.m))
        y = record(truth, u, rng.normal(size=(N, len(J))) @ F.T)
        fits.append(als_fit(guess, y, u if truth.m else None, x0=np.zeros(truth.n),
                            P0=np.eye(truth.n), **kw))
    return fits


def test_the_monte_carlo_simulator_is_the_models():
    u = np.random.default_rng(0).normal(size=(50, 1))
    noise = np.random.default_rng(1).normal(size=(50, 2))
    x = np.zeros(1)
    expected = []
    for k in range(50):
        expected.append(SCALAR.C @ x + SCALAR.D @ u[k] + noise[k, 1:])
        x = SCALAR.A @ x + SCALAR.B @ u[k] + noise[k, :1]
    np.testing.assert_allclose(record(SCALAR, u, noise), np.array(expected), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# the linear map and the sample autocovariances


@pytest.mark.parametrize("which", ["plain", "noise inputs and S", "two outputs"])
def test_the_map_equals_the_lyapunov_equation_of_the_plant_and_filter(which):
    if which == "plain":
        model, L = TWO, np.array([[0.5], [0.1]])
    elif which == "noise inputs and S":  # G, H and a cross-covariance all enter Qx, Ry, Sxy
        model = xhat.LinearModel([[0.8, 0.3], [-0.2, 0.6]], None, [[1.0, 0.5]], Q=[[0.4]],
                                 R=0.3, S=[[0.1]], G=[[0.5], [1.0]], H=[[0.7]])
        L = np.array([[0.2], [-0.3]])
    else:
        model, L = TWO_OUT, np.array([[0.3, 0.1], [0.0, 0.2]])
    mine = innovation_autocovariances(model, 8, gain=L)
    np.testing.assert_allclose(mine, augmented_autocovariances(model, L, 8), rtol=1e-11,
                               atol=1e-13)
    assert np.abs(mine[1:]).max() > 1e-3  # a suboptimal gain: the innovations are coloured


def test_with_the_kalman_gain_the_innovations_are_white():
    model = xhat.LinearModel([[0.8, 0.3], [-0.2, 0.6]], None, [[1.0, 0.5]], Q=[[0.4]], R=0.3,
                             S=[[0.1]], G=[[0.5], [1.0]], H=[[0.7]])
    c = innovation_autocovariances(model, 6)
    ss = xhat.steady_state(model)
    np.testing.assert_allclose(c[0], model.C @ ss.P @ model.C.T + model.Ry, rtol=1e-12)
    assert np.abs(c[1:]).max() < 1e-12 * abs(c[0, 0, 0])


def test_sample_autocovariances_by_fft_equal_the_direct_sums():
    e = np.random.default_rng(0).normal(size=(1000, 3)) + np.array([5.0, 0.0, -2.0])
    lags = 30
    direct = np.array([e[j:].T @ e[:len(e) - j] / (len(e) - j) for j in range(lags)])
    np.testing.assert_allclose(_sample_autocovariances(e, lags), direct, rtol=1e-12,
                               atol=1e-12 * np.abs(direct).max())


def test_the_sample_autocovariances_of_a_long_record_approach_the_map():
    L = np.array([[0.2]])  # a poor gain: strongly coloured innovations
    data = xhat.simulate(SCALAR, np.zeros(400_000), 0.0, seed=4)
    f = als_fit(SCALAR, data.y, np.zeros(400_000), x0=0.0, P0=1.0, gain=L, lags=6)
    exact = innovation_autocovariances(SCALAR, 6, gain=L)
    # standard error of a sample autocovariance ~ c0 sqrt(sum rho^2 / N), below 0.01 here
    np.testing.assert_allclose(f.autocovariances, exact, atol=0.03)


# ---------------------------------------------------------------------------------------------
# the estimates against the truth: Monte Carlo over 20 records each


@pytest.mark.parametrize(("truth", "guess", "kw"), [
    (SCALAR, SCALAR.replace(Q=0.05, R=5.0), {}),
    (TWO, TWO.replace(Q=np.eye(2), R=2.0), {"structure": "diagonal"}),
    (TWO_OUT, TWO_OUT.replace(Q=np.eye(2), R=np.eye(2)), {}),
], ids=["scalar", "two states, one output", "two states, two outputs"])
def test_estimates_lie_within_their_spread_of_the_truth_and_shrink_as_one_over_root_n(
        truth, guess, kw):
    spread = {}
    for N in (10_000, 100_000):
        fits = monte_carlo(truth, guess, N, 20, **kw)
        est = np.array([np.r_[f.Q.ravel(), f.R.ravel()] for f in fits])
        true = np.r_[truth.Q.ravel(), truth.R.ravel()]
        sd = est.std(axis=0, ddof=1)
        live = sd > 0  # the entries a structure fixes at zero are exactly zero
        assert np.all(est[:, ~live] == true[~live])
        # unbiased to within the Monte Carlo error of the mean, every run within 4 sd
        assert np.all(np.abs(est.mean(axis=0) - true)[live] <= 3.5 * sd[live] / np.sqrt(20))
        assert np.all(np.abs(est - true)[:, live] <= 4.0 * sd[live])
        spread[N] = sd[live]
    ratio = spread[100_000] / spread[10_000]
    assert np.all((ratio > 0.15) & (ratio < 0.6))  # 1/sqrt(10) = 0.32, with MC slack


def test_the_estimate_does_not_depend_on_the_starting_guess_beyond_its_spread():
    data = xhat.simulate(SCALAR, np.ones(50_000), 0.0, seed=9)
    a = als_fit(SCALAR.replace(Q=0.01, R=10.0), data.y, np.ones(50_000), x0=0.0, P0=1.0)
    b = als_fit(SCALAR.replace(Q=5.0, R=0.1), data.y, np.ones(50_000), x0=0.0, P0=1.0)
    assert abs(a.Q[0, 0] - 0.5) < 0.1 and abs(b.Q[0, 0] - 0.5) < 0.1
    assert abs(a.R[0, 0] - 1.0) < 0.1 and abs(b.R[0, 0] - 1.0) < 0.1


def test_result_fields():
    data = xhat.simulate(TWO_OUT, 20_000, np.zeros(2), seed=1)
    f = als_fit(TWO_OUT, data.y, x0=np.zeros(2), P0=np.eye(2), lags=9)
    assert isinstance(f, ALSFit) and isinstance(f.model, xhat.LinearModel)
    assert f.lags == 9 and f.autocovariances.shape == (9, 2, 2) and f.S is None
    np.testing.assert_array_equal(f.model.Q, f.Q)
    np.testing.assert_array_equal(f.model.R, f.R)
    np.testing.assert_allclose(f.gain, xhat.steady_state(TWO_OUT).L)
    assert f.solver == "lstsq" and 0 < f.residual < 1 and f.burn_in > 0
    np.testing.assert_array_equal(f.model.A, TWO_OUT.A)


def rescaled(model, tx, ty):
    Ti = np.linalg.inv(tx)
    return xhat.LinearModel(tx @ model.A @ Ti, None, ty @ model.C @ Ti, Q=tx @ model.Q @ tx,
                            R=ty @ model.R @ ty)


def test_the_fit_is_the_same_in_any_units():
    tx, ty = np.diag([1e3, 1e-2]), np.diag([1e-4, 1e5])
    Ti, Tyi = np.linalg.inv(tx), np.linalg.inv(ty)
    data = xhat.simulate(TWO_OUT, 3000, np.zeros(2), seed=3)
    guess = TWO_OUT.replace(Q=0.04 * np.eye(2), R=np.eye(2))
    for structure in ("full", "diagonal"):
        a = als_fit(guess, data.y, x0=np.zeros(2), P0=np.eye(2), structure=structure)
        b = als_fit(rescaled(guess, tx, ty), data.y @ ty, x0=np.zeros(2), P0=tx @ tx,
                    structure=structure)
        assert (a.lags, a.burn_in) == (b.lags, b.burn_in)
        np.testing.assert_allclose(Ti @ b.Q @ Ti, a.Q, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(Tyi @ b.R @ Tyi, a.R, rtol=1e-9, atol=1e-12)
    # with the constraint active, to the semidefinite solver's accuracy
    truth = xhat.LinearModel(0.9, None, 1.0, Q=0.0, R=1.0)
    y = xhat.simulate(truth, 3000, 0.0, seed=3).y
    a = als_fit(truth.replace(Q=0.3), y, x0=0.0, P0=1.0, gain=0.5, lags=12)
    b = als_fit(rescaled(truth.replace(Q=0.3), np.array([[1e3]]), np.array([[1e-4]])), y * 1e-4,
                x0=0.0, P0=1e6, gain=0.5 * 1e7, lags=12)
    assert a.solver != "lstsq" and b.solver != "lstsq" and a.Q[0, 0] == b.Q[0, 0] == 0
    np.testing.assert_allclose(b.R / 1e-8, a.R, rtol=1e-6)


def test_default_lags_follow_the_filters_decay():
    data = xhat.simulate(SCALAR, np.zeros(20_000), 0.0, seed=1)
    L = np.array([[0.9 - 0.5]])  # A - L C = 0.5: 0.5^k <= 1e-3 first at k = 10
    assert als_fit(SCALAR, data.y, np.zeros(20_000), x0=0.0, P0=1.0, gain=L).lags == 10
    slow = np.array([[0.9 - 0.999]])  # 6905 lags to decay, capped by a quarter of the record
    f = als_fit(SCALAR, data.y[:4000], np.zeros(4000), x0=0.0, P0=1.0, gain=slow)
    assert f.lags == (4000 - f.burn_in) // 4


def test_a_batch_is_pooled():
    N = 20_000
    ys = np.stack([xhat.simulate(TWO_OUT, N, np.zeros(2), seed=s).y for s in range(3)])
    kw = dict(x0=np.zeros(2), P0=np.eye(2), lags=6)
    pooled = als_fit(TWO_OUT, ys, **kw)
    alone = [als_fit(TWO_OUT, y, **kw) for y in ys]
    assert all(f.burn_in == pooled.burn_in for f in alone)
    np.testing.assert_allclose(pooled.autocovariances,
                               np.mean([f.autocovariances for f in alone], axis=0), rtol=1e-12,
                               atol=1e-14)
    np.testing.assert_allclose(pooled.Q, TWO_OUT.Q, atol=0.05)
    per = als_fit(TWO_OUT, ys, x0=np.zeros((3, 2)), P0=np.eye(2), lags=6)  # x0 per series
    np.testing.assert_allclose(per.Q, pooled.Q, rtol=1e-12)
    gap = ys.copy()
    gap[2, 50, 1] = np.nan
    with pytest.raises(xhat.DataError, match=r"sample 50 \(output 1\) of series 2"):
        als_fit(TWO_OUT, gap, **kw)


# ---------------------------------------------------------------------------------------------
# positive semi-definite by construction


def test_psd_when_the_unconstrained_least_squares_gives_a_negative_variance():
    truth = xhat.LinearModel(0.9, None, 1.0, Q=0.0, R=1.0)  # no process noise at all
    guess = truth.replace(Q=0.3)
    L = np.array([[0.5]])
    mQ = innovation_autocovariances(truth.replace(Q=1.0), 12, gain=L) - \
        innovation_autocovariances(truth, 12, gain=L)
    mR = innovation_autocovariances(truth, 12, gain=L)  # linear: R = 1 and Q = 0
    for seed in range(40):
        data = xhat.simulate(truth, 3000, 0.0, seed=seed)
        f = als_fit(guess, data.y, x0=0.0, P0=1.0, gain=L, lags=12)
        c = f.autocovariances.ravel()
        M = np.column_stack([mQ.ravel(), mR.ravel()])
        free = np.linalg.lstsq(M, c, rcond=None)[0]
        if free[0] < 0:
            break
    else:
        pytest.fail("no record gave a negative unconstrained Q")
    assert f.solver != "lstsq"
    assert f.Q[0, 0] >= 0 and f.Q[0, 0] <= 1e-6 * f.R[0, 0]
    best_R = float(mR.ravel() @ c / (mR.ravel() @ mR.ravel()))  # the optimum on Q = 0
    assert abs(f.R[0, 0] - best_R) <= 1e-5 * best_R
    assert f.residual >= np.linalg.norm(M @ free - c) / f.autocovariances[0, 0, 0] - 1e-12


def test_psd_full_matrices_on_short_records_of_a_singular_q():
    truth = TWO_OUT.replace(Q=[[0.4, 0.4], [0.4, 0.4]])  # rank one
    active = 0
    for seed in range(8):
        data = xhat.simulate(truth, 1500, np.zeros(2), seed=seed)
        f = als_fit(TWO_OUT, data.y, x0=np.zeros(2), P0=np.eye(2), lags=6)
        for M in (f.Q, f.R):
            assert np.linalg.eigvalsh(M)[0] >= -1e-12 * np.linalg.norm(M)
        active += f.solver != "lstsq"
    assert active >= 1  # the constraints did bind on some record


# ---------------------------------------------------------------------------------------------
# structures, S, noise inputs


def test_structures_diagonal_scalar_and_per_matrix():
    data = xhat.simulate(TWO_OUT, 30_000, np.zeros(2), seed=2)
    kw = dict(x0=np.zeros(2), P0=np.eye(2))
    d = als_fit(TWO_OUT, data.y, structure="diagonal", **kw)
    assert d.Q[0, 1] == d.Q[1, 0] == 0 and d.R[0, 1] == d.R[1, 0] == 0
    guess = TWO_OUT.replace(Q=3 * TWO_OUT.Q, R=0.2 * TWO_OUT.R)  # right shapes, wrong sizes
    s = als_fit(guess, data.y, structure="scalar", **kw)
    aq, ar = s.Q[0, 0] / guess.Q[0, 0], s.R[0, 0] / guess.R[0, 0]
    np.testing.assert_allclose(s.Q, aq * guess.Q, rtol=1e-14)
    np.testing.assert_allclose(s.R, ar * guess.R, rtol=1e-14)
    assert abs(aq - 1 / 3) < 0.05 and abs(ar - 5.0) < 0.5
    mixed = als_fit(guess, data.y, structure={"Q": "scalar", "R": "full"}, **kw)
    np.testing.assert_allclose(mixed.Q / mixed.Q[0, 0], guess.Q / guess.Q[0, 0], rtol=1e-14)
    np.testing.assert_allclose(mixed.R, TWO_OUT.R, atol=0.05)


def test_fit_r_only_keeps_q():
    data = xhat.simulate(TWO, 30_000, np.zeros(2), seed=3)
    f = als_fit(TWO.replace(R=5.0), data.y, x0=np.zeros(2), P0=np.eye(2), fit=("R",))
    np.testing.assert_array_equal(f.Q, TWO.Q)
    assert abs(f.R[0, 0] - 0.5) < 0.05


def test_fit_q_and_s_with_r_known():
    truth = xhat.LinearModel(0.8, None, 1.0, Q=0.5, R=1.0, S=0.3)
    fits = [als_fit(truth.replace(Q=0.1, S=0.0), xhat.simulate(truth, 50_000, 0.0, seed=s).y,
                    x0=0.0, P0=1.0, fit=("Q", "S")) for s in range(5)]
    for f in fits:
        assert abs(f.Q[0, 0] - 0.5) < 0.1 and abs(f.S[0, 0] - 0.3) < 0.1
        assert f.R[0, 0] == 1.0 and np.array_equal(f.model.S, f.S)


def test_noise_inputs_fit_q_in_the_noise_space():
    truth = xhat.LinearModel([[1.0, 1.0], [0.0, 0.5]], None, [[1.0, 0.0]], Q=0.2, R=1.0,
                             G=[[0.5], [1.0]])  # a marginally stable plant: the filter's gain
    fits = [als_fit(truth.replace(Q=2.0, R=0.2), xhat.simulate(truth, 50_000, np.zeros(2),
                                                               seed=s).y,
                    x0=np.zeros(2), P0=np.eye(2)) for s in range(5)]
    for f in fits:
        assert f.Q.shape == (1, 1) and f.model.has_noise_inputs
        assert abs(f.Q[0, 0] - 0.2) < 0.05 and abs(f.R[0, 0] - 1.0) < 0.1


def test_inputs_and_priors():
    u = np.random.default_rng(5).normal(size=(30_000, 1))
    data = xhat.simulate(SCALAR, u, 50.0, seed=5)  # far from x0 = 0: the burn-in drops it
    for P0 in (1e4, "diffuse", "stationary"):
        f = als_fit(SCALAR, data.y, u, x0=0.0, P0=P0)
        assert abs(f.Q[0, 0] - 0.5) < 0.1 and abs(f.R[0, 0] - 1.0) < 0.1
    assert als_fit(SCALAR, data.y, u, x0=0.0, P0=1e4).burn_in > \
        als_fit(SCALAR, data.y, u, x0=0.0, P0=1.0).burn_in
    held = u.copy()
    held[7] = np.nan
    f = als_fit(SCALAR, data.y, held, x0=0.0, P0=1.0, inputs="hold")
    assert abs(f.R[0, 0] - 1.0) < 0.1


# ---------------------------------------------------------------------------------------------
# refusals


def test_a_record_with_gaps_is_refused_pointing_to_em():
    y = xhat.simulate(SCALAR, np.zeros(5000), 0.0, seed=0).y
    y[100] = np.nan
    with pytest.raises(xhat.DataError, match=r"y: missing measurement \(NaN\) at sample 100.*em"):
        als_fit(SCALAR, y, np.zeros(5000), x0=0.0, P0=1.0)


def test_unidentifiable_requests_name_the_parameters():
    white = xhat.LinearModel(0.0, None, 1.0, Q=0.5, R=1.0)  # y = w + v: only Q + R is seen
    y = xhat.simulate(white, 5000, 0.0, seed=0).y
    with pytest.raises(xhat.ShapeError, match=r"fit: Q\[0, 0\] and R\[0, 0\] cannot be told"):
        als_fit(white, y, x0=0.0, P0=1.0)
    y2 = xhat.simulate(TWO, 5000, np.zeros(2), seed=0).y
    with pytest.raises(xhat.ShapeError, match=r"fit: Q\[0, 0\], Q\[0, 1\] and Q\[1, 1\]"):
        als_fit(TWO, y2, x0=np.zeros(2), P0=np.eye(2), fit=("Q",))  # full Q, p = 1 < n = 2
    scalar = xhat.LinearModel(0.8, None, 1.0, Q=0.5, R=1.0, S=0.3)
    ys = xhat.simulate(scalar, 5000, 0.0, seed=0).y
    with pytest.raises(xhat.ShapeError, match="cannot be told apart"):
        als_fit(scalar, ys, x0=0.0, P0=1.0, fit=("Q", "R", "S"))
    unseen = xhat.LinearModel(np.diag([0.9, 0.5]), None, [[1.0, 0.0]], Q=np.eye(2), R=1.0)
    with pytest.raises(xhat.ShapeError, match=r"Q\[1, 1\] does not affect the innovations"):
        als_fit(unseen, y2, x0=np.zeros(2), P0=np.eye(2), structure="diagonal")


def test_a_negligible_measurement_noise_is_a_data_error():
    truth = xhat.LinearModel(0.9, None, 1.0, Q=1.0, R=1e-9)
    for seed in range(30):
        y = xhat.simulate(truth, 2000, 0.0, seed=seed).y
        try:
            als_fit(truth.replace(R=1.0), y, x0=0.0, P0=1.0, lags=5)
        except xhat.DataError as exc:
            assert "measurement noise is negligible" in str(exc)
            break
    else:
        pytest.fail("no record put R on the boundary")


@pytest.mark.parametrize(("kw", "error", "match"), [
    (dict(model="tank"), xhat.ShapeError, "model: expected an xhat.LinearModel"),
    (dict(fit=("x0",)), xhat.ShapeError, "fit: .*x0 and P0 need method"),
    (dict(fit=("Q", "Q")), xhat.ShapeError, "fit: each matrix once"),
    (dict(fit=()), xhat.ShapeError, "fit: expected at least one"),
    (dict(fit=3), xhat.ShapeError, "fit: expected a sequence"),
    (dict(structure="banded"), xhat.ShapeError, "structure: expected one of"),
    (dict(structure={"P": "full"}), xhat.ShapeError, "structure: expected keys"),
    (dict(structure={"Q": "band"}), xhat.ShapeError, r"structure\['Q'\]"),
    (dict(lags=0), xhat.ShapeError, "lags: expected an integer >= 1"),
    (dict(lags=2.5), xhat.ShapeError, "lags: expected an integer"),
    (dict(lags=3000), xhat.DataError, "y: .* too few for lags=3000"),
    (dict(gain=[[0.1, 0.2]]), xhat.ShapeError, "Incompatible dimensions of gain"),
    (dict(gain=-0.5), xhat.ShapeError, "gain: expected a gain L that makes A - L C stable"),
    (dict(x0=np.zeros((3, 1))), xhat.ShapeError, "Incompatible dimensions of x0"),
    (dict(y=np.ones(6)), xhat.DataError, "y: .* too few for ALS"),
    (dict(P0=np.eye(2)), xhat.ShapeError, "Incompatible dimensions of P0"),
    (dict(P0="flat"), xhat.ShapeError, "P0: expected one of"),
    (dict(x0=[0.0, 1.0]), xhat.ShapeError, "Incompatible dimensions of x0"),
    (dict(u=None), xhat.ShapeError, "u: expected inputs"),
    (dict(inputs="keep"), xhat.ShapeError, "inputs: expected one of"),
])
def test_bad_input_names_the_argument(kw, error, match):
    y = xhat.simulate(SCALAR, np.zeros(5000), 0.0, seed=0).y
    args = dict(model=SCALAR, y=y, u=np.zeros(len(kw.get("y", y))), x0=0.0, P0=1.0)
    args.update(kw)
    model, yy, u = args.pop("model"), args.pop("y"), args.pop("u")
    with pytest.raises(error, match=match):
        als_fit(model, yy, u, **args)


def test_more_refusals():
    y = xhat.simulate(SCALAR, np.zeros(5000), 0.0, seed=0).y
    with pytest.raises(xhat.ShapeError, match="structure: 'scalar' fits a multiple of the "
                       "given S, which is zero"):
        als_fit(SCALAR, y, np.zeros(5000), x0=0.0, P0=1.0, fit=("Q", "S"), structure="scalar")
    varying = xhat.LinearModel(0.9, None, np.ones((5000, 1, 1)), Q=0.5, R=1.0)
    with pytest.raises(xhat.ShapeError, match=r"model: ALS .* time-invariant"):
        als_fit(varying, y, x0=0.0, P0=1.0)
    unstable = xhat.LinearModel(1.1, None, 1.0, Q=0.5, R=1.0)
    with pytest.raises(xhat.ShapeError, match="P0: 'stationary' needs a stable A"):
        als_fit(unstable, y, x0=0.0, P0="stationary")
    with pytest.raises(xhat.DataError, match=r"u: non-finite input"):
        u = np.zeros(5000)
        u[3] = np.nan
        als_fit(SCALAR, y, u, x0=0.0, P0=1.0)
    with pytest.raises(xhat.ShapeError, match="lags: expected at least 2 lags"):
        als_fit(TWO_OUT, np.ones((5000, 2)), x0=np.zeros(2), P0=np.eye(2), lags=1)
    with pytest.raises(xhat.ShapeError, match="lags: expected an integer"):
        innovation_autocovariances(SCALAR, 0)


def test_the_module_is_an_attribute_of_the_package():
    import subprocess
    import sys

    code = "import xhat\nprint(xhat.als.als_fit.__name__)\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "als_fit"
