"""Section 7: the steady-state gain by LMIs, and a robust gain for kv in [0.08, 0.12]."""

import numpy as np

import xhat

model = xhat.tank()
design = xhat.lmi_gain(model)
print(f"LMI gain {design.L[0, 0]:.10f}, Riccati gain {xhat.steady_state(model).L[0, 0]:.10f}")

vertices = [xhat.tank(kv=0.08), xhat.tank(kv=0.12)]
robust = xhat.robust_gain(vertices, radius=0.9)
for m in vertices:
    pole = np.abs(np.linalg.eigvals(m.A - robust.L @ m.C)).max()
    print(f"vertex kv = {m.C[0, 0]:.2f}: pole {pole:.3f} <= 0.9, error variance <= "
          f"{robust.P[0, 0]:.4f}")
