"""In-process A/B of two cfdash trees: a base tree (imported as `cfdash_base`) against this one (`cfdash`),
episodes interleaved (the order alternating) so a shared machine's load hits both alike.

    OMP_NUM_THREADS=1 python benchmarks/speed_ab.py /path/to/base/worktree [--rounds 4]
        [--cases cf/linear,nominal/linear,cf/deep] [--mode sim|run]

mode sim: `cfdash.simulate` (records kept, what `side_by_side.py` times); run: `run_closed_loop` (the sweep's
task, no records). Per case: the controller step median and p99 from the records' timing (sim), the whole
run's wall per step, wall / mean controller time, and the thread CPU time per step of the whole run (it does
not count time spent waiting for a core: the load-robust figure). Ratios are new / base.
(Both trees must use relative imports inside the package, as cfdash does.)
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("base", help="root of the base worktree (holding cfdash/)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--cases", default="cf/linear,nominal/linear,cf/deep")
    ap.add_argument("--mode", choices=("sim", "run"), default="sim")
    ap.add_argument("--scenario", default="abrupt")
    a = ap.parse_args()
    link_dir = tempfile.mkdtemp(prefix="cfdash_ab_")
    os.symlink(os.path.join(os.path.abspath(a.base), "cfdash"), os.path.join(link_dir, "cfdash_base"))
    sys.path.insert(0, link_dir)
    import cfdash_base.api as base_api  # type: ignore[import-not-found]
    import cfdash_base.core.registry as base_reg  # type: ignore[import-not-found]

    import cfdash.api as new_api
    import cfdash.core.registry as new_reg

    trees = {"base": (base_api, base_reg), "new": (new_api, new_reg)}
    cases = [tuple(c.split("/")) for c in a.cases.split(",")]

    def episode(tree: str, ctrl: str, model: str, seed: int) -> tuple[float, float, np.ndarray]:
        api, reg = trees[tree]
        c0, t0 = time.thread_time(), time.perf_counter()
        if a.mode == "sim":
            recs = api.simulate(a.scenario, controller=ctrl, model=model, seed=seed).records
            n, tt = len(recs), np.array([r.timing.total_us for r in recs])
        else:
            res = reg.run_closed_loop(reg.get_scenario(a.scenario), ctrl, model, seed)
            n, tt = res.steps, np.array([res.metrics["step_us_median"]])
        return (time.perf_counter() - t0) / n * 1e6, (time.thread_time() - c0) / n * 1e6, tt

    for ctrl, model in cases:   # warm both (model caches, imports)
        episode("base", ctrl, model, 0)
        episode("new", ctrl, model, 0)
    got: dict[tuple, dict[str, list]] = {}
    for r in range(a.rounds):
        for ctrl, model in cases:
            for seed in range(2):
                for tree in (("base", "new") if (r + seed) % 2 == 0 else ("new", "base")):
                    w, cpu, tt = episode(tree, ctrl, model, seed)
                    d = got.setdefault((ctrl, model, tree), {"w": [], "cpu": [], "t": [], "ratio": []})
                    d["w"].append(w)
                    d["cpu"].append(cpu)
                    d["t"].append(tt[20:] if len(tt) > 20 else tt)
                    d["ratio"].append(w / float(np.mean(tt)))
    print(f"mode {a.mode}, scenario {a.scenario}, {a.rounds} rounds x 2 seeds, load average {os.getloadavg()[0]:.1f}")
    for ctrl, model in cases:
        b, n = got[(ctrl, model, "base")], got[(ctrl, model, "new")]
        bt, nt = np.concatenate(b["t"]), np.concatenate(n["t"])
        line = f"{ctrl + '/' + model:16s}"
        if a.mode == "sim":
            line += (f" ctrl median {np.median(bt):7.1f} -> {np.median(nt):7.1f} ({np.median(nt) / np.median(bt):.3f})"
                     f"  p99 {np.percentile(bt, 99):7.1f} -> {np.percentile(nt, 99):7.1f}"
                     f"  wall/mean ctrl {np.median(b['ratio']):.3f} -> {np.median(n['ratio']):.3f}")
        bw, nw, bc, nc = (float(np.median(x)) for x in (b["w"], n["w"], b["cpu"], n["cpu"]))
        line += f"  wall/step {bw:7.1f} -> {nw:7.1f} ({nw / bw:.3f})  cpu/step {bc:7.1f} -> {nc:7.1f} ({nc / bc:.3f})"
        print(line)
    print(f"load average {os.getloadavg()[0]:.1f} at end")


if __name__ == "__main__":
    main()
