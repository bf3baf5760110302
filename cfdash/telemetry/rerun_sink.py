"""The Rerun recording of one run: every rerun-sdk call of the project lives in this module.

One `RecordingStream` per run (application id ``cfdash``, recording id = the run id) writes a file
``<path>`` and, optionally, serves it live over gRPC on 127.0.0.1. Time is the sequence timeline
``step`` (the record's ``t``). Step records are buffered and sent as columns (`send_columns`) every
`flush_every` steps or `flush_sec` seconds, whichever comes first: logging one row at a time costs
tens of microseconds per entity and step; a column send costs ~0.3 ms per entity and *batch*,
so the series are grouped into few entities (several series each) and batches are large.

Entity layout (SPEC section 7) and the default blueprint built from it:

    /timeseries/state/x                    Scalars x1, x2 (true state)    view "state vs reference"
    /timeseries/state/reference_estimate   Scalars r, x1 estimate, x2 estimate
    /timeseries/input/u                    Scalars u, +u_max, -u_max      view "input vs bounds"
    /timeseries/surprise/values            raw, normalised, smoothed surprise, alpha, eta
                                                                          view "surprise and alpha"
    /timeseries/cfi/values                 CFI, drift                     view "CFI"
    /timeseries/tightening/values          beta x1, beta x2, tightened x1 max, x2 max   view "tightening"
    /timeseries/qp/values                  QP iterations, solved (0/1), fallback, violation
    /timeseries/qp/timing_us               filter, adapt, QP build, QP solve, total (us)
    /phase/box                 LineStrips2D, static: the constraint box |x_i| <= x_max_i
    /phase/tight_box           LineStrips2D per step: the tightened box x_max - beta[0]
    /phase/state               Points2D per step: the true state (x1, x2)
    /phase/plan                LineStrips2D per step: the predicted plan over the horizon
    /events/shifts             TextLog per shift, at the step it applies

`close()` sends what is buffered, flushes and disconnects, which writes the file's footer. It is
idempotent, so the run manager may call it at the end of a run and again at service shutdown.
"""

from __future__ import annotations

import json
import math
import threading
import time
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cfdash.core.scenario import Scenario

from ..core.records import TIMING_FIELDS, StepRecord

APP_ID = "cfdash"
TIMELINE = "step"

# name -> (entity, number of columns, extractor(record) -> list of floats)
_SERIES: dict[str, tuple[str, list[str]]] = {
    "x": ("/timeseries/state/x", ["x1", "x2"]),
    "ref_est": ("/timeseries/state/reference_estimate", ["r (x1 reference)", "x1 estimate", "x2 estimate"]),
    "u": ("/timeseries/input/u", ["u", "+u_max", "-u_max"]),
    "surprise": ("/timeseries/surprise/values",
                 ["surprise (raw)", "surprise (normalised)", "surprise (smoothed)", "alpha", "eta"]),
    "cfi": ("/timeseries/cfi/values", ["CFI", "drift"]),
    "tightening": ("/timeseries/tightening/values",
                   ["beta x1", "beta x2", "tightened x1 max", "tightened x2 max"]),
    "qp": ("/timeseries/qp/values", ["QP iterations", "QP solved", "fallback", "violation"]),
    "timing": ("/timeseries/qp/timing_us", ["filter us", "adapt us", "qp build us", "qp solve us", "total us"]),
}
_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]


_WIDTH = {k: len(names) for k, (_e, names) in _SERIES.items()}
_SLICES: dict[str, slice] = {}
_o = 0
for _k, _w in _WIDTH.items():
    _SLICES[_k] = slice(_o, _o + _w)
    _o += _w
N_COLS = _o


def _row(rec: StepRecord) -> list[float]:
    """One step record as the flat float row of the series, in `_SERIES` order."""
    b, tm = rec.bounds, rec.timing
    return [rec.x[0], rec.x[1], rec.r, rec.x_hat[0], rec.x_hat[1], rec.u, b.u_max, -b.u_max,
            rec.surprise, rec.surprise_norm, rec.surprise_smoothed, rec.alpha, rec.eta,
            rec.cfi, rec.drift, rec.beta[0], rec.beta[1], b.x_tight[0], b.x_tight[1],
            float(rec.qp_iters), 1.0 if rec.qp_status == "solved" else 0.0, 1.0 if rec.fallback else 0.0,
            1.0 if rec.violation else 0.0, *(getattr(tm, k) for k in TIMING_FIELDS)]


def _box(xm: np.ndarray) -> np.ndarray:
    a, b = float(xm[0]), float(xm[1])
    return np.array([[-a, -b], [a, -b], [a, b], [-a, b], [-a, -b]], dtype=np.float32)


def default_blueprint() -> rrb.Blueprint:
    """SPEC section 7: five time-series views and the 2-D phase plane, plus the shift log."""
    ts = [
        rrb.TimeSeriesView(origin="/timeseries/state", name="state vs reference"),
        rrb.TimeSeriesView(origin="/timeseries/input", name="input vs bounds"),
        rrb.TimeSeriesView(origin="/timeseries/surprise", name="surprise and alpha"),
        rrb.TimeSeriesView(origin="/timeseries/cfi", name="CFI"),
        rrb.TimeSeriesView(origin="/timeseries/tightening", name="tightening"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*ts),
            rrb.Vertical(rrb.Spatial2DView(origin="/phase", name="phase plane"),
                         rrb.TimeSeriesView(origin="/timeseries/qp", name="QP and timing"),
                         rrb.TextLogView(origin="/events", name="shifts"),
                         row_shares=[3, 1, 1]),
            column_shares=[3, 2]),
        collapse_panels=True)


class RerunSink:
    """A step sink that records one run to an .rrd file (and optionally serves it live).

    Args:
        path: the .rrd file to write (created or truncated).
        run_id: used as the Rerun recording id.
        scenario: for the static constraint box and the description text.
        controller: the controller name, written as a text-log entry.
        live_grpc_port: if given, also serve the stream on ``rerun+http://127.0.0.1:PORT/proxy``.

    `__call__(record)` buffers one step record (SPEC section 7); `on_shift(event)` logs a shift
    (`{"t", "at", "target", ...}`) as a text-log entry at the step it applies; `close()` flushes,
    disconnects and so writes the footer (idempotent). Thread-safe: the worker thread calls
    `__call__`/`on_shift`, a shutdown path may call `close()` from another thread.
    """

    # Every chunk sent costs ~850 bytes of RAM until close (the footer's manifest), so batches are
    # large: 256 steps, or 5 s (0.25 s when a live viewer may be watching). At 20 Hz that is about
    # 90 bytes per step; at full speed about 40.
    flush_every = 256
    flush_sec = 5.0
    live_flush_sec = 0.25

    def __init__(self, path: str, run_id: str, scenario: Scenario, controller: str,
                 live_grpc_port: int | None = None):
        self.path = path
        self.run_id = run_id
        self.live_url: str | None = None
        self._lock = threading.Lock()
        self._closed = False
        # preallocated column buffers: one row per buffered step
        self._n = 0
        self._steps = np.empty(self.flush_every, dtype=np.int64)
        self._vals = np.empty((self.flush_every, N_COLS))
        self._tight = np.empty((self.flush_every, 5, 2), dtype=np.float32)
        self._plans: np.ndarray | None = None     # (flush_every, N + 1, 2), sized by the first plan
        self._last_send = time.monotonic()
        self._n_steps = 0
        rec = rr.RecordingStream(APP_ID, recording_id=run_id, make_default=False, make_thread_default=False)
        sinks: list[Any] = [rr.FileSink(path)]
        if live_grpc_port is not None:
            # the server keeps recent data for late viewers: cap it, a run may go on for days
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(live_grpc_port),
                                           server_memory_limit="64MiB"))
            self.live_url = f"rerun+http://127.0.0.1:{int(live_grpc_port)}/proxy"
            self.flush_sec = self.live_flush_sec
        rec.set_sinks(*sinks, default_blueprint=default_blueprint())
        self._rec = rec
        self._log_static(scenario, controller)

    # ------------------------------------------------------------------ static
    def _log_static(self, sc: Scenario, controller: str) -> None:
        rec = self._rec
        for entity, names in _SERIES.values():
            cols = [_COLORS[i % len(_COLORS)] for i in range(len(names))]
            for i, n in enumerate(names):
                if "max" in n:   # bounds in grey
                    cols[i] = (128, 128, 128)
            rec.log(entity, rr.SeriesLines(colors=cols, names=names, widths=[1.5] * len(names)), static=True)
        rec.log("/phase/box", rr.LineStrips2D([_box(sc.x_max)], colors=[(200, 60, 60)], radii=[0.01]),
                static=True)
        rec.log("/events/run", rr.TextLog(
            f"run {self.run_id}: scenario {sc.name!r}, controller {controller!r}; "
            f"scenario = {json.dumps(sc.to_dict())}", level=rr.TextLogLevel.INFO), static=True)

    # ------------------------------------------------------------------ per step
    def __call__(self, record: StepRecord) -> None:
        with self._lock:
            if self._closed:
                return
            if self._n == len(self._steps):
                self._grow()
            i = self._n
            self._steps[i] = record.t
            row = _row(record)
            self._vals[i] = row
            self._tight[i] = _box(np.asarray(record.bounds.x_tight, dtype=float))
            xp = record.plan.x if record.plan is not None else None
            if self._plans is None:
                self._plans = np.empty((len(self._steps), (len(xp) if xp else 0) + 1, 2), dtype=np.float32)
            P = self._plans[i]
            P[0] = row[3:5] if not math.isnan(row[3]) else row[0:2]     # the plan starts at the estimate
            if xp is not None and len(xp) + 1 == P.shape[0]:
                P[1:] = xp
            else:
                P[1:] = P[0]
            self._n += 1
            self._n_steps += 1
            if self._n >= self.flush_every or time.monotonic() - self._last_send >= self.flush_sec:
                self._send_locked()

    def _grow(self) -> None:   # flush_every was raised after construction
        n = max(self.flush_every, 2 * len(self._steps))
        self._steps = np.resize(self._steps, n)
        self._vals = np.resize(self._vals, (n, N_COLS))
        self._tight = np.resize(self._tight, (n, 5, 2))
        if self._plans is not None:
            self._plans = np.resize(self._plans, (n, *self._plans.shape[1:]))

    def on_shift(self, event: dict) -> None:
        """Log a shift as a text-log entry at the step it applies (`event["at"]`)."""
        with self._lock:
            if self._closed:
                return
            at = int(event.get("at", event.get("t", 0)))
            rec = self._rec
            rec.set_time(TIMELINE, sequence=at)
            rec.log("/events/shifts", rr.TextLog(f"shift at step {at}: {json.dumps(event)}",
                                                 level=rr.TextLogLevel.WARN))
            rec.reset_time()

    def note(self, step: int, text: str, level: str = "INFO") -> None:
        """A free text-log entry on the run's event log (state changes, errors)."""
        with self._lock:
            if self._closed:
                return
            self._rec.set_time(TIMELINE, sequence=int(step))
            self._rec.log("/events/run", rr.TextLog(text, level=level))
            self._rec.reset_time()

    def _send_locked(self) -> None:
        n = self._n
        if n == 0:
            return
        rec = self._rec
        # copies: the buffers are reused and Rerun may hold on to the arrays it is given
        idx = [rr.TimeColumn(TIMELINE, sequence=self._steps[:n].copy())]
        vals = self._vals[:n].copy()
        for key, (entity, _names) in _SERIES.items():
            rec.send_columns(entity, indexes=idx, columns=rr.Scalars.columns(scalars=np.ascontiguousarray(vals[:, _SLICES[key]])))
        ones = np.ones(n, dtype=np.int32)
        # uniform-length strips go in as one (n, k, 2) array: 25x faster than a list of strips
        rec.send_columns("/phase/tight_box", indexes=idx,
                         columns=rr.LineStrips2D.columns(strips=self._tight[:n].copy()).partition(lengths=ones))
        rec.send_columns("/phase/state", indexes=idx,
                         columns=rr.Points2D.columns(positions=vals[:, 0:2].astype(np.float32))
                         .partition(lengths=ones))
        if self._plans is not None:
            rec.send_columns("/phase/plan", indexes=idx,
                             columns=rr.LineStrips2D.columns(strips=self._plans[:n].copy()).partition(lengths=ones))
        self._n = 0
        self._last_send = time.monotonic()

    def flush(self) -> None:
        """Send the buffered steps now (the file is written by Rerun's own batcher shortly after)."""
        with self._lock:
            if not self._closed:
                self._send_locked()
                self._rec.flush(timeout_sec=5.0)

    @property
    def steps_logged(self) -> int:
        return self._n_steps

    def close(self) -> None:
        """Send what is buffered, flush and disconnect (writes the footer). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._send_locked()
                self._rec.flush(timeout_sec=10.0)
            finally:
                self._rec.disconnect()
