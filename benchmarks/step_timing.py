"""Controller step timing: median and p99 per controller, with the breakdown
(filter, adaptation, QP build, QP solve), plant excluded.

usage: python benchmarks/step_timing.py [--scenario abrupt] [--seeds 3] [--model linear] [--controllers ...]
Prints one row per controller. The figures come from the `timing` block of each step record
(time.perf_counter inside Controller.step); run on an otherwise idle machine for stable numbers. The last
column is the thread CPU time of the whole loop.step (plant and record included): it does not count
the time the thread waited for a core, so it is the load-robust figure on a shared machine.
The ratio to an independent nominal MPC of the same plant, measured in the same process, is
`benchmarks/side_by_side.py` (beside this file); the structural bank's refit, the cf tail, alone and against a
base tree: `benchmarks/bank_fit_ab.py`.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from cfdash.core import get_scenario
from cfdash.core.registry import make_loop

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from service_common import machine

KEYS = ["filter_us", "adapt_us", "qp_build_us", "qp_solve_us", "total_us"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="abrupt")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--model", default="linear")
    ap.add_argument("--controllers", default="cf,cf-no-ratelimit,cf-no-tightening,fixed,robust,nominal,oracle")
    a = ap.parse_args()
    print(machine() + f", load average {os.getloadavg()[0]:.1f}")
    print(f"scenario {a.scenario}, model {a.model}, {a.seeds} seeds x 900 steps; microseconds per controller step")
    print(f"{'controller':<18} {'median':>8} {'p99':>8}   " + "  ".join(f"{k[:-3] + ' med/p99':>18}" for k in KEYS[:-1])
          + f"  {'loop.step cpu med/p99':>21}")
    for c in a.controllers.split(","):
        tm: dict[str, list[float]] = {k: [] for k in (*KEYS, "cpu_us")}
        for s in range(a.seeds):
            loop = make_loop(get_scenario(a.scenario), c, a.model, s)
            for _ in range(loop.scenario.steps):
                c0 = time.thread_time()
                r = loop.step()
                tm["cpu_us"].append((time.thread_time() - c0) * 1e6)
                for k in KEYS:
                    tm[k].append(getattr(r.timing, k))
        arr = {k: np.array(v[20:]) for k, v in tm.items()}  # skip warm-up
        parts = "  ".join(f"{np.median(arr[k]):>8.1f}/{np.percentile(arr[k], 99):<9.1f}" for k in KEYS[:-1])
        cpu = arr["cpu_us"]
        print(f"{c:<18} {np.median(arr['total_us']):>8.1f} {np.percentile(arr['total_us'], 99):>8.1f}   {parts}"
              f"  {np.median(cpu):>10.1f}/{np.percentile(cpu, 99):<10.1f}")


if __name__ == "__main__":
    main()
