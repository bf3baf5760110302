"""Telemetry sinks: where step records go (SPEC section 7).

A sink is any callable taking a `cfdash.core.records.StepRecord` (type `cfdash.core.loop.Sink`),
optionally with `on_shift(event)` and `close()`. `store.TelemetryStore` persists records to JSONL
with a bounded in-memory ring; `rerun_sink.RerunSink` writes a Rerun recording (imported lazily: it
pulls rerun-sdk).
"""

from .store import TelemetryStore

__all__ = ["TelemetryStore"]
