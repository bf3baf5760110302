"""Per-run persistence: where a run's files go, its summary file, and the archive reload at start-up.

    <data dir>/<id>.jsonl    the telemetry (one step record per line; `TelemetryStore`)
    <data dir>/<id>.rrd      the Rerun recording (`RerunSink`)
    <data dir>/<id>.json     the summary and the scenario, written at the start and at the end of the run

The summary is written when the run starts, at each command (pause, resume, shift) and every
`limits.SUMMARY_EVERY_S` while it runs, and when it ends. At start-up the runs of earlier service
processes are listed again from their summaries, read-only (telemetry and recording): finished,
stopped or failed. A run whose process was killed (its summary still says running or paused) is
repaired once (`repair`): listed as stopped, with what happened in `error`.
"""

from __future__ import annotations

import glob
import json
import logging
import os
from typing import Any

from cfdash.telemetry.store import TelemetryStore, encode

from .run import FINAL, PUBLIC_SPEC_KEYS, Run, RunFiles

log = logging.getLogger("cfdash.server")

KILLED = "the service was killed while this run was {state} (at t={t})"


def run_files(data_dir: str, run_id: str) -> RunFiles:
    return RunFiles(telemetry=os.path.join(data_dir, f"{run_id}.jsonl"),
                    recording=os.path.join(data_dir, f"{run_id}.rrd"),
                    summary=os.path.join(data_dir, f"{run_id}.json"))


def write_summary(run: Run, state: str | None = None, strict: bool = False) -> None:
    """<id>.json: the run's summary (as GET /runs/{id}, last metrics) and its scenario object.
    `strict`: raise what went wrong (creating a run); otherwise it is logged (a run going on)."""
    path = run.files.summary
    try:
        data = encode({**run.summary(with_metrics=False), "state": state or run.state,
                       "scenario_spec": run.scenario_spec})
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            f.write(data)
        os.replace(tmp, path)
    except (OSError, ValueError):
        if strict:
            raise
        log.exception("run %s: could not write %s", run.id, path)


def archived_run(meta: dict[str, Any], data_dir: str) -> Run:
    """A run of an earlier service process, from its <id>.json (read-only: telemetry and recording)."""
    rid = meta["id"]
    if not isinstance(rid, str) or not rid.isalnum():
        raise ValueError(f"id: not a run id: {rid!r}")
    files = run_files(data_dir, rid)
    if not os.path.exists(files.telemetry):
        raise ValueError(f"{rid}: no telemetry file")
    store = TelemetryStore.reopen(files.telemetry)
    r = Run(rid, None, {k: meta.get(k) for k in PUBLIC_SPEC_KEYS}, {}, files, store=store)   # the
    # scenario stays in the file: an archived run never runs again
    r.state = meta.get("state", "stopped")
    r.error = meta.get("error")
    r.t = len(store)
    r.last_metrics = meta.get("metrics")
    r.metrics_t = meta["metrics_t"] if isinstance(meta.get("metrics_t"), int) else r.t
    r.paired_with = meta.get("paired_with")
    r.shifts = list(meta.get("shifts") or [])
    r.created = float(meta.get("created") or 0.0)
    r.ended = meta.get("ended")
    if r.state not in FINAL:   # the process ended without closing the run (killed): repair it
        repair(r, meta)
    return r


def repair(run: Run, meta: dict[str, Any]) -> None:
    """A run its process never closed (kill -9): rewrite its recording from the readable chunks
    (`repair_recording`: then it verifies), recompute its metrics from the telemetry file, keep the
    shifts and the state (running or paused) its summary had, and write the summary back (stopped,
    with what happened in `error`), so that the next start finds nothing to repair."""
    notes = [KILLED.format(state=run.state, t=run.t)]
    run.state = "stopped"
    if os.path.exists(run.files.recording):
        try:
            from cfdash.telemetry.rerun_sink import repair_recording

            repair_recording(run.files.recording)
            notes.append("recording repaired from its readable chunks")
        except Exception as e:   # the run is still listed, with its telemetry
            log.error("run %s: could not repair %s: %s", run.id, run.files.recording, e)
            notes.append(f"recording not repaired ({e})")
    try:
        run.last_metrics = metrics_from_telemetry(run.files.telemetry, meta.get("scenario_spec") or {},
                                                  run.shifts, run.t)
        run.metrics_t = run.t
        notes.append("metrics recomputed from the telemetry")
    except Exception as e:
        log.error("run %s: could not recompute its metrics: %s", run.id, e)
    run.error = "; ".join(notes)
    run.ended = run.ended or os.path.getmtime(run.files.telemetry)
    run.scenario_spec = meta.get("scenario_spec") or {}
    write_summary(run)
    run.scenario_spec = {}


def metrics_from_telemetry(path: str, scenario_spec: dict, shifts: list[dict], n: int,
                           batch: int = 10_000) -> dict:
    """SPEC section-4 metrics of the first `n` step records of a telemetry file, as the run's own
    `MetricsAccumulator` would have them (read in batches: bounded memory)."""
    from cfdash.core.metrics import MetricsAccumulator
    from cfdash.core.records import decode_records
    from cfdash.core.scenario import parse_scenario

    acc = MetricsAccumulator(parse_scenario(scenario_spec))
    for ev in shifts:   # the shifts injected while it ran (the scenario's own are in the scenario)
        if isinstance(ev.get("at"), int):
            acc.note_shift(ev["at"])
    with open(path, "rb") as f:
        done = 0
        while done < n:
            lines = []
            for line in f:
                lines.append(line)
                if len(lines) >= min(batch, n - done):
                    break
            if not lines:
                break
            for rec in decode_records(b"".join(lines)):
                acc.add(t=rec.t, x=rec.x, u=rec.u, r=rec.r, cfi=rec.cfi, drift=rec.drift, surprise=rec.surprise,  # type: ignore[arg-type]
                        violation=rec.violation, qp_ok=not rec.fallback, step_us=rec.timing.total_us)
            done += len(lines)
    return json.loads(encode(acc.compute()))


def load_archive(data_dir: str) -> list[Run]:
    """The runs found in the data dir, oldest first; unreadable or incomplete ones are skipped (logged)."""
    metas = []
    for p in glob.glob(os.path.join(data_dir, "*.json")):
        try:
            with open(p) as f:
                metas.append(json.load(f))
        except (OSError, ValueError):
            log.warning("data dir: skipping unreadable %s", p)
    runs = []
    for meta in sorted((m for m in metas if isinstance(m, dict)), key=lambda m: m.get("created") or 0):
        try:
            runs.append(archived_run(meta, data_dir))
        except (KeyError, ValueError, OSError) as e:
            log.warning("data dir: skipping run %s: %s", meta.get("id"), e)
    return runs
