"""The worker thread of a run (or of a lockstep pair): it owns the loop, steps it, paces it and
applies the run's commands between two steps.

While a paced run waits for its next tick it waits *on its command queue*, so a command is applied
at once, not a tick later. An exception inside a run marks it `failed` with the error and closes
its files; the service goes on.
"""

from __future__ import annotations

import functools
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cfdash.core.scenario import Shift

from . import limits
from .commands import Command, InjectShift, Pause, Resume, Stop
from .errors import ConflictError, RunLimitError, StorageError, describe
from .limits import MAX_LAG_S, SUMMARY_EVERY_S
from .run import ACTIVE, Run

log = logging.getLogger("cfdash.server")

# what a scenario whose numbers make no sense (a plant that cannot be fitted or that overflows) ends
# a run with: the run fails saying so, the log says so in a line
NUMERIC_FAILURES: tuple[type[BaseException], ...] = (np.linalg.LinAlgError, FloatingPointError, OverflowError)


@dataclass(frozen=True)
class Cycle:
    """Inject `shifts` in turn every `period` steps after the scenario's last shift (the demo run)."""

    period: int
    shifts: tuple[Shift, ...]

    def __post_init__(self) -> None:
        if isinstance(self.period, bool) or not isinstance(self.period, int) or self.period < 1 or not self.shifts:
            raise ValueError("cycle: needs a period >= 1 and at least one shift")


@dataclass
class Pending:
    """A command on its way to the worker, and its answer on the way back."""

    command: Command | None                 # None: only wakes the worker (shutdown)
    done: threading.Event = field(default_factory=threading.Event)
    result: dict[str, Any] | None = None
    error: Exception | None = None
    cancelled: bool = False                 # the caller gave up waiting: not applied


class Worker(threading.Thread):
    """Steps one run (or a lockstep pair, `runs[0]` the main one) and applies its commands between steps.

    Args:
        runs: the run, or the pair; every command applies to all of them.
        loop_factory: `run -> loop` (a `ClosedLoop` with the run as its sink).
        close_files: `(run, final state)`, called before the final state is published.
        on_exit: called with the worker when it is done.
    """

    def __init__(self, runs: Sequence[Run], loop_factory: Callable[[Run], Any], cycle: Cycle | None,
                 close_files: Callable[[Run, str], None], on_exit: Callable[[Worker], None],
                 save_summary: Callable[[Run], None] | None = None):
        super().__init__(name=f"run-{runs[0].id}", daemon=True)
        spec = runs[0].spec
        assert spec is not None   # only archived runs have none, and they never run
        self.runs = list(runs)
        self.rate_hz = spec.rate_hz
        self.steps = spec.steps
        self.cycle = cycle
        self.loop_factory = loop_factory
        self.close_files = close_files
        self.on_exit = on_exit
        self.save_summary = save_summary
        self._saved_at = time.monotonic()
        self.q: queue.Queue[Pending] = queue.Queue()
        self.paused = False
        self.stopping = False
        self._next = 0.0
        self._cycle_i = 0
        self._cycle_next: int | None = None
        self.live_shifts = 0                # injected by commands (the demo's cycle is not counted)

    def request_stop(self) -> None:
        """Stop at the next step boundary (shutdown), waking a waiting worker."""
        self.stopping = True
        self.q.put(Pending(None, cancelled=True))

    # --- commands ---
    def apply(self, p: Pending) -> None:
        """Apply a command now (on this thread) and answer it."""
        if p.cancelled or p.command is None:
            return
        try:
            p.result = self._do(p.command)
        except Exception as e:   # the answer goes back to the caller
            p.error = e
        else:
            self._save()   # the state and shifts on disk as they are now (a kill -9 keeps them)
        finally:
            p.done.set()

    def _save(self) -> None:
        self._saved_at = time.monotonic()
        if self.save_summary is not None:
            for r in self.runs:
                self.save_summary(r)

    def _do(self, cmd: Command) -> dict[str, Any]:
        state = self.runs[0].state
        match cmd:
            case Stop():
                if state not in ACTIVE:
                    raise ConflictError(f"run is {state}; only a running or paused run can be stopped")
                self.stopping = True
                return {"state": "stopped"}
            case Pause():
                if state != "running":
                    raise ConflictError(f"run is {state}; only a running run can be paused")
                self.paused = True
                for r in self.runs:
                    r.set_state("paused")
                return {"state": "paused"}
            case Resume():
                if state != "paused":
                    raise ConflictError(f"run is {state}; only a paused run can be resumed")
                self.paused = False
                for r in self.runs:
                    r.set_state("running")
                self._next = time.monotonic()
                return {"state": "running"}
            case InjectShift(shift=shift):
                if state not in ACTIVE:
                    raise ConflictError(f"run is {state}; shifts go to a running or paused run")
                if self.live_shifts >= limits.MAX_LIVE_SHIFTS:
                    raise RunLimitError(f"limit reached: {self.live_shifts} shifts injected into this run "
                                        f"(at most {limits.MAX_LIVE_SHIFTS}); start a new run")
                self.live_shifts += 1
                at = None
                for r in self.runs:
                    with r.lock:
                        at = r.loop.inject(shift)
                return {"applies_at": at}
        raise TypeError(f"not a command: {cmd!r}")

    def _drain(self) -> None:
        while True:
            try:
                p = self.q.get_nowait()
            except queue.Empty:
                return
            self.apply(p)

    def _wait(self, until: float) -> None:
        """Sleep until `until` (monotonic) while applying the commands that arrive."""
        while not self.stopping:
            rem = until - time.monotonic()
            if rem <= 0:
                return
            try:
                p = self.q.get(timeout=min(rem, 1.0))   # bounded: a slow pace never overflows a timeout
            except queue.Empty:
                continue
            self.apply(p)
            if self.paused:
                return

    # --- the loop ---
    def _build(self) -> None:
        for r in self.runs:
            r.loop = self.loop_factory(r)
        if self.cycle is not None:
            spec = self.runs[0].spec
            last = max((s.at for s in spec.scenario.shifts), default=0) if spec is not None else 0
            self._cycle_next = last + self.cycle.period

    def _step_all(self) -> None:
        for r in self.runs:
            with r.lock:
                r.loop.step()
        if self.cycle is not None and self._cycle_next is not None and self.runs[0].t >= self._cycle_next:
            sh = self.cycle.shifts[self._cycle_i % len(self.cycle.shifts)]
            self._cycle_i += 1
            self._cycle_next += self.cycle.period
            for r in self.runs:
                with r.lock:
                    r.loop.inject(sh)
            self._save()

    def run(self) -> None:
        final, error = "finished", None
        try:
            self._build()
            period = 1.0 / self.rate_hz if self.rate_hz else 0.0
            self._next = time.monotonic()
            while True:
                self._drain()
                if self.stopping:
                    final = "stopped"
                    break
                if self.paused:
                    try:
                        self.apply(self.q.get(timeout=0.5))
                    except queue.Empty:
                        pass
                    continue
                if self.steps is not None and self.runs[0].t >= self.steps:
                    break
                self._step_all()
                if time.monotonic() - self._saved_at >= SUMMARY_EVERY_S:
                    self._save()
                if period:
                    # Keep the average pace: a late step is caught up by the next ones, unless the
                    # backlog exceeds MAX_LAG_S (a long stall): then the schedule restarts from now.
                    self._next += period
                    now = time.monotonic()
                    if self._next < now - MAX_LAG_S:
                        self._next = now
                    self._wait(self._next)
        except Exception as e:   # a crash marks the run failed, never the service
            final, error = "failed", describe(e)
            if isinstance(e, (OSError, StorageError, *NUMERIC_FAILURES)):   # not a bug: no traceback
                log.error("run %s failed: %s", self.runs[0].id, error)
            else:
                log.exception("run %s failed", self.runs[0].id)
        finally:
            self._finish(final, error)

    def _finish(self, final: str, error: str | None) -> None:
        for r in self.runs:
            try:
                r.metrics(force=True)
            except Exception:   # the last metrics are a nicety; the run must still end
                log.exception("run %s: metrics failed", r.id)
            try:
                r.set_state(final, error, before_publish=functools.partial(self.close_files, r, final))
            except Exception:   # e.g. a full disk while closing: still end the run
                log.exception("run %s: closing failed", r.id)
                r.state = final
            with r.lock:
                # a finished run keeps its summary and files, not its controller nor its scenario
                # (the summary file has it): the history of runs stays small however big they were
                r.loop = None
                r.spec = None
                r.scenario_spec = {}
        # anyone still waiting for an answer gets a refusal
        while True:
            try:
                p = self.q.get_nowait()
            except queue.Empty:
                break
            p.error = ConflictError(f"run is {final}")
            p.done.set()
        self.on_exit(self)
