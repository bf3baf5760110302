"""The one job runner behind `sweep`, `compare`, `reproduce` and `suite`: a local process pool or Ray.

    jobs = [Job("cfdash.experiments.sweep:run_row", scenario, "cf", "linear", seed, 900) for seed in range(20)]
    for r in run_jobs(jobs, backend="local", workers=4, journal="out.journal.jsonl", resume=True):
        r.job, r.ok, r.value, r.error, r.attempts       # in completion order

- A `Job` is a small frozen record: the task ("module:function", or a module-level function, called as
  `task(job)` in a worker), the scenario, controller, model, seed, steps and a task-specific `extra`.
  Its `key` is stable across processes and runs (task, scenario content hash, controller, model, seed,
  steps, extra); jobs with the same key are run once.
- A run that raises, or whose worker process dies (killed, out of memory, `os._exit`), is retried up to
  `retries` times; if it still fails it comes back as a failed `JobResult` with the error text, and the
  other runs go on. The runner never raises for a failed run.
- `journal`: every finished run is appended to a JSON-lines file as it finishes (flushed), so a runner
  killed at any moment loses nothing finished; with `resume=True` the runs already there (and not
  failed) come back first, marked `resumed`, and are not run again. A partial last line is dropped.
- local: in this process when `workers` <= 1, else `workers` processes (fork; spawn when a deep model
  is involved), each running one run at a time (a dying run cannot take the driver with it), so a dead worker is charged to exactly its run and
  replaced. ray: one task of one CPU per run on a Ray cluster (see `ray_connect`): `ray_address`, else
  `RAY_ADDRESS` (as Ray's own tools read it), else a local instance of `workers` CPUs, started and
  stopped here. `runtime_env` (e.g. {"working_dir": ".", "pip": ["cfdash"]}) lets a cluster without
  cfdash run it; worker output reaches this process (`log_to_driver`).
- Models are prepared once in the driver before any run: on the local backend every (base plant,
  family) model is built here (a deep model for a new plant trains once, not in every worker); on Ray
  the deep checkpoints are put in the object store once and every worker builds its model from them.
- Progress: a tqdm bar on stderr with the ETA; `Stats` counts runs, failures, retries, resumed, runs/s.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import gc
import hashlib
import json
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

from .workers import DEEP_FACTORY, execute, install_shared, progress_bar, worker_init

BACKENDS = ("local", "ray")


# ----------------------------------------------------------------------------- jobs and results

_SCENARIO_HASH: dict[int, tuple[Any, str]] = {}


def scenario_hash(scenario: Any) -> str:
    """A short hash of the scenario's content (its JSON form), memoised per scenario object."""
    hit = _SCENARIO_HASH.get(id(scenario))
    if hit is not None and hit[0] is scenario:
        return hit[1]
    d = scenario.to_dict()
    d["description"] = getattr(scenario, "description", "")
    h = hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:12]
    if len(_SCENARIO_HASH) > 10_000:
        _SCENARIO_HASH.clear()
    _SCENARIO_HASH[id(scenario)] = (scenario, h)
    return h


def task_name(task: str | Callable[..., Any]) -> str:
    return task if isinstance(task, str) else f"{task.__module__}:{task.__qualname__}"


@dataclass(frozen=True, eq=False)
class Job:
    """One closed-loop run for a task; `key` names it across processes, runs and journals."""

    task: str | Callable[..., Any]
    scenario: Any
    controller: str
    model: str
    seed: int
    steps: int | None = None
    extra: tuple = ()

    @cached_property
    def key(self) -> str:
        sc = self.scenario
        parts = [task_name(self.task).rpartition(":")[2], f"{sc.name}#{scenario_hash(sc)}", self.controller,
                 self.model, f"seed={self.seed}", f"steps={self.steps or sc.steps}"]
        if self.extra:
            parts.append(json.dumps(list(self.extra), default=str, separators=(",", ":")))
        return "|".join(parts)

    def label(self) -> str:
        """scenario/controller/model/seed N, for messages."""
        return f"{self.scenario.name}/{self.controller}/{self.model}/seed {self.seed}"


@dataclass
class JobResult:
    job: Job
    ok: bool
    value: Any = None
    error: str | None = None       # the last attempt's error ("Type: message"), when not ok
    traceback: str | None = None   # the last attempt's traceback, when it raised
    attempts: int = 1
    wall_s: float = 0.0            # the last attempt, seconds
    started: float = 0.0           # time.time() of the last attempt's start (driver side)
    finished: float = 0.0
    resumed: bool = False          # read back from the journal, not run now


@dataclass
class Stats:
    """Filled in by `run_jobs` as it goes."""

    total: int = 0       # distinct jobs
    ran: int = 0         # finished in this call (ok or failed)
    resumed: int = 0
    failures: int = 0
    retries: int = 0
    wall_s: float = 0.0
    backend: str = "local"
    workers: int = 1

    @property
    def rate(self) -> float:
        return self.ran / self.wall_s if self.wall_s > 0 else 0.0

    def summary(self, desc: str) -> str:
        s = (f"{desc}: {self.ran} runs in {self.wall_s:.1f} s ({self.rate:.2f} runs/s, backend {self.backend}, "
             f"workers {self.workers}), {self.failures} failed, {self.retries} retries")
        if self.resumed:
            s += f", {self.resumed} more from the journal ({self.ran + self.resumed} in all)"
        return s


class JobsFailed(RuntimeError):
    """Some runs still failed after their retries (raised by the commands that cannot report a failed row)."""

    def __init__(self, failed: list[JobResult], total: int):
        self.failed, self.total = failed, total
        super().__init__(f"{len(failed)} of {total} runs failed after retries")


# ----------------------------------------------------------------------------- journal


def _enc(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        a = np.ascontiguousarray(o)
        return {"__ndarray__": base64.b64encode(a.tobytes()).decode("ascii"), "dtype": a.dtype.str,
                "shape": list(a.shape)}
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def _dec(d: dict) -> Any:
    if "__ndarray__" in d and len(d) == 3:
        import numpy as np

        return np.frombuffer(base64.b64decode(d["__ndarray__"]), dtype=np.dtype(d["dtype"])).reshape(d["shape"]).copy()
    return d


def read_journal(path: str) -> dict[str, dict]:
    """{key: last record} of a journal; a partial or unreadable line (a kill mid-write) is skipped."""
    out: dict[str, dict] = {}
    if not os.path.isfile(path):
        return out
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.endswith("\n"):
                break
            try:
                rec = json.loads(line, object_hook=_dec)
            except ValueError:
                continue
            if isinstance(rec, dict) and "key" in rec:
                out[rec["key"]] = rec
    return out


class Journal:
    """Append-only JSON lines, one per finished run: key, ok, value, error, attempts, wall_s, started, finished."""

    def __init__(self, path: str, resume: bool):
        self.path = path
        os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
        self.done: dict[str, dict] = {}
        if resume and os.path.isfile(path):
            self.done = read_journal(path)
            self._drop_partial_line()
            self.f = open(path, "a", encoding="utf-8")
        else:
            self.f = open(path, "w", encoding="utf-8")
        self._synced = time.monotonic()

    def _drop_partial_line(self) -> None:
        with open(self.path, "rb+") as f:
            data = f.read()
            end = data.rfind(b"\n") + 1
            if end != len(data):
                f.truncate(end)

    def write(self, r: JobResult) -> None:
        rec = {"key": r.job.key, "ok": r.ok, "value": r.value if r.ok else None, "error": r.error,
               "attempts": r.attempts, "wall_s": r.wall_s, "started": r.started, "finished": r.finished}
        self.f.write(json.dumps(rec, default=_enc, separators=(",", ":")) + "\n")
        self.f.flush()
        if time.monotonic() - self._synced > 1.0:
            os.fsync(self.f.fileno())
            self._synced = time.monotonic()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.f.flush()
            os.fsync(self.f.fileno())
        self.f.close()


# ----------------------------------------------------------------------------- in a worker

def _local_worker(conn: Any, table: dict | None) -> None:
    """A local pool process: one job at a time from `conn` until None or the driver goes away."""
    # what the process inherited (or imported at start) lives as long as it does: out of the cyclic
    # collector's walks (which would also touch, and so copy, every page shared with the driver)
    gc.freeze()
    worker_init()
    sys.stdout = sys.stderr  # a stray print in a run must not land in a --json stdout
    install_shared(table)
    parent = os.getppid()
    while True:
        try:
            while not conn.poll(1.0):
                if os.getppid() != parent:
                    return  # the driver died (killed): stop rather than run on as an orphan
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        out = execute(job)
        try:
            conn.send(out)
        except (BrokenPipeError, OSError):
            return


# ----------------------------------------------------------------------------- driver side


def prepare_models(jobs: Sequence[Job], backend: str) -> dict | None:
    """Build each (base plant, family) model once here; on Ray, return the deep checkpoints to share."""
    from ..core.models.deep import DeepModel
    from ..core.models.deep_checkpoint import plant_key
    from ..core.registry import get_controller, get_model_family

    seen: set = set()
    table: dict[tuple, tuple[dict, dict]] = {}
    for j in jobs:
        try:
            if get_controller(j.controller).oracle:
                continue  # the oracle runs on the true plant, never on the family's model
            fam = get_model_family(j.model)
        except ValueError:
            continue  # an unknown name fails in its run, with its error
        sc = j.scenario
        k = (sc.plant_key(), sc.u_max, j.model)
        if k in seen:
            continue
        seen.add(k)
        if backend == "ray" and fam.factory != DEEP_FACTORY:
            continue  # nothing to share: workers build it themselves
        try:
            m = fam.build(sc)
        except Exception:  # the runs that need it fail with this error, each in its row
            continue
        if backend == "ray" and isinstance(m, DeepModel):
            table[tuple(plant_key(sc))] = (m.params, m.meta)
    return table or None


class _Worker:
    def __init__(self, ctx: Any, table: dict | None):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_local_worker, args=(child, table), daemon=True)
        self.proc.start()
        child.close()
        self.job: tuple | None = None   # (job, attempt, started)

    def stop(self, now: bool = False) -> None:
        if not now:
            with contextlib.suppress(OSError, BrokenPipeError):
                self.conn.send(None)
            self.proc.join(2.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2.0)
        self.conn.close()


def _died(code: int | None) -> str:
    if code is not None and code < 0:
        import signal

        try:
            return f"WorkerDied: the worker process was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"WorkerDied: the worker process was killed by signal {-code}"
    return f"WorkerDied: the worker process exited with code {code} during the run"


Attempt = tuple[Job, int, bool, Any, str | None, str | None, float, float]  # job, attempt, ok, value, err, tb, wall, t0


def _serial(queue: deque) -> Iterator[Attempt]:
    while queue:
        job, attempt = queue.popleft()
        t0 = time.time()
        ok, value, err, tb, wall = execute(job)
        yield job, attempt, ok, value, err, tb, wall, t0


def _local_pool(queue: deque, workers: int, start_method: str | None, table: dict | None) -> Iterator[Attempt]:
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context(start_method) if start_method else mp.get_context()
    pool = [_Worker(ctx, table) for _ in range(min(workers, len(queue)))]
    clean = False
    try:
        while queue or any(w.job for w in pool):
            for i, w in enumerate(pool):
                if w.job is None and queue:
                    if not w.proc.is_alive():
                        w.stop(now=True)
                        pool[i] = w = _Worker(ctx, table)
                    job, attempt = queue.popleft()
                    try:
                        w.conn.send(job)
                    except (BrokenPipeError, OSError):  # died while idle: not the job's fault
                        queue.appendleft((job, attempt))
                        w.stop(now=True)
                        pool[i] = _Worker(ctx, table)
                        continue
                    w.job = (job, attempt, time.time())
            busy = [w for w in pool if w.job]
            ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy])
            for i, w in enumerate(pool):
                if not w.job or (w.conn not in ready and w.proc.sentinel not in ready):
                    continue
                job, attempt, t0 = w.job
                out = None
                if w.conn.poll():
                    with contextlib.suppress(EOFError, OSError):
                        out = w.conn.recv()
                w.job = None
                if out is None:  # the process died with the run
                    w.proc.join(5.0)
                    err = _died(w.proc.exitcode)
                    w.stop(now=True)
                    pool[i] = _Worker(ctx, table)
                    yield job, attempt, False, None, err, None, time.time() - t0, t0
                else:
                    ok, value, err, tb, wall = out
                    yield job, attempt, ok, value, err, tb, wall, t0
        clean = True
    finally:
        for w in pool:
            w.stop(now=not clean)


def _note(bar: Any, text: str) -> None:
    if hasattr(bar, "write"):
        bar.write(text, file=sys.stderr)
    else:
        print(text, file=sys.stderr)


def run_jobs(jobs: Iterable[Job], backend: str = "local", workers: int = 1, ray_address: str | None = None,
             runtime_env: dict | None = None, retries: int = 2, journal: str | None = None, resume: bool = False,
             progress: bool = True, desc: str = "runs", stats: Stats | None = None,
             start_method: str | None = None) -> Iterator[JobResult]:
    """Run every distinct job (by key) and yield its `JobResult` as it finishes (see the module doc)."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend: must be 'local' or 'ray', got {backend!r}")
    if retries < 0:
        raise ValueError(f"--retries: must be >= 0, got {retries}")
    if workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {workers}")
    if backend == "local" and (ray_address or runtime_env):
        raise ValueError("--ray-address/--ray-runtime-env: only with --backend ray")
    uniq: dict[str, Job] = {}
    for j in jobs:
        uniq.setdefault(j.key, j)
    st = stats if stats is not None else Stats()
    st.total, st.backend, st.workers = len(uniq), backend, workers
    if backend == "ray":
        from .ray_backend import ray_check

        ray_check()
    return _run(list(uniq.values()), backend, workers, ray_address, runtime_env, retries, journal, resume,
                progress, desc, st, start_method)


def _run(jobs: list[Job], backend: str, workers: int, ray_address: str | None, runtime_env: dict | None,
         retries: int, journal: str | None, resume: bool, progress: bool, desc: str, st: Stats,
         start_method: str | None) -> Iterator[JobResult]:
    t_start = time.perf_counter()
    jr = Journal(journal, resume) if journal else None
    bar = progress_bar(len(jobs), desc, progress)
    try:
        todo = []
        for j in jobs:
            rec = jr.done.get(j.key) if jr else None
            if rec is not None and rec.get("ok"):
                st.resumed += 1
                bar.update(1)
                yield JobResult(j, True, rec.get("value"), attempts=int(rec.get("attempts") or 1),
                                wall_s=float(rec.get("wall_s") or 0.0), started=float(rec.get("started") or 0.0),
                                finished=float(rec.get("finished") or 0.0), resumed=True)
            else:
                todo.append(j)
        if not todo:
            return
        table = prepare_models(todo, backend)
        t_start = time.perf_counter()  # runs/s counts the runs, not the model preparation
        queue: deque = deque((j, 1) for j in todo)
        if backend == "ray":
            from .ray_backend import ray_attempts

            attempts = ray_attempts(queue, workers, ray_address, runtime_env, table, st)
        elif workers <= 1:
            attempts = _serial(queue)
        else:
            if start_method is None and any(j.model == "deep" for j in todo):
                start_method = "spawn"  # torch's threads and fork do not mix
            attempts = _local_pool(queue, workers, start_method, table)
        for job, attempt, ok, value, err, tb, wall, t0 in attempts:
            if not ok and attempt <= retries:
                st.retries += 1
                _note(bar, f"{desc}: {job.label()} failed on attempt {attempt} of {retries + 1} ({err}); retrying")
                queue.append((job, attempt + 1))
                if hasattr(bar, "set_postfix_str"):
                    bar.set_postfix_str(f"failed {st.failures}, retries {st.retries}", refresh=False)
                continue
            r = JobResult(job, ok, value, err, tb, attempt, wall, t0, time.time())
            st.ran += 1
            st.failures += not ok
            st.wall_s = time.perf_counter() - t_start
            if jr:
                jr.write(r)
            bar.update(1)
            if not ok and hasattr(bar, "set_postfix_str"):
                bar.set_postfix_str(f"failed {st.failures}, retries {st.retries}", refresh=False)
            yield r
    finally:
        st.wall_s = time.perf_counter() - t_start
        bar.close()
        if jr:
            jr.close()


def collect(results: Iterable[JobResult]) -> dict[str, JobResult]:
    """{key: result} of all results."""
    return {r.job.key: r for r in results}


def report_failures(results: Iterable[JobResult], desc: str, limit: int = 5) -> int:
    """The failed runs on stderr (the first with its traceback); returns how many failed."""
    failed = [r for r in results if not r.ok]
    for i, r in enumerate(failed[:limit]):
        print(f"{desc}: failed {r.job.label()} after {r.attempts} attempt(s): {r.error}", file=sys.stderr)
        if i == 0 and r.traceback:
            print(r.traceback.rstrip(), file=sys.stderr)
    if len(failed) > limit:
        print(f"{desc}: ... and {len(failed) - limit} more failed runs", file=sys.stderr)
    return len(failed)


# ----------------------------------------------------------------------------- command-line flags


def add_backend_arguments(p: argparse.ArgumentParser, resume: bool = False) -> None:
    """--backend, --ray-address, --ray-runtime-env, --retries (and --resume, --journal) for a command."""
    p.add_argument("--backend", choices=list(BACKENDS), default="local",
                   help="local process pool (default) or Ray (pip install 'cfdash[ray]'): the cluster at "
                        "--ray-address, else at $RAY_ADDRESS (as under `ray job submit`), else a local Ray "
                        "of --workers CPUs")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="Ray cluster to join (host:6379, ray://head:10001, auto); default $RAY_ADDRESS, else "
                        "start a local one")
    p.add_argument("--ray-runtime-env", default=None, metavar="JSON|FILE",
                   help='Ray runtime_env as JSON or a JSON file, e.g. \'{"working_dir": ".", "pip": ["cfdash"]}\', '
                        "for a cluster without cfdash installed")
    p.add_argument("--retries", type=int, default=2, metavar="N",
                   help="retry a failed or crashed run up to N times (default 2); then it is reported as failed")
    if resume:
        p.add_argument("--resume", action="store_true",
                       help="skip the runs already in the journal (of an earlier, interrupted call)")
        p.add_argument("--journal", default=None, metavar="FILE",
                       help="where finished runs are appended as they finish (default: beside --out)")


def parse_runtime_env(text: str | None) -> dict | None:
    if not text:
        return None
    src = text
    if not text.lstrip().startswith("{"):
        if not os.path.isfile(text):
            raise ValueError(f"--ray-runtime-env: neither a JSON object nor a file: {text!r}")
        with open(text, encoding="utf-8") as f:
            src = f.read()
    try:
        env = json.loads(src)
    except ValueError as e:
        raise ValueError(f"--ray-runtime-env: not valid JSON ({e})") from None
    if not isinstance(env, dict):
        raise ValueError("--ray-runtime-env: must be a JSON object, e.g. {\"working_dir\": \".\"}")
    if isinstance(env.get("working_dir"), str) and "://" not in env["working_dir"]:
        wd = os.path.abspath(env["working_dir"])
        if not os.path.isdir(wd):
            raise ValueError(f"--ray-runtime-env: working_dir {env['working_dir']!r} is not a folder")
        env["working_dir"] = wd
    return env


def backend_options(args: argparse.Namespace) -> dict[str, Any]:
    """The `run_jobs` keyword arguments of a command's flags (validated: ValueError names the flag)."""
    backend = getattr(args, "backend", "local")
    if backend != "ray" and (getattr(args, "ray_address", None) or getattr(args, "ray_runtime_env", None)):
        raise ValueError("--ray-address/--ray-runtime-env: only with --backend ray")
    if args.workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {args.workers}")
    retries = getattr(args, "retries", 2)
    if retries < 0:
        raise ValueError(f"--retries: must be >= 0, got {retries}")
    opts = {"backend": backend, "workers": args.workers, "ray_address": getattr(args, "ray_address", None),
            "runtime_env": parse_runtime_env(getattr(args, "ray_runtime_env", None)), "retries": retries}
    if backend == "ray":
        from .ray_backend import ray_check

        ray_check()
    return opts
