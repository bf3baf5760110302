"""Sweep throughput (runs/s) and per-run overhead of the job runner: local pool vs a local Ray, same CPUs.

    python benchmarks/sweep_throughput.py [--runs 16] [--repeats 3] [--steps 900] [--workers 2]
                                          [--backends local,ray]

Each repeat sweeps `runs` closed loops (abrupt scenario, cf and nominal alternately, linear model,
distinct seeds) through `cfdash.experiments.jobs.run_jobs`, the backends interleaved repeat by repeat
(so a change in the machine's load hits both). The local pool is started by each call (fork), as
`cfdash sweep` does; Ray is started once with `--workers` CPUs before the timed repeats (its start and
a first, cold repeat, where each Ray worker imports cfdash, are printed apart), as for a sweep sent
to a running cluster. Per repeat:

- throughput = runs / wall time of the whole call;
- per-run overhead = wall x workers / runs - c, where c is the mean closed-loop time measured inside
  the workers over both backends in that repeat (one baseline for both, so a backend whose fresh
  workers run slower is charged for it): what one run costs beyond its closed loop (pool or worker
  start, dispatch, pickling, result transfer, the idle tail of the last runs).

Prints medians over repeats. Timings on a shared machine vary; its load average is printed with them.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from cfdash.core.registry import get_scenario
from cfdash.experiments.jobs import Job, run_jobs
from cfdash.experiments.sweep import TASK


def one(jobs: list[Job], backend: str, workers: int) -> tuple[float, float]:
    """(wall x workers / runs, mean run time inside the workers), seconds, of one call."""
    t0 = time.perf_counter()
    rs = list(run_jobs(jobs, backend=backend, workers=workers, progress=False, retries=0))
    wall = time.perf_counter() - t0
    assert all(r.ok for r in rs), [r.error for r in rs if not r.ok]
    return wall * workers / len(rs), float(np.mean([r.value["wall_s"] for r in rs]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=900)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--backends", default="local,ray")
    a = ap.parse_args()
    backends = [b.strip() for b in a.backends.split(",") if b.strip()]
    sc = get_scenario("abrupt")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f} at start")
    print(f"{a.runs} runs of {a.steps} steps (abrupt, cf/nominal, linear), {a.workers} workers, {a.repeats} repeats")
    if "ray" in backends:
        import ray

        t0 = time.perf_counter()
        ray.init(num_cpus=a.workers, include_dashboard=False, log_to_driver=True)
        t1 = time.perf_counter()
        cold = [Job(TASK, sc, "nominal", "linear", 10_000 + i, a.steps) for i in range(a.workers * 2)]
        per, inside = one(cold, "ray", a.workers)
        print(f"ray: start {t1 - t0:.1f} s; cold first call ({len(cold)} runs, each worker imports cfdash): "
              f"{a.workers / per:.2f} runs/s, overhead {(per - inside) * 1e3:.0f} ms/run")
    rates: dict[str, list[float]] = {b: [] for b in backends}
    overs: dict[str, list[float]] = {b: [] for b in backends}
    for rep in range(a.repeats):
        jobs = [Job(TASK, sc, ("cf", "nominal")[i % 2], "linear", rep * 1000 + i, a.steps) for i in range(a.runs)]
        got = {b: one(jobs, b, a.workers) for b in backends}
        c = float(np.mean([inside for _, inside in got.values()]))
        for b, (per, _) in got.items():
            rates[b].append(a.workers / per)
            overs[b].append((per - c) * 1e3)
    for b in backends:
        r = np.array(rates[b])
        print(f"{b:5s}: throughput median {np.median(r):.2f} runs/s (min {r.min():.2f}, max {r.max():.2f}); "
              f"per-run overhead median {np.median(overs[b]):.0f} ms")
    if {"local", "ray"} <= set(backends):
        lr, rr = np.median(rates["local"]), np.median(rates["ray"])
        lo, ro = np.median(overs["local"]), np.median(overs["ray"])
        print(f"ray vs local: throughput {100 * (rr / lr - 1):+.1f} %, per-run overhead {ro - lo:+.0f} ms "
              f"({100 * (ro - lo) / max(abs(lo), 1e-9):+.0f} % of local's)")
    print(f"load average {os.getloadavg()[0]:.1f} at end")


if __name__ == "__main__":
    main()
