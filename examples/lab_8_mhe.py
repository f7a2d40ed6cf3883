"""Section 8: moving horizon estimation in real time, and what constraints buy."""

import numpy as np

import xhat
from xhat.lab import drain_scenario

model, x, y, u = drain_scenario()  # the tank draining to empty, measured very noisily
kf = xhat.kalman_filter(model, y, u, x0=2.0, P0=1.0)
mhe = xhat.MovingHorizonEstimator(model, 10, x0=2.0, P0=1.0,
                                  constraints=xhat.Constraints(x_min=0.0))
estimates = [mhe.update(y_k, u_k) for y_k, u_k in zip(y, u, strict=True)]  # one sample at a time
est = np.vstack([[2.0], estimates])
print(f"Kalman: lowest volume estimate {kf.predicted_means.min():.3f}, "
      f"rmse {np.sqrt(np.mean((kf.predicted_means[:, 0] - x) ** 2)):.4f}")
print(f"MHE:    lowest volume estimate {est.min():.3f}, "
      f"rmse {np.sqrt(np.mean((est[:, 0] - x) ** 2)):.4f}")
