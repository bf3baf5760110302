"""Cost of serving a run (telemetry JSONL + Rerun recording + one subscriber) over the bare loop step.

    python benchmarks/service_overhead.py [--steps 3000] [--repeats 3] [--controller cf]

Bare: `ClosedLoop.step()` with no sink, timed step by step (plant included, like a served step).
Served: the same scenario, seed and steps through `RunManager` at full speed (`rate_hz: null`);
per-step time = the interval between consecutive `step` events seen by a subscriber. Also the
process CPU time per step (all threads, Rerun's writer included), which other load on the machine
does not inflate the way it inflates wall time. Each repeat
runs both, alternating, so drifts of this noisy machine hit both. Target: <= 15 % overhead.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time

import numpy as np
from service_common import machine, stats

from cfdash.core.registry import get_scenario, make_loop
from server.manager import RunManager


def bare(scenario: str, controller: str, steps: int, seed: int, plan: bool) -> tuple[np.ndarray, float]:
    sc = get_scenario(scenario).with_steps(steps)
    loop = make_loop(sc, controller, "linear", seed, plan_in_record=plan)
    dt = np.empty(steps)
    c0 = time.process_time()
    for i in range(steps):
        t0 = time.perf_counter()
        loop.step()
        dt[i] = time.perf_counter() - t0
    return dt * 1e6, (time.process_time() - c0) / steps * 1e6


def served(scenario: str, controller: str, steps: int, seed: int, record: bool) -> tuple[np.ndarray, float]:
    """Per-step wall intervals (us) and the process CPU time per step (us, all threads, Rerun's too)."""
    with tempfile.TemporaryDirectory() as d:
        m = RunManager(d, record=record)
        stamps: list[float] = []
        done = threading.Event()

        cpu: list[float] = []

        def on(ev: str, data: dict) -> None:
            if ev == "step":
                stamps.append(time.perf_counter())
                if data.record.t in (10, steps - 1):
                    cpu.append(time.process_time())
            elif ev == "state" and data["state"] in ("finished", "failed", "stopped"):
                done.set()

        rid = m.create({"scenario": scenario, "controller": controller, "seed": seed, "steps": steps,
                        "rate_hz": None})[0]
        m.subscribe(rid, on)
        done.wait(600)
        assert m.get(rid)["state"] == "finished", m.get(rid)
        m.shutdown()
    return np.diff(np.asarray(stamps)) * 1e6, (cpu[1] - cpu[0]) / (steps - 11) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="abrupt")
    ap.add_argument("--controller", default="cf")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    print(machine())
    print(f"scenario {a.scenario}, controller {a.controller}, {a.steps} steps x {a.repeats} repeats")
    b, bp, s, sn = [], [], [], []
    cpu: dict[str, list[float]] = {"b": [], "bp": [], "s": [], "sn": []}
    for r in range(a.repeats):
        for key, out, fn, flag in (("b", b, bare, False), ("bp", bp, bare, True),
                                   ("s", s, served, True), ("sn", sn, served, False)):
            dt, c = fn(a.scenario, a.controller, a.steps, r, flag)
            out.append(dt)
            cpu[key].append(c)
    b, bp, s, sn = (np.concatenate(x) for x in (b, bp, s, sn))
    print(f"bare loop step (no plan in record)      : {stats(b)}")
    print(f"bare loop step (plan in record)         : {stats(bp)}")
    print(f"served, telemetry only                  : {stats(sn)}")
    print(f"served, telemetry + Rerun recording     : {stats(s)}")
    for name, base in (("no-plan bare", b), ("plan bare", bp)):
        print(f"wall overhead vs {name:<12}: median {np.median(s) / np.median(base) - 1:+.1%}, "
              f"mean {np.mean(s) / np.mean(base) - 1:+.1%}  (target <= +15%)")
    med = {k: float(np.median(v)) for k, v in cpu.items()}
    print(f"process CPU per step (median of repeats; all threads): bare {med['b']:.0f} us, bare+plan "
          f"{med['bp']:.0f} us, served telemetry {med['sn']:.0f} us, served telemetry+recording {med['s']:.0f} us")
    print(f"CPU overhead of serving (telemetry + recording): vs no-plan bare {med['s'] / med['b'] - 1:+.1%}, "
          f"vs plan bare {med['s'] / med['bp'] - 1:+.1%}  (target <= +15%; CPU time is robust to other load)")


if __name__ == "__main__":
    main()
