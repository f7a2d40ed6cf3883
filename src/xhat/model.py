"""The discrete-time linear Gaussian model, its exact discretization, and the lab's tank."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg

from . import _display
from ._validate import (
    DEFINITE_RTOL,
    SYMMETRY_RTOL,
    as_covariance,
    as_matrix,
    as_real_array,
    as_square,
)
from .exceptions import ShapeError

__all__ = ["LinearModel", "tank"]


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False, init=False, repr=False)
class LinearModel:
    """``x[k+1] = A x[k] + B u[k] + G w[k]``, ``y[k] = C x[k] + D u[k] + H w[k] + v[k]``.

    ``w ~ N(0, Q)`` (q of them), ``v ~ N(0, R)`` and ``E[w v'] = S``. Without G and H the noise
    enters every state directly (``G = I``, ``H = 0``, q = n), as in the lab. The model is
    immutable and validated when built: shapes must agree, Q must be positive semi-definite, R
    positive definite (semi-definite with noise inputs, when ``Ry`` below is definite) and the
    joint covariance ``[[Q, S], [S', R]]`` positive semi-definite.

    With noise inputs G (n x q) and H (p x q), as MATLAB's ``kalman(ss(A, [B G], C, [D H]),
    Qn, Rn, Nn)`` takes them, every estimator sees the noise as it enters the state and the
    output (MATLAB's documented equations):

    * ``Qx = G Q G'`` (n x n), the covariance of the state noise ``G w`` (singular when q < n);
    * ``Ry = R + H Q H' + H S + S' H'`` (p x p), of the output noise ``H w + v``, which must be
      positive definite;
    * ``Sxy = G Q H' + G S`` (n x p), their cross-covariance.

    Without G and H these are Q, R and S themselves.

    Any of A, B, C, D, Q, R, S, G and H may be given per step, as a 3-D array with a leading
    axis of length N (A of shape (N, n, n), C (N, p, n), Q (N, q, q), ...): step k of a
    record uses ``A[k]``, and ``Q[k]``, ``R[k]`` are the covariances of ``w[k]``, ``v[k]``.
    Each step is validated as a constant matrix would be (errors name the argument and the
    step), and Qx, Ry, Sxy are then per step too where their ingredients are. Such a model is
    ``time_varying`` with ``steps`` N, runs on records of exactly N samples, and has no steady
    state. The matrices given in 2-D stay 2-D: a time-invariant model is unchanged.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like or None
        ``None`` means a model without inputs (m = 0). A 1-D array is one input column.
    C : (p, n) array_like
        A 1-D array is one output row.
    D : (p, m) array_like, optional
        Feed-through; zero when omitted.
    Q, R : (q, q) and (p, p) array_like
        Process and measurement noise covariances. A scalar system may use plain floats.
    S : (q, p) array_like, optional
        Cross-covariance ``E[w v']``; zero when omitted.
    G : (n, q) array_like, optional
        How the process noise enters the state; the identity when omitted.
    H : (p, q) array_like, optional
        How the process noise enters the output; zero when omitted.
    T : float, optional
        Sample time, kept for time stamps and conversions (python-control's ``dt``); None when
        unspecified.
    state_names, input_names, output_names : sequence of str, optional
        Signal names (n, m and p of them), used to label frames and converted systems;
        ``x1..xn``, ``u1..um`` and ``y1..yp`` when omitted.

    Examples
    --------
    >>> import xhat
    >>> model = xhat.LinearModel(0.9, 1.9, 0.1, Q=0.1, R=0.1)
    >>> model.n, model.m, model.p
    (1, 1, 1)
    >>> two = xhat.LinearModel([[1, 1], [0, 1]], None, [[1, 0]], Q=0.5, R=1.0, G=[[0.5], [1]])
    >>> two.Qx.tolist()
    [[0.125, 0.25], [0.25, 0.5]]
    >>> import numpy as np
    >>> tv = xhat.LinearModel(0.9, 1.9, [[[0.1]], [[0.2]], [[0.3]]], Q=0.1, R=0.1)
    >>> tv.time_varying, tv.steps, tv.C.shape
    (True, 3, (3, 1, 1))
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    G: np.ndarray
    H: np.ndarray
    T: float | None
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    Qx: np.ndarray = field(repr=False)
    Ry: np.ndarray = field(repr=False)
    Sxy: np.ndarray = field(repr=False)
    _inputs_required: bool = field(repr=False)
    _steps: int | None = field(repr=False)

    def __repr__(self) -> str:
        return _display.text(self)

    def _repr_html_(self) -> str:
        return _display.html(self)

    def __init__(
        self,
        A: Any,
        B: Any,
        C: Any,
        D: Any = None,
        *,
        Q: Any,
        R: Any,
        S: Any = None,
        G: Any = None,
        H: Any = None,
        T: Any = None,
        state_names: Any = None,
        input_names: Any = None,
        output_names: Any = None,
    ) -> None:
        given = dict(A=A, B=B, C=C, D=D, Q=Q, R=R, S=S, G=G, H=H)
        steps = _per_step_length(given)
        if steps is not None:
            fields = _varying_fields(given, steps)
            n, m = fields["B"].shape[-2:]
            p = fields["C"].shape[-2]
        else:
            fields = _constant_fields(A, B, C, D, Q, R, S, G, H)
            n, m = fields["B"].shape
            p = fields["C"].shape[0]
        for key, value in fields.items():
            object.__setattr__(self, key, _frozen(value))
        object.__setattr__(self, "_steps", steps)
        object.__setattr__(self, "T", None if T is None else _positive_scalar(T, "T"))
        for key, names, size, stem in (("state_names", state_names, n, "x"),
                                       ("input_names", input_names, m, "u"),
                                       ("output_names", output_names, p, "y")):
            object.__setattr__(self, key, _names(names, size, key, stem))
        B, D = fields["B"], fields["D"]
        object.__setattr__(self, "_inputs_required", bool(B.any() or D.any()))

    @property
    def q(self) -> int:
        """Number of process noise inputs (columns of G); n when the noise enters directly."""
        return self.G.shape[-1]

    @property
    def time_varying(self) -> bool:
        """True when some matrix was given per step (a leading axis of length ``steps``)."""
        return self._steps is not None

    @property
    def steps(self) -> int | None:
        """The number of steps N of a time-varying model (its records have N samples), or None.

        Examples
        --------
        >>> import xhat
        >>> xhat.tank().steps is None
        True
        """
        return self._steps

    @property
    def has_noise_inputs(self) -> bool:
        """True when the model was given G or H (noise not entering every state directly)."""
        return self.Qx is not self.Q

    def replace(self, **changes: Any) -> LinearModel:
        """A copy with some constructor arguments changed (the model itself is immutable).

        Parameters
        ----------
        **changes
            Arguments of :class:`LinearModel` by name (``A``, ``Q``, ``T``, ``state_names``,
            ...), validated as by the constructor; the others keep the model's values.

        Returns
        -------
        LinearModel
            The new model.

        Examples
        --------
        >>> import xhat
        >>> xhat.tank().replace(T=0.5).T
        0.5
        """
        args: dict[str, Any] = dict(
            A=self.A, B=self.B, C=self.C, D=self.D, Q=self.Q, R=self.R, S=self.S, T=self.T,
            state_names=self.state_names, input_names=self.input_names,
            output_names=self.output_names)
        if self.has_noise_inputs:
            args.update(G=self.G, H=self.H)
        args.update(changes)
        return LinearModel(**args)

    def _with_valid_noise(self, Q: np.ndarray, R: np.ndarray, S: np.ndarray) -> LinearModel:
        """A copy with noise covariances the caller guarantees valid (symmetric, Q positive
        semi-definite, R and the output noise's covariance positive definite, the joint one
        semi-definite), of a time-invariant model, built without validating them again.

        For a fit, whose parametrization keeps every candidate valid and which builds dozens
        of candidates from inputs validated once; the fit's result is built by
        :meth:`replace`, which validates.
        """
        new = object.__new__(LinearModel)
        for f in dataclasses.fields(LinearModel):
            object.__setattr__(new, f.name, getattr(self, f.name))
        Q, R, S = (_frozen(np.array(X, dtype=float)) for X in (Q, R, S))
        for key, value in (("Q", Q), ("R", R), ("S", S)):
            object.__setattr__(new, key, value)
        if self.has_noise_inputs:
            derived = _noise_covariances(self.G, self.H, Q, R, S, validate=False)
        else:  # the same objects, as the constructor makes them (has_noise_inputs reads it)
            derived = (Q, R, S)
        for key, value in zip(("Qx", "Ry", "Sxy"), derived, strict=True):
            object.__setattr__(new, key, value if value is Q or value is R or value is S
                               else _frozen(value))
        return new

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[-1]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.B.shape[-1]

    @property
    def p(self) -> int:
        """Number of outputs."""
        return self.C.shape[-2]

    @property
    def inputs_required(self) -> bool:
        """True when B or D is nonzero, so that ``u`` must be given."""
        return self._inputs_required

    @classmethod
    def from_continuous(
        cls,
        A: Any,
        B: Any,
        C: Any,
        D: Any = None,
        *,
        T: float,
        Q: Any = None,
        R: Any,
        S: Any = None,
        Qc: Any = None,
        G: Any = None,
        H: Any = None,
        **names: Any,
    ) -> LinearModel:
        """Discretize ``dx/dt = A x + B u``, ``y = C x + D u`` exactly with a zero-order hold.

        The process noise is given either in discrete time, as the covariance ``Q`` of
        ``w[k]`` (as the lab does), or in continuous time, as the intensity ``Qc`` of a white
        noise ``dx/dt = A x + B u + w(t)``, ``E[w(t) w(s)'] = Qc delta(t - s)``; then ``Q`` is
        its exact discretization ``int_0^T exp(A s) Qc exp(A' s) ds``, computed by Van Loan's
        method as MATLAB's ``kalmd`` does: with ``M = [[-A, Qc], [0, A']] T`` and
        ``expm(M) = [[., F12], [0, F22]]``, ``Ad = F22'`` and ``Q = Ad F12``. R and S are always
        discrete.

        Parameters
        ----------
        A, B, C, D : array_like
            Continuous-time matrices, shapes as in :class:`LinearModel`.
        T : float
            Sample time, positive.
        Q : (n, n) array_like, optional
            Discrete-time process noise covariance. Exactly one of Q and Qc must be given.
        R : (p, p) array_like
            Discrete-time measurement noise covariance.
        S : (n, p) array_like, optional
            Discrete-time cross-covariance ``E[w[k] v[k]']``.
        Qc : (n, n) or (q, q) array_like, optional
            Continuous-time process noise intensity, positive semi-definite; (q, q) with G.
        G : (n, q) array_like, optional
            Continuous-time noise input matrix. With Q the noise is held over each sample like
            the inputs, and G is discretized as B is; with Qc the intensity ``G Qc G'`` is
            discretized, and the model gets that (n, n) Q with no G.
        H : (p, q) array_like, optional
            Noise feed-through, with Q only (a continuous white noise has no sampled value).
        **names
            ``state_names``, ``input_names``, ``output_names`` as in :class:`LinearModel`.
            The model keeps ``T`` as its sample time.

        Returns
        -------
        LinearModel

        Examples
        --------
        >>> import xhat
        >>> m = xhat.LinearModel.from_continuous(-0.1, 2.0, 0.1, T=1.0, Q=0.1, R=0.1)
        >>> round(float(m.A[0, 0]), 12), round(float(m.B[0, 0]), 12)
        (0.904837418036, 1.903251639281)
        >>> mc = xhat.LinearModel.from_continuous(-0.1, 2.0, 0.1, T=1.0, Qc=0.1, R=0.1)
        >>> round(float(mc.Q[0, 0]), 12)  # 0.1 (1 - exp(-0.2)) / 0.2
        0.090634623461
        """
        Tf = _positive_scalar(T, "T")
        Ac, Bc = _state_matrices(A, B)
        n, m = Bc.shape
        if (Q is None) == (Qc is None):
            raise ShapeError("Q, Qc: expected exactly one of the discrete-time covariance Q and "
                             "the continuous-time intensity Qc, got "
                             + ("both" if Q is not None else "neither"))
        if G is not None:
            G = as_matrix(G, "G", (n, None), vector_as="column")
        if Qc is not None and H is not None:
            raise ShapeError("H: a continuous white noise has no sampled value to feed through; "
                             "with Qc give no H (or give the discrete Q)")
        held = Bc if G is None or Qc is not None else np.hstack([Bc, G])
        # exp([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]: the ZOH discretization in one expm.
        k = held.shape[1]
        block = np.zeros((n + k, n + k))
        block[:n, :n] = Ac
        block[:n, n:] = held
        E = scipy.linalg.expm(block * float(Tf))
        Bd = E[:n, n:n + m]
        if Qc is not None:
            if G is None:
                Qc = as_covariance(Qc, "Qc", n)
            else:
                Qc = as_covariance(Qc, "Qc", G.shape[1])
                Qc = G @ Qc @ G.T
            Q = _van_loan(Ac, 0.5 * (Qc + Qc.T), float(Tf))
            G = None
        elif G is not None:
            G = E[:n, n + m:]
        return cls(E[:n, :n], Bd, C, D, Q=Q, R=R, S=S, G=G, H=H, T=Tf, **names)

    @classmethod
    def from_control(
        cls,
        sys: Any,
        *,
        Q: Any,
        R: Any,
        S: Any = None,
        noise_inputs: Any = None,
        T: Any = None,
    ) -> LinearModel:
        """A model from a python-control or scipy.signal ``StateSpace``, as MATLAB's ``kalman``.

        ``noise_inputs`` lists the inputs of ``sys`` that are the process noise w
        (``G = B[:, noise_inputs]``, ``H = D[:, noise_inputs]``, ``E[w w'] = Q``,
        ``E[w v'] = S``); the model gets state noise ``G Q G'``, measurement noise
        ``R + H Q H' + H S + S' H'`` and cross-covariance ``G Q H' + G S``. See
        :func:`xhat.interop.from_control` for every parameter; ``T`` discretizes a continuous
        ``sys`` exactly.

        Parameters
        ----------
        sys : control.StateSpace or scipy.signal.StateSpace
            Discrete, or continuous together with ``T``.
        Q : array_like
            ``(q, q)`` covariance of the noise inputs when ``noise_inputs`` is given, else the
            ``(n, n)`` state-noise covariance.
        R : (p, p) array_like
            Measurement noise covariance.
        S : array_like, optional
            Cross-covariance ``E[w v']`` (MATLAB's Nn); zero when omitted.
        noise_inputs : int or sequence of int, optional
            Indices (from 0) of the inputs of ``sys`` that are the process noise w.
        T : float, optional
            Sample time, for a continuous ``sys`` only (exact zero-order-hold discretization).

        Returns
        -------
        LinearModel
            With the known inputs as B and D, the noise inputs as G and H.

        Examples
        --------
        >>> import control, xhat
        >>> sys = control.ss(0.9, [[1.9, 1.0]], 0.1, [[0.0, 0.0]], True)
        >>> xhat.LinearModel.from_control(sys, Q=0.1, R=0.1, noise_inputs=[1]).B
        array([[1.9]])
        """
        from .interop import from_control

        return from_control(sys, Q=Q, R=R, S=S, noise_inputs=noise_inputs, T=T)

    def to_control(self, T: Any = None, *, noise_inputs: bool = False) -> Any:
        """The system ``(A, B, C, D)`` as a python-control ``StateSpace`` with ``dt=T``, the
        model's own T, or True (unspecified), and the model's signal names.

        ``noise_inputs=True`` appends the q noise inputs ``[G; H]``; see
        :func:`xhat.interop.model_to_control`.

        Parameters
        ----------
        T : float, optional
            Sample time of the system; the model's own ``T`` by default, True (discrete, time
            unspecified) when it has none.
        noise_inputs : bool, optional
            Append the noise inputs ``[G; H]`` after the known inputs (False by default).

        Returns
        -------
        control.StateSpace
            The discrete system, with the model's signal names.

        Examples
        --------
        >>> import xhat
        >>> sys = xhat.tank().to_control()
        >>> sys.dt, sys.input_labels, sys.output_labels
        (1.0, ['q_in'], ['q_out'])
        """
        from .interop import model_to_control

        if self.time_varying:
            raise ShapeError(f"model: a time-varying model ({self.steps} steps) is not one "
                             "state-space system; take one step's matrices instead")
        return model_to_control(self, T, noise_inputs=noise_inputs)


def tank(
    kv: float = 0.1, kb: float = 2.0, T: float = 1.0, Q: float = 0.1, R: float = 0.1
) -> LinearModel:
    """The lab's tank: ``dV/dt = -kv V + kb u``, measured outflow ``q_out = kv V``.

    Parameters
    ----------
    kv : float
        Outflow coefficient (1/s).
    kb : float
        Inflow gain.
    T : float
        Sample time.
    Q, R : float
        Discrete-time process and measurement noise variances.

    Examples
    --------
    >>> import xhat
    >>> m = xhat.tank()
    >>> round(float(m.A[0, 0]), 6), round(float(m.B[0, 0]), 6), float(m.C[0, 0])
    (0.904837, 1.903252, 0.1)
    """
    kv_f = float(_positive_scalar(kv, "kv"))
    kb_f = as_real_array(kb, "kb")
    if kb_f.ndim != 0:
        raise ShapeError(f"kb: expected a number, got an array of shape {kb_f.shape}")
    return LinearModel.from_continuous(-kv_f, float(kb_f), kv_f, T=T, Q=Q, R=R,
                                       state_names=("V",), input_names=("q_in",),
                                       output_names=("q_out",))


def _constant_fields(A: Any, B: Any, C: Any, D: Any, Q: Any, R: Any, S: Any, G: Any,
                     H: Any) -> dict[str, np.ndarray]:
    """The validated matrices of a time-invariant model, with the derived Qx, Ry, Sxy."""
    A, B = _state_matrices(A, B)
    n, m = B.shape
    C = as_matrix(C, "C", (None, n), vector_as="row")
    p = C.shape[0]
    if p == 0:
        raise ShapeError("C: expected at least one output row, got shape "
                         f"{C.shape}")
    D = np.zeros((p, m)) if D is None else as_matrix(D, "D", (p, m))
    inputs = G is not None or H is not None
    if G is None:
        # the noise enters every state (G = I) also when only its feed-through H is given
        if H is not None and as_matrix(H, "H", (p, None), vector_as="row").shape[1] != n:
            raise ShapeError(f"H: without G the noise enters every state (G = I), so H needs "
                             f"{n} columns; got shape "
                             f"{as_matrix(H, 'H', (p, None), vector_as='row').shape}: give G")
        G = np.eye(n)
    else:
        G = as_matrix(G, "G", (n, None), vector_as="column")
    q = G.shape[1]
    if q == 0:
        raise ShapeError(f"G: expected at least one noise input column, got shape {G.shape}")
    H = np.zeros((p, q)) if H is None else as_matrix(H, "H", (p, q), vector_as="row")
    Q = as_covariance(Q, "Q", q)
    # with H the output noise is H w + v: only its covariance Ry must be definite
    R = as_covariance(R, "R", p, positive=not inputs)
    S = np.zeros((q, p)) if S is None else as_matrix(S, "S", (q, p), vector_as="column")
    if S.any():
        joint = np.block([[Q, S], [S.T, R]])
        as_covariance(joint, "[[Q, S], [S', R]]", q + p)
    if inputs:
        Qx, Ry, Sxy = _noise_covariances(G, H, Q, R, S)
    else:
        Qx, Ry, Sxy = Q, R, S
    return dict(A=A, B=B, C=C, D=D, Q=Q, R=R, S=S, G=G, H=H, Qx=Qx, Ry=Ry, Sxy=Sxy)


def _per_step_length(given: dict[str, Any]) -> int | None:
    """N when some matrix is given per step (3-D, a leading axis of N), all with the same N."""
    lengths = {}
    for key, value in given.items():
        if value is not None and _ndim(value) == 3:
            lengths[key] = np.shape(value)[0]
    if not lengths:
        return None
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{key} has {N}" for key, N in lengths.items())
        raise ShapeError(f"{', '.join(lengths)}: expected the same number of steps (leading "
                         f"axis) for every per-step matrix, got {listed}")
    steps = next(iter(lengths.values()))
    if steps == 0:
        raise ShapeError(f"{next(iter(lengths))}: expected at least one step, got a leading axis "
                         "of length 0")
    return steps


def _varying_fields(given: dict[str, Any], steps: int) -> dict[str, np.ndarray]:
    """The matrices of a time-varying model: per step (N, ., .) where given so, else 2-D.

    Step 0 goes through the time-invariant validator (shapes, defaults); every step is then
    checked as that one was, vectorized, with a failing step named by its index."""
    varying = {}
    for key, value in given.items():
        if value is not None and _ndim(value) == 3:
            arr = as_real_array(value, key, allow_nan=True, allow_inf=True)
            bad = ~np.isfinite(arr).reshape(steps, -1).all(axis=1)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                as_real_array(arr[k], f"{key}[{k}]")  # raises, naming the step
            varying[key] = arr
    first = {key: (varying[key][0] if key in varying else value) for key, value in given.items()}
    try:
        base = _constant_fields(**first)
    except ShapeError as exc:  # a per-step argument: say that its steps have that shape
        bad = [key for key in varying if str(exc).replace("Incompatible dimensions of ", "")
               .startswith(key + ":")]
        if not bad:
            raise
        raise ShapeError(f"{exc} (step 0 of the per-step {bad[0]}, shape "
                         f"{varying[bad[0]].shape})") from None
    inputs = given["G"] is not None or given["H"] is not None
    out = dict(base)
    for key, arr in varying.items():
        out[key] = np.ascontiguousarray(arr)
    q, p = out["G"].shape[-1], out["C"].shape[-2]
    for key, size, positive in (("Q", q, False), ("R", p, not inputs)):
        if key in varying:
            out[key] = _covariance_steps(out[key], key, size, positive)
    Q, R, S = out["Q"], out["R"], out["S"]
    if any(key in varying for key in "QRS") and np.any(S):
        Qs, Ss, Rs = (_at_steps(M, steps) for M in (Q, S, R))
        joint = np.concatenate([np.concatenate([Qs, Ss], axis=-1),
                                np.concatenate([np.swapaxes(Ss, 1, 2), Rs], axis=-1)], axis=-2)
        _covariance_steps(joint, "[[Q, S], [S', R]]", q + p, False)
    if inputs:
        if any(key in varying for key in "GHQRS"):
            out["Qx"], out["Ry"], out["Sxy"] = _noise_covariance_steps(
                out["G"], out["H"], Q, R, S)
    else:
        out["Qx"], out["Ry"], out["Sxy"] = Q, R, S
    return out


def _ndim(value: Any) -> int:
    """The number of dimensions, or -1 for what is no array (refused later, by name)."""
    if isinstance(value, np.ndarray):
        return value.ndim
    try:
        return int(np.ndim(value))
    except Exception:  # ragged lists and the like: the validator names them
        return -1


def _at_steps(arr: np.ndarray, steps: int) -> np.ndarray:
    return arr if arr.ndim == 3 else np.broadcast_to(arr, (steps, *arr.shape))


def _covariance_steps(arr: np.ndarray, name: str, size: int, positive: bool) -> np.ndarray:
    """Per-step covariances (N, size, size), each judged as ``as_covariance`` judges one.

    A vectorized screen finds the steps that could fail; those go through ``as_covariance``
    itself (in order), so that the verdicts and messages are the constant case's, naming
    ``name[k]``."""
    var = np.diagonal(arr, axis1=-2, axis2=-1)
    sd = np.sqrt(np.abs(var))
    unit = sd[:, :, None] * sd[:, None, :]
    suspect = (var < 0).any(axis=1) | (var == 0).any(axis=1) & positive
    suspect |= np.abs(arr).reshape(len(arr), -1).max(axis=1) > 1e150
    suspect |= (np.abs(arr - np.swapaxes(arr, 1, 2)) > SYMMETRY_RTOL * unit).any(axis=(1, 2))
    dead = var == 0
    suspect |= (np.abs(arr) * dead[:, :, None]).reshape(len(arr), -1).max(axis=1) > 0
    if size > 1:
        scale = np.where(sd > 0, sd, 1.0)
        with np.errstate(invalid="ignore", over="ignore"):
            corr = arr / (scale[:, :, None] * scale[:, None, :])
            corr = 0.5 * (corr + np.swapaxes(corr, 1, 2))
        ok = np.isfinite(corr).reshape(len(arr), -1).all(axis=1)
        low = np.full(len(arr), -np.inf)
        low[ok] = np.linalg.eigvalsh(corr[ok])[:, 0]
        suspect |= ~(low > DEFINITE_RTOL) if positive else ~(low >= -DEFINITE_RTOL)
    for k in np.flatnonzero(suspect):
        as_covariance(arr[k], f"{name}[{k}]", size, positive=positive)
    return np.ascontiguousarray(0.5 * (arr + np.swapaxes(arr, 1, 2)))


def _noise_covariance_steps(G: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray,
                            S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_noise_covariances`` with any of its arguments per step (broadcast along the steps)."""
    def t(M: np.ndarray) -> np.ndarray:
        return np.swapaxes(M, -1, -2)

    Qx = G @ Q @ t(G)
    HS = H @ S
    Ry = R + H @ Q @ t(H) + HS + t(HS)
    Ry = 0.5 * (Ry + t(Ry))
    name = "R + H Q H' + H S + S' H' (the covariance of the output noise H w + v)"
    if Ry.ndim == 3:
        Ry = _covariance_steps(Ry, name, Ry.shape[-1], True)
    else:
        Ry = as_covariance(Ry, name, len(Ry), positive=True)
    return np.ascontiguousarray(0.5 * (Qx + t(Qx))), Ry, np.ascontiguousarray(G @ (Q @ t(H) + S))


def _state_matrices(A: Any, B: Any) -> tuple[np.ndarray, np.ndarray]:
    """A square A (n, n) and B (n, m), with B = None meaning no inputs."""
    A = as_square(A, "A")
    n = A.shape[0]
    B = np.zeros((n, 0)) if B is None else as_matrix(B, "B", (n, None), vector_as="column")
    return A, B


def _van_loan(A: np.ndarray, Qc: np.ndarray, T: float) -> np.ndarray:
    """``int_0^T exp(A s) Qc exp(A' s) ds`` by one matrix exponential (Van Loan, 1978).

    The block holds ``-A T`` too, whose exponential overflows for a fast stable mode sampled
    slowly (``exp(1000)``) although the answer is tame; then the integral is taken over
    ``T / 2^j`` and doubled back j times: ``Q(2t) = Q(t) + Ad(t) Q(t) Ad(t)'``.
    """
    n = A.shape[0]
    size = float(np.abs(A).sum(axis=0).max()) * T
    halvings = 0 if size <= _VAN_LOAN_SIZE else int(np.ceil(np.log2(size / _VAN_LOAN_SIZE)))
    t = T / 2.0**halvings
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = Qc
    M[n:, n:] = A.T
    F = scipy.linalg.expm(M * t)
    Ad = F[n:, n:].T
    Qd = Ad @ F[:n, n:]
    Qd = 0.5 * (Qd + Qd.T)
    with np.errstate(over="ignore", invalid="ignore"):  # an unstable A T: checked by the model
        for _ in range(halvings):
            Qd = Qd + Ad @ Qd @ Ad.T
            Qd = 0.5 * (Qd + Qd.T)
            Ad = Ad @ Ad
    return Qd


# Largest 1-norm of A T put into one Van Loan exponential: exp(100) ~ 1e43 is far from overflow.
_VAN_LOAN_SIZE = 100.0


def _positive_scalar(value: Any, name: str) -> float:
    if isinstance(value, bool | np.bool_):  # python-control's dt=True is no sample time
        raise ShapeError(f"{name}: expected a positive number, got {value!r}")
    arr = as_real_array(value, name)
    if arr.ndim != 0 or not arr > 0:
        raise ShapeError(f"{name}: expected a positive number, got {value!r}")
    return float(arr)


def _noise_covariances(G: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray,
                       S: np.ndarray, *, validate: bool = True
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``G Q G'``, ``R + H Q H' + H S + S' H'`` and ``G Q H' + G S``: the covariances of the
    state noise ``G w`` and the output noise ``H w + v`` (MATLAB's ``kalman`` equations);
    the output noise's checked positive definite unless the caller vouches for it."""
    Qx = G @ Q @ G.T
    HS = H @ S
    Ry = R + H @ Q @ H.T + HS + HS.T
    Ry = 0.5 * (Ry + Ry.T)
    if validate:
        Ry = as_covariance(Ry, "R + H Q H' + H S + S' H' (the covariance of the output "
                           "noise H w + v)", len(R), positive=True)
    return 0.5 * (Qx + Qx.T), Ry, G @ (Q @ H.T + S)


def _names(names: Any, size: int, key: str, stem: str) -> tuple[str, ...]:
    """Signal names: ``size`` distinct non-empty strings, or ``stem1..stem<size>``."""
    if names is None:
        return tuple(f"{stem}{i + 1}" for i in range(size))
    if isinstance(names, str):
        names = [names]
    try:
        out = tuple(names)
    except TypeError:
        raise ShapeError(f"{key}: expected {size} names (strings), got "
                         f"{type(names).__name__}") from None
    if len(out) != size or not all(isinstance(s, str) and s for s in out):
        raise ShapeError(f"{key}: expected {size} non-empty strings, got {list(out)!r}")
    if len(set(out)) != size:
        raise ShapeError(f"{key}: expected distinct names, got {list(out)!r}")
    return out
