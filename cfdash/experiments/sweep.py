"""`cfdash sweep`: Monte Carlo sweeps over scenarios x controllers x models x seeds, to one parquet file.

    cfdash sweep --scenarios abrupt,gradual --controllers cf,nominal --models linear --seeds 0-19 \\
                 --out results.parquet [--scenario-file case.json ...] [--backend local|ray] [--workers N] \\
                 [--ray-address ADDR] [--ray-runtime-env JSON] [--retries 2] [--resume] [--journal FILE]

One row per (scenario, controller, model, seed), one column per SPEC section-4 metric (`max_abs_x` is
split into `max_abs_x1` / `max_abs_x2`), plus `steps`, `wall_s`, `error` (null unless the run failed)
and `attempts`. Runs are independent and deterministic given the seed, so the local process pool and
Ray give the same metrics (all but the wall-clock ones, `step_us_median`, `step_us_p99` and `wall_s`).

Runs go through `jobs.run_jobs`: each finished run is appended to the journal (`<out stem>.journal.jsonl`
unless --journal) as it finishes, and the parquet file is compacted from it at the end; `--resume`
skips the runs already journaled, so a sweep killed at any moment loses nothing finished and redoes
nothing. A failed or crashed run is retried (--retries) and then kept as a row with its error; the
sweep goes on and exits 1 at the end with the count. With `--backend ray` and no --ray-address the
cluster at $RAY_ADDRESS is used when set (as `ray job submit` sets it), else a local Ray is started.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from .jobs import Job, JobResult, Stats, add_backend_arguments, backend_options, execute, report_failures, run_jobs

RUN_KEYS = ("scenario", "controller", "model", "seed")
TASK = "cfdash.experiments.sweep:run_row"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", default="", help="comma-separated registered scenarios (e.g. abrupt,gradual)")
    p.add_argument("--scenario-file", action="append", default=[], metavar="FILE",
                   help="scenario JSON file (docs/scenarios.md); repeatable")
    p.add_argument("--controllers", default="cf,nominal,robust,oracle", help="comma-separated controllers")
    p.add_argument("--models", default="linear", help="comma-separated model families (linear,deep)")
    p.add_argument("--seeds", default="0-9", help="e.g. 0-19 or 0,3,5")
    p.add_argument("--steps", type=int, default=None, help="override every scenario's length")
    p.add_argument("--out", required=True, help="output parquet file")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="local processes, or CPUs of a local Ray instance (default: all cores; a Ray cluster "
                        "uses its own CPUs)")
    add_backend_arguments(p, resume=True)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


# ----------------------------------------------------------------------------- one run


def base_row(job: Job) -> dict[str, Any]:
    sc = job.scenario
    return {"scenario": sc.name, "controller": job.controller, "model": job.model, "seed": job.seed,
            "steps": job.steps or sc.steps}


def run_row(job: Job) -> dict:
    """The sweep's task: one closed loop -> one flat row (raises when the run fails; the runner retries)."""
    import time

    from ..core.registry import run_closed_loop

    t0 = time.perf_counter()
    res = run_closed_loop(job.scenario, job.controller, job.model, job.seed, job.steps)
    row = base_row(job)
    row.update(flatten_metrics(res.metrics))
    row["error"] = None
    row["wall_s"] = time.perf_counter() - t0
    return row


def result_row(r: JobResult) -> dict:
    """A runner result -> its parquet row; a failed run is a row of nulls with its error."""
    if r.ok:
        row = dict(r.value)
    else:
        row = base_row(r.job)
        row.update(flatten_metrics({}))
        row["error"] = r.error
        row["wall_s"] = r.wall_s
    row["attempts"] = r.attempts
    return row


def run_one(job: tuple) -> dict:
    """(scenario, controller, model, seed, steps) -> one flat row in this process (never raises)."""
    scenario, controller, model, seed, steps = job
    j = Job(TASK, scenario, controller, model, seed, steps)
    ok, value, err, _, wall = execute(j)
    return result_row(JobResult(j, ok, value, err, wall_s=wall))


def metric_columns() -> list[str]:
    from ..core.metrics import METRIC_KEYS

    cols: list[str] = []
    for k in METRIC_KEYS:
        cols += ["max_abs_x1", "max_abs_x2"] if k == "max_abs_x" else [k]
    return cols


def flatten_metrics(m: dict) -> dict:
    """SPEC section-4 dict -> flat columns (`max_abs_x` -> `max_abs_x1`, `max_abs_x2`); missing -> None."""
    out: dict[str, Any] = {}
    for k in metric_columns():
        if k in ("max_abs_x1", "max_abs_x2"):
            v = m.get("max_abs_x")
            out[k] = None if v is None else float(v[int(k[-1]) - 1])
        else:
            out[k] = m.get(k)
    return out


# ----------------------------------------------------------------------------- command


def _split(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def build_jobs(args: argparse.Namespace) -> list[Job]:
    """The sweep's jobs (scenario-major, then model, controller, seed), each seed once."""
    from ..core.registry import controller_names, get_scenario, model_names
    from ..core.scenario import load_scenario_file
    from .compare import parse_seeds

    scenarios = [get_scenario(n) for n in _split(args.scenarios)]
    scenarios += [load_scenario_file(f) for f in args.scenario_file]
    if not scenarios:
        raise ValueError("--scenarios: give at least one scenario (or --scenario-file)")
    names = [s.name for s in scenarios]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--scenarios: scenario names must be unique in a sweep, {dup[0]!r} appears twice")
    ctrls = _split(args.controllers)
    for c in ctrls:
        if c not in controller_names():
            raise ValueError(f"--controllers: unknown controller {c!r}; known: {', '.join(controller_names())}")
    models = _split(args.models)
    for m in models:
        if m not in model_names():
            raise ValueError(f"--models: unknown model family {m!r}; known: {', '.join(model_names())}")
    if not ctrls or not models:
        raise ValueError("--controllers/--models: must not be empty")
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        raise ValueError(str(e) if str(e).startswith("--seeds") else f"--seeds: {e}") from None
    if args.steps is not None and args.steps < 1:
        raise ValueError("--steps: must be >= 1")
    seeds = list(dict.fromkeys(seeds))
    return [Job(TASK, sc, c, m, s, args.steps) for sc in scenarios for m in models for c in ctrls for s in seeds]


def write_parquet(rows: list[dict], path: str) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = list(RUN_KEYS) + ["steps"] + metric_columns() + ["wall_s", "error", "attempts"]
    types = {"scenario": pa.string(), "controller": pa.string(), "model": pa.string(), "seed": pa.int64(),
             "steps": pa.int64(), "violations": pa.int64(), "recovery_steps": pa.int64(),
             "qp_failures": pa.int64(), "error": pa.string(), "attempts": pa.int64()}
    schema = pa.schema([(c, types.get(c, pa.float64())) for c in cols])
    table = pa.table({c: [r.get(c) for r in rows] for c in cols}, schema=schema)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = f"{path}.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def journal_path(out: str) -> str:
    """results.parquet -> results.journal.jsonl (beside it)."""
    return os.path.splitext(out)[0] + ".journal.jsonl"


def main(args: argparse.Namespace) -> int:
    opts = backend_options(args)
    jobs = build_jobs(args)
    journal = args.journal or journal_path(args.out)
    if not args.resume and os.path.isfile(journal) and os.path.getsize(journal) > 0:
        print(f"sweep: starting over; {journal} (an earlier sweep's runs) is replaced; --resume would continue it",
              file=sys.stderr)
    stats = Stats()
    rows: dict[str, dict] = {}
    results: list[JobResult] = []
    try:
        for r in run_jobs(jobs, **opts, journal=journal, resume=args.resume, progress=not args.quiet,
                          desc="sweep", stats=stats):
            rows[r.job.key] = result_row(r)
            results.append(r)
    except KeyboardInterrupt:
        print(f"sweep: interrupted after {len(rows)} of {stats.total} runs; they are in {journal}: rerun with "
              "--resume to finish", file=sys.stderr)
        return 130
    ordered = list(dict.fromkeys(j.key for j in jobs))
    write_parquet([rows[k] for k in ordered], args.out)
    print(stats.summary("sweep") + f" -> {args.out}", file=sys.stderr)
    failed = report_failures(results, "sweep")
    if failed:
        print(f"sweep: {failed} of {len(ordered)} runs failed (rows kept with their error); --resume retries "
              "only them", file=sys.stderr)
        return 1
    return 0
