"""Sweep throughput (runs/s) of `cfdash sweep`'s executor for 1 and 2 workers.

    python benchmarks/sweep_throughput.py [--runs 8] [--repeats 3] [--steps 900] [--workers 1,2] [--backend local]

Each repeat sweeps `runs` closed loops (abrupt scenario, cf and nominal alternately, linear model,
distinct seeds) through `cfdash.experiments.sweep.run_jobs` and times the whole sweep (pool start
included). Prints, per worker count, the median and p99 over repeats of runs/s, and the median and p99
of the single-run wall time. Timings on a shared machine vary; the machine's load is printed with them.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from cfdash.core.registry import get_scenario
from cfdash.experiments.sweep import run_jobs, run_one, warm_models


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=900)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--backend", default="local", choices=["local", "ray"])
    a = ap.parse_args()
    sc = get_scenario("abrupt")
    warm_models([sc], ["linear"])
    jobs = [(sc, ("cf", "nominal")[i % 2], "linear", i, a.steps) for i in range(a.runs)]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f} at start; backend {a.backend}")
    print(f"{a.runs} runs of {a.steps} steps (abrupt, cf/nominal), {a.repeats} repeats")
    for w in (int(x) for x in a.workers.split(",")):
        rates, per_run = [], []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            rows = run_jobs(run_one, jobs, workers=w, progress=False, backend=a.backend)
            rates.append(len(jobs) / (time.perf_counter() - t0))
            per_run += [r["wall_s"] for r in rows]
            assert all(r["error"] is None for r in rows), [r["error"] for r in rows if r["error"]]
        print(f"workers {w}: throughput median {np.median(rates):.2f} runs/s, p99 {np.percentile(rates, 99):.2f} "
              f"runs/s; single run median {np.median(per_run):.2f} s, p99 {np.percentile(per_run, 99):.2f} s")
    print(f"load average {os.getloadavg()[0]:.1f} at end")


if __name__ == "__main__":
    main()
