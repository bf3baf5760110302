"""Compare controllers on the same seeds (SPEC section 5), on the job runner (local pool or Ray).

Each (controller, seed) run is independent and deterministic: the plant noise depends only on the
seed, so every controller meets the same noise. Results are ordered by seed whatever the backend does.
A run that still fails after its retries fails the comparison (`jobs.JobsFailed`), after all runs.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any

import numpy as np

from ..core.metrics import METRIC_KEYS
from ..core.registry import run_closed_loop
from ..core.scenario import Scenario
from .jobs import Job, JobsFailed, Stats, run_jobs

TASK = "cfdash.experiments.compare:metrics_task"


def _seed(word: str, part: str) -> int:
    try:
        return int(word)
    except ValueError:
        raise ValueError(f"--seeds: {part!r} is not a seed or a range of seeds; give integers >= 0 "
                         "like 0-9, 0,3,5 or 0-2,7") from None


def parse_seeds(text: str) -> list[int]:
    """'0-9' -> [0..9]; '0,3,5' -> [0, 3, 5]; '2' -> [2]; mixes like '0-2,7' work."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part[1:]:
            a, b = part.split("-", 1) if not part.startswith("-") else (part, part)
            lo, hi = _seed(a, part), _seed(b, part)
            if hi < lo:
                raise ValueError(f"--seeds: range {part!r} is empty")
            out.extend(range(lo, hi + 1))
        else:
            out.append(_seed(part, part))
    if not out:
        raise ValueError("--seeds: no seeds given")
    if any(s < 0 for s in out):
        raise ValueError("--seeds: seeds must be >= 0")
    return out


def metrics_task(job: Job) -> dict:
    """compare's task: the SPEC section-4 metrics of one run."""
    return run_closed_loop(job.scenario, job.controller, job.model, job.seed, job.steps).metrics


COUNT_KEYS = ("violations", "qp_failures")


def mean_metrics(per_seed: list[dict]) -> dict:
    """Mean over seeds; lists element-wise; None when any seed has None (e.g. recovery never reached).

    Counts stay integers as the contract wants: `violations` and `qp_failures` are the worst seed's
    count, and `violations_total`, `violations_mean`, `qp_failures_total` are added beside them.
    """
    out: dict[str, Any] = {}
    for k in COUNT_KEYS:
        counts = [int(m.get(k) or 0) for m in per_seed]
        out[k] = max(counts)
        out[f"{k}_total"] = sum(counts)
        if k == "violations":
            out["violations_mean"] = float(np.mean(counts))
    for k in METRIC_KEYS:
        if k in COUNT_KEYS:
            continue
        vals = [m.get(k) for m in per_seed]
        if any(v is None for v in vals):
            out[k] = None  # e.g. a seed that never recovered: no honest mean
            continue
        if isinstance(vals[0], list):
            out[k] = np.mean(np.array(vals, dtype=float), axis=0).tolist()
        else:
            out[k] = float(np.mean(np.asarray(vals, dtype=float)))
    return out


def compare(scenario: Scenario, controllers: Iterable[str], seeds: list[int], model: str = "linear",
            steps: int | None = None, workers: int = 1, progress: bool = True, backend: str = "local",
            ray_address: str | None = None, runtime_env: dict | None = None, retries: int = 2) -> dict:
    """{"scenario", "seeds", "controllers": {NAME: {"mean", "per_seed"}}} (SPEC section 5).

    Raises `JobsFailed` (with the failed results) when a run still fails after `retries`.
    """
    controllers = list(controllers)
    jobs = {(c, s): Job(TASK, scenario, c, model, s, steps) for c in controllers for s in seeds}
    st = Stats()
    done = {r.job.key: r for r in run_jobs(jobs.values(), backend=backend, workers=workers, ray_address=ray_address,
                                           runtime_env=runtime_env, retries=retries, progress=progress,
                                           desc="compare", stats=st)}
    if progress:
        print(st.summary("compare"), file=sys.stderr)
    failed = [r for r in done.values() if not r.ok]
    if failed:
        raise JobsFailed(failed, len(done))
    out: dict[str, Any] = {"scenario": scenario.name, "model": model, "seeds": list(seeds), "controllers": {}}
    for c in controllers:
        per = [done[jobs[(c, s)].key].value for s in seeds]
        out["controllers"][c] = {"mean": mean_metrics(per), "per_seed": per}
    return out


TABLE_KEYS = ["rmse_x1_pre", "rmse_x1_transient", "rmse_x1_post", "rmse_x2_post", "violations", "cfi_max",
              "cfi_mean", "surprise_peak", "recovery_steps", "qp_failures", "step_us_median"]


def format_table(result: dict, keys: list[str] = TABLE_KEYS) -> str:
    head = ["controller"] + keys
    rows = []
    for name, e in result["controllers"].items():
        m = e["mean"]
        rows.append([name] + [fmt_value(m.get(k)) for k in keys])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = [f"scenario {result['scenario']}  model {result.get('model', 'linear')}  seeds {format_seeds(result['seeds'])}",
             "  ".join(h.ljust(w) for h, w in zip(head, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


def format_seeds(s: list[int]) -> str:
    return f"{s[0]}-{s[-1]}" if s == list(range(s[0], s[-1] + 1)) and len(s) > 1 else ",".join(map(str, s))


def fmt_value(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return "[" + ", ".join(fmt_value(x) for x in v) + "]"
    if isinstance(v, float):
        if abs(v) >= 100:
            return f"{v:.0f}"
        return f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}"
    return str(v)
