"""The consistency of a Kalman filter on one record, per sensor, and what the numbers suggest.

Without the true states only the innovations can be tested: their NIS (too large or too small
for the covariance the filter claims) and their whiteness (correlated innovations mean the
filter's gain is wrong for the data). ``xhat check``, ``xhat estimate --check`` and
``xhat lab --data`` print these.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import diagnostics
from .diagnostics import ConsistencyTest
from .kalman import KalmanResult

__all__ = ["SensorVerdict", "record_tests", "sensor_verdicts"]


@dataclass(frozen=True)
class SensorVerdict:
    """The tests of one sensor's innovations and the one-line reading of them."""

    sensor: str
    nis: ConsistencyTest | None  # None: the sensor measured too little to be tested
    whiteness: ConsistencyTest | None
    advice: str

    @property
    def consistent(self) -> bool:
        """Whether both tests passed (a sensor with too few measurements to test counts as
        consistent: nothing speaks against it)."""
        if self.nis is None or self.whiteness is None:
            return True
        return bool(self.nis.passed and self.whiteness.passed)


def _lags(N: int) -> int:
    return max(1, min(20, N - 1))


# fewer measurements of a sensor than this leave nothing to test (whiteness needs a lag)
FEWEST = 2


def _testable(filt: KalmanResult, j: int) -> bool:
    return int(np.count_nonzero(~np.isnan(filt.innovations[:, j]))) >= FEWEST


def _one(filt: KalmanResult, j: int, confidence: float) -> tuple[ConsistencyTest,
                                                                  ConsistencyTest]:
    e = filt.innovations[:, j:j + 1]
    S = filt.innovation_covariances[:, j:j + 1, j:j + 1]
    nis = diagnostics.nis(e, S, confidence=confidence)
    white = diagnostics.whiteness(e, S, lags=_lags(len(e)), confidence=confidence)
    return nis, white


def record_tests(filt: KalmanResult, level: float = 0.99) -> dict[str, ConsistencyTest]:
    """NIS and whiteness of each sensor's innovations: keys ``"NIS y1"``, ``"whiteness y1"``..

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat._consistency import record_tests
    >>> m = xhat.tank()
    >>> d = xhat.simulate(m, np.ones(200), 10.0, seed=2)
    >>> r = xhat.kalman_filter(m, d.y, d.u, x0=10.0, P0=0.2)
    >>> sorted(record_tests(r))
    ['NIS y1', 'whiteness y1']
    """
    out: dict[str, ConsistencyTest] = {}
    for j in range(filt.innovations.shape[-1]):
        if _testable(filt, j):  # (a sensor that measured nothing has nothing to test)
            out[f"NIS y{j + 1}"], out[f"whiteness y{j + 1}"] = _one(filt, j, level)
    return out


def _advice(name: str, nis: ConsistencyTest, white: ConsistencyTest) -> str:
    stat = float(nis.statistic)
    parts = []
    if nis.passed:
        parts.append(f"NIS {stat:.3g} in [{float(nis.lower):.3g}, {float(nis.upper):.3g}]")
    elif stat > float(nis.upper):
        parts.append(f"NIS {stat:.3g} above {float(nis.upper):.3g}: the innovations of {name} "
                     f"are larger than the model says; R looks too small for {name} (or Q too "
                     "small)")
    else:
        parts.append(f"NIS {stat:.3g} below {float(nis.lower):.3g}: the innovations of {name} "
                     f"are smaller than the model says; R looks too large for {name}")
    lags = int(np.size(white.statistic))
    if white.passed:
        parts.append(f"white ({white.outside} of {lags} lags outside)")
    else:
        parts.append(f"Q may be too small: innovations are correlated ({white.outside} of "
                     f"{lags} lags outside, {white.allowed} allowed)")
    verdict = "consistent" if nis.passed and white.passed else "NOT consistent"
    return f"{name}: {verdict}: " + "; ".join(parts)


def sensor_verdicts(filt: KalmanResult, level: float = 0.95,
                    names: tuple[str, ...] | None = None) -> list[SensorVerdict]:
    """Per sensor: its NIS and whiteness tests at ``level`` and a line saying what they
    suggest ("R looks too large for y2", "Q may be too small: innovations are correlated").

    Parameters
    ----------
    filt : KalmanResult
        A filter run with its innovations (``store="all"``) on one record.
    level : float
        Confidence of the tests.
    names : tuple of str, optional
        The sensors' names (default ``y1..yp``).

    Returns
    -------
    list of SensorVerdict

    Examples
    --------
    >>> import numpy as np, xhat
    >>> from xhat._consistency import sensor_verdicts
    >>> truth = xhat.tank(R=0.1)
    >>> d = xhat.simulate(truth, np.ones(400), 10.0, seed=2)
    >>> r = xhat.kalman_filter(xhat.tank(R=2.0), d.y, d.u, x0=10.0, P0=0.2)
    >>> "R looks too large for y1" in sensor_verdicts(r)[0].advice
    True
    """
    p = filt.innovations.shape[-1]
    names = tuple(f"y{j + 1}" for j in range(p)) if names is None else names
    out = []
    for j in range(p):
        if not _testable(filt, j):
            out.append(SensorVerdict(names[j], None, None, f"{names[j]}: not tested: fewer "
                                     f"than {FEWEST} measurements of it in the record"))
            continue
        nis, white = _one(filt, j, level)
        out.append(SensorVerdict(names[j], nis, white, _advice(names[j], nis, white)))
    return out
