"""Sections 4-6: the time-varying filter with bounds, the steady state, MATLAB's kalman."""

import numpy as np

import xhat

model = xhat.tank()
data = xhat.simulate(model, np.ones(100), 10.0, seed=5)

r = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
for k in range(5):
    print(f"L[{k}] = {r.gains[k, 0, 0]:.4f}   P[{k}] = {r.predicted_covariances[k, 0, 0]:.4f}")
lower, upper = r.interval(0.95)
inside = np.mean((data.x >= lower) & (data.x <= upper))
print(f"95 % bounds hold the true volume {100 * inside:.0f} % of the time")

ss = xhat.steady_state(model)
print(f"steady state: L = {ss.L[0, 0]:.4f}, P = {ss.P[0, 0]:.4f}, pole {ss.poles[0].real:.3f}")

est = xhat.kalman(model, "delayed")
out = est.simulate(data.u, data.y, 10.0)  # lsim(KEST, [u y], x1)
print("KEST: A =", est.A.round(3).tolist(), " B =", est.B.round(4).tolist())
print("last estimate", out[-1, 1].round(4))
