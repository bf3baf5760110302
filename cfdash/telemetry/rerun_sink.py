"""The Rerun recording of one run: every rerun-sdk call of the project lives in this module.

One `RecordingStream` per run (application id ``cfdash``, recording id = the run id) writes a file
``<path>`` and, optionally, serves it live over gRPC on 127.0.0.1. Time is the sequence timeline
``step`` (the record's ``t``). Step records are buffered and sent as columns (`send_columns`) every
`flush_every` steps or `flush_sec` seconds, whichever comes first: logging one row at a time costs
tens of microseconds per entity and step, a column send costs about the same per *batch*.

Entity layout (SPEC section 7) and the default blueprint built from it:

    /timeseries/state/x        Scalars (x1, x2), true state       -- view "state vs reference"
    /timeseries/state/x_hat    Scalars (x1_hat, x2_hat)
    /timeseries/state/r        Scalars (r)
    /timeseries/input/u        Scalars (u)                        -- view "input vs bounds"
    /timeseries/input/bounds   Scalars (+u_max, -u_max)
    /timeseries/surprise/*     raw, norm, smoothed, alpha, eta    -- view "surprise and alpha"
    /timeseries/cfi/*          cfi, drift                         -- view "CFI"
    /timeseries/tightening/*   beta (2), x_tight (2)              -- view "tightening"
    /timeseries/qp/*           iters, status_ok, fallback, violation, timing_us (5)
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

APP_ID = "cfdash"
TIMELINE = "step"

# name -> (entity, number of columns, extractor(record) -> list of floats)
_SERIES: dict[str, tuple[str, list[str]]] = {
    "x": ("/timeseries/state/x", ["x1", "x2"]),
    "x_hat": ("/timeseries/state/x_hat", ["x1 estimate", "x2 estimate"]),
    "r": ("/timeseries/state/r", ["r (x1 reference)"]),
    "u": ("/timeseries/input/u", ["u"]),
    "u_bounds": ("/timeseries/input/bounds", ["+u_max", "-u_max"]),
    "surprise": ("/timeseries/surprise/raw", ["surprise (raw)"]),
    "surprise_norm": ("/timeseries/surprise/norm", ["surprise (normalised)"]),
    "surprise_smoothed": ("/timeseries/surprise/smoothed", ["surprise (smoothed)"]),
    "alpha": ("/timeseries/surprise/alpha", ["alpha"]),
    "eta": ("/timeseries/surprise/eta", ["eta"]),
    "cfi": ("/timeseries/cfi/cfi", ["CFI"]),
    "drift": ("/timeseries/cfi/drift", ["drift"]),
    "beta": ("/timeseries/tightening/beta", ["beta x1", "beta x2"]),
    "x_tight": ("/timeseries/tightening/x_tight", ["tightened x1 max", "tightened x2 max"]),
    "qp_iters": ("/timeseries/qp/iters", ["QP iterations"]),
    "qp_ok": ("/timeseries/qp/ok", ["QP solved"]),
    "fallback": ("/timeseries/qp/fallback", ["fallback"]),
    "violation": ("/timeseries/qp/violation", ["violation"]),
    "timing": ("/timeseries/qp/timing_us", ["filter us", "adapt us", "qp build us", "qp solve us", "total us"]),
}
_TIMING_KEYS = ("filter_us", "adapt_us", "qp_build_us", "qp_solve_us", "total_us")
_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189)]


def _f(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _row(rec: dict) -> dict[str, list[float]]:
    b = rec.get("bounds") or {}
    um = _f(b.get("u_max"))
    tm = rec.get("timing") or {}
    return {
        "x": [_f(v) for v in rec["x"]], "x_hat": [_f(v) for v in rec.get("x_hat", (math.nan, math.nan))],
        "r": [_f(rec.get("r"))], "u": [_f(rec.get("u"))], "u_bounds": [um, -um],
        "surprise": [_f(rec.get("surprise"))], "surprise_norm": [_f(rec.get("surprise_norm"))],
        "surprise_smoothed": [_f(rec.get("surprise_smoothed"))], "alpha": [_f(rec.get("alpha"))],
        "eta": [_f(rec.get("eta"))], "cfi": [_f(rec.get("cfi"))], "drift": [_f(rec.get("drift"))],
        "beta": [_f(v) for v in rec.get("beta", (math.nan, math.nan))],
        "x_tight": [_f(v) for v in b.get("x_tight", (math.nan, math.nan))],
        "qp_iters": [_f(rec.get("qp_iters"))], "qp_ok": [1.0 if rec.get("qp_status") == "solved" else 0.0],
        "fallback": [1.0 if rec.get("fallback") else 0.0], "violation": [1.0 if rec.get("violation") else 0.0],
        "timing": [_f(tm.get(k)) for k in _TIMING_KEYS],
    }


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

    flush_every = 64
    flush_sec = 0.25

    def __init__(self, path: str, run_id: str, scenario: Scenario, controller: str,
                 live_grpc_port: int | None = None):
        self.path = path
        self.run_id = run_id
        self.live_url: str | None = None
        self._lock = threading.Lock()
        self._closed = False
        self._rows: list[dict[str, list[float]]] = []
        self._steps: list[int] = []
        self._tight: list[np.ndarray] = []
        self._state: list[list[float]] = []
        self._plans: list[np.ndarray] = []
        self._last_send = time.monotonic()
        self._n_steps = 0
        rec = rr.RecordingStream(APP_ID, recording_id=run_id, make_default=False, make_thread_default=False)
        sinks: list[Any] = [rr.FileSink(path)]
        if live_grpc_port is not None:
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(live_grpc_port)))
            self.live_url = f"rerun+http://127.0.0.1:{int(live_grpc_port)}/proxy"
        rec.set_sinks(*sinks, default_blueprint=default_blueprint())
        self._rec = rec
        self._log_static(scenario, controller)

    # ------------------------------------------------------------------ static
    def _log_static(self, sc: Scenario, controller: str) -> None:
        rec = self._rec
        for key, (entity, names) in _SERIES.items():
            cols = [_COLORS[i % len(_COLORS)] for i in range(len(names))]
            if key == "u_bounds" or key == "x_tight":
                cols = [(128, 128, 128)] * len(names)
            rec.log(entity, rr.SeriesLines(colors=cols, names=names, widths=[1.5] * len(names)), static=True)
        rec.log("/phase/box", rr.LineStrips2D([_box(sc.x_max)], colors=[(200, 60, 60)], radii=[0.01]),
                static=True)
        rec.log("/events/run", rr.TextLog(
            f"run {self.run_id}: scenario {sc.name!r}, controller {controller!r}; "
            f"scenario = {json.dumps(sc.to_dict())}", level=rr.TextLogLevel.INFO), static=True)

    # ------------------------------------------------------------------ per step
    def __call__(self, record: dict) -> None:
        with self._lock:
            if self._closed:
                return
            t = int(record["t"])
            self._steps.append(t)
            self._rows.append(_row(record))
            b = record.get("bounds") or {}
            self._tight.append(_box(np.asarray(b.get("x_tight", b.get("x_max", (1.0, 1.0))), dtype=float)))
            x = record["x"]
            self._state.append([_f(x[0]), _f(x[1])])
            plan = record.get("plan")
            if plan is not None and plan.get("x"):
                xp = np.asarray(plan["x"], dtype=np.float32).reshape(-1, 2)
                xh = record.get("x_hat", x)
                self._plans.append(np.vstack([np.asarray(xh, dtype=np.float32).reshape(1, 2), xp]))
            else:
                self._plans.append(np.asarray([x], dtype=np.float32).reshape(1, 2))
            self._n_steps += 1
            if len(self._steps) >= self.flush_every or time.monotonic() - self._last_send >= self.flush_sec:
                self._send_locked()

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
        if not self._steps:
            return
        rec = self._rec
        steps = np.asarray(self._steps, dtype=np.int64)
        idx = [rr.TimeColumn(TIMELINE, sequence=steps)]
        for key, (entity, _names) in _SERIES.items():
            vals = np.asarray([r[key] for r in self._rows], dtype=np.float64)
            rec.send_columns(entity, indexes=idx, columns=rr.Scalars.columns(scalars=vals))
        n = len(steps)
        ones = [1] * n
        rec.send_columns("/phase/tight_box", indexes=idx,
                         columns=rr.LineStrips2D.columns(strips=self._tight).partition(lengths=ones))
        rec.send_columns("/phase/state", indexes=idx,
                         columns=rr.Points2D.columns(positions=np.asarray(self._state, dtype=np.float32))
                         .partition(lengths=ones))
        rec.send_columns("/phase/plan", indexes=idx,
                         columns=rr.LineStrips2D.columns(strips=self._plans).partition(lengths=ones))
        self._rows.clear(); self._steps.clear(); self._tight.clear(); self._state.clear(); self._plans.clear()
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
