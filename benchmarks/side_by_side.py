"""Side-by-side step timing in ONE process, against the independent numpy + OSQP nominal MPC anchor
(`../shared/bench/anchor_mpc.py`, or --anchor-dir), episodes interleaved so machine noise hits both alike.

The shared script `../shared/bench/side_by_side.py` reads records as dicts (`r["timing"]["total_us"]`);
since the core's records became typed msgspec structs (`StepRecord`) it stops with
`TypeError: 'StepRecord' object is not subscriptable`. This is the same measurement with attribute
access, plus the whole-run wall per step against that run's own controller time (target <= 1.15).

usage: OMP_NUM_THREADS=1 python benchmarks/side_by_side.py [--rounds 3] [--scenario abrupt] [--deep]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from service_common import machine  # noqa: E402

SCN = {"abrupt": 1, "obs-drift": 2, "gradual": 3}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scenario", default="abrupt")
    ap.add_argument("--deep", action="store_true")
    ap.add_argument("--anchor-dir", default=os.path.join(HERE, "..", "..", "shared", "bench"))
    a = ap.parse_args()
    sys.path.insert(0, os.path.abspath(a.anchor_dir))
    import anchor_mpc as anchor

    import cfdash

    def anchor_ep(kind, seed):
        return anchor.run_episode(kind, SCN[a.scenario], seed)["step_ns"][20:] / 1e3

    def cf_ep(ctrl, model, seed):
        recs = cfdash.simulate(a.scenario, controller=ctrl, model=model, seed=seed).records
        return np.array([r.timing.total_us for r in recs][20:])

    def cf_wall(ctrl, model, seed):
        """(wall per step of a whole simulate() call, that run's mean controller time per step)."""
        t0 = time.perf_counter()
        recs = cfdash.simulate(a.scenario, controller=ctrl, model=model, seed=seed).records
        wall = (time.perf_counter() - t0) / len(recs) * 1e6
        return wall, float(np.mean([r.timing.total_us for r in recs]))

    rows: dict[str, list[np.ndarray]] = {k: [] for k in ["anchor nominal", "anchor adapt_A", "cfdash nominal",
                                                         "cfdash cf", "cfdash cf loop.step wall"]}
    if a.deep:
        rows["cfdash cf deep"] = []
    walls: list[tuple[float, float]] = []
    for _ in range(a.rounds):
        for seed in range(2):
            rows["anchor nominal"].append(anchor_ep("nominal", seed))
            rows["anchor adapt_A"].append(anchor_ep("adapt_A", seed))
            rows["cfdash nominal"].append(cf_ep("nominal", "linear", seed))
            rows["cfdash cf"].append(cf_ep("cf", "linear", seed))
            w = cf_wall("cf", "linear", seed)
            walls.append(w)
            rows["cfdash cf loop.step wall"].append(np.array([w[0]]))
            if a.deep:
                rows["cfdash cf deep"].append(cf_ep("cf", "deep", seed))
    base = np.median(np.concatenate(rows["anchor nominal"]))
    print(machine() + f", load average {os.getloadavg()[0]:.1f}")
    print(f"scenario {a.scenario}; {a.rounds} rounds x 2 seeds, interleaved; us per controller step")
    print(f"{'who':<26} {'median':>8} {'p99':>8} {'p99/med':>8} {'x anchor nominal':>17}")
    for k, v in rows.items():
        x = np.concatenate(v)
        med = np.median(x)
        p99 = np.percentile(x, 99)
        print(f"{k:<26} {med:8.1f} {p99:8.1f} {p99 / med:8.2f} {med / base:17.2f}")
    ratio = np.median([w / c for w, c in walls])
    print(f"cf whole run: wall per step / its mean controller time = {ratio:.2f} (median over runs)")


if __name__ == "__main__":
    main()
