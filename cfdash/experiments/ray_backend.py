"""Ray backend for sweeps (optional extra: `pip install "cfdash[ray]"`, i.e. `ray[default]`).

Without an address a local Ray instance is started with `workers` CPUs (no dashboard) and shut down
afterwards; with `--ray-address` (for example `auto` on a cluster node or `ray://head:10001`) the jobs go
to that cluster, which is left running. Each job is one Ray task with one CPU; the cluster's nodes must
have cfdash installed (same version) since tasks import it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from .workers import progress_bar, worker_init


def run_jobs_ray(fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int = 1, address: str | None = None,
                 progress: bool = True, desc: str = "runs") -> list:
    """Apply `fn` to each job as a Ray task; results in job order."""
    try:
        import ray
    except ImportError:
        raise ValueError("--backend: ray is not installed; install the extra with pip install 'cfdash[ray]'") from None
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
            started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(_call)
        refs = [task.remote(fn, j) for j in jobs]
        index = {r: i for i, r in enumerate(refs)}
        out: list = [None] * len(jobs)
        pending = list(refs)
        bar = progress_bar(len(jobs), desc, progress)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for r in done:
                    out[index[r]] = ray.get(r)
                    bar.update(1)
        finally:
            bar.close()
        return out
    finally:
        if started:
            ray.shutdown()


def _call(fn: Callable[[Any], Any], job: Any) -> Any:
    worker_init()
    return fn(job)
