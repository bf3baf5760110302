"""The `cfdash` command: closed loops, comparisons, exports, plots, the service (docs/cli.md).

    cfdash run      one closed loop; --json prints {"scenario", "controller", "model", "seed", "steps", "metrics"};
                    --out FILE writes the per-step table (.parquet, .csv) or the step records (.jsonl)
    cfdash compare  several controllers on the same seeds; --json prints {"scenario", "seeds", "controllers"}
    cfdash export   a recorded run (.jsonl of a server run, .rrd written by cfdash) -> the per-step table
    cfdash serve | train | reproduce | sweep | suite | plot   (their modules add their own arguments)

With --json nothing but the JSON object goes to stdout; progress and warnings go to stderr. Bad
input exits 2 with a one-line message naming the field, never a traceback. A closed pipe
(`cfdash compare --json | head`) ends the command quietly.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from typing import Any

# Sub-commands that live with their feature: module path -> it provides add_arguments(p) and main(args).
PLUGINS = {
    "serve": ("server.cli", "run the HTTP service with the live panel"),
    "train": ("cfdash.training.cli", "train the deep SSSM checkpoint"),
    "reproduce": ("cfdash.experiments.reproduce", "reproduce the paper's figures and claims"),
    "sweep": ("cfdash.experiments.sweep", "Monte Carlo sweeps on a local pool or Ray"),
    "suite": ("cfdash.experiments.suite", "score cf against nominal and oracle on a folder of scenario files"),
    "plot": ("cfdash.experiments.plot", "plot one recorded run (.jsonl, .rrd, .parquet or .csv) to PNG or SVG"),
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
    from .core.registry import model_names, scenario_names

    g = p.add_mutually_exclusive_group()
    g.add_argument("--scenario", default="abrupt", choices=scenario_names(), metavar="NAME",
                   help=f"registered scenario (default abrupt): {', '.join(scenario_names())}")
    g.add_argument("--scenario-file", default=None, metavar="FILE",
                   help="scenario JSON file (docs/scenarios.md) instead of a registered scenario")
    p.add_argument("--model", default="linear", choices=model_names(),
                   help="latent model family (default linear; deep: the deep SSSM)")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="override the scenario's length (its shifts stay where they are; a run that ends "
                        "before the post-shift window has null post metrics, with a warning)")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")


def _check_steps(sc: Any, steps: int | None, command: str) -> None:
    """Refuse steps < 1; warn (stderr) when the run ends before a metric window starts, so the
    metrics that are null say why."""
    from .core.metrics import RECOVERY_WINDOW, TRANSIENT

    if steps is None:
        return
    if steps < 1:
        raise CliError(f"--steps: must be >= 1, got {steps}")
    n = steps
    ts = min(s.at for s in sc.shifts) if sc.shifts else n // 3
    null = []
    if n <= ts:
        null += ["rmse_x1_transient"]
    if n < ts + RECOVERY_WINDOW:
        null += ["recovery_steps"]
    if n <= ts + TRANSIENT:
        null += ["rmse_x1_post", "rmse_x2_post", "cost_post"]
    if null:
        what = f"the first shift at t={ts}" if sc.shifts else f"t_s = steps // 3 = {ts} (no shift)"
        print(f"cfdash {command}: warning: --steps {n} ends before the post-shift window [t_s + {TRANSIENT}, steps) "
              f"starts ({what}); {', '.join(sorted(null))} will be null. Use --steps > {ts + TRANSIENT} "
              f"for post-shift metrics.", file=sys.stderr)


def cmd_run(args: argparse.Namespace) -> int:
    from .api import simulate
    from .tables import check_suffix, write_records

    sc = _scenario(args)
    _check_steps(sc, args.steps, "run")
    if args.seed < 0:
        raise CliError(f"--seed: must be >= 0, got {args.seed}")
    if args.out is not None:
        check_suffix(args.out)
    run = simulate(sc, args.controller, args.model, args.seed, args.steps, rrd=args.rrd,
                   plan=bool(args.rrd or args.out), keep_records=args.out is not None)
    if args.out is not None:
        write_records(run.records, args.out, plan=args.plan)
        print(f"cfdash run: wrote {run.steps} steps to {args.out}", file=sys.stderr)
    res = run
    if args.json:
        print(json.dumps(res.to_dict()))
    else:
        from .experiments.compare import fmt_value

        print(f"scenario {res.scenario.name}  controller {res.controller}  model {res.model}  seed {res.seed}  "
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
    _check_steps(sc, args.steps, "compare")
    from .experiments.jobs import JobsFailed, backend_options, report_failures

    try:
        res = compare(sc, ctrls, seeds, args.model, args.steps, progress=not args.quiet, **backend_options(args))
    except JobsFailed as e:
        report_failures(e.failed, "cfdash compare")
        print(f"cfdash compare: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(res) if args.json else format_table(res))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .tables import INPUT_SUFFIXES, check_suffix, read_records, read_table, write_records, write_table

    src = check_suffix(args.input, INPUT_SUFFIXES, what="IN")
    dst = check_suffix(args.out)
    if not os.path.isfile(args.input):
        raise CliError(f"IN: no such file {args.input!r}")
    if src in (".jsonl", ".rrd"):
        recs = read_records(args.input)
        write_records(recs, args.out, plan=args.plan)
        n = len(recs)
    else:
        if dst == ".jsonl":
            raise CliError("--out: a .jsonl needs step records; IN is a table (give a .jsonl or .rrd IN)")
        table = read_table(args.input)
        write_table(table, args.out)
        n = table.num_rows
    print(f"cfdash export: wrote {n} steps to {args.out}", file=sys.stderr)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .core.registry import controller_names

    ap = argparse.ArgumentParser(prog="cfdash", description=__doc__.split("\n")[0],
                                 epilog="Reference: docs/cli.md. `cfdash COMMAND --help` for a command's flags.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser("run", help="run one closed loop", description="Run one closed loop and print its metrics.")
    _add_common(p)
    p.add_argument("--controller", default="cf", choices=controller_names(), metavar="NAME",
                   help=f"registered controller (default cf): {', '.join(controller_names())}")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the plant, >= 0 (default 0)")
    p.add_argument("--rrd", default=None, metavar="FILE", help="also write a Rerun recording here (.rrd)")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="also write the per-step table (.parquet, .csv) or the step records (.jsonl); "
                        "the format follows the suffix (columns: docs/tables.md)")
    p.add_argument("--plan", action="store_true",
                   help="with --out .parquet/.csv: add the predicted plan columns (plan_x1_1, ...)")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("compare", help="compare controllers on the same seeds",
                       description="Run several controllers on the same seeds and print their metrics.")
    _add_common(p)
    p.add_argument("--controllers", default="cf,nominal,robust,oracle", metavar="LIST",
                   help=f"comma-separated controllers (default cf,nominal,robust,oracle) from: "
                        f"{', '.join(controller_names())}")
    p.add_argument("--seeds", default="0-9", help="seeds: a range 0-9 (default), a list 0,3,5, or both 0-2,7")
    p.add_argument("--workers", type=int, default=1, help="local processes, or CPUs of a local Ray (default 1)")
    from .experiments.jobs import add_backend_arguments

    add_backend_arguments(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_compare)
    p = sub.add_parser("export", help="convert a recorded run to the per-step table",
                       description="Convert a recorded run (a server run's .jsonl, an .rrd written by cfdash, "
                                   "or a table) into the per-step table; the format follows --out's suffix.")
    p.add_argument("input", metavar="IN", help="a server run's telemetry (.jsonl), a cfdash recording (.rrd), "
                                               "or a table (.parquet, .csv)")
    p.add_argument("--out", required=True, metavar="OUT", help="the table to write: .parquet, .csv or .jsonl")
    p.add_argument("--plan", action="store_true",
                   help="add the predicted plan columns when IN's records carry plans (.jsonl)")
    p.set_defaults(func=cmd_export)
    for name, (mod, help_) in PLUGINS.items():
        p = sub.add_parser(name, help=help_, description=help_[0].upper() + help_[1:] + ".")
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


def _run(argv: list[str] | None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    from .core.scenario import ScenarioError

    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()     # a closed pipe shows here, inside the handler below
        return code
    except (ScenarioError, CliError) as e:
        print(f"cfdash {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        # configuration errors from the registries name what is wrong
        print(f"cfdash {args.command}: error: {e}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    try:
        return _run(argv)
    except BrokenPipeError:
        # the reader went away (`| head`): no traceback, and none at exit when Python flushes stdout
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141   # 128 + SIGPIPE, what a shell reports for a command ended by a closed pipe


if __name__ == "__main__":
    sys.exit(main())
