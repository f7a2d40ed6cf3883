"""The lab student: MATLAB code and its data.mat, done with xhat in MATLAB's own words.

    load data.mat; sys = ss(a, b, c, 0, 1);
    [kest, L, P] = kalman(sys, Q, R, 0, 'current'); out = lsim(kest, [u y], x1);
"""

import tempfile
from pathlib import Path

import numpy as np
import scipy.io

import xhat
from xhat.io import read_record

# a data.mat as the lab stores it, data = [u x y]
truth = xhat.simulate(xhat.tank(), np.ones(100), 10.0, seed=5)
path = Path(tempfile.mkdtemp()) / "data.mat"
scipy.io.savemat(path, {"data": np.hstack([truth.u, truth.x[:-1], truth.y])})

rec = read_record(path)
sys = xhat.LinearModel(0.904837418036, 1.903251639281, 0.1, Q=0.1, R=0.1)
kest = xhat.kalman(sys, "current")  # MATLAB's word; the library calls it "filtered"
out = kest.simulate(rec.u, rec.y, 10.0)  # lsim(kest, [u y], x1): [y(k|k), x(k|k)]
print(f"kest: A = {kest.A[0, 0]:.4f}, form = {kest.form!r}, L = {kest.L[0, 0]:.4f}, "
      f"P = {kest.P[0, 0]:.4f}")

r = xhat.kalman_filter(sys, rec.y, rec.u, x0=10.0, P0=0.2)
lb, ub = r.interval(0.95, which="current")  # x(k|k) -+ 1.96 sd, as which="filtered"
inside = np.mean((rec.x >= lb) & (rec.x <= ub))
print(f"x(k|k) at the last sample {out[-1, 1]:.4f} (lsim) and {r.filtered_means[-1, 0]:.4f} "
      f"(time-varying filter); 95 % bounds hold the volume {100 * inside:.0f} % of the time")
