"""Calibration of the one-step predictive density on held-out nominal data, deep vs linear.

    python benchmarks/deep_calibration.py [--steps 2000] [--seeds 0,1,2]

Two kinds of held-out data from the default plant (never used in training):
  exciting   open-loop multi-level input (training distribution, fresh seeds 7000+)
  closed     the `nominal` scenario under the `nominal` linear controller (the operating regime)
For each, the EKF runs along the data and the one-step predictive N(o_mean, o_cov) of y[t+1] is
scored: coverage of the 95 % interval per output component (target 0.90-0.99) and of the joint 95 %
ellipse, one-step RMSE, mean NLL, and the RMSE of the filtered physical estimate.
"""

from __future__ import annotations

import argparse

import numpy as np

from cfdash.core.models.linear import pretrained_linear
from cfdash.core.registry import get_scenario, make_loop
from cfdash.training.cache import pretrained_deep
from cfdash.training.calibration import one_step_calibration
from cfdash.training.svi import simulate_exciting


def closed_loop_data(seed: int, steps: int):
    sc = get_scenario("nominal").with_steps(steps + 1)
    loop = make_loop(sc, "nominal", "linear", seed, plan_in_record=False)
    xs, ys, us = [], [], []
    for _ in range(steps + 1):
        r = loop.step()
        xs.append(r.x)
        ys.append(r.y)
        us.append(r.u)
    return np.array(xs), np.array(ys), np.array(us[:-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--seeds", default="0,1,2")
    a = ap.parse_args()
    sc = get_scenario("nominal")
    models = {"deep": pretrained_deep(sc), "linear": pretrained_linear(sc)}
    print(f"held-out one-step predictive, {a.steps} steps x seeds {a.seeds}")
    print(f"{'data':<9} {'model':<7} {'cov95':>6} {'joint95':>8} {'rmse':>8} {'nll':>8} {'x_rmse':>8}")
    for kind in ("exciting", "closed"):
        for name, m in models.items():
            rows = []
            for s in (int(v) for v in a.seeds.split(",")):
                if kind == "exciting":
                    d = simulate_exciting(sc, a.steps, 7000 + s, 0.9)
                    x, y, u = d.x, d.y, d.u
                else:
                    x, y, u = closed_loop_data(s, a.steps)
                rows.append(one_step_calibration(m.clone(), x, y, u))
            mean = {k: float(np.mean([r[k] for r in rows])) for k in ("coverage_95", "coverage_95_joint", "rmse",
                                                                       "nll", "x_rmse")}
            print(f"{kind:<9} {name:<7} {mean['coverage_95']:>6.3f} {mean['coverage_95_joint']:>8.3f} "
                  f"{mean['rmse']:>8.4f} {mean['nll']:>8.3f} {mean['x_rmse']:>8.4f}")


if __name__ == "__main__":
    main()
