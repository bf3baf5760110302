"""Tasks for the job-runner tests (imported by the workers: local pool, or Ray through a working_dir).

Each takes a `cfdash.experiments.jobs.Job`; `job.extra[0]` is a file path the task uses to leave a trace.
"""

from __future__ import annotations

import os
import time


def crash_once(job):
    """Kills its own worker process on the first attempt (marker file absent), then succeeds."""
    marker = job.extra[0]
    if not os.path.exists(marker):
        with open(marker, "w") as f:
            f.write(str(os.getpid()))
        os._exit(1)
    return {"seed": job.seed, "pid": os.getpid()}


def always_crash(job):
    os._exit(3)


def always_raise(job):
    raise RuntimeError(f"boom on seed {job.seed}")


def counted(job):
    """Appends '<key> <time>' to the counter file for every execution; returns the seed doubled."""
    with open(job.extra[0], "a") as f:
        f.write(f"{job.key} {time.time()}\n")
    if len(job.extra) > 1:
        time.sleep(float(job.extra[1]))
    return job.seed * 2
