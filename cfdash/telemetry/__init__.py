"""Telemetry sinks: where step records go (SPEC section 7).

`sink.StepSink` is the protocol; `store.TelemetryStore` persists records to JSONL with a bounded
in-memory ring; `rerun_sink.RerunSink` writes a Rerun recording (imported lazily: it pulls rerun-sdk).
"""

from .sink import StepSink
from .store import TelemetryStore

__all__ = ["StepSink", "TelemetryStore"]
