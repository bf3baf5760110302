"""Controller step time of `cf --model deep` (and linear for reference), from record["timing"].

    python benchmarks/deep_step_timing.py [--scenario abrupt] [--steps 900] [--seeds 0,1]

Prints median and p99 (microseconds) of total, filter, adaptation, QP build and QP solve per
controller and model family, with the machine it ran on. The plant step is not timed.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from cfdash.core.registry import get_scenario, make_loop

KEYS = ("total_us", "filter_us", "adapt_us", "qp_build_us", "qp_solve_us")
# wall-clock figures inflate on a shared machine; the thread CPU time of the whole loop.step (plant
# included, a few microseconds) is printed too as the load-robust figure
CPU = "cpu_us"


def measure(scenario: str, controller: str, model: str, steps: int, seeds: list[int]) -> dict[str, np.ndarray]:
    sc = get_scenario(scenario).with_steps(steps)
    out: dict[str, list[float]] = {k: [] for k in (*KEYS, CPU)}
    for seed in seeds:
        loop = make_loop(sc, controller, model, seed, plan_in_record=False)
        for _ in range(steps):
            c0 = time.thread_time()
            rec = loop.step()
            out[CPU].append((time.thread_time() - c0) * 1e6)
            for k in KEYS:
                out[k].append(getattr(rec.timing, k))
    return {k: np.array(v) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="abrupt")
    ap.add_argument("--steps", type=int, default=900)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--controllers", default="cf,fixed")
    ap.add_argument("--models", default="deep,linear")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cpus, "
          f"python {platform.python_version()}, numpy {np.__version__}, load average {os.getloadavg()[0]:.1f}")
    print(f"scenario {a.scenario}, {a.steps} steps x seeds {seeds}; microseconds per controller step")
    print(f"{'controller':<10} {'model':<7} " + " ".join(f"{k[:-3] + ' med/p99':>20}" for k in (*KEYS, CPU)))
    for c in a.controllers.split(","):
        for m in a.models.split(","):
            r = measure(a.scenario, c, m, a.steps, seeds)
            cells = " ".join(f"{np.median(r[k]):>10.0f}/{np.percentile(r[k], 99):<9.0f}" for k in (*KEYS, CPU))
            print(f"{c:<10} {m:<7} {cells}")


if __name__ == "__main__":
    main()
