"""The controls engineer: a python-control plant with a noise input, and KEST back as a system.

MATLAB's ``kalman(ss(a, [b 1], c, [0 0], -1), Qn, Rn)``: the second input is the process noise.
"""

import control
import numpy as np

import xhat

plant = control.ss(0.904837418036, [[1.903251639281, 1.0]], 0.1, [[0.0, 0.0]], 1.0,
                   inputs=["valve", "w"], outputs=["q_out"])
model = xhat.LinearModel.from_control(plant, Q=0.1, R=0.1, noise_inputs=[1])  # G = 1, H = 0
print(f"B = {model.B[0, 0]:.4f}, state noise G Q G' = {model.Q[0, 0]:.4f}")

# python-control's own steady-state gain for the same noise input agrees
L, P, _ = control.dlqe(plant.A, plant.B[:, 1:], plant.C, 0.1, 0.1)
ss = xhat.steady_state(model)
print(f"L = {ss.L[0, 0]:.6f} (control.dlqe {L[0, 0]:.6f}), "
      f"P = {ss.P[0, 0]:.6f} (dlqe {P[0, 0]:.6f})")

kest = xhat.kalman(model, "filtered").to_control(T=plant.dt)  # inputs [u; y], outputs [y; x]
data = xhat.simulate(model, np.ones(50), 10.0, seed=1)
resp = control.forced_response(kest, np.arange(50), np.hstack([data.u, data.y]).T, 10.0)
print(f"KEST as a StateSpace, dt = {kest.dt}: x(k|k) at the last sample "
      f"{resp.outputs[1, -1]:.4f}, true volume {data.x[-2, 0]:.4f}")
