"""What the job runner (`jobs`) shares between its backends (local pool and Ray): the progress bar and the
worker side, i.e. the process set-up, the deep checkpoints shared from the driver and running one job."""

from __future__ import annotations

import importlib
import os
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

DEEP_FACTORY = "cfdash.training.cache:pretrained_deep"


class NoBar:
    """A progress bar that shows nothing (`--quiet`)."""

    def update(self, n: int) -> None: ...
    def close(self) -> None: ...


def progress_bar(total: int, desc: str, enabled: bool) -> Any:
    """A tqdm bar on stderr with `update(n)` and `close()`, or a `NoBar` when not `enabled`."""
    if not enabled:
        return NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False, unit="run", dynamic_ncols=True)


def worker_init() -> None:
    """One process per core: keep BLAS / torch from oversubscribing the cores with their own threads."""
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[v] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def resolve_task(task: str | Callable[..., Any]) -> Callable[..., Any]:
    if not isinstance(task, str):
        return task
    mod, _, fn = task.partition(":")
    return getattr(importlib.import_module(mod), fn)


_SHARED_ID: Any = None


def execute(job: Any) -> tuple[bool, Any, str | None, str | None, float]:
    """Run one job here: (ok, value, error, traceback, wall_s); never raises for the job's own error."""
    t0 = time.perf_counter()
    try:
        value = resolve_task(job.task)(job)
        return True, value, None, None, time.perf_counter() - t0
    except Exception as e:
        return False, None, f"{type(e).__name__}: {e}", traceback.format_exc(), time.perf_counter() - t0


class SharedDeep:
    """The deep family's factory inside a worker: the driver's checkpoints for known base plants."""

    def __init__(self, table: dict[tuple, tuple[dict, dict]]):
        self.table = table

    def __call__(self, scenario: Any) -> Any:
        from ..core.models.deep import DeepModel
        from ..core.models.deep_checkpoint import plant_key

        hit = self.table.get(tuple(plant_key(scenario)))
        if hit is None:
            return resolve_task(DEEP_FACTORY)(scenario)
        return DeepModel(hit[0], hit[1])


def install_shared(table: dict | None, ident: Any = None) -> None:
    """Make the registry's deep family use the driver's checkpoints (once per worker process)."""
    global _SHARED_ID
    if not table or (ident is not None and ident == _SHARED_ID):
        return
    from ..core import registry

    fam = registry.get_model_family("deep")
    if fam.factory == DEEP_FACTORY or isinstance(fam.factory, SharedDeep):
        registry.register_model_family("deep", SharedDeep(table), fam.description, replace=True)
    _SHARED_ID = ident
