"""Which deep-SSSM parameters to adapt online: the linear skips ('skip') or the last layers ('head').

    python benchmarks/deep_adapt_subsets.py [--seeds 0-4] [--scenarios abrupt,gradual,obs-drift]

Runs `cf --model deep` with each subset (same shared AdaptConfig, rescaled by the model's
adapt_config) and prints the mean rmse_x1_pre / rmse_x1_post, cfi_max and the median adaptation
time per step, next to `nominal --model deep`.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from functools import partial

import numpy as np

from cfdash.core.registry import get_scenario, make_loop
from cfdash.experiments.compare import parse_seeds
from cfdash.training.cache import pretrained_deep


def factory(scenario, adapt="skip"):
    return pretrained_deep(scenario, adapt=adapt)


def one(job):
    scen, ctrl, adapt, seed = job
    sc = get_scenario(scen)
    loop = make_loop(sc, ctrl, "deep", seed, plan_in_record=False, model_factory=partial(factory, adapt=adapt))
    ad = [loop.step().timing.adapt_us for _ in range(sc.steps)]
    m = loop.metrics.compute()
    return job, m["rmse_x1_pre"], m["rmse_x1_post"], m["cfi_max"], m["violations"], float(np.median(ad))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--scenarios", default="abrupt,gradual,obs-drift")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    seeds = parse_seeds(a.seeds)
    variants = [("cf", "skip"), ("cf", "head"), ("nominal", "skip")]
    jobs = [(s, c, v, seed) for s in a.scenarios.split(",") for c, v in variants for seed in seeds]
    with ProcessPoolExecutor(a.workers) as ex:
        res = list(ex.map(one, jobs))
    print(f"seeds {a.seeds}; means over seeds")
    print(f"{'scenario':<10} {'controller':<8} {'subset':<5} {'pre':>7} {'post':>7} {'cfi_max':>7} {'viol':>5} "
          f"{'adapt_us':>8}")
    for s in a.scenarios.split(","):
        for c, v in variants:
            rows = [r for r in res if r[0][0] == s and r[0][1] == c and r[0][2] == v]
            pre, post, cfi, vio, ad = (np.mean([r[i] for r in rows]) for i in range(1, 6))
            print(f"{s:<10} {c:<8} {v if c == 'cf' else '-':<5} {pre:>7.4f} {post:>7.4f} {cfi:>7.3f} {vio:>5.1f} "
                  f"{ad:>8.0f}")


if __name__ == "__main__":
    main()
