"""One run's state, shared by its worker thread (the only writer) and the readers; the loop's sink.

The run is the one sink its `ClosedLoop` is given. Each step record goes, in this order:
the shifts due at its step are attached (a copy: records are frozen), the record is encoded once
and persisted (`TelemetryStore`), buffered for the recording (`RerunSink`) and handed to the
subscribers with its encoded JSON (`StepEvent`). One sink rather than the loop's list of
store, recorder and subscribers: they all need the record with its shifts and the one encoding.

A subscriber's exception is caught, logged and the subscriber dropped: it can never stop a run.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cfdash.core.records import RunSpec, StepRecord
from cfdash.telemetry.store import TelemetryStore, encode

from .limits import METRICS_DUTY

log = logging.getLogger("cfdash.server")

ACTIVE = ("running", "paused")
FINAL = ("finished", "stopped", "failed")
PUBLIC_SPEC_KEYS = ("scenario", "controller", "model", "seed", "steps", "rate_hz")


@dataclass(frozen=True, slots=True)
class StepEvent:
    """The data of a "step" event: the record and its JSON (what the store wrote; the SSE sends it)."""

    record: StepRecord
    json: str


Callback = Callable[[str, Any], None]   # (event, data): "step" StepEvent, "shift" / "state" dict


@dataclass(frozen=True, slots=True)
class RunFiles:
    """Where a run's files live under the data dir."""

    telemetry: str      # <id>.jsonl
    recording: str      # <id>.rrd
    summary: str        # <id>.json


class Run:
    """The state of one run. `spec` is None for a run of an earlier process (archived: read-only)."""

    def __init__(self, run_id: str, spec: RunSpec | None, public: dict[str, Any], scenario_spec: dict,
                 files: RunFiles, store: TelemetryStore | None = None):
        self.id = run_id
        self.spec = spec
        self.public = public                   # the spec as the API shows it
        self.scenario_spec = scenario_spec
        self.files = files
        self.state = "running"
        self.error: str | None = None
        self.paired_with: str | None = None
        self.loop: Any = None
        self.t = 0
        self.created = time.time()
        self.ended: float | None = None
        self.shifts: list[dict] = []
        self.lock = threading.RLock()          # held by the worker during a step; readers of the loop take it
        self.subscribers: dict[int, Callback] = {}
        self.sub_lock = threading.Lock()
        self.store = store if store is not None else TelemetryStore(files.telemetry)
        self.recorder: Any = None
        self.live_url: str | None = None
        self.grpc_port: int | None = None
        self.last_metrics: dict | None = None
        self._metrics_at = -1.0
        self.metrics_t = -1
        self._metrics_cost = 0.0
        self._pending_shift: list[dict] = []

    # --- the loop's sink (worker thread) ---
    def __call__(self, rec: StepRecord) -> None:
        if self._pending_shift:
            due = [e for e in self._pending_shift if e["at"] <= rec.t]
            if due:
                rec = rec.with_shifts(due)
                self._pending_shift = [e for e in self._pending_shift if e["at"] > rec.t]
        line = self.store.append(rec)
        if self.recorder is not None:
            self.recorder(rec)
        self.t = rec.t + 1
        if self.subscribers:
            self.publish("step", StepEvent(rec, line))

    def on_shift(self, event: dict) -> None:
        ev = {"run_id": self.id, **event}
        self.shifts.append(ev)
        self._pending_shift.append(ev)
        if self.recorder is not None:
            self.recorder.on_shift(event)
        self.publish("shift", ev)

    def publish(self, event: str, data: Any) -> None:
        with self.sub_lock:
            subs = list(self.subscribers.items())
        for token, cb in subs:
            try:
                cb(event, data)
            except Exception:   # a subscriber must never stop the loop
                log.exception("run %s: subscriber %d failed on %r; dropped", self.id, token, event)
                with self.sub_lock:
                    self.subscribers.pop(token, None)

    def set_state(self, state: str, error: str | None = None,
                  before_publish: Callable[[], None] | None = None) -> None:
        """Change state, log it in the recording, run `before_publish` (closing the files), tell
        the subscribers: whoever sees a final state finds the files complete."""
        if state in FINAL:
            self.ended = time.time()
        if error is not None:
            self.error = error
        if state not in FINAL:
            self.state = state
        if self.recorder is not None:
            try:
                self.recorder.note(max(self.t - 1, 0), f"state: {state}" + (f" ({error})" if error else ""),
                                   "ERROR" if state == "failed" else "INFO")
            except Exception:   # the recording is a record of the run, not a reason to stop it
                log.exception("run %s: could not log the state change", self.id)
        if before_publish is not None:
            before_publish()
        self.state = state
        self.publish("state", {"id": self.id, "state": state, "t": self.t, "error": self.error})

    # --- readers ---
    def metrics(self, force: bool = False) -> dict | None:
        """SPEC section-4 metrics of the run at its step `metrics_t` (the current step, normally).

        Recomputed whenever the run has moved on, except that the recomputation (which holds the
        run's lock, so the worker waits) may take at most `limits.METRICS_DUTY` of the time: on a
        long run (18 ms at 5x10^4 steps here) a poller gets metrics at most ten computations old
        and the run's pace does not suffer. `force`: now (the final metrics)."""
        if self.loop is None:
            return self.last_metrics
        if self.last_metrics is not None and self.metrics_t == self.t:
            return self.last_metrics
        now = time.monotonic()
        if not force and self.last_metrics is not None and now - self._metrics_at < self._metrics_cost / METRICS_DUTY:
            return self.last_metrics
        with self.lock:
            if self.loop is None or len(self.loop.metrics) == 0:
                return self.last_metrics
            t0 = time.perf_counter()
            m = json.loads(encode(self.loop.metrics.compute()))
            self._metrics_cost = time.perf_counter() - t0
            self.last_metrics, self._metrics_at, self.metrics_t = m, now, self.t
        return m

    def summary(self, with_metrics: bool = True) -> dict:
        m = self.metrics() if with_metrics else self.last_metrics
        mt = self.metrics_t   # read before t, which the worker moves on: metrics_t <= t
        return {"id": self.id, "state": self.state, "t": self.t, "metrics": m,
                "metrics_t": mt if mt >= 0 else None,
                "error": self.error, **{k: self.public.get(k) for k in PUBLIC_SPEC_KEYS},
                "paired_with": self.paired_with, "shifts": list(self.shifts),
                "created": self.created, "ended": self.ended, "rerun_live_url": self.live_url}
