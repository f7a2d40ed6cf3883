"""Section 3: full-information estimation, exact and with constraints, and the cvxpy route."""

import cvxpy as cp
import numpy as np

import xhat

model = xhat.tank()
data = xhat.simulate(model, np.ones(100), 10.0, seed=5)

b = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2)
k = xhat.kalman_filter(model, data.y, data.u, x0=10.0, P0=0.2)
print(f"last state {b.means[-1, 0]:.10f} = Kalman prediction {k.predicted_means[-1, 0]:.10f}")

capped = xhat.batch_estimate(model, data.y, data.u, x0=10.0, P0=0.2,
                             constraints=xhat.Constraints(x_max=19.5))
print(f"with x <= 19.5: max {capped.means.max():.4f}, cost {capped.cost:.3f} vs {b.cost:.3f}")

problem, X = xhat.batch_problem(model, data.y, data.u, x0=10.0, P0=0.2)  # the YALMIP route
cp.Problem(problem.objective, [X <= 19.5]).solve(solver="CLARABEL")
print(f"cvxpy agrees to {np.max(np.abs(X.value - capped.means)):.1e}")
