"""Memory of a long served run: does RSS stay flat over 10^5 steps?

    python benchmarks/service_memory.py [--steps 100000] [--no-bare]

Runs `--steps` steps of abrupt/cf through `RunManager` at full speed with telemetry and recording,
sampling the process RSS every 10 % of the run, then (unless --no-bare) the same number of steps of
a bare `ClosedLoop` with no sink, to separate what the core itself keeps per step (its metrics
accumulator) from what the service keeps. Also times a telemetry page read from the file.
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import threading
import time

from service_common import machine, rss_mb

from cfdash.core.registry import get_scenario, make_loop
from server.manager import RunManager


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--no-bare", action="store_true")
    a = ap.parse_args()
    print(machine())
    every = max(1, a.steps // 10)
    with tempfile.TemporaryDirectory() as d:
        m = RunManager(d)
        samples: list[tuple[int, float]] = []
        done = threading.Event()

        def on(ev: str, data: dict) -> None:
            if ev == "step" and data.record.t % every == 0:
                samples.append((data.record.t, rss_mb()))
            elif ev == "state" and data["state"] in ("finished", "failed", "stopped"):
                done.set()

        gc.collect()
        r0 = rss_mb()
        t0 = time.perf_counter()
        rid = m.create({"scenario": "abrupt", "controller": "cf", "steps": a.steps, "rate_hz": None})[0]
        m.subscribe(rid, on)
        done.wait(3600)
        wall = time.perf_counter() - t0
        info = m.get(rid)
        print(f"served {info['t']} steps in {wall:.1f} s ({wall / max(info['t'], 1) * 1e6:.0f} us/step), "
              f"state {info['state']}")
        print("RSS (MB) at step: " + ", ".join(f"{t}: {r:.1f}" for t, r in samples))
        base = next((r for t, r in samples if t >= every), samples[0][1])
        print(f"RSS before {r0:.1f} MB; growth from step {every} to the end: {samples[-1][1] - base:+.1f} MB")
        t1 = time.perf_counter()
        page = m.telemetry_json(rid, a.steps // 2, 1000)
        print(f"telemetry page of {len(page)} records from the middle of the file: "
              f"{(time.perf_counter() - t1) * 1e3:.1f} ms")
        m.shutdown()
    if not a.no_bare:
        gc.collect()
        loop = make_loop(get_scenario("abrupt").with_steps(a.steps), "cf", plan_in_record=False)
        bs = []
        for i in range(a.steps):
            loop.step()
            if i % every == 0:
                bs.append((i, rss_mb()))
        print("bare ClosedLoop RSS (MB) at step: " + ", ".join(f"{t}: {r:.1f}" for t, r in bs))
        print(f"bare loop growth from step {every} to the end: {bs[-1][1] - bs[1][1]:+.1f} MB "
              "(the core's per-step metrics history)")


if __name__ == "__main__":
    main()
