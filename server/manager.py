"""The run manager: the registry of runs. Creates them, lists them, routes commands to their workers,
serves their telemetry and recordings. Thread-safe.

One writer per run: HTTP routes (and the panel) never touch a `ClosedLoop`; they hand a typed
command (`server.commands`) to the run's worker (`server.worker`), which applies it between two
steps, then answers. A run's state and its fan-out to store, recording and subscribers are
`server.run`; its files and the reload of earlier runs are `server.archive`; limits `server.limits`.

    spec                                  a `cfdash.core.records.RunSpec` (the POST /runs body,
                                           converted once by `server.schemas`)
    states                                running -> paused <-> running -> finished | stopped | failed
    files under the data dir              <id>.jsonl (telemetry), <id>.rrd (Rerun), <id>.json (summary)

Errors (`server.errors`): `UnknownRun` (a KeyError) for an unknown id, `ValueError`/`ScenarioError`
naming the field for bad input, `ConflictError` for a command the run's state does not allow and
`RunLimitError` (a ConflictError) when the limit of concurrent runs is reached.
"""

from __future__ import annotations

import builtins
import dataclasses
import functools
import json
import logging
import os
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from typing import Any

from cfdash.core.records import RunSpec

from . import archive
from .commands import COMMANDS, Command, Stop
from .errors import ConflictError, RunLimitError, StorageFull, StorageUnavailable, UnknownRun, storage_error
from .limits import COMMAND_TIMEOUT_S, DEFAULT_MAX_RUNS, MAX_HISTORY, MAX_SUBSCRIBERS, MIN_FREE_BYTES
from .run import ACTIVE, FINAL, Callback, Run
from .schemas import controller_name, run_spec
from .worker import Cycle, Pending, Worker

log = logging.getLogger("cfdash.server")

__all__ = ["ConflictError", "Cycle", "RunLimitError", "RunManager", "UnknownRun", "default_loop"]


def default_loop(run: Run) -> Any:
    """The run's `ClosedLoop`, with the run as its one sink."""
    from cfdash.core.registry import make_loop

    s = run.spec
    assert s is not None   # only archived runs have none, and they never run
    return make_loop(s.scenario, s.controller, s.model, s.seed, sinks=[run])


class RunManager:
    """Creates runs, routes commands to their workers, serves their telemetry. Thread-safe.

    Args:
        data_dir: where `<id>.jsonl`, `<id>.rrd` and `<id>.json` go (created).
        max_runs: most runs active (running or paused) at once; a lockstep pair counts as two.
        record: write a Rerun recording per run.
        rerun_grpc_port: first port of a pool of `max_runs` ports; each active run then also serves
            its recording live on 127.0.0.1 (None: no live gRPC).
        max_history: most runs kept in memory (finished ones are forgotten first; files stay).
        loop_factory: builds the loop of a run (tests inject failures through it).
        load_existing: list the runs found in the data dir (earlier processes) as finished history.
    """

    def __init__(self, data_dir: str, max_runs: int = DEFAULT_MAX_RUNS, record: bool = True,
                 rerun_grpc_port: int | None = None, max_history: int = MAX_HISTORY,
                 loop_factory: Callable[[Run], Any] | None = None, load_existing: bool = True):
        if max_runs < 1:
            raise ValueError(f"max_runs: must be >= 1, got {max_runs}")
        self.data_dir = os.path.abspath(data_dir)
        os.makedirs(self.data_dir, exist_ok=True)
        self.max_runs = max_runs
        self.record = record
        self.rerun_grpc_port = rerun_grpc_port
        self.max_history = max_history
        self._lock = threading.RLock()
        self._runs: dict[str, Run] = {}
        self._workers: dict[str, Worker] = {}    # run id -> worker (both ids of a pair)
        self._free_ports = list(range(rerun_grpc_port, rerun_grpc_port + max_runs)) if rerun_grpc_port else []
        self._loop_factory = loop_factory or default_loop
        self._closed = False
        self._next_sub = 0
        if load_existing:
            for r in archive.load_archive(self.data_dir):
                self._runs[r.id] = r
            self._trim_history()

    # ----------------------------------------------------------------- helpers
    def _get(self, run_id: str) -> Run:
        r = self._runs.get(run_id) if isinstance(run_id, str) else None
        if r is None:
            raise UnknownRun(run_id)
        return r

    def _new_run(self, spec: RunSpec) -> Run:
        rid = uuid.uuid4().hex[:12]
        return Run(rid, spec, spec.public(), spec.scenario.to_dict(), archive.run_files(self.data_dir, rid))

    def _open_recorder(self, run: Run) -> None:
        if not self.record or run.spec is None:
            return
        from cfdash.telemetry.rerun_sink import RerunSink

        port = self._free_ports.pop(0) if self._free_ports else None
        try:
            run.recorder = RerunSink(run.files.recording, run.id, run.spec.scenario, run.spec.controller,
                                     live_grpc_port=port)
        except Exception:
            if port is not None:
                self._free_ports.append(port)
            raise
        run.grpc_port = port
        run.live_url = run.recorder.live_url

    def _close_files(self, run: Run, state: str | None = None, write_summary: bool = True) -> None:
        """Close the recording (footer), the telemetry file, write the summary. Idempotent, and
        never raises: each part is closed whatever the others did (a full disk, a stalled one)."""
        rec, run.recorder = run.recorder, None
        if rec is not None:
            try:
                rec.close()
            except OSError as e:   # the telemetry and the summary must still be closed and written
                log.error("run %s: closing the recording failed: %s", run.id, e)
            except Exception:
                log.exception("run %s: closing the recording failed", run.id)
        try:
            run.store.close()
        except OSError as e:
            log.error("run %s: closing the telemetry failed: %s", run.id, e)
        if run.grpc_port is not None:
            with self._lock:
                self._free_ports.append(run.grpc_port)
            run.grpc_port = None
        if write_summary:
            archive.write_summary(run, state)

    def _check_storage(self) -> None:
        """Refuse a new run up front when the data dir is gone (503) or nearly full (507)."""
        if not os.path.isdir(self.data_dir):
            raise StorageUnavailable(f"data_dir: {self.data_dir} is missing (was it removed?)")
        try:
            st = os.statvfs(self.data_dir)
        except OSError as e:
            raise storage_error(e, self.data_dir) from None
        free = st.f_bavail * st.f_frsize
        if free < MIN_FREE_BYTES:
            raise StorageFull(f"data_dir: disk full, {free} bytes free in {self.data_dir} "
                              f"(a new run needs {MIN_FREE_BYTES})")

    def storage_status(self) -> str:
        """"ok", "full" or "unavailable" (GET /health)."""
        try:
            self._check_storage()
        except StorageFull:
            return "full"
        except StorageUnavailable:
            return "unavailable"
        return "ok"

    def _worker_done(self, w: Worker) -> None:
        with self._lock:
            for r in w.runs:
                self._workers.pop(r.id, None)
            self._trim_history()

    def _trim_history(self) -> None:
        done = [r for r in self._runs.values() if r.state in FINAL]
        for r in done[: max(0, len(self._runs) - self.max_history)]:
            self._runs.pop(r.id, None)

    def _active(self) -> int:
        return sum(1 for r in self._runs.values() if r.state in ACTIVE)

    # ----------------------------------------------------------------- API
    def create(self, spec: RunSpec | Mapping[str, Any], lockstep_with: str | None = None, *,
               cycle: Cycle | None = None) -> list[str]:
        """Start a run; returns [run_id] or, with `lockstep_with` (a controller name), [main_id,
        baseline_id]: the baseline runs that controller on the same scenario, seed, steps and rate,
        stepped in the same worker thread in lockstep; every command sent to either applies to both.
        `cycle` injects shifts in turn every period after the scenario's last shift (the demo run).

        `spec`: a `RunSpec`, or a POST /runs body as a dict (checked and converted by the same
        `server.schemas.run_spec` as the HTTP edge). Raises ValueError / ScenarioError naming the
        field, RunLimitError at the limit.
        """
        if not isinstance(spec, RunSpec):
            spec = run_spec(spec)
        specs = [spec]
        if lockstep_with is not None:
            try:
                specs.append(dataclasses.replace(spec, controller=controller_name(lockstep_with)))
            except ValueError as e:
                raise ValueError(f"lockstep_with: {e}") from None
        with self._lock:
            if self._closed:
                raise ConflictError("the service is shutting down")
            if self._active() + len(specs) > self.max_runs:
                raise RunLimitError(f"limit reached: {self._active()} of {self.max_runs} runs active; "
                                    "stop one (POST /runs/{id}/stop) and retry")
            # Everything that can fail (files, the summary, the thread) happens before the run is
            # registered: a refused run leaves nothing behind, holds no slot, lists nowhere.
            self._check_storage()
            runs: list[Run] = []
            try:
                for s in specs:
                    r = self._new_run(s)
                    runs.append(r)
                    self._open_recorder(r)
                if len(runs) == 2:
                    runs[0].paired_with, runs[1].paired_with = runs[1].id, runs[0].id
                for r in runs:
                    archive.write_summary(r, strict=True)
                w = Worker(runs, self._loop_factory, cycle, close_files=self._close_files,
                           on_exit=self._worker_done, save_summary=archive.write_summary)
                for r in runs:
                    self._runs[r.id] = r
                    self._workers[r.id] = w
                w.start()
            except BaseException as e:
                for r in runs:
                    self._runs.pop(r.id, None)
                    self._workers.pop(r.id, None)
                    self._discard(r)
                if isinstance(e, OSError):
                    raise storage_error(e, "the files of a new run") from None
                raise
        return [r.id for r in runs]

    def _discard(self, run: Run) -> None:
        """Undo a run that never started: close and remove its files."""
        try:
            self._close_files(run, write_summary=False)
        except Exception:
            log.exception("run %s: closing the files of a refused run failed", run.id)
        for path in (run.files.telemetry, run.files.recording, run.files.summary):
            try:
                os.remove(path)
            except OSError:
                pass

    def list(self) -> builtins.list[dict]:
        """All runs kept in memory, oldest first (metrics: the last computed, may be null)."""
        with self._lock:
            runs = list(self._runs.values())
        return [r.summary(with_metrics=False) for r in runs]

    def get(self, run_id: str) -> dict:
        """{"id","state","t","metrics","error","scenario","controller","model","seed","steps","rate_hz",
        "paired_with", "shifts", "created", "ended", "rerun_live_url"}."""
        return self._get(run_id).summary()

    def command(self, run_id: str, cmd: Command) -> dict:
        """Apply a command (`server.commands`: Pause, Resume, Stop, InjectShift) between two steps and
        return its answer ({"state": ...}; InjectShift: {"applies_at": t})."""
        run = self._get(run_id)
        if not isinstance(cmd, COMMANDS):
            raise TypeError(f"command: not a command: {cmd!r}")
        with self._lock:
            w = self._workers.get(run.id)
        if w is None or not w.is_alive() or run.state in FINAL:
            raise ConflictError(f"run is {run.state}; it takes no more commands")
        p = Pending(cmd)
        if threading.current_thread() is w:   # from a subscriber callback: between steps already
            w.apply(p)
        else:
            w.q.put(p)
            deadline = time.monotonic() + COMMAND_TIMEOUT_S
            while not p.done.wait(0.05):
                if not w.is_alive() and not p.done.is_set():
                    p.cancelled = True
                    raise ConflictError(f"run is {run.state}; it takes no more commands")
                if time.monotonic() > deadline:
                    p.cancelled = True
                    raise ConflictError(f"run did not take the command within {COMMAND_TIMEOUT_S:g} s "
                                        "(still starting?)")
        if p.error is not None:
            raise p.error
        if isinstance(cmd, Stop) and threading.current_thread() is not w:
            w.join(COMMAND_TIMEOUT_S)   # the files are closed (footer written) when stop returns
        assert p.result is not None
        return p.result

    def subscribe(self, run_id: str, callback: Callback) -> Callable[[], None]:
        """Call `callback(event, data)` from the worker thread for "step" (a `server.run.StepEvent`:
        the record and its encoded JSON), "shift" and "state" (dicts) events. Returns the unsubscribe
        function. Keep the callback cheap; if it raises it is dropped (the run goes on)."""
        run = self._get(run_id)
        with run.sub_lock:
            if len(run.subscribers) >= MAX_SUBSCRIBERS:
                raise RunLimitError(f"run {run_id} already has {MAX_SUBSCRIBERS} subscribers (streams); close one")
            self._next_sub += 1
            token = self._next_sub
            run.subscribers[token] = callback

        def unsubscribe() -> None:
            with run.sub_lock:
                run.subscribers.pop(token, None)

        return unsubscribe

    def subscriber_count(self, run_id: str) -> int:
        return len(self._get(run_id).subscribers)

    def telemetry(self, run_id: str, since: int = 0, limit: int = 1000) -> builtins.list[dict]:
        """Step records number since .. since + limit - 1 (those that exist), as JSON dicts."""
        return [json.loads(s) for s in self.telemetry_json(run_id, since, limit)]

    def telemetry_json(self, run_id: str, since: int = 0, limit: int = 1000) -> builtins.list[str]:
        """The same records, each already encoded as JSON (what the HTTP API sends)."""
        run = self._get(run_id)
        try:
            return run.store.read(since, limit)
        except OSError as e:
            raise storage_error(e, f"the telemetry file of run {run.id}") from None

    def recording_path(self, run_id: str) -> str:
        """The run's .rrd path (the file may still be growing while the run is active); 503 when the
        file is gone (a removed data dir)."""
        run = self._get(run_id)
        if not self.record:
            raise ConflictError("this service runs without recordings")
        if not os.path.exists(run.files.recording):
            raise StorageUnavailable(f"data_dir: the recording file of run {run.id} is missing "
                                     "(was the data dir removed?)")
        return run.files.recording

    def recording_file(self, run_id: str) -> tuple[str, bool]:
        """(path, temporary) of a file holding the run's complete recording: its own .rrd once the run
        has ended; for a live run, a snapshot written now beside it, which verifies (the live file
        has no footer yet): the caller removes it when done. 503/507 for storage faults."""
        path = self.recording_path(run_id)
        rec = self._get(run_id).recorder
        if rec is None:
            return path, False
        fd, snap = tempfile.mkstemp(prefix=f".{run_id}.", suffix=".rrd.snapshot", dir=self.data_dir)
        os.close(fd)
        try:
            rec.snapshot(snap)
        except BaseException as e:
            try:
                os.remove(snap)
            except OSError:
                pass
            if isinstance(e, OSError):
                raise storage_error(e, f"a snapshot of the recording of run {run_id}") from None
            raise
        return snap, True

    def workers_alive(self) -> int:
        with self._lock:
            return len({id(w) for w in self._workers.values() if w.is_alive()})

    def counts(self) -> dict:
        with self._lock:
            runs = list(self._runs.values())
        out: dict[str, int] = {}
        for r in runs:
            out[r.state] = out.get(r.state, 0) + 1
        return out

    def __len__(self) -> int:
        return len(self._runs)

    def shutdown(self, timeout: float = 10.0) -> None:
        """Stop every run, wait for the workers, close every file (footers written). Idempotent."""
        with self._lock:
            self._closed = True
            workers = list({id(w): w for w in self._workers.values()}.values())
        for w in workers:
            w.request_stop()
        deadline = time.monotonic() + timeout
        for w in workers:
            if w.ident is not None:   # started (a refused run's worker never is, and is never listed)
                w.join(max(0.0, deadline - time.monotonic()))
        with self._lock:
            runs = list(self._runs.values())
        for r in runs:
            if r.state in ACTIVE:   # a worker that did not stop in time (a long step): close anyway
                try:
                    r.set_state("stopped", "service stopped",
                                before_publish=functools.partial(self._close_files, r, "stopped"))
                except Exception:   # the service must still end
                    log.exception("run %s: closing at shutdown failed", r.id)
