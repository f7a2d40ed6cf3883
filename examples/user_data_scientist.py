"""The data scientist: a DataFrame of sensor readings on a DatetimeIndex with dropped rows."""

import numpy as np
import pandas as pd

import xhat

model = xhat.tank(T=10.0)  # one sample every 10 s
data = xhat.simulate(model, np.ones(100), 10.0, seed=5)
t = pd.date_range("2024-05-01 08:00", periods=100, freq="10s", name="time")
sensors = pd.DataFrame({"flow": data.y[:, 0], "valve": data.u[:, 0]}, index=t).drop(t[[3, 50]])
print(f"{len(sensors)} rows logged of {len(t)}")

grid = xhat.on_grid(sensors, "10s", hold="valve")  # a dropped row is a missing sample
fit = xhat.kalman_filter(model, grid["flow"], grid["valve"], x0=10.0, P0=0.2)
frame = fit.to_pandas(which="filtered", index=grid, names=["volume"], level=0.95)
print(frame.iloc[[2, 3, 4]].round(3).to_string())
volume = data.x[:-1, 0]
inside = np.mean((frame["volume_lower"] <= volume) & (volume <= frame["volume_upper"]))
print(f"95 % bounds hold the true volume {100 * inside:.0f} % of the time")

# A fleet: one column per tank, and an input logger that misses every value at :30.
units = pd.DataFrame({f"tank{i}": xhat.simulate(model, data.u, 10.0, seed=i).y[:, 0]
                      for i in range(3)}, index=t)
valve = pd.Series(data.u[:, 0], index=t).mask(t.second == 30)
fleet = xhat.kalman_filter(model, units, valve, x0=10.0, P0=0.2, series="columns",
                           inputs="hold")  # the columns are the series; hold the valve
table = fleet.to_pandas(level=0.95)  # rows (series, time), indexed like the data
print(table.loc["tank2"].tail(2).round(3).to_string())
