"""cf --model deep with two checkpoints: SVI only vs with the noise stage (the shipped one).

    python benchmarks/deep_variants.py --svi-only PATH [--seeds 0-9]

PATH: a checkpoint trained with `noise_iters=0, encoder_epochs=0` (see `cfdash.training.svi.train_deep`);
the shipped checkpoint is the other arm. Prints mean rmse_x1_pre / post over seeds, per scenario.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from functools import partial

import numpy as np

from cfdash.core.models.deep import DeepModel
from cfdash.core.models.deep_checkpoint import ASSET, load_checkpoint
from cfdash.core.registry import get_scenario, run_closed_loop
from cfdash.experiments.compare import parse_seeds


def factory(scenario, path):
    params, meta = load_checkpoint(path)
    return DeepModel(params, meta)


def one(job):
    scen, name, path, seed = job
    m = run_closed_loop(get_scenario(scen), "cf", "deep", seed,
                        model_factory=partial(factory, path=path)).metrics
    return job, m["rmse_x1_pre"], m["rmse_x1_post"], m["violations"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--svi-only", required=True)
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--scenarios", default="abrupt,gradual,obs-drift")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    arms = [("svi-only", a.svi_only), ("shipped", str(ASSET))]
    jobs = [(s, n, p, seed) for s in a.scenarios.split(",") for n, p in arms for seed in parse_seeds(a.seeds)]
    with ProcessPoolExecutor(a.workers) as ex:
        res = list(ex.map(one, jobs))
    print(f"cf --model deep, seeds {a.seeds}, means")
    print(f"{'scenario':<10} {'variant':<13} {'pre':>7} {'post':>7} {'viol':>5}")
    for s in a.scenarios.split(","):
        for n, _ in arms:
            rows = [r for r in res if r[0][0] == s and r[0][1] == n]
            print(f"{s:<10} {n:<13} " + " ".join(f"{np.mean([r[i] for r in rows]):>7.4f}" for i in (1, 2))
                  + f" {np.mean([r[3] for r in rows]):>5.1f}")


if __name__ == "__main__":
    main()
