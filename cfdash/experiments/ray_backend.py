"""The Ray backend of the job runner (`jobs.run_jobs(..., backend="ray")`; extra `pip install "cfdash[ray]"`).

Which cluster (`ray_connect`), as Ray's own tools choose it: `--ray-address` (host:6379, ray://head:10001,
auto); else `RAY_ADDRESS`, which `ray.init()` reads itself (what `ray job submit` sets); else a local Ray
of `workers` CPUs, started here (no dashboard) and shut down afterwards. CPUs are never passed when
joining an existing cluster, and a cluster is never shut down by us. A Ray already initialised in this
process is used as it is.

Each run is one task of one CPU with Ray's own retries off: the runner retries a failed task itself
(`WorkerCrashedError` for a killed worker, a lost node, a task error), so it can count retries and
record a run that still fails. At most 2 x the cluster's CPUs tasks are in flight. `log_to_driver` is
on, so worker output and tracebacks reach this process's stderr (a task's stdout is redirected to its
stderr: nothing lands in a --json stdout). `runtime_env` ({"working_dir": ..., "pip": [...]}) goes to
`ray.init`, so the cluster need not have cfdash installed. The deep checkpoints prepared in the driver
are put in the object store once; each worker builds its models from them (`workers.install_shared`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

NOT_INSTALLED = "--backend: ray is not installed; install the extra with pip install 'cfdash[ray]'"


def ray_check() -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        raise ValueError(NOT_INSTALLED) from None


def ray_connect(address: str | None, workers: int, runtime_env: dict | None) -> bool:
    """Join or start Ray (see the module doc); True when this call started it (and must shut it down)."""
    try:
        import ray
    except ImportError:
        raise ValueError(NOT_INSTALLED) from None
    if ray.is_initialized():
        return False
    kw: dict[str, Any] = {"log_to_driver": True}
    if runtime_env:
        kw["runtime_env"] = runtime_env
    env = os.environ.get("RAY_ADDRESS")
    try:
        if address:
            ray.init(address=address, **kw)
        elif env:
            ray.init(**kw)  # Ray reads RAY_ADDRESS; no num_cpus when joining a cluster
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, **kw)
    except (ConnectionError, RuntimeError, TimeoutError) as e:
        where = f"--ray-address {address}" if address else (f"RAY_ADDRESS={env}" if env else "a local Ray")
        raise ValueError(f"--backend ray: could not start or join {where}: {type(e).__name__}: {e}") from None
    return True


def ray_execute(job: Any, shared: list | None) -> tuple:
    """The Ray task: one job (`workers.execute`), its stdout sent to stderr."""
    from .workers import execute, install_shared, worker_init

    worker_init()
    if shared:
        import ray

        install_shared(ray.get(shared[0]), shared[0].hex())
    with contextlib.redirect_stdout(sys.stderr):
        return execute(job)


def _error_text(e: BaseException) -> str:
    lines = [x.strip() for x in str(e).strip().splitlines() if x.strip()]
    return f"{type(e).__name__}: {lines[0] if lines else ''}".strip()


def ray_attempts(queue: deque, workers: int, address: str | None, runtime_env: dict | None,
                 table: dict | None, stats: Any = None) -> Iterator[tuple]:
    """Run the (job, attempt) pairs of `queue` (which the runner refills with retries) as Ray tasks; yield
    (job, attempt, ok, value, error, traceback, wall_s, started) as each finishes. `stats.workers` is set
    to the cluster's CPUs."""
    started = ray_connect(address, workers, runtime_env)
    import ray

    try:
        task = ray.remote(num_cpus=1, max_retries=0)(ray_execute)
        shared = [ray.put(table)] if table else None  # in a list: not resolved per task, once per worker
        cpus = int(ray.cluster_resources().get("CPU", workers) or workers)
        window = max(8, 2 * cpus)
        if stats is not None:
            stats.workers = cpus
        inflight: dict[Any, tuple[Any, int, float]] = {}
        while queue or inflight:
            while queue and len(inflight) < window:
                job, attempt = queue.popleft()
                inflight[task.remote(job, shared)] = (job, attempt, time.time())
            done, rest = ray.wait(list(inflight), num_returns=1)
            if rest:
                done += ray.wait(rest, num_returns=len(rest), timeout=0)[0]
            for ref in done:
                job, attempt, t0 = inflight.pop(ref)
                try:
                    ok, value, err, tb, wall = ray.get(ref)
                except ray.exceptions.RayError as e:  # a dead worker, a lost node, a bad runtime_env
                    ok, value, err, tb, wall = False, None, _error_text(e), None, time.time() - t0
                yield job, attempt, ok, value, err, tb, wall, t0
    finally:
        if started:
            ray.shutdown()
