"""Noise inputs G and H in the model (MATLAB's kalman(sys, Qn, Rn, Nn)), sample time and names."""

import numpy as np
import pytest

import xhat
from xhat.modelfile import read_model, write_model


def _system(rng, n=3, q=2, p=2, m=1):
    A = rng.standard_normal((n, n))
    A *= 0.8 / np.max(np.abs(np.linalg.eigvals(A)))
    L = rng.standard_normal((q + p, q + p))
    joint = L @ L.T
    return dict(A=A, B=rng.standard_normal((n, m)), C=rng.standard_normal((p, n)),
                D=rng.standard_normal((p, m)), G=rng.standard_normal((n, q)),
                H=rng.standard_normal((p, q)), Q=joint[:q, :q], S=joint[:q, q:],
                R=joint[q:, q:])


def test_the_noise_enters_as_matlabs_kalman_documents():
    k = _system(np.random.default_rng(0))
    model = xhat.LinearModel(k["A"], k["B"], k["C"], k["D"], Q=k["Q"], R=k["R"], S=k["S"],
                             G=k["G"], H=k["H"])
    G, H, Q, R, S = k["G"], k["H"], k["Q"], k["R"], k["S"]
    # MATLAB: Qb = G Q G', Rb = R + H N + N' H' + H Q H', Nb = G (Q H' + N)
    np.testing.assert_allclose(model.Qx, G @ Q @ G.T, rtol=1e-13)
    np.testing.assert_allclose(model.Ry, R + H @ S + S.T @ H.T + H @ Q @ H.T, rtol=1e-13)
    np.testing.assert_allclose(model.Sxy, G @ (Q @ H.T + S), rtol=1e-13)
    # which is the covariance of (G w, H w + v)
    T = np.block([[G, np.zeros((3, 2))], [H, np.eye(2)]])
    want = T @ np.block([[Q, S], [S.T, R]]) @ T.T
    got = np.block([[model.Qx, model.Sxy], [model.Sxy.T, model.Ry]])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)
    assert model.q == 2 and model.has_noise_inputs
    for key in "GHQRS":
        np.testing.assert_array_equal(getattr(model, key), k[key])
    # the same noise given by its covariances alone is the same model to every estimator
    flat = xhat.LinearModel(k["A"], k["B"], k["C"], k["D"], Q=model.Qx, R=model.Ry, S=model.Sxy)
    assert not flat.has_noise_inputs and flat.Qx is flat.Q
    np.testing.assert_array_equal(xhat.steady_state(model).L, xhat.steady_state(flat).L)


def test_simulated_state_noise_lies_in_the_range_of_G():
    rng = np.random.default_rng(1)
    k = _system(rng, n=4, q=1)
    model = xhat.LinearModel(k["A"], k["B"], k["C"], k["D"], Q=k["Q"][:1, :1], R=k["R"],
                             G=k["G"][:, :1])
    data = xhat.simulate(model, rng.standard_normal((200, 1)), np.zeros(4), seed=2)
    G = model.G
    resid = data.w - data.w @ G @ np.linalg.pinv(G)
    assert np.max(np.abs(resid)) <= 1e-12 * np.max(np.abs(data.w))
    # and its sample variance is that of G w (Monte Carlo: 20000 draws, 5 standard errors)
    big = xhat.simulate(model, np.zeros((20000, 1)), np.zeros(4), seed=3)
    scale = (big.w @ np.linalg.pinv(G).T).ravel()
    assert abs(scale.var() / model.Q[0, 0] - 1) < 5 * np.sqrt(2 / 20000)


def test_an_output_noise_through_H_alone_needs_no_R():
    # y = x + w: all the measurement noise is the process noise itself (R = 0, H = 1)
    model = xhat.LinearModel(0.9, None, 1.0, Q=1.0, R=0.0, G=1.0, H=1.0)
    assert float(model.Ry[0, 0]) == 1.0 and float(model.Sxy[0, 0]) == 1.0
    ss = xhat.steady_state(model)
    assert np.isfinite(ss.L).all()


def test_sample_time_and_names_are_kept():
    model = xhat.tank()
    assert model.T == 1.0 and model.state_names == ("V",) and model.output_names == ("q_out",)
    bare = xhat.LinearModel(np.eye(2), None, [[1.0, 0.0]], Q=np.eye(2), R=1.0)
    assert bare.T is None and bare.state_names == ("x1", "x2") and bare.input_names == ()
    named = bare.replace(T=0.1, state_names=["pos", "vel"])
    assert named.T == 0.1 and named.state_names == ("pos", "vel")
    np.testing.assert_array_equal(named.A, bare.A)
    f = xhat.kalman_filter(named, np.zeros((3, 1)), x0=np.zeros(2), P0=np.eye(2)).to_pandas(
        names=named.state_names)
    assert list(f.columns) == ["pos", "vel"]


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(G=np.ones((3, 1))), r"G: "),
        (dict(G=np.ones((2, 0))), r"G: expected at least one"),
        (dict(G=np.ones((2, 1)), H=np.ones((1, 2))), r"H: "),
        (dict(G=np.ones((2, 1)), Q=np.eye(2)), r"Q: expected \(1, 1\)"),
        (dict(G=np.ones((2, 1)), S=np.ones((2, 1))), r"S: "),
        (dict(G=np.ones((2, 1)), H=[[1.0]], R=1.0, Q=1.0, S=-1.0), r"R \+ H Q H'"),
        (dict(G=np.ones((2, 1)), R=0.0), r"R \+ H Q H'"),
        (dict(T=0.0), r"T: expected a positive"),
        (dict(T="1"), r"T: "),
        (dict(state_names=["a"]), r"state_names: expected 2"),
        (dict(state_names=["a", "a"]), r"state_names: expected distinct"),
        (dict(output_names=[1]), r"output_names: expected 1 non-empty"),
        (dict(state_names=3), r"state_names: expected 2 names"),
    ],
)
def test_bad_noise_inputs_and_names_are_refused_naming_the_argument(kwargs, pattern):
    base = dict(A=np.eye(2) * 0.5, B=None, C=[[1.0, 0.0]], Q=1.0, R=1.0)
    if "G" not in kwargs:
        base["Q"] = np.eye(2)
    base.update(kwargs)
    with pytest.raises(xhat.XhatError, match=pattern):
        xhat.LinearModel(**base)


def test_a_model_file_keeps_the_noise_inputs(tmp_path):
    k = _system(np.random.default_rng(4))
    model = xhat.LinearModel(k["A"], k["B"], k["C"], k["D"], Q=k["Q"], R=k["R"], S=k["S"],
                             G=k["G"], H=k["H"])
    back, _ = read_model(write_model(tmp_path / "m.json", model))
    for key in "ABCDGHQRS":
        np.testing.assert_array_equal(getattr(back, key), getattr(model, key), err_msg=key)


def test_continuous_noise_inputs_are_held_or_integrated():
    Ac, Bc, C = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), [[1.0, 0.0]]
    T = 0.1
    # a held noise input is discretized as the input is: the same column
    held = xhat.LinearModel.from_continuous(Ac, Bc, C, T=T, Q=2.0, R=1.0, G=Bc)
    np.testing.assert_allclose(held.G, held.B, rtol=1e-15)
    np.testing.assert_allclose(held.Qx, 2.0 * held.B @ held.B.T, rtol=1e-14)
    assert held.T == T
    # a white intensity through G: the double integrator's exact covariance
    white = xhat.LinearModel.from_continuous(Ac, Bc, C, T=T, Qc=2.0, R=1.0, G=Bc)
    want = 2.0 * np.array([[T**3 / 3, T**2 / 2], [T**2 / 2, T]])
    np.testing.assert_allclose(white.Qx, want, rtol=1e-13)
    assert not white.has_noise_inputs
    with pytest.raises(xhat.ShapeError, match="H: a continuous white noise"):
        xhat.LinearModel.from_continuous(Ac, Bc, C, T=T, Qc=2.0, R=1.0, G=Bc, H=[[1.0]])
