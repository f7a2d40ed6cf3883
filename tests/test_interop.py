"""python-control and scipy.signal as peers: models in, models and estimators out."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import scipy.signal as signal
from systems import random_model

import xhat

control = pytest.importorskip("control")


def _noise_system(rng, n=3, m=1, q=2, p=2, *, feedthrough=True):
    A = rng.standard_normal((n, n))
    A *= 0.9 / np.max(np.abs(np.linalg.eigvals(A)))
    B, G = rng.standard_normal((n, m)), rng.standard_normal((n, q))
    C = rng.standard_normal((p, n))
    D = rng.standard_normal((p, m))
    H = rng.standard_normal((p, q)) if feedthrough else np.zeros((p, q))
    J = rng.standard_normal((q + p, q + p))
    J = J @ J.T / (q + p) + 0.2 * np.eye(q + p)
    return A, B, G, C, D, H, J[:q, :q], J[q:, q:], J[:q, q:]


def test_the_labs_matlab_system_gives_the_tank_filter_exactly():
    tank = xhat.tank()
    a, b, c = float(tank.A[0, 0]), float(tank.B[0, 0]), float(tank.C[0, 0])
    sys_ = control.ss(a, [[b, 1.0]], c, [[0.0, 0.0]], True)  # ss(a, [b 1], c, [0 0], -1)
    model = xhat.LinearModel.from_control(sys_, Q=0.1, R=0.1, noise_inputs=[1])
    for key in "ABCDQRS":
        np.testing.assert_array_equal(getattr(model, key), getattr(tank, key), err_msg=key)
    rng = np.random.default_rng(1)
    u, y = rng.uniform(0, 1, 30), rng.uniform(1, 3, 30)
    ours = xhat.kalman_filter(model, y, u, x0=10.0, P0=1.0)
    lab = xhat.kalman_filter(tank, y, u, x0=10.0, P0=1.0)
    np.testing.assert_array_equal(ours.filtered_means, lab.filtered_means)
    np.testing.assert_array_equal(ours.predicted_covariances, lab.predicted_covariances)
    np.testing.assert_array_equal(xhat.kalman(model).B, xhat.kalman(tank).B)
    # python-control's unspecified timebase (dt=None) is discrete-compatible, as control says
    unspecified = control.ss(a, [[b, 1.0]], c, [[0.0, 0.0]], None)
    np.testing.assert_array_equal(
        xhat.LinearModel.from_control(unspecified, Q=0.1, R=0.1, noise_inputs=[1]).A, tank.A)
    # scipy.signal's dlti of the same system says the same
    dl = signal.StateSpace(a, [[b, 1.0]], c, [[0.0, 0.0]], dt=True)
    np.testing.assert_array_equal(
        xhat.LinearModel.from_control(dl, Q=0.1, R=0.1, noise_inputs=1).Qx, tank.Q)


def test_noise_through_G_matches_python_control_dlqe():
    A, B, G, C, D, _, Qw, Rv, _ = _noise_system(np.random.default_rng(2), feedthrough=False)
    sys_ = control.ss(A, np.hstack([B, G]), C, np.hstack([D, np.zeros((2, 2))]), True)
    model = xhat.LinearModel.from_control(sys_, Q=Qw, R=Rv, noise_inputs=[1, 2])
    assert np.linalg.matrix_rank(model.Qx) == 2  # singular state noise, dlqe's usual case
    ss = xhat.steady_state(model)
    L, P, E = control.dlqe(A, G, C, Qw, Rv)
    # dlqe's L is the predictor gain, x_e[n+1] = A x_e + B u + L (y - C x_e - D u): xhat's L,
    # and A times xhat's filter gain M (no cross-covariance); its P is the a priori covariance
    np.testing.assert_allclose(ss.L, L, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(A @ ss.M, L, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ss.P, P, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.sort_complex(ss.poles), np.sort_complex(E), atol=1e-10)


def test_noise_through_G_and_H_with_cross_covariance_follows_matlabs_kalman():
    A, B, G, C, D, H, Qw, Rv, Nn = _noise_system(np.random.default_rng(3))
    # the noise inputs first, the known one last: any order of inputs is read by index
    sys_ = control.ss(A, np.hstack([G, B]), C, np.hstack([H, D]), 0.5)
    model = xhat.LinearModel.from_control(sys_, Q=Qw, R=Rv, S=Nn, noise_inputs=[0, 1])
    np.testing.assert_array_equal(model.B, B)
    np.testing.assert_array_equal(model.D, D)
    # MATLAB's kalman: Qb = G Q G', Rb = R + H N + N' H' + H Q H', Nb = G (Q H' + N) ...
    np.testing.assert_allclose(model.Qx, G @ Qw @ G.T, rtol=1e-13)
    np.testing.assert_allclose(model.Ry, Rv + H @ Nn + Nn.T @ H.T + H @ Qw @ H.T, rtol=1e-13)
    np.testing.assert_allclose(model.Sxy, G @ (Qw @ H.T + Nn), rtol=1e-13)
    # the model keeps the noise inputs and their covariances as MATLAB's kalman takes them
    for got, want in ((model.G, G), (model.H, H), (model.Q, Qw), (model.S, Nn), (model.R, Rv)):
        np.testing.assert_array_equal(got, want)
    assert model.T == 0.5 and model.q == 2
    # ... which is the covariance of (G w, H w + v)
    T = np.block([[G, np.zeros((3, 2))], [H, np.eye(2)]])
    joint = T @ np.block([[Qw, Nn], [Nn.T, Rv]]) @ T.T
    np.testing.assert_allclose(np.block([[model.Qx, model.Sxy], [model.Sxy.T, model.Ry]]), joint,
                               rtol=1e-12, atol=1e-14)
    # and python-control's Riccati solver with that cross term gives xhat's gain
    P, _, K = control.dare(A.T, C.T, model.Qx, model.Ry, model.Sxy)
    ss = xhat.steady_state(model)
    np.testing.assert_allclose(ss.P, P, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ss.L, K.T, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("T", [None, 0.25])
def test_round_trip_through_python_control(T):
    model = random_model(np.random.default_rng(4), 3, 2, 2)
    sys_ = model.to_control(T)
    assert sys_.dt == (True if T is None else T)
    assert sys_.input_labels == ["u1", "u2"] and sys_.state_labels[0] == "x1"
    back = xhat.LinearModel.from_control(sys_, Q=model.Q, R=model.R, S=model.S)
    assert back.T == T and back.state_names == model.state_names
    for key in "ABCDQRS":
        np.testing.assert_array_equal(getattr(back, key), getattr(model, key), err_msg=key)
    # with the noise as inputs, python-control holds a model without inputs too
    bare = random_model(np.random.default_rng(5), 2, 1, 0)
    noisy = bare.to_control(noise_inputs=True)
    assert noisy.ninputs == 2
    again = xhat.LinearModel.from_control(noisy, Q=bare.Q, R=bare.R, S=bare.S,
                                          noise_inputs=range(2))
    assert again.m == 0
    for key in "ACQRS":
        np.testing.assert_allclose(getattr(again, key), getattr(bare, key), rtol=1e-15,
                                   err_msg=key)


def test_continuous_systems_are_discretized_exactly_with_T():
    rng = np.random.default_rng(6)
    Ac, Bc, C = -np.eye(2) + 0.3 * rng.standard_normal((2, 2)), rng.standard_normal((2, 2)), \
        rng.standard_normal((1, 2))
    want = xhat.LinearModel.from_continuous(Ac, Bc, C, T=0.5, Q=np.eye(2), R=1.0)
    for sys_ in (control.ss(Ac, Bc, C, 0), signal.StateSpace(Ac, Bc, C, np.zeros((1, 2)))):
        got = xhat.LinearModel.from_control(sys_, Q=np.eye(2), R=1.0, T=0.5)
        np.testing.assert_array_equal(got.A, want.A)
        np.testing.assert_array_equal(got.B, want.B)
    # a noise input is held over the sample like a known one: G is its ZOH column
    noisy = xhat.LinearModel.from_control(control.ss(Ac, Bc, C, 0), Q=2.0, R=1.0,
                                          noise_inputs=[1], T=0.5)
    np.testing.assert_array_equal(noisy.B, want.B[:, :1])
    np.testing.assert_allclose(noisy.Qx, 2.0 * np.outer(want.B[:, 1], want.B[:, 1]), rtol=1e-14)
    np.testing.assert_array_equal(noisy.G[:, 0], want.B[:, 1])


@pytest.mark.parametrize("form", ["delayed", "current"])
def test_estimator_systems_simulate_like_the_estimator(form):
    model = random_model(np.random.default_rng(7), 3, 2, 1)
    est = xhat.kalman(model, form)
    rng = np.random.default_rng(8)
    u, y, x0 = rng.standard_normal((25, 1)), rng.standard_normal((25, 2)), rng.standard_normal(3)
    want = est.simulate(u, y, x0)
    kest = est.to_control()
    assert kest.dt is True and kest.input_labels == ["u[0]", "y[0]", "y[1]"]
    assert kest.output_labels == ["y_est[0]", "y_est[1]", "x_est[0]", "x_est[1]", "x_est[2]"]
    resp = control.forced_response(kest, np.arange(25), np.hstack([u, y]).T, x0)
    np.testing.assert_allclose(resp.outputs.T, want, rtol=1e-12, atol=1e-12)
    dl = est.to_scipy(T=0.5)
    assert isinstance(dl, signal.dlti) and dl.dt == 0.5
    _, out, _ = signal.dlsim(dl, np.hstack([u, y]), x0=x0)
    np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-12)


def test_neither_library_is_imported_until_used():
    code = ("import sys, numpy as np, xhat, xhat.interop\n"
            "e = xhat.kalman(xhat.tank()); e.simulate(np.ones(2), np.ones(2), 0.0)\n"
            "print('control' in sys.modules, 'scipy.signal' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout == "False False\n", out.stderr


_SYS = control.ss(0.9, [[1.9, 1.0]], 0.1, [[0.0, 0.0]], True)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: xhat.LinearModel.from_control(np.eye(2), Q=1, R=1), "sys: expected a python"),
        (lambda: xhat.LinearModel.from_control("ss", Q=1, R=1), "sys: expected a python"),
        (lambda: xhat.LinearModel.from_control(control.tf([1], [1, 0.5], True), Q=1, R=1),
         "control.ss"),
        (lambda: xhat.LinearModel.from_control(signal.dlti([1], [1, 0.5]), Q=1, R=1),
         "to_ss"),
        (lambda: xhat.LinearModel.from_control(control.ss(-1, 1, 1, 0), Q=1, R=1),
         "T: a continuous"),
        (lambda: xhat.LinearModel.from_control(signal.StateSpace(-1, 1, 1, 0), Q=1, R=1),
         "T: a continuous"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=1, T=1.0), "T: only for"),
        (lambda: xhat.LinearModel.from_control(control.ss(-1, 1, 1, 0), Q=1, R=1, T=-1.0),
         "T"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=1, noise_inputs=[2]),
         r"0 to 1\), got 2"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=1, noise_inputs=-1), "got -1"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=np.eye(2), R=1, noise_inputs=[1, 1]),
         "distinct"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=1, noise_inputs=[]),
         "at least one"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=1, noise_inputs=[1.0]), "ints"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=1, noise_inputs="1"), "ints"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=1, noise_inputs=True), "ints"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=np.eye(2), R=1, noise_inputs=[1]),
         r"Q: expected \(1, 1\)"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=1, S=[1.0, 2.0], noise_inputs=[1]),
         "S"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=1, S=5.0, noise_inputs=[1]),
         r"\[\[Q, S\], \[S', R\]\]"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=1, R=0.0, noise_inputs=[1]),
         "R \\+ H Q H'"),
        (lambda: xhat.LinearModel.from_control(_SYS, Q=np.eye(2), R=1), r"Q: expected \(1, 1\)"),
        (lambda: xhat.LinearModel(0.5, None, 1.0, Q=1, R=1).to_control(), "noise_inputs=True"),
        (lambda: xhat.tank().to_control(T=0.0), "T: expected a positive"),
        (lambda: xhat.tank().to_control(noise_inputs=1), "noise_inputs: expected a bool"),
        (lambda: xhat.kalman(xhat.tank()).to_scipy(T="1"), "T: expected a positive"),
        (lambda: xhat.kalman(xhat.tank()).to_control(T=np.nan), "T: expected a positive"),
    ],
)
def test_bad_input_is_named(call, match):
    with pytest.raises(xhat.ShapeError, match=match):
        call()


def test_the_estimator_keeps_the_models_sample_time():
    est = xhat.kalman(xhat.tank(T=0.25))
    assert est.T == 0.25
    assert est.to_control().dt == 0.25 and est.to_scipy().dt == 0.25
    assert est.to_control(T=2.0).dt == 2.0
    bare = xhat.kalman(xhat.LinearModel(0.5, 1.0, 1.0, Q=1.0, R=1.0))
    assert bare.T is None and bare.to_control().dt is True
    # a python-control plant's sample time reaches KEST
    plant = control.ss(0.9, [[1.0, 1.0]], 1.0, [[0.0, 0.0]], 0.1)
    kest = xhat.kalman(xhat.LinearModel.from_control(plant, Q=1.0, R=1.0, noise_inputs=[1]))
    assert kest.to_control().dt == 0.1
    with pytest.raises(xhat.ShapeError, match="T: expected a positive sample time"):
        dataclasses.replace(est, T=-1.0)
