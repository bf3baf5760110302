"""cfdash quick start: one closed loop from Python, its table, a metric recomputed, a file and a figure.

    python examples/quickstart.py [OUT_DIR]       (default: the current folder)
"""

import sys
from pathlib import Path

import numpy as np

import cfdash
from cfdash.experiments.plot import plot_table

out = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
out.mkdir(parents=True, exist_ok=True)

# 1. The paper's abrupt shift (A1 -> A2 at t = 300), the full method, the linear latent model, seed 0.
run = cfdash.simulate("abrupt", controller="cf", model="linear", seed=0)
print(f"{run.steps} steps, rmse_x1_post = {run.metrics['rmse_x1_post']:.4f}, "
      f"violations = {run.metrics['violations']}, recovery = {run.metrics['recovery_steps']} steps")

# 2. One row per step, flat columns (docs/tables.md); pandas is optional: to_arrow() needs none.
table = run.to_arrow()
t, x1, r = (table.column(c).to_numpy() for c in ("t", "x1", "r"))
post = t >= 300 + 100
print(f"recomputed rmse_x1_post = {np.sqrt(np.mean((x1[post] - r[post]) ** 2)):.4f}")

# 3. The hypothesis the controller settled on after the shift, and when.
hyp = table.column("hypothesis").to_pylist()
first = next(i for i, h in enumerate(hyp) if h not in (None, "none"))
print(f"hypothesis {hyp[first]!r} from step {first} (the shift was at 300)")

# 4. A scenario file and a baseline on the same seed.
here = Path(__file__).resolve().parent
drift = cfdash.simulate(here / "scenarios" / "sensor-drift.json", controller="nominal", seed=0, steps=500)
print(f"sensor-drift, nominal: rmse_x1_post = {drift.metrics['rmse_x1_post']:.4f}")

# 5. Files: the table as Parquet, and a figure.
run.to_parquet(out / "abrupt-cf.parquet")
plot_table(table, str(out / "abrupt-cf.png"), title="abrupt, cf, seed 0")
print(f"wrote {out / 'abrupt-cf.parquet'} and {out / 'abrupt-cf.png'}")
