"""`cfdash sweep`: Monte Carlo sweeps over scenarios x controllers x models x seeds, to one parquet file.

    cfdash sweep --scenarios abrupt,gradual --controllers cf,nominal --models linear --seeds 0-19 \\
                 --out results.parquet [--scenario-file case.json ...] [--backend local|ray] [--workers N] \\
                 [--ray-address ADDR]

One row per (scenario, controller, model, seed), one column per SPEC section-4 metric (`max_abs_x` is
split into `max_abs_x1` / `max_abs_x2`), plus `steps`, `wall_s` and `error` (null unless the run failed).
Runs are independent and deterministic given the seed, so the local process pool and Ray give the same
metrics (all but the wall-clock ones, `step_us_median`, `step_us_p99` and `wall_s`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from .workers import progress_bar, worker_init

RUN_KEYS = ("scenario", "controller", "model", "seed")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenarios", default="", help="comma-separated registered scenarios (e.g. abrupt,gradual)")
    p.add_argument("--scenario-file", action="append", default=[], metavar="FILE",
                   help="scenario JSON (SPEC section 2); repeatable")
    p.add_argument("--controllers", default="cf,nominal,robust,oracle", help="comma-separated controllers")
    p.add_argument("--models", default="linear", help="comma-separated model families (linear,deep)")
    p.add_argument("--seeds", default="0-9", help="e.g. 0-19 or 0,3,5")
    p.add_argument("--steps", type=int, default=None, help="override every scenario's length")
    p.add_argument("--out", required=True, help="output parquet file")
    p.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="local process pool (default) or a Ray cluster (pip install 'cfdash[ray]')")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="local processes, or Ray CPUs for a local Ray instance (default: all cores)")
    p.add_argument("--ray-address", default=None,
                   help="connect to this Ray cluster (e.g. ray://head:10001 or auto); default: start a local one")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


# ----------------------------------------------------------------------------- one run


def run_one(job: tuple) -> dict:
    """(scenario: Scenario, controller, model, seed, steps) -> one flat row (never raises)."""
    scenario, controller, model, seed, steps = job
    from ..core.registry import run_closed_loop

    row: dict[str, Any] = {"scenario": scenario.name, "controller": controller, "model": model, "seed": seed,
                           "steps": steps or scenario.steps}
    t0 = time.perf_counter()
    try:
        res = run_closed_loop(scenario, controller, model, seed, steps)
        row.update(flatten_metrics(res.metrics))
        row["error"] = None
    except Exception as e:  # a failed run is a row with its error, not a lost sweep
        row.update(flatten_metrics({}))
        row["error"] = f"{type(e).__name__}: {e}"
        if os.environ.get("CFDASH_SWEEP_TRACEBACK"):
            traceback.print_exc()
    row["wall_s"] = time.perf_counter() - t0
    return row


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


# ----------------------------------------------------------------------------- executors


def run_jobs(fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int = 1, progress: bool = True,
             desc: str = "runs", backend: str = "local", ray_address: str | None = None,
             start_method: str | None = None) -> list:
    """Apply `fn` to every job; results in job order. `fn` must be a module-level function.

    local: in-process when workers <= 1, else a ProcessPoolExecutor (`start_method` fork or spawn; fork
    by default on Linux so the children inherit the parent's model caches). ray: see `ray_backend`.
    """
    if backend == "ray":
        from .ray_backend import run_jobs_ray

        return run_jobs_ray(fn, jobs, workers=workers, address=ray_address, progress=progress, desc=desc)
    if backend != "local":
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    bar = progress_bar(len(jobs), desc, progress)
    out: list = [None] * len(jobs)
    try:
        if workers <= 1 or len(jobs) <= 1:
            for i, j in enumerate(jobs):
                out[i] = fn(j)
                bar.update(1)
            return out
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        ctx = mp.get_context(start_method) if start_method else None
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=worker_init) as ex:
            futs = {ex.submit(fn, j): i for i, j in enumerate(jobs)}
            for f in as_completed(futs):
                out[futs[f]] = f.result()
                bar.update(1)
        return out
    finally:
        bar.close()


# ----------------------------------------------------------------------------- command


def _split(text: str) -> list[str]:
    return [s.strip() for s in text.split(",") if s.strip()]


def build_jobs(args: argparse.Namespace) -> list[tuple]:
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
    if args.workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {args.workers}")
    return [(sc, c, m, s, args.steps) for sc in scenarios for m in models for c in ctrls for s in seeds]


def write_parquet(rows: list[dict], path: str) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = list(RUN_KEYS) + ["steps"] + metric_columns() + ["wall_s", "error"]
    types = {"scenario": pa.string(), "controller": pa.string(), "model": pa.string(), "seed": pa.int64(),
             "steps": pa.int64(), "violations": pa.int64(), "recovery_steps": pa.int64(),
             "qp_failures": pa.int64(), "error": pa.string()}
    schema = pa.schema([(c, types.get(c, pa.float64())) for c in cols])
    table = pa.table({c: [r.get(c) for r in rows] for c in cols}, schema=schema)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = f"{path}.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def warm_models(scenarios: Sequence[Any], models: Sequence[str]) -> None:
    """Build each (base plant, family) model once in this process, so a first-use training (deep model on
    a new plant) happens once with its own progress, not in every worker at once."""
    from ..core.registry import get_model_family

    seen = set()
    for sc in scenarios:
        for m in models:
            key = (sc.plant_key(), sc.u_max, m)
            if key not in seen:
                seen.add(key)
                get_model_family(m).build(sc)


def main(args: argparse.Namespace) -> int:
    jobs = build_jobs(args)
    scen = list({id(j[0]): j[0] for j in jobs}.values())
    models = list(dict.fromkeys(j[2] for j in jobs))
    if args.backend == "local":
        warm_models(scen, models)
    t0 = time.perf_counter()
    rows = run_jobs(run_one, jobs, workers=args.workers, progress=not args.quiet, desc="sweep",
                    backend=args.backend, ray_address=args.ray_address,
                    start_method="spawn" if "deep" in models else None)
    wall = time.perf_counter() - t0
    write_parquet(rows, args.out)
    failed = [r for r in rows if r["error"]]
    print(f"sweep: {len(rows)} runs in {wall:.1f} s ({len(rows) / wall:.2f} runs/s, backend {args.backend}, "
          f"workers {args.workers}) -> {args.out}", file=sys.stderr)
    for r in failed[:5]:
        print(f"sweep: failed {r['scenario']}/{r['controller']}/{r['model']}/seed {r['seed']}: {r['error']}",
              file=sys.stderr)
    if failed:
        print(f"sweep: {len(failed)} of {len(rows)} runs failed (rows kept with their error)", file=sys.stderr)
        return 1
    return 0
