"""`cfdash train`: train the deep SSSM by SVI on a scenario's nominal regime and write a checkpoint.

    cfdash train [--out PATH] [--seed S] [--epochs E] [--scenario NAME | --scenario-file F.json]

Defaults reproduce the shipped checkpoint (`cfdash/assets/deep_default.npz`): the default plant,
seed 0, the TrainConfig defaults. Progress (tqdm) and the calibration summary go to stderr; stdout
gets one line, or one JSON object with --json. Top-level imports stay light (torch loads in train_deep).
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .svi import TrainConfig

    d = TrainConfig()
    p.add_argument("--out", default="deep_sssm.npz", help="checkpoint path (.npz)")
    p.add_argument("--seed", type=int, default=d.seed, help="data and initialisation seed")
    p.add_argument("--epochs", type=int, default=d.epochs, help="passes over the training windows")
    p.add_argument("--nz", type=int, default=d.nz, help="latent dimension")
    p.add_argument("--hidden", type=int, default=d.hidden, help="hidden width of every MLP")
    g = p.add_mutually_exclusive_group()
    from ..core.registry import scenario_names

    g.add_argument("--scenario", default="nominal", choices=scenario_names(), metavar="NAME",
                   help=f"registered scenario whose base plant is used (default nominal): {', '.join(scenario_names())}")
    g.add_argument("--scenario-file", default=None, help="scenario JSON file (docs/scenarios.md); its base plant")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the checkpoint's metadata as JSON")


def main(args: argparse.Namespace) -> int:
    import json
    import sys
    from dataclasses import replace

    from ..core.models.deep_checkpoint import save_checkpoint
    from ..core.registry import get_scenario
    from ..core.scenario import load_scenario_file
    from .svi import TrainConfig, train_deep

    sc = load_scenario_file(args.scenario_file) if args.scenario_file else get_scenario(args.scenario)
    if args.seed < 0:
        raise ValueError(f"--seed: must be >= 0, got {args.seed}")
    try:
        cfg = replace(TrainConfig(), seed=args.seed, epochs=args.epochs, nz=args.nz, hidden=args.hidden)
    except ValueError as e:
        raise ValueError(f"--epochs/--nz/--hidden: {e}") from None
    params, meta = train_deep(sc, cfg, progress=not args.quiet)
    save_checkpoint(args.out, params, meta)
    cal = meta["calibration"]
    print(f"trained in {meta['train_seconds']} s; held-out ELBO/step {meta['elbo_heldout_initial']:.3f} -> "
          f"{meta['elbo_heldout_svi']:.3f} (SVI) -> "
          f"{meta['elbo_heldout_final']:.3f}", file=sys.stderr)
    for fam in ("deep", "linear"):
        c = cal[fam]
        print(f"  {fam:<6} one-step coverage95 {c['coverage_95']:.3f} (joint {c['coverage_95_joint']:.3f})  "
              f"rmse {c['rmse']:.4f}  nll {c['nll']:.3f}  x_rmse {c['x_rmse']:.4f}", file=sys.stderr)
    if args.json:
        print(json.dumps({"out": args.out, **{k: v for k, v in meta.items() if k != "history"}}))
    else:
        print(f"wrote {args.out}")
    return 0
