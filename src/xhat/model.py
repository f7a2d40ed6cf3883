"""The discrete-time linear Gaussian model, its exact discretization, and the lab's tank."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg

from ._validate import as_covariance, as_matrix, as_real_array, as_square
from .exceptions import ShapeError

__all__ = ["LinearModel", "tank"]


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False, init=False)
class LinearModel:
    """``x[k+1] = A x[k] + B u[k] + w[k]``, ``y[k] = C x[k] + D u[k] + v[k]``.

    ``w ~ N(0, Q)``, ``v ~ N(0, R)`` and ``E[w v'] = S``. The model is immutable and validated
    when built: shapes must agree, Q must be positive semi-definite, R positive definite and the
    joint covariance ``[[Q, S], [S', R]]`` positive semi-definite.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like or None
        ``None`` means a model without inputs (m = 0). A 1-D array is one input column.
    C : (p, n) array_like
        A 1-D array is one output row.
    D : (p, m) array_like, optional
        Feed-through; zero when omitted.
    Q, R : (n, n) and (p, p) array_like
        Process and measurement noise covariances. A scalar system may use plain floats.
    S : (n, p) array_like, optional
        Cross-covariance ``E[w v']``; zero when omitted.

    Examples
    --------
    >>> import xhat
    >>> model = xhat.LinearModel(0.9, 1.9, 0.1, Q=0.1, R=0.1)
    >>> model.n, model.m, model.p
    (1, 1, 1)
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    _inputs_required: bool = field(repr=False)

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
    ) -> None:
        A, B = _state_matrices(A, B)
        n, m = B.shape
        C = as_matrix(C, "C", (None, n), vector_as="row")
        p = C.shape[0]
        if p == 0:
            raise ShapeError("C: expected at least one output row, got shape "
                             f"{C.shape}")
        D = np.zeros((p, m)) if D is None else as_matrix(D, "D", (p, m))
        Q = as_covariance(Q, "Q", n)
        R = as_covariance(R, "R", p, positive=True)
        S = np.zeros((n, p)) if S is None else as_matrix(S, "S", (n, p), vector_as="column")
        if S.any():
            joint = np.block([[Q, S], [S.T, R]])
            as_covariance(joint, "[[Q, S], [S', R]]", n + p)
        for key, value in dict(A=A, B=B, C=C, D=D, Q=Q, R=R, S=S).items():
            object.__setattr__(self, key, _frozen(value))
        object.__setattr__(self, "_inputs_required", bool(B.any() or D.any()))

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def p(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]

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
        Qc : (n, n) array_like, optional
            Continuous-time process noise intensity, positive semi-definite.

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
        # exp([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]: the ZOH discretization in one expm.
        block = np.zeros((n + m, n + m))
        block[:n, :n] = Ac
        block[:n, n:] = Bc
        E = scipy.linalg.expm(block * float(Tf))
        if Qc is not None:
            Q = _van_loan(Ac, as_covariance(Qc, "Qc", n), float(Tf))
        return cls(E[:n, :n], E[:n, n:], C, D, Q=Q, R=R, S=S)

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
        """The system ``(A, B, C, D)`` as a python-control ``StateSpace`` with ``dt=T`` or True.

        ``noise_inputs=True`` appends n inputs for the process noise (``G = I``); see
        :func:`xhat.interop.model_to_control`.

        Examples
        --------
        >>> import xhat
        >>> xhat.tank().to_control().dt
        True
        """
        from .interop import model_to_control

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
    return LinearModel.from_continuous(-kv_f, float(kb_f), kv_f, T=T, Q=Q, R=R)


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
    arr = as_real_array(value, name)
    if arr.ndim != 0 or not arr > 0:
        raise ShapeError(f"{name}: expected a positive number, got {value!r}")
    return float(arr)
