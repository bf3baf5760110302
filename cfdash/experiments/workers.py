"""What the job runner (`jobs`) shares between its backends: the progress bar and the worker-process set-up."""

from __future__ import annotations

import os
import sys
from typing import Any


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
