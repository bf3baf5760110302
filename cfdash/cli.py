"""The `cfdash` command (SPEC section 5).

    cfdash run      one closed loop; --json prints {"scenario", "controller", "model", "seed", "steps", "metrics"}
    cfdash compare  several controllers on the same seeds; --json prints {"scenario", "seeds", "controllers"}
    cfdash serve | train | reproduce | sweep   (their modules add their own arguments)

With --json nothing but the JSON object goes to stdout; progress goes to stderr. Bad input exits 2
with a one-line message naming the field, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from typing import Any

# Sub-commands that live with their feature: module path -> it provides add_arguments(p) and main(args).
PLUGINS = {
    "serve": ("server.cli", "run the HTTP service with the live panel"),
    "train": ("cfdash.training.cli", "train the deep SSSM checkpoint"),
    "reproduce": ("cfdash.experiments.reproduce", "reproduce the paper's figures and claims"),
    "sweep": ("cfdash.experiments.sweep", "Monte Carlo sweeps on a local pool or Ray"),
    "suite": ("cfdash.experiments.suite", "score cf against nominal and oracle on a folder of scenario files"),
}


class CliError(Exception):
    pass


def _scenario(args: argparse.Namespace):
    from .core.registry import get_scenario
    from .core.scenario import load_scenario_file

    if args.scenario_file:
        return load_scenario_file(args.scenario_file)
    return get_scenario(args.scenario)


def _add_common(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scenario", default="abrupt", help="registered scenario name")
    g.add_argument("--scenario-file", default=None, help="scenario JSON (SPEC section 2)")
    p.add_argument("--model", default="linear", choices=["linear", "deep"])
    p.add_argument("--steps", type=int, default=None, help="override the scenario's length")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")


def cmd_run(args: argparse.Namespace) -> int:
    from .core.registry import run_closed_loop

    sc = _scenario(args)
    if args.steps is not None and args.steps < 1:
        raise CliError("--steps: must be >= 1")
    sinks: list[Any] = []
    rec_sink = None
    if args.rrd:
        from .telemetry.rerun_sink import RerunSink

        rec_sink = RerunSink(args.rrd, run_id=f"{sc.name}-{args.controller}-{args.seed}",
                             scenario=sc, controller=args.controller)
        sinks.append(rec_sink)
    try:
        res = run_closed_loop(sc, args.controller, args.model, args.seed, args.steps, sinks=sinks)
    finally:
        if rec_sink is not None:
            rec_sink.close()
    if args.json:
        print(json.dumps(res.to_dict()))
    else:
        from .experiments.compare import fmt_value

        print(f"scenario {res.scenario}  controller {res.controller}  model {res.model}  seed {res.seed}  "
              f"steps {res.steps}")
        for k, v in res.metrics.items():
            print(f"  {k:<20} {fmt_value(v)}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from .core.registry import controller_names
    from .experiments.compare import compare, format_table, parse_seeds

    sc = _scenario(args)
    ctrls = [c.strip() for c in args.controllers.split(",") if c.strip()]
    for c in ctrls:
        if c not in controller_names():
            raise CliError(f"--controllers: unknown controller {c!r}; known: {', '.join(controller_names())}")
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        raise CliError(str(e) if str(e).startswith("--seeds") else f"--seeds: {e}") from None
    res = compare(sc, ctrls, seeds, args.model, args.steps, workers=args.workers, progress=not args.quiet)
    print(json.dumps(res) if args.json else format_table(res))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="cfdash", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run one closed loop")
    _add_common(p)
    p.add_argument("--controller", default="cf")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rrd", default=None, help="write a Rerun recording here")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("compare", help="compare controllers on the same seeds")
    _add_common(p)
    p.add_argument("--controllers", default="cf,nominal,robust,oracle")
    p.add_argument("--seeds", default="0-9")
    p.add_argument("--workers", type=int, default=1, help="local processes")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_compare)
    for name, (mod, help_) in PLUGINS.items():
        p = sub.add_parser(name, help=help_)
        p.set_defaults(plugin=mod)
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if not mod.startswith(e.name or "\0"):
                raise
            p.set_defaults(func=lambda a, n=name: _missing(n))
            continue
        m.add_arguments(p)
        p.set_defaults(func=m.main)
    return ap


def _missing(name: str) -> int:
    print(f"cfdash {name}: not available in this build", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    from .core.scenario import ScenarioError

    try:
        return int(args.func(args) or 0)
    except (ScenarioError, CliError) as e:
        print(f"cfdash {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        # configuration errors from the registries name what is wrong
        print(f"cfdash {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
