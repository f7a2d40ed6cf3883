"""Sections 1-2: the tank from physical parameters, simulated data, the lab's MATLAB file."""

import tempfile
from pathlib import Path

import numpy as np
import scipy.io

import xhat
from xhat.io import read_record

model = xhat.tank(kv=0.1, kb=2.0, T=1.0, Q=0.1, R=0.1)  # exact zero-order-hold discretization
print(f"a = {model.A[0, 0]:.12f}, b = {model.B[0, 0]:.12f}, c = {model.C[0, 0]}")

data = xhat.simulate(model, np.ones(100), 10.0, seed=5)
print(f"volume rises from {data.x[0, 0]:.1f} to {data.x[-1, 0]:.2f} (equilibrium 20)")

# the lab stores data = [u x y] in a MATLAB file; xhat reads it back
path = Path(tempfile.mkdtemp()) / "data.mat"
scipy.io.savemat(path, {"data": np.hstack([data.u, data.x[:-1], data.y])})
record = read_record(path)
print("read", record.y.shape[0], "samples of u, x, y from", path.name)
