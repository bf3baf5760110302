"""Per-run persistence: where a run's files go, its summary file, and the archive reload at start-up.

    <data dir>/<id>.jsonl    the telemetry (one step record per line; `TelemetryStore`)
    <data dir>/<id>.rrd      the Rerun recording (`RerunSink`)
    <data dir>/<id>.json     the summary and the scenario, written at the start and at the end of the run

At start-up the runs of earlier service processes are listed again from their summaries, read-only
(telemetry and recording): finished, stopped or failed; a run whose process was killed shows as
stopped, with a note in `error`.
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

KILLED = "the service ended without stopping this run (killed?); recording has no footer"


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
    if r.state not in FINAL:   # the process ended without closing the run (killed)
        r.state = "stopped"
        r.error = r.error or KILLED
    r.t = len(store)
    r.last_metrics = meta.get("metrics")
    r.metrics_t = meta["metrics_t"] if isinstance(meta.get("metrics_t"), int) else r.t
    r.paired_with = meta.get("paired_with")
    r.shifts = list(meta.get("shifts") or [])
    r.created = float(meta.get("created") or 0.0)
    r.ended = meta.get("ended")
    return r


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
