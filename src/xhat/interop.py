"""Models and estimators to and from python-control and scipy.signal.

:meth:`LinearModel.from_control <xhat.LinearModel.from_control>` reads a python-control
``StateSpace`` or a scipy.signal ``StateSpace`` (``dlti``); ``LinearModel.to_control``,
``Estimator.to_control`` and ``Estimator.to_scipy`` go the other way. Neither library is a
dependency: each is imported only when one of these functions meets or builds one of its systems.

Noise inputs, as MATLAB's ``kalman(sys, Qn, Rn, Nn)``
-----------------------------------------------------
When ``noise_inputs`` lists inputs of ``sys``, those inputs are the process noise ``w`` (q of
them) and the others the known inputs ``u``::

    x[k+1] = A x[k] + B u[k] + G w[k]        G = sys.B[:, noise_inputs]
    y[k]   = C x[k] + D u[k] + H w[k] + v[k]  H = sys.D[:, noise_inputs]

with ``E[w w'] = Q`` (q x q), ``E[v v'] = R`` and ``E[w v'] = S`` (q x p, MATLAB's Nn). The
model keeps G, H, Q and S as they are; its filters see the noise as it enters the state and the
output, through the covariances MATLAB's ``kalman`` documents (the model's ``Qx``, ``Ry`` and
``Sxy``):

* state noise ``G Q G'`` (n x n, singular when q < n),
* measurement noise ``R + H Q H' + H S + S' H'`` (must be positive definite),
* cross-covariance ``G Q H' + G S`` (n x p).

Without ``noise_inputs`` every input is a known input and Q is the state-noise covariance itself,
as in :class:`~xhat.LinearModel`. The model keeps the system's sample time (``T``; None for
python-control's unspecified ``dt=True``) and python-control's signal names.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np

from ._validate import as_matrix, describe
from .exceptions import ShapeError
from .model import LinearModel

__all__ = ["estimator_to_control", "estimator_to_scipy", "from_control", "model_to_control"]


def from_control(
    sys: Any, *, Q: Any, R: Any, S: Any = None, noise_inputs: Any = None, T: Any = None
) -> LinearModel:
    """A :class:`~xhat.LinearModel` from a python-control or scipy.signal state-space system.

    Parameters
    ----------
    sys : control.StateSpace or scipy.signal.StateSpace
        Discrete (python-control ``dt`` True, None or a sample time; a scipy ``dlti``), or
        continuous (python-control ``dt = 0``, a scipy ``lti``) together with ``T``.
    Q : array_like
        ``(q, q)`` covariance of the noise inputs when ``noise_inputs`` is given, else the
        ``(n, n)`` state-noise covariance.
    R : (p, p) array_like
        Measurement noise covariance.
    S : array_like, optional
        ``(q, p)`` cross-covariance ``E[w v']`` of the noise inputs with v (MATLAB's Nn), or
        ``(n, p)`` without ``noise_inputs``; zero when omitted.
    noise_inputs : int or sequence of int, optional
        Indices (from 0) of the inputs of ``sys`` that are the process noise w; see the module
        docstring for how they enter the model.
    T : float, optional
        Sample time, only for a continuous ``sys``: it is discretized exactly with a zero-order
        hold (:meth:`~xhat.LinearModel.from_continuous`), the noise inputs held over each sample
        like the known ones, so Q stays the covariance of the discrete ``w[k]``.

    Returns
    -------
    LinearModel
        With the known inputs only as B and D, the noise inputs as G and H.

    Examples
    --------
    >>> import control, xhat
    >>> a, b, c = 0.904837418036, 1.903251639281, 0.1
    >>> sys = control.ss(a, [[b, 1.0]], c, [[0.0, 0.0]], True)  # MATLAB ss(a, [b 1], c, 0, -1)
    >>> model = xhat.LinearModel.from_control(sys, Q=0.1, R=0.1, noise_inputs=[1])
    >>> model.m, model.q, float(model.Qx[0, 0]), model.G.tolist()
    (1, 1, 0.1, [[1.0]])
    """
    A, B, C, D, dt = _matrices(sys)
    continuous = _is_continuous(sys, dt)
    if continuous:
        if T is None:
            raise ShapeError("T: a continuous-time sys (dt = 0) needs the sample time T to be "
                             "discretized, got none")
        # The exact ZOH discretization of every input column, noise inputs included.
        n, p = A.shape[0], C.shape[0]
        held = LinearModel.from_continuous(A, B, C, D, T=T, Q=np.zeros((n, n)), R=np.eye(p))
        A, B, period = np.array(held.A), np.array(held.B), held.T
    elif T is not None:
        raise ShapeError(f"T: only for a continuous-time sys, to discretize it; sys is already "
                         f"discrete (dt={dt!r}), got T={T!r}")
    else:
        period = _sample_time(dt)
    states, inputs, outputs = _labels(sys, A.shape[0], B.shape[1], C.shape[0])
    if noise_inputs is None:
        return LinearModel(A, B, C, D, Q=Q, R=R, S=S, T=period, state_names=states,
                           input_names=inputs, output_names=outputs)
    noise = _indices(noise_inputs, B.shape[1])
    known = np.setdiff1d(np.arange(B.shape[1]), noise)
    return LinearModel(A, B[:, known], C, D[:, known], Q=Q, R=R, S=S, G=B[:, noise],
                       H=D[:, noise], T=period, state_names=states,
                       input_names=None if inputs is None else [inputs[i] for i in known],
                       output_names=outputs)


def _sample_time(dt: Any) -> float | None:
    """python-control's or scipy's dt as a sample time: None when unspecified (True, None)."""
    if dt is None or dt is True or isinstance(dt, bool | np.bool_):
        return None
    value = float(dt)
    return value if np.isfinite(value) and value > 0 else None


def _labels(sys: Any, n: int, m: int, p: int
            ) -> tuple[list[str] | None, list[str] | None, list[str] | None]:
    """python-control's signal names (scipy's systems have none), when they suit a model."""
    out = []
    for attr, size in (("state_labels", n), ("input_labels", m), ("output_labels", p)):
        names = getattr(sys, attr, None)
        ok = (isinstance(names, list | tuple) and len(names) == size and len(set(names)) == size
              and all(isinstance(s, str) and s for s in names))
        out.append(list(names) if ok else None)
    return out[0], out[1], out[2]


def model_to_control(model: LinearModel, T: Any = None, *, noise_inputs: bool = False) -> Any:
    """The model's system ``(A, B, C, D)`` as a discrete python-control ``StateSpace``.

    Parameters
    ----------
    model : LinearModel
    T : float, optional
        Sample time; the model's ``T`` when omitted, and ``dt=True`` (discrete, unspecified)
        when the model has none.
    noise_inputs : bool
        Append the q noise inputs ``[G; H]`` (``G = I``, ``H = 0`` for a model without noise
        inputs), so that ``from_control(sys, Q=model.Q, R=model.R, S=model.S,
        noise_inputs=range(m, m + q))`` gives the model back. Needed for a model without
        inputs, which python-control cannot represent.

    Returns
    -------
    control.StateSpace

    Examples
    --------
    >>> import xhat
    >>> sys = xhat.tank().to_control(T=1.0)
    >>> sys.dt, sys.ninputs, sys.noutputs
    (1.0, 1, 1)
    """
    from .varying import refuse_time_varying

    refuse_time_varying(model, "a python-control StateSpace (constant matrices)")
    control = _import("control", "python-control")
    dt = _dt(model.T if T is None else T)
    A, B, C, D = (np.array(a) for a in (model.A, model.B, model.C, model.D))
    if not isinstance(noise_inputs, bool | np.bool_):
        raise ShapeError(f"noise_inputs: expected a bool, got {describe(noise_inputs)}")
    if noise_inputs:
        B = np.hstack([B, model.G])
        D = np.hstack([D, model.H])
    elif model.m == 0:
        raise ShapeError("model: has no inputs (m = 0), which a python-control StateSpace cannot "
                         "hold; use to_control(noise_inputs=True) for a system driven by the "
                         "process noise")
    inputs = list(model.input_names)
    inputs += _fresh([f"w[{i}]" for i in range(B.shape[1] - model.m)], inputs)
    return control.ss(A, B, C, D, dt, inputs=inputs, outputs=list(model.output_names),
                      states=list(model.state_names))


def _fresh(names: list[str], taken: list[str]) -> list[str]:
    """``names`` made distinct from ``taken`` by a trailing underscore where they clash."""
    out = []
    for name in names:
        while name in taken:
            name += "_"
        out.append(name)
    return out


def estimator_to_control(est: Any, T: Any = None) -> Any:
    """The estimator system (input ``[u; y]``, outputs ``[y_est; x_est]``) for python-control.

    Parameters
    ----------
    est : Estimator
    T : float, optional
        Sample time; ``dt=True`` (discrete, unspecified) when omitted.

    Returns
    -------
    control.StateSpace
        Signals named ``u[i]``, ``y[j]`` (inputs), ``y_est[j]``, ``x_est[i]`` (outputs) and
        ``xe[i]`` (states), so that it can be connected by name.

    Examples
    --------
    >>> import xhat
    >>> kest = xhat.kalman(xhat.tank()).to_control()
    >>> kest.input_labels, kest.output_labels
    (['u[0]', 'y[0]'], ['y_est[0]', 'x_est[0]'])
    """
    control = _import("control", "python-control")
    A, B, C, D = _estimator_matrices(est)
    n, m = A.shape[0], est.n_inputs
    p = B.shape[1] - m
    return control.ss(A, B, C, D, _dt(T),
                      inputs=[f"u[{i}]" for i in range(m)] + [f"y[{j}]" for j in range(p)],
                      outputs=[f"y_est[{j}]" for j in range(p)] + [f"x_est[{i}]"
                                                                   for i in range(n)],
                      states=[f"xe[{i}]" for i in range(n)])


def estimator_to_scipy(est: Any, T: Any = None) -> Any:
    """The estimator system as a discrete ``scipy.signal.StateSpace``.

    Parameters
    ----------
    est : Estimator
    T : float, optional
        Sample time; ``dt=True`` (discrete, unspecified) when omitted.

    Returns
    -------
    scipy.signal.StateSpace
        A ``dlti``: input ``[u; y]``, outputs ``[y_est; x_est]``.

    Examples
    --------
    >>> import xhat
    >>> kest = xhat.kalman(xhat.tank()).to_scipy(T=1.0)
    >>> kest.dt, kest.B.shape
    (1.0, (1, 2))
    """
    signal = _import("scipy.signal", "scipy")
    return signal.StateSpace(*_estimator_matrices(est), dt=_dt(T))


def _matrices(sys: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Any]:
    """A, B, C, D and dt of a python-control or scipy.signal system, checked for shape."""
    root = type(sys).__module__.split(".")[0]
    kind = None
    if root == "control":
        control = _import("control", "python-control")
        if isinstance(sys, control.StateSpace):
            kind = "control"
        elif isinstance(sys, control.LTI):
            raise ShapeError(f"sys: expected a state-space system, got a python-control "
                             f"{type(sys).__name__}; convert it with control.ss(sys) (its "
                             "states are then a realization of your choosing)")
    elif root == "scipy":
        signal = _import("scipy.signal", "scipy")
        if isinstance(sys, signal.StateSpace):
            kind = "scipy"
        elif isinstance(sys, signal.lti | signal.dlti):
            raise ShapeError(f"sys: expected a state-space system, got a scipy.signal "
                             f"{type(sys).__name__}; convert it with sys.to_ss() (its states are "
                             "then a realization of your choosing)")
    if kind is None:
        raise ShapeError("sys: expected a python-control StateSpace or a scipy.signal "
                         f"StateSpace, got {describe(sys)}")
    A = as_matrix(sys.A, "sys.A", (None, None))
    n = A.shape[0]
    B = as_matrix(sys.B, "sys.B", (n, None))
    C = as_matrix(sys.C, "sys.C", (None, n))
    D = as_matrix(sys.D, "sys.D", (C.shape[0], B.shape[1]))
    return A, B, C, D, sys.dt


def _is_continuous(sys: Any, dt: Any) -> bool:
    if type(sys).__module__.split(".")[0] == "scipy":
        signal = _import("scipy.signal", "scipy")
        return not isinstance(sys, signal.dlti)
    # python-control: 0 is continuous; True, None (unspecified) and a sample time are discrete
    return dt is not None and dt is not True and dt == 0


def _indices(value: Any, m: int) -> np.ndarray:
    """Distinct input indices ``0 <= i < m``, at least one, in the order given."""
    items = [value] if isinstance(value, numbers.Integral | np.integer) else value
    try:
        items = list(items)
    except TypeError:
        raise ShapeError(f"noise_inputs: expected input indices (ints), got "
                         f"{describe(value)}") from None
    bad = [i for i in items if isinstance(i, bool | np.bool_)
           or not isinstance(i, numbers.Integral | np.integer)]
    if bad:
        raise ShapeError(f"noise_inputs: expected input indices (ints), got {describe(bad[0])}")
    if not items:
        raise ShapeError("noise_inputs: expected at least one input index, got none (omit "
                         "noise_inputs to give Q for the state directly)")
    idx = np.array([int(i) for i in items], dtype=np.intp)
    out = idx[(idx < 0) | (idx >= m)]
    if out.size:
        raise ShapeError(f"noise_inputs: expected indices of the {m} inputs of sys "
                         f"(0 to {m - 1}), got {int(out[0])}")
    if len(set(idx.tolist())) < idx.size:
        raise ShapeError(f"noise_inputs: expected distinct indices, got {idx.tolist()}")
    return idx


def _estimator_matrices(est: Any) -> tuple[np.ndarray, ...]:
    from .steady import Estimator

    if not isinstance(est, Estimator):
        raise ShapeError(f"est: expected an xhat.Estimator, got {describe(est)}")
    return tuple(np.array(a) for a in (est.A, est.B, est.C, est.D))


def _dt(T: Any) -> Any:
    if T is None:
        return True
    if (isinstance(T, bool | np.bool_) or not isinstance(T, numbers.Real)
            or not np.isfinite(float(T)) or not float(T) > 0):
        raise ShapeError(f"T: expected a positive sample time, got {describe(T)}")
    return float(T)


def _import(module: str, package: str) -> Any:
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"{module} is needed here: install it with "
                          f"`pip install {package}`") from exc
