"""The same answer in any units.

Rescaling states, outputs and inputs (``x' = Tx x``, ``y' = Ty y``, ``u' = Tu u``, diagonal factors
anywhere in 1e-9 .. 1e9) and transforming the model accordingly must transform every result
exactly, to round-off: means by Tx, covariances by Tx . Tx, gains by Tx . Ty^-1, the cost and
the consistency statistics not at all, the log-likelihood by the Jacobian. Two decoupled states
of very different scales must equal each state estimated alone.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from systems import random_model, rescaled, steady_or_refused

import xhat

RTOL = 1e-8  # relative to each quantity's own scale (its standard deviation)


def close_in_units(got, want, sd, what):
    """``|got - want| <= RTOL sd`` entry by entry (sd broadcast to the shapes)."""
    err = float(np.nanmax(np.abs(got - want) / sd))
    assert err <= RTOL, f"{what}: {err:.3g} standard deviations apart"


def cov_close(got, want, what):
    sd = np.sqrt(np.einsum("...ii,...jj->...ij", want, want))
    close_in_units(got, want, np.where(sd > 0, sd, np.inf), what)


scales = st.lists(st.floats(-9, 9), min_size=3, max_size=3)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), lx=scales, ly=scales, lu=scales,
       gaps=st.booleans())
def test_every_estimator_transforms_exactly(seed, lx, ly, lu, gaps):
    rng = np.random.default_rng(seed)
    n, p, m = int(rng.integers(1, 4)), int(rng.integers(1, 3)), int(rng.integers(0, 2))
    model = random_model(rng, n, p, m, radius=rng.uniform(0.3, 1.05))
    tx, ty, tu = (10.0 ** np.array(v[:k]) for v, k in ((lx, n), (ly, p), (lu, m)))
    moved = rescaled(model, tx, ty, tu)
    N = 60
    u = rng.normal(size=(N, m))
    y = rng.normal(size=(N, p)) * 3
    if gaps:
        y[rng.random(y.shape) < 0.2] = np.nan
    x0 = rng.normal(size=n)
    P0 = np.eye(n) + 0.3 * np.diag(rng.random(n))
    kw = dict(x0=x0, P0=P0)
    kw2 = dict(x0=tx * x0, P0=tx[:, None] * P0 * tx)
    uu, uu2 = (u, u * tu) if m else (None, None)
    jacobian = float(np.sum(np.log(ty) * np.sum(~np.isnan(y), axis=0)))

    for method in ("standard", "square_root"):
        try:
            r = xhat.kalman_filter(model, y, uu, method=method, **kw)
        except xhat.NumericalError:
            continue
        r2 = xhat.kalman_filter(moved, y * ty, uu2, method=method, **kw2)
        sd = np.sqrt(np.diagonal(r.predicted_covariances, axis1=1, axis2=2))
        close_in_units(r2.predicted_means / tx, r.predicted_means, sd, f"{method} means")
        cov_close(r2.predicted_covariances / tx[:, None] / tx, r.predicted_covariances,
                  f"{method} covariances")
        gain_unit = sd[:-1, :, None] / np.sqrt(np.diag(model.R))[None, None, :]
        close_in_units(r2.gains / tx[:, None] * ty, r.gains, gain_unit, f"{method} gains")
        assert r2.log_likelihood + jacobian == pytest.approx(r.log_likelihood, rel=1e-9,
                                                             abs=1e-7)

    s = xhat.rts_smoother(model, y, uu, **kw)
    s2 = xhat.rts_smoother(moved, y * ty, uu2, **kw2)
    sd = np.sqrt(np.diagonal(s.covariances, axis1=1, axis2=2))
    close_in_units(s2.means / tx, s.means, sd, "smoother means")
    cov_close(s2.covariances / tx[:, None] / tx, s.covariances, "smoother covariances")

    b = xhat.batch_estimate(model, y, uu, **kw)
    b2 = xhat.batch_estimate(moved, y * ty, uu2, **kw2)
    close_in_units(b2.means / tx, b.means, sd, "batch means")
    cov_close(b2.covariances / tx[:, None] / tx, b.covariances, "batch covariances")
    assert b2.cost == pytest.approx(b.cost, rel=1e-8, abs=1e-8)

    if (ss := steady_or_refused(model, moved)) is None:
        return
    ss2 = xhat.steady_state(moved)
    cov_close(ss2.P / tx[:, None] / tx, ss.P, "steady P")
    if not gaps:
        f = xhat.steady_state_filter(model, y, uu, x0=x0)
        f2 = xhat.steady_state_filter(moved, y * ty, uu2, x0=tx * x0)
        sd = np.sqrt(np.diag(ss.P))
        close_in_units(f2.predicted_means / tx, f.predicted_means, sd, "steady filter")
        out = xhat.kalman(model).simulate(uu if m else np.zeros((N, 0)), y, x0)
        out2 = xhat.kalman(moved).simulate(uu2 if m else np.zeros((N, 0)), y * ty, tx * x0)
        t = np.concatenate([ty, tx])
        scale = np.concatenate([np.sqrt(np.diag(model.C @ ss.P @ model.C.T)), sd])
        close_in_units(out2 / t, out, np.where(scale > 0, scale, np.inf), "estimator")


@pytest.mark.parametrize("A", [1.0, 0.9])
def test_decoupled_states_of_very_different_scales_equal_each_alone(A):
    """Q = diag(1e4, 1e-6), R = diag(1e4, 1), 2e4 samples: the small state used to be frozen
    by a convergence test judged against the large one (its estimate off by thousands, its
    covariance 100x too large in the full-information estimate, 9x in the filter)."""
    rng = np.random.default_rng(0)
    N = 20_000
    y = rng.normal(size=(N, 2)) * np.sqrt([1e4, 1.0]) + [0.0, 3.0]
    both = xhat.LinearModel(A * np.eye(2), None, np.eye(2), Q=np.diag([1e4, 1e-6]),
                            R=np.diag([1e4, 1.0]))
    alone = [xhat.LinearModel(A, None, 1.0, Q=q, R=r) for q, r in ((1e4, 1e4), (1e-6, 1.0))]
    P0 = np.diag([1e4, 1.0])
    r = xhat.kalman_filter(both, y, x0=[0.0, 0.0], P0=P0)
    b = xhat.batch_estimate(both, y, x0=[0.0, 0.0], P0=P0)
    s = xhat.rts_smoother(both, y, x0=[0.0, 0.0], P0=P0)
    for i, m in enumerate(alone):
        ri = xhat.kalman_filter(m, y[:, i], x0=0.0, P0=P0[i, i])
        bi = xhat.batch_estimate(m, y[:, i], x0=0.0, P0=P0[i, i])
        si = xhat.rts_smoother(m, y[:, i], x0=0.0, P0=P0[i, i])
        sd = np.sqrt(ri.predicted_covariances[:, 0, 0])
        close_in_units(r.predicted_means[:, i], ri.predicted_means[:, 0], sd, "filter")
        np.testing.assert_allclose(r.predicted_covariances[:, i, i],
                                   ri.predicted_covariances[:, 0, 0], rtol=1e-12)
        sd = np.sqrt(bi.covariances[:, 0, 0])
        close_in_units(b.means[:, i], bi.means[:, 0], sd, "batch")
        np.testing.assert_allclose(b.covariances[:, i, i], bi.covariances[:, 0, 0],
                                   rtol=1e-10)
        close_in_units(s.means[:, i], si.means[:, 0], sd, "smoother")
