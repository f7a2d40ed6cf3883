"""Beyond the lab: is the filter consistent? NEES, NIS and whiteness over 200 runs at once."""

import numpy as np

import xhat
from xhat import diagnostics

model = xhat.tank()
rng = np.random.default_rng(0)
runs = [xhat.simulate(model, np.ones(100), 10.0 + np.sqrt(0.2) * rng.standard_normal(), seed=rng)
        for _ in range(200)]
x = np.stack([r.x for r in runs])
y = np.stack([r.y for r in runs])                           # (200, 100, 1): a batch
r = xhat.kalman_filter(model, y, np.ones(100), x0=10.0, P0=0.2)  # one compiled call
for test in (diagnostics.nees(x - r.predicted_means, r.predicted_covariances, axis=(0, 1),
                              method="replicates"),
             diagnostics.nis(r.innovations, r.innovation_covariances, axis=(0, 1)),
             diagnostics.whiteness(r.innovations, r.innovation_covariances)):
    print(f"{test.name:10s} passed: {test.passed}")
