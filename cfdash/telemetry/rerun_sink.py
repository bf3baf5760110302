"""The Rerun recording of one run: every rerun-sdk call of the project lives in this module.

One `RecordingStream` per run (application id ``cfdash``, recording id = the run id; a CLI or Python
run's is `recording_id(scenario, controller, model, seed)`, so runs that differ in any of them never
collide in one viewer or catalog) writes a file
``<path>`` and, optionally, serves it live over gRPC on 127.0.0.1. Time is the sequence timeline
``step`` (the record's ``t``). Step records are buffered and sent as columns (`send_columns`) every
`flush_every` steps or `flush_sec` seconds, whichever comes first: logging one row at a time costs
tens of microseconds per entity and step; a column send costs ~0.3 ms per entity and *batch*,
so the series are grouped into few entities (several series each) and batches are large.

Entity layout (SPEC section 7) and the default blueprint built from it, one scale per view:

    /timeseries/state/x                    Scalars x1, x2 (true state)    view "state vs reference"
    /timeseries/state/reference_estimate   Scalars r, x1 estimate, x2 estimate
    /timeseries/input/u                    Scalars u, +u_max, -u_max      view "input vs bounds"
    /timeseries/tightening/values          beta x1, beta x2, tightened x1 max, x2 max   view "tightening"
    /timeseries/surprise/values            raw, normalised, smoothed surprise (nats)    view "surprise"
    /timeseries/step_size/values           alpha, eta                     view "step size"
    /timeseries/cfi/values                 CFI (0..1)                     view "CFI"
    /timeseries/drift/values               drift ||theta[t+1] - theta[t]||              view "drift"
    /timeseries/hypothesis/<name>          P(name | data), one per hypothesis           view "hypothesis"
    /timeseries/qp/values                  QP iterations                  view "QP iterations"
    /timeseries/flags/values               QP solved, fallback, violation (0/1)         view "flags"
    /timeseries/timing/us                  filter, adapt, QP build, QP solve, total     view "timing (us)"
    /phase/box                 LineStrips2D, static: the constraint box |x_i| <= x_max_i
    /phase/tight_box           LineStrips2D per step: the tightened box x_max - beta[0]
    /phase/state               Points2D per step: the true state (x1, x2)
    /phase/plan                LineStrips2D per step: the predicted plan over the horizon
    /events/shifts             TextLog per shift, at the step it applies
    /events/hypothesis         TextLog per change of the adapted hypothesis
    /records                   AnyValues `record`: the step record's JSON (without the plan), one row per
                               step: what `cfdash export run.rrd` reads back (`cfdash.tables`)

`close()` sends what is buffered, flushes and disconnects, which writes the file's footer. It is
idempotent, so the run manager may call it at the end of a run and again at service shutdown.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import re
import threading
import time
from typing import Any

import msgspec
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cfdash.core.scenario import Scenario

from ..core.records import TIMING_FIELDS, StepRecord, encode_record

log = logging.getLogger("cfdash.telemetry")

APP_ID = "cfdash"
TIMELINE = "step"

RECORDS_ENTITY = "/records"        # cfdash.tables.RRD_RECORDS_ENTITY reads it back
HYPOTHESIS_ROOT = "/timeseries/hypothesis"


def recording_id(scenario: str, controller: str, model: str, seed: int) -> str:
    """The recording id of a run outside the server: unique per scenario, controller, model and seed."""
    return f"{scenario}-{controller}-{model}-seed{seed}"


# name -> (entity, series names); `_row` lists the values in this order
_SERIES: dict[str, tuple[str, list[str]]] = {
    "x": ("/timeseries/state/x", ["x1", "x2"]),
    "ref_est": ("/timeseries/state/reference_estimate", ["r (x1 reference)", "x1 estimate", "x2 estimate"]),
    "u": ("/timeseries/input/u", ["u", "+u_max", "-u_max"]),
    "surprise": ("/timeseries/surprise/values", ["surprise (raw)", "surprise (normalised)", "surprise (smoothed)"]),
    "step_size": ("/timeseries/step_size/values", ["alpha", "eta"]),
    "cfi": ("/timeseries/cfi/values", ["CFI"]),
    "drift": ("/timeseries/drift/values", ["drift"]),
    "tightening": ("/timeseries/tightening/values",
                   ["beta x1", "beta x2", "tightened x1 max", "tightened x2 max"]),
    "qp": ("/timeseries/qp/values", ["QP iterations"]),
    "flags": ("/timeseries/flags/values", ["QP solved", "fallback", "violation"]),
    "timing": ("/timeseries/timing/us", ["filter us", "adapt us", "qp build us", "qp solve us", "total us"]),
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


def _hyp_entity(name: str) -> str:
    return f"{HYPOTHESIS_ROOT}/{rr.escape_entity_path_part(name)}"


def _box(xm: np.ndarray) -> np.ndarray:
    a, b = float(xm[0]), float(xm[1])
    return np.array([[-a, -b], [a, -b], [a, b], [-a, b], [-a, -b]], dtype=np.float32)


def default_blueprint() -> rrb.Blueprint:
    """SPEC section 7: time-series views, one scale each (states, input, tightening margins, surprise
    in nats, step sizes, CFI, drift, hypothesis probabilities, QP iterations, 0/1 flags, microseconds),
    the 2-D phase plane, and the event log (shifts, hypothesis changes)."""
    ts = lambda origin, name: rrb.TimeSeriesView(origin=origin, name=name)
    left = [
        ts("/timeseries/state", "state vs reference"),
        ts("/timeseries/input", "input vs bounds"),
        ts("/timeseries/tightening", "tightening"),
        ts("/timeseries/surprise", "surprise"),
        ts("/timeseries/step_size", "step size (alpha, eta)"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*left),
            rrb.Vertical(rrb.Spatial2DView(origin="/phase", name="phase plane"),
                         rrb.Tabs(ts("/timeseries/cfi", "CFI"), ts(HYPOTHESIS_ROOT, "hypothesis"),
                                  ts("/timeseries/drift", "drift")),
                         rrb.Tabs(ts("/timeseries/qp", "QP iterations"), ts("/timeseries/flags", "flags"),
                                  ts("/timeseries/timing", "timing (us)")),
                         rrb.TextLogView(origin="/events", name="events"),
                         row_shares=[3, 2, 2, 1]),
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
        # the step records (JSON, no plan) for /records, their hypothesis scores, the hypotheses seen
        self._json: list[str] = []
        self._scores: list[dict[str, float] | None] = []
        self._hyp_names: list[str] = []
        self._hyp_last: str | None = None
        rec = new_stream(APP_ID, run_id)
        sinks: list[Any] = [rr.FileSink(path)]
        if live_grpc_port is not None:
            # the server keeps recent data for late viewers: cap it, a run may go on for days
            sinks.append(rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(live_grpc_port),
                                           server_memory_limit="64MiB"))
            self.live_url = f"rerun+http://127.0.0.1:{int(live_grpc_port)}/proxy"
            self.flush_sec = self.live_flush_sec
        try:
            set_sinks(rec, sinks, default_blueprint())
        except RuntimeError as e:   # e.g. a full disk: the errno back
            raise _os_error(e) from e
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
            self._json.append(encode_record(msgspec.structs.replace(record, plan=None)).decode())
            self._scores.append(record.hypothesis_scores)
            if record.hypothesis != self._hyp_last:
                if record.hypothesis is not None and (self._hyp_last is not None or record.hypothesis != "none"):
                    self._rec.set_time(TIMELINE, sequence=record.t)
                    self._rec.log("/events/hypothesis", rr.TextLog(
                        f"step {record.t}: hypothesis {self._hyp_last} -> {record.hypothesis}",
                        level=rr.TextLogLevel.INFO))
                    self._rec.reset_time()
                self._hyp_last = record.hypothesis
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
        self._send_hypotheses_locked(idx)
        rec.send_columns(RECORDS_ENTITY, indexes=idx, columns=rr.AnyValues.columns(record=self._json))
        self._json = []
        self._scores = []
        self._n = 0
        self._last_send = time.monotonic()

    def _send_hypotheses_locked(self, idx: list) -> None:
        """P(hypothesis) series, one entity per hypothesis seen so far (0 where a step does not list it)."""
        scores = self._scores
        if all(s is None for s in scores):
            return
        for s in scores:
            for name in s or ():
                if name not in self._hyp_names:
                    self._hyp_names.append(name)
                    self._rec.log(_hyp_entity(name), rr.SeriesLines(
                        colors=[_COLORS[(len(self._hyp_names) - 1) % len(_COLORS)]], names=[f"P({name})"],
                        widths=[1.5]), static=True)
        for name in self._hyp_names:
            v = np.array([(s or {}).get(name, 0.0) if s is not None else math.nan for s in scores])
            self._rec.send_columns(_hyp_entity(name), indexes=idx, columns=rr.Scalars.columns(scalars=v))

    def flush(self) -> None:
        """Send the buffered steps now (the file is written by Rerun's own batcher shortly after)."""
        with self._lock:
            if not self._closed:
                try:
                    self._send_locked()
                    self._rec.flush(timeout_sec=5.0)
                except RuntimeError as e:   # e.g. a full disk: the errno back
                    raise _os_error(e) from e

    def snapshot(self, dst: str) -> int:
        """A complete copy of the recording so far at `dst`, one that verifies (the live file gets its
        footer only when closed): the buffered steps are sent and flushed, then the file's readable
        chunks are written out (`repair_recording`). Returns the number of data chunks."""
        self.flush()
        return repair_recording(self.path, dst)

    @property
    def steps_logged(self) -> int:
        return self._n_steps

    close_timeout_s = 10.0

    def close(self, timeout: float | None = None) -> None:
        """Send what is buffered, flush and disconnect (writes the footer), then release the stream so
        that its threads end (`release_streams`). Idempotent.

        Bounded: Rerun's disconnect can block on a stalled disk, so the closing runs on a helper
        thread; if it has not returned within `timeout` (default `close_timeout_s`) the stream is
        left to it and `TimeoutError` is raised. Rerun's own I/O errors come back as `OSError`."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._send_locked()
            except Exception as e:   # e.g. a full disk: still disconnect below
                first: BaseException | None = _os_error(e)
            else:
                first = None
            rec, self._rec = self._rec, None  # type: ignore[assignment]
        errors: list[BaseException] = []
        held = [rec]      # the helper takes the last reference: the stream is dropped when it is done
        del rec

        def finish() -> None:
            stream = held.pop()
            try:
                stream.flush(timeout_sec=min(5.0, timeout or self.close_timeout_s))
            except Exception as e:
                errors.append(_os_error(e))
            try:
                stream.disconnect()
            except Exception as e:
                errors.append(_os_error(e))
            del stream
            release_streams()

        helper = threading.Thread(target=finish, name=f"rerun-close-{self.run_id}", daemon=True)
        helper.start()
        helper.join(timeout if timeout is not None else self.close_timeout_s)
        if helper.is_alive():
            raise TimeoutError(f"recording: Rerun did not close {self.path} within "
                               f"{timeout if timeout is not None else self.close_timeout_s:g} s")
        if first is not None:
            raise first
        if errors:
            raise errors[0]


# rerun-sdk keeps its streams in a registry behind a mutex. Creating a stream takes that mutex while
# holding the GIL; `flush_and_cleanup_orphaned_recordings` takes it (GIL released) and then waits
# for the streams' batchers, which need the GIL to drop the numpy-backed arrays they were sent:
# run concurrently, the two deadlock the process. This lock keeps them apart (a thread waiting on
# it releases the GIL).
_registry_lock = threading.Lock()


def new_stream(app_id: str, recording_id: str, **kw: Any) -> rr.RecordingStream:
    """A RecordingStream of its own (never the global or thread default), made under `_registry_lock`."""
    with _registry_lock:
        return rr.RecordingStream(app_id, recording_id=recording_id, make_default=False,
                                  make_thread_default=False, **kw)


def set_sinks(rec: rr.RecordingStream, sinks: list[Any], blueprint: rrb.Blueprint | Any) -> None:
    """`rec.set_sinks(*sinks, default_blueprint=blueprint)`, without its leak.

    rerun-sdk 0.41 builds the default blueprint on a stream of its own whose memory sink holds that
    stream (a cycle): it is never dropped, and keeps two threads per recording for the life of the
    process. Here the same steps are taken (`rerun.blueprint.api.create_in_memory_blueprint`), then
    the blueprint stream is disconnected once the sinks have its data, which breaks the cycle.
    `blueprint` may also be the chunks of a blueprint store (`repair_recording` copies a file's own)."""
    import rerun_bindings
    from rerun.recording_stream import RecordingStream

    app_id = rec.get_application_id() or APP_ID  # type: ignore[misc]
    with _registry_lock:
        bp_stream = RecordingStream._from_native(rerun_bindings.new_blueprint(
            application_id=app_id, make_default=False, make_thread_default=False, default_enabled=True))
    try:
        if hasattr(blueprint, "to_blueprint"):
            bp_stream.set_time("blueprint", sequence=0)
            blueprint.to_blueprint()._log_to_stream(bp_stream)
            storage = bp_stream.memory_recording().storage
        else:
            storage = bp_stream.memory_recording().storage
            bp_stream.send_chunks(blueprint)  # type: ignore[arg-type]
        rerun_bindings.set_sinks(list(sinks), default_blueprint=storage, recording=rec.to_native())
    finally:
        bp_stream.disconnect()


def repair_recording(path: str, dst: str | None = None) -> int:
    """Rewrite the .rrd at `path` from its readable chunks into a file that verifies (`rerun rrd
    verify`): what a killed process left has no footer, and its last message may be cut short.
    The recording keeps its application and recording ids, and the file's own blueprint (the
    current default one if it has none). Written to `dst`, or atomically over `path`. Returns the
    number of data chunks written; OSError if the file cannot be read or written."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # "no footer/manifest": the very thing being repaired
        try:
            reader = RrdReader(path)
            stores = reader.recordings()
        except RuntimeError as e:
            raise _os_error(e) from e
        if not stores:
            raise OSError(errno.EINVAL, f"no readable recording in {path}")
        src = stores[0]
        bps = reader.blueprints()
        blueprint: Any = list(reader.stream(store=bps[0])) if bps else default_blueprint()
        chunks = list(reader.stream(store=src))
    out = dst or f"{path}.repair"
    rec = new_stream(src.application_id, src.recording_id, send_properties=False)
    try:
        set_sinks(rec, [rr.FileSink(out)], blueprint)
        rec.send_chunks(chunks)
        rec.flush(timeout_sec=30.0)
    except RuntimeError as e:
        raise _os_error(e) from e
    finally:
        rec.disconnect()
        del rec
        release_streams()
    if dst is None:
        os.replace(out, path)
    return len(chunks)


_OS_ERROR = re.compile(r"\(os error (\d+)\)")


def _os_error(e: BaseException) -> BaseException:
    """Rerun reports I/O failures as RuntimeError("... (os error 28)"): give them back their errno."""
    if isinstance(e, RuntimeError):
        m = _OS_ERROR.search(str(e))
        if m:
            err = OSError(int(m.group(1)), f"{os.strerror(int(m.group(1)))} (rerun: {e})")
            err.__cause__ = e
            return err
    return e


_reaper_lock = threading.Lock()
_reaper_wake = threading.Event()
_reaper: threading.Thread | None = None


def release_streams() -> None:
    """Let Rerun drop the streams nobody holds any more, so that their threads end.

    rerun-sdk 0.41 keeps every stream in a registry of its own: a stream that was disconnected and
    dropped on the Python side keeps its RecordingStream and ChunkBatcher threads (2 per stream,
    data and blueprint) until `flush_and_cleanup_orphaned_recordings()` runs. That call also flushes
    every live stream, blocking, and gives up at the first failed flush, so it runs here on one
    background thread (never on a run's worker), and again a second later if it failed."""
    global _reaper
    with _reaper_lock:
        if _reaper is None or not _reaper.is_alive():
            _reaper = threading.Thread(target=_reap_forever, name="rerun-release", daemon=True)
            _reaper.start()
    _reaper_wake.set()


def _reap_forever() -> None:
    import rerun_bindings

    while True:
        _reaper_wake.wait()
        _reaper_wake.clear()
        try:
            with _registry_lock:
                rerun_bindings.flush_and_cleanup_orphaned_recordings()
        except Exception as e:   # another live stream could not flush (a full disk): try again later
            log.debug("rerun: releasing closed streams failed (%s); retrying in 1 s", e)
            time.sleep(1.0)
            _reaper_wake.set()
