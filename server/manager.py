"""The run manager: one worker thread per run, commands through a queue, telemetry and recording.

One writer per run: HTTP routes (and the panel) never touch a `ClosedLoop`; they put a command on
the run's queue and the worker applies it between two steps, then answers. While a paced run waits
for its next tick it waits *on the queue*, so a command is applied at once, not a tick later.

    spec (the POST /runs body)            {"scenario": NAME | "scenario_spec": {SPEC section 2},
                                           "controller", "model", "seed", "steps" (None: until
                                           stopped), "rate_hz" (None: as fast as it can)}
    states                                running -> paused <-> running -> finished | stopped | failed
    files under the data dir              <id>.jsonl (telemetry), <id>.rrd (Rerun), <id>.json (summary)

Each step the worker steps the loop (two loops for a lockstep pair), persists the record
(`TelemetryStore`), buffers it for the recording (`RerunSink`) and calls the subscribers. A
subscriber's exception is caught, logged once and the subscriber dropped: it can never stop a run.
An exception inside a run marks it `failed` with the error and closes its files.

Errors: `UnknownRun` (a KeyError) for an unknown id, `ValueError`/`ScenarioError` naming the field
for bad input, `ConflictError` for a command the run's state does not allow and `RunLimitError`
(a ConflictError) when the limit of concurrent runs is reached.
"""

from __future__ import annotations

import builtins
import functools
import json
import logging
import math
import os
import queue
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from cfdash.core.scenario import Scenario, ScenarioError, Shift, get_scenario, parse_scenario, parse_shift
from cfdash.telemetry.store import TelemetryStore, encode

log = logging.getLogger("cfdash.server")

ACTIVE = ("running", "paused")
FINAL = ("finished", "stopped", "failed")
SPEC_KEYS = {"scenario", "scenario_spec", "controller", "model", "seed", "steps", "rate_hz"}
MAX_RATE_HZ = 10_000.0
MAX_STEPS = 100_000_000
COMMAND_TIMEOUT_S = 10.0
MAX_LAG_S = 1.0
MAX_SUBSCRIBERS = 64   # per run: each costs the worker a callback per step

Callback = Callable[[str, dict], None]


class UnknownRun(KeyError):
    """No run with this id."""

    def __str__(self) -> str:
        return f"unknown run {self.args[0]!r}" if self.args else "unknown run"


class ConflictError(Exception):
    """The command is not allowed in the run's current state."""


class RunLimitError(ConflictError):
    """Too many concurrent runs."""


class StepRecord(dict):
    """A step record (plain dict) that also carries its encoded JSON in `.json`."""

    __slots__ = ("json",)
    json: str


# ----------------------------------------------------------------------------- spec validation

def _opt_int(v: Any, name: str, lo: int, hi: int) -> int | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v != int(v):
        raise ValueError(f"{name}: must be an integer or null, got {v!r}")
    if not lo <= int(v) <= hi:
        raise ValueError(f"{name}: must be between {lo} and {hi}, got {v}")
    return int(v)


def normalise_spec(spec: Any) -> tuple[dict, Scenario]:
    """Validate a POST /runs body; returns (normalised spec, scenario). Raises naming the field."""
    from cfdash.core.controllers import CONTROLLERS, MODEL_FAMILIES

    if not isinstance(spec, dict):
        raise ValueError(f"body: must be an object, got {type(spec).__name__}")
    unknown = sorted(set(spec) - SPEC_KEYS)
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown key; allowed: {sorted(SPEC_KEYS)}")
    has_name = spec.get("scenario") is not None
    has_spec = spec.get("scenario_spec") is not None
    if has_name and has_spec:
        raise ValueError("scenario: give either 'scenario' (a name) or 'scenario_spec' (an object), not both")
    if has_spec:
        try:
            sc = parse_scenario(spec["scenario_spec"])
        except ScenarioError as e:
            raise ScenarioError(f"scenario_spec.{e.field}" if e.field else "scenario_spec", e.message) from None
    else:
        name = spec.get("scenario", "abrupt") if has_name else "abrupt"
        if not isinstance(name, str):
            raise ValueError(f"scenario: must be a scenario name (string), got {type(name).__name__}")
        sc = get_scenario(name)
    controller = spec.get("controller", "cf")
    if not isinstance(controller, str) or controller not in CONTROLLERS:
        raise ValueError(f"controller: must be one of {list(CONTROLLERS)}, got {controller!r}")
    model = spec.get("model", "linear")
    if model is None:
        model = "linear"
    if not isinstance(model, str) or model not in MODEL_FAMILIES:
        raise ValueError(f"model: must be one of {list(MODEL_FAMILIES)}, got {model!r}")
    seed = _opt_int(spec.get("seed", 0), "seed", 0, 2**32 - 1)
    steps = _opt_int(spec.get("steps", sc.steps), "steps", 1, MAX_STEPS) if "steps" in spec else sc.steps
    rate = spec.get("rate_hz")
    if rate is not None:
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate):
            raise ValueError(f"rate_hz: must be a number or null, got {rate!r}")
        if not 0 < rate <= MAX_RATE_HZ:
            raise ValueError(f"rate_hz: must be > 0 and <= {MAX_RATE_HZ:g}, got {rate}")
        rate = float(rate)
    if steps is not None and steps != sc.steps:
        sc = sc.with_steps(steps)
    norm = {"scenario": sc.name, "controller": controller, "model": model, "seed": seed or 0,
            "steps": steps, "rate_hz": rate}
    return norm, sc


def parse_live_shift(payload: Any) -> Shift:
    """A shift injected live (SPEC section 2): `at` optional, default the next step."""
    return parse_shift(payload, "", default_at=0)


# ----------------------------------------------------------------------------- runs and workers

@dataclass
class _Command:
    kind: str
    payload: Any = None
    done: threading.Event = field(default_factory=threading.Event)
    result: Any = None
    error: Exception | None = None
    cancelled: bool = False


class _Run:
    """The state of one run, shared by its worker (the only writer) and readers."""

    def __init__(self, run_id: str, spec: dict, scenario: Scenario | None, data_dir: str, scenario_spec: dict,
                 store: TelemetryStore | None = None):
        self.id = run_id
        self.spec = spec
        self.scenario = scenario
        self.scenario_spec = scenario_spec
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
        self.store = store if store is not None else TelemetryStore(os.path.join(data_dir, f"{run_id}.jsonl"))
        self.rrd_path = os.path.join(data_dir, f"{run_id}.rrd")
        self.meta_path = os.path.join(data_dir, f"{run_id}.json")
        self.recorder: Any = None
        self.live_url: str | None = None
        self.grpc_port: int | None = None
        self._metrics: dict | None = None
        self._metrics_at = -1.0
        self._metrics_t = -1
        self._pending_shift: list[dict] = []

    # --- called by the worker (composite sink) ---
    def on_record(self, rec: dict) -> None:
        if self._pending_shift:
            due = [e for e in self._pending_shift if e["at"] <= rec["t"]]
            if due:
                rec["shifts"] = due
                self._pending_shift = [e for e in self._pending_shift if e["at"] > rec["t"]]
        line = self.store.append(rec)
        if self.recorder is not None:
            self.recorder(rec)
        self.t = rec["t"] + 1
        if self.subscribers:
            r = StepRecord(rec)
            r.json = line
            self.publish("step", r)

    def on_shift(self, event: dict) -> None:
        ev = {"run_id": self.id, **event}
        self.shifts.append(ev)
        self._pending_shift.append(ev)
        if self.recorder is not None:
            self.recorder.on_shift(event)
        self.publish("shift", ev)

    def publish(self, event: str, data: dict) -> None:
        with self.sub_lock:
            subs = list(self.subscribers.items())
        for token, cb in subs:
            try:
                cb(event, data)
            except Exception:  # noqa: BLE001 - a subscriber must never stop the loop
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
            except Exception:  # noqa: BLE001
                log.exception("run %s: could not log the state change", self.id)
        if before_publish is not None:
            before_publish()
        self.state = state
        self.publish("state", {"id": self.id, "state": state, "t": self.t, "error": self.error})

    # --- readers ---
    def metrics(self, fresh_s: float = 1.0) -> dict | None:
        if self.loop is None:
            return self._metrics
        now = time.monotonic()
        if self._metrics is not None and (self._metrics_t == self.t or now - self._metrics_at < fresh_s):
            return self._metrics
        with self.lock:
            if self.loop is None or len(self.loop.metrics) == 0:
                return self._metrics
            m = json.loads(encode(self.loop.metrics.compute()))
            self._metrics, self._metrics_at, self._metrics_t = m, now, self.t
        return m

    def write_meta(self, state: str | None = None) -> None:
        """<id>.json: the summary and the scenario, written at the start and at the end of the run."""
        try:
            tmp = self.meta_path + ".tmp"
            with open(tmp, "w") as f:
                f.write(encode({**self.summary(with_metrics=False), "state": state or self.state,
                                "scenario_spec": self.scenario_spec}))
            os.replace(tmp, self.meta_path)
        except OSError:
            log.exception("run %s: could not write %s", self.id, self.meta_path)

    @classmethod
    def archived(cls, meta: dict, data_dir: str) -> _Run:
        """A run of an earlier service process, from its <id>.json (read-only: telemetry and recording)."""
        rid = meta["id"]
        if not isinstance(rid, str) or not rid.isalnum():
            raise ValueError(f"id: not a run id: {rid!r}")
        spec = {k: meta.get(k) for k in ("scenario", "controller", "model", "seed", "steps", "rate_hz")}
        jsonl = os.path.join(data_dir, f"{rid}.jsonl")
        store = TelemetryStore.reopen(jsonl) if os.path.exists(jsonl) else None
        if store is None:
            raise ValueError(f"{rid}: no telemetry file")
        r = cls(rid, spec, None, data_dir, meta.get("scenario_spec") or {}, store=store)
        r.state = meta.get("state", "stopped")
        r.error = meta.get("error")
        if r.state not in FINAL:   # the process ended without closing the run (killed)
            r.state = "stopped"
            r.error = r.error or "the service ended without stopping this run (killed?); recording has no footer"
        r.t = len(store)
        r._metrics = meta.get("metrics")
        r.paired_with = meta.get("paired_with")
        r.shifts = list(meta.get("shifts") or [])
        r.created = float(meta.get("created") or 0.0)
        r.ended = meta.get("ended")
        return r

    def summary(self, with_metrics: bool = True) -> dict:
        return {"id": self.id, "state": self.state, "t": self.t,
                "metrics": self.metrics() if with_metrics else self._metrics,
                "error": self.error, **{k: self.spec[k] for k in
                                         ("scenario", "controller", "model", "seed", "steps", "rate_hz")},
                "paired_with": self.paired_with, "shifts": list(self.shifts),
                "created": self.created, "ended": self.ended, "rerun_live_url": self.live_url}


class _CompositeSink:
    """What the ClosedLoop sees: one sink per run, forwarding to store, recorder and subscribers."""

    def __init__(self, run: _Run):
        self.run = run

    def __call__(self, rec: dict) -> None:
        self.run.on_record(rec)

    def on_shift(self, event: dict) -> None:
        self.run.on_shift(event)


class _Worker(threading.Thread):
    """Steps one run (or a lockstep pair) and applies its commands between steps."""

    def __init__(self, manager: RunManager, runs: list[_Run], rate_hz: float | None, steps: int | None,
                 cycle: tuple[int, list[dict]] | None, loop_factory: Callable[..., Any]):
        super().__init__(name=f"run-{runs[0].id}", daemon=True)
        self.manager = manager
        self.runs = runs
        self.rate_hz = rate_hz
        self.steps = steps
        self.cycle = cycle
        self.loop_factory = loop_factory
        self.q: queue.Queue[_Command] = queue.Queue()
        self.paused = False
        self.stopping = False
        self._cycle_i = 0
        self._cycle_next: int | None = None

    # --- commands ---
    def _apply(self, cmd: _Command) -> None:
        if cmd.cancelled:
            return
        try:
            state = self.runs[0].state
            if cmd.kind == "stop":
                if state not in ACTIVE:
                    raise ConflictError(f"run is {state}; only a running or paused run can be stopped")
                self.stopping = True
                cmd.result = {"state": "stopped"}
            elif cmd.kind == "pause":
                if state != "running":
                    raise ConflictError(f"run is {state}; only a running run can be paused")
                self.paused = True
                for r in self.runs:
                    r.set_state("paused")
                cmd.result = {"state": "paused"}
            elif cmd.kind == "resume":
                if state != "paused":
                    raise ConflictError(f"run is {state}; only a paused run can be resumed")
                self.paused = False
                for r in self.runs:
                    r.set_state("running")
                self._next = time.monotonic()
                cmd.result = {"state": "running"}
            elif cmd.kind == "shift":
                if state not in ACTIVE:
                    raise ConflictError(f"run is {state}; shifts go to a running or paused run")
                at = None
                for r in self.runs:
                    with r.lock:
                        at = r.loop.inject(cmd.payload)
                cmd.result = {"applies_at": at}
            else:  # pragma: no cover - command() only sends the four kinds
                raise ValueError(f"command: unknown command {cmd.kind!r}")
        except Exception as e:  # noqa: BLE001 - the answer goes back to the caller
            cmd.error = e
        finally:
            cmd.done.set()

    def _drain(self) -> None:
        while True:
            try:
                cmd = self.q.get_nowait()
            except queue.Empty:
                return
            self._apply(cmd)

    def _wait(self, until: float) -> None:
        """Sleep until `until` (monotonic) while applying the commands that arrive."""
        while not self.stopping:
            rem = until - time.monotonic()
            if rem <= 0:
                return
            try:
                cmd = self.q.get(timeout=rem)
            except queue.Empty:
                return
            self._apply(cmd)
            if self.paused:
                return

    # --- the loop ---
    def _build(self) -> None:
        for r in self.runs:
            r.loop = self.loop_factory(r)
        if self.cycle is not None:
            period, _ = self.cycle
            sc = self.runs[0].scenario
            last = max((s.at for s in sc.shifts), default=0) if sc is not None else 0
            self._cycle_next = last + period

    def _step_all(self) -> None:
        for r in self.runs:
            with r.lock:
                r.loop.step()
        if self._cycle_next is not None and self.runs[0].t >= self._cycle_next and self.cycle is not None:
            period, shifts = self.cycle
            sh = parse_shift(shifts[self._cycle_i % len(shifts)], "cycle", default_at=0)
            self._cycle_i += 1
            self._cycle_next += period
            for r in self.runs:
                with r.lock:
                    r.loop.inject(sh)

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
                        self._apply(self.q.get(timeout=0.5))
                    except queue.Empty:
                        pass
                    continue
                if self.steps is not None and self.runs[0].t >= self.steps:
                    break
                self._step_all()
                if period:
                    # Keep the average pace: a late step is caught up by the next ones, unless the
                    # backlog exceeds MAX_LAG_S (a long stall): then the schedule restarts from now.
                    self._next += period
                    now = time.monotonic()
                    if self._next < now - MAX_LAG_S:
                        self._next = now
                    self._wait(self._next)
        except Exception as e:  # noqa: BLE001 - a crash marks the run failed, never the service
            final, error = "failed", f"{type(e).__name__}: {e}"
            log.exception("run %s failed", self.runs[0].id)
        finally:
            self._finish(final, error)

    def _finish(self, final: str, error: str | None) -> None:
        for r in self.runs:
            try:
                r.metrics(fresh_s=0.0)
            except Exception:  # noqa: BLE001
                log.exception("run %s: metrics failed", r.id)
            try:
                r.set_state(final, error, before_publish=functools.partial(self.manager._close_files, r, final))
            except Exception:  # noqa: BLE001 - e.g. a full disk while closing: still end the run
                log.exception("run %s: closing failed", r.id)
                r.state = final
            with r.lock:
                r.loop = None   # a finished run keeps its summary and files, not its controller
        # anyone still waiting for an answer gets a refusal
        while True:
            try:
                cmd = self.q.get_nowait()
            except queue.Empty:
                break
            cmd.error = ConflictError(f"run is {final}")
            cmd.done.set()
        self.manager._worker_done(self)


# ----------------------------------------------------------------------------- the manager

class RunManager:
    """Creates runs, routes commands to their workers, serves their telemetry. Thread-safe.

    Args:
        data_dir: where `<id>.jsonl`, `<id>.rrd` and `<id>.json` go (created).
        max_runs: most runs active (running or paused) at once; a lockstep pair counts as two.
        record: write a Rerun recording per run.
        rerun_grpc_port: first port of a pool of `max_runs` ports; each active run then also serves
            its recording live on 127.0.0.1 (None: no live gRPC).
        loop_factory: builds the `ClosedLoop` of a run (tests inject failures through it).
        load_existing: list the runs found in the data dir (earlier processes) as finished history.
    """

    def __init__(self, data_dir: str, max_runs: int = 8, record: bool = True,
                 rerun_grpc_port: int | None = None, max_history: int = 1000,
                 loop_factory: Callable[..., Any] | None = None, load_existing: bool = True):
        if max_runs < 1:
            raise ValueError(f"max_runs: must be >= 1, got {max_runs}")
        self.data_dir = os.path.abspath(data_dir)
        os.makedirs(self.data_dir, exist_ok=True)
        self.max_runs = max_runs
        self.record = record
        self.rerun_grpc_port = rerun_grpc_port
        self.max_history = max_history
        self._lock = threading.RLock()
        self._runs: dict[str, _Run] = {}
        self._workers: dict[str, _Worker] = {}    # run id -> worker (both ids of a pair)
        self._free_ports = list(range(rerun_grpc_port, rerun_grpc_port + max_runs)) if rerun_grpc_port else []
        self._loop_factory = loop_factory or self._default_loop
        self._closed = False
        self._next_sub = 0
        if load_existing:
            self._load_archive()

    def _load_archive(self) -> None:
        """List the runs of earlier service processes found in the data dir (finished, stopped or
        failed; a run whose process was killed shows as stopped, with a note in `error`)."""
        import glob

        metas = []
        for p in glob.glob(os.path.join(self.data_dir, "*.json")):
            try:
                with open(p) as f:
                    metas.append(json.load(f))
            except (OSError, ValueError):
                log.warning("data dir: skipping unreadable %s", p)
        for meta in sorted((m for m in metas if isinstance(m, dict)), key=lambda m: m.get("created") or 0):
            try:
                r = _Run.archived(meta, self.data_dir)
            except (KeyError, ValueError, OSError) as e:
                log.warning("data dir: skipping run %s: %s", meta.get("id"), e)
                continue
            self._runs[r.id] = r
        self._trim_history()

    # ----------------------------------------------------------------- helpers
    @staticmethod
    def _default_loop(run: _Run) -> Any:
        from cfdash.core.loop import ClosedLoop

        s = run.spec
        assert run.scenario is not None   # only archived runs have none, and they never run
        return ClosedLoop(run.scenario, s["controller"], s["model"], s["seed"], sinks=[_CompositeSink(run)])

    def _get(self, run_id: str) -> _Run:
        r = self._runs.get(run_id) if isinstance(run_id, str) else None
        if r is None:
            raise UnknownRun(run_id)
        return r

    def _open_recorder(self, run: _Run) -> None:
        if not self.record or run.scenario is None:
            return
        from cfdash.telemetry.rerun_sink import RerunSink

        port = self._free_ports.pop(0) if self._free_ports else None
        try:
            run.recorder = RerunSink(run.rrd_path, run.id, run.scenario, run.spec["controller"],
                                     live_grpc_port=port)
        except Exception:
            if port is not None:
                self._free_ports.append(port)
            raise
        run.grpc_port = port
        run.live_url = run.recorder.live_url

    def _close_files(self, run: _Run, state: str | None = None) -> None:
        """Close the recording (footer), the telemetry file, write the summary. Idempotent."""
        rec, run.recorder = run.recorder, None
        if rec is not None:
            try:
                rec.close()
            except Exception:  # noqa: BLE001
                log.exception("run %s: closing the recording failed", run.id)
        run.store.close()
        if run.grpc_port is not None:
            with self._lock:
                self._free_ports.append(run.grpc_port)
            run.grpc_port = None
        run.write_meta(state)

    def _worker_done(self, w: _Worker) -> None:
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
    def create(self, spec: dict, lockstep_with: str | None = None, *,
               cycle: tuple[int, list[dict]] | None = None) -> list[str]:
        """Start a run from a POST /runs body; returns [run_id] or, with `lockstep_with` (a controller
        name), [main_id, baseline_id]: the baseline runs that controller on the same scenario, seed,
        steps and rate, stepped in the same worker thread in lockstep; every command sent to either
        applies to both. `cycle=(period, [shift, ...])` injects the shifts in turn every `period`
        steps after the scenario's last shift (the demo run).

        Raises ValueError / ScenarioError naming the field, RunLimitError at the limit.
        """
        norm, sc = normalise_spec(spec)
        scenario_spec = sc.to_dict()
        specs = [norm]
        if lockstep_with is not None:
            bspec = dict(spec)
            bspec["controller"] = lockstep_with
            try:
                bnorm, _ = normalise_spec(bspec)
            except ValueError as e:
                raise ValueError(f"lockstep_with: {e}") from None
            specs.append(bnorm)
        if cycle is not None:
            period, shifts = cycle
            if int(period) < 1 or not shifts:
                raise ValueError("cycle: needs a period >= 1 and at least one shift")
            for i, s in enumerate(shifts):
                parse_shift(s, f"cycle[{i}]", default_at=0)
        with self._lock:
            if self._closed:
                raise ConflictError("the service is shutting down")
            if self._active() + len(specs) > self.max_runs:
                raise RunLimitError(f"limit reached: {self._active()} of {self.max_runs} runs active; "
                                    "stop one (POST /runs/{id}/stop) and retry")
            runs = []
            try:
                for s in specs:
                    rid = uuid.uuid4().hex[:12]
                    r = _Run(rid, s, sc, self.data_dir, scenario_spec)
                    runs.append(r)
                    self._open_recorder(r)
            except Exception:
                for r in runs:
                    self._close_files(r)
                raise
            if len(runs) == 2:
                runs[0].paired_with, runs[1].paired_with = runs[1].id, runs[0].id
            w = _Worker(self, runs, norm["rate_hz"], norm["steps"], cycle, self._loop_factory)
            for r in runs:
                self._runs[r.id] = r
                self._workers[r.id] = w
                r.write_meta()
            w.start()
        return [r.id for r in runs]

    def list(self) -> builtins.list[dict]:
        """All runs kept in memory, oldest first (metrics: the last computed, may be null)."""
        with self._lock:
            runs = list(self._runs.values())
        return [r.summary(with_metrics=False) for r in runs]

    def get(self, run_id: str) -> dict:
        """{"id","state","t","metrics","error","scenario","controller","model","seed","steps","rate_hz",
        "paired_with", "shifts", "created", "ended", "rerun_live_url"}."""
        return self._get(run_id).summary()

    def command(self, run_id: str, cmd: str, payload: Any = None) -> dict:
        """Apply "shift" | "pause" | "resume" | "stop" between two steps and return its answer
        (shift: {"applies_at": t}). A shift payload is SPEC section 2 with `at` optional."""
        run = self._get(run_id)
        if cmd not in ("shift", "pause", "resume", "stop"):
            raise ValueError(f"command: must be shift, pause, resume or stop, got {cmd!r}")
        if cmd == "shift":
            payload = payload if isinstance(payload, Shift) else parse_live_shift(payload)
        with self._lock:
            w = self._workers.get(run.id)
        if w is None or not w.is_alive() or run.state in FINAL:
            raise ConflictError(f"run is {run.state}; it takes no more commands")
        c = _Command(cmd, payload)
        if threading.current_thread() is w:   # from a subscriber callback: between steps already
            w._apply(c)
            if c.error is not None:
                raise c.error
            return c.result
        w.q.put(c)
        deadline = time.monotonic() + COMMAND_TIMEOUT_S
        while not c.done.wait(0.05):
            if not w.is_alive() and not c.done.is_set():
                c.cancelled = True
                raise ConflictError(f"run is {run.state}; it takes no more commands")
            if time.monotonic() > deadline:
                c.cancelled = True
                raise ConflictError(f"run did not take the command within {COMMAND_TIMEOUT_S:g} s (still starting?)")
        if c.error is not None:
            raise c.error
        if cmd == "stop" and threading.current_thread() is not w:
            w.join(COMMAND_TIMEOUT_S)   # the files are closed (footer written) when stop returns
        return c.result

    def subscribe(self, run_id: str, callback: Callback) -> Callable[[], None]:
        """Call `callback(event, data)` from the worker thread for "step" (the record, a dict with the
        encoded JSON in `.json`), "shift" and "state" events. Returns the unsubscribe function.
        Keep the callback cheap; if it raises it is dropped (the run goes on)."""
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
        """Step records number since .. since + limit - 1 (those that exist), as dicts."""
        return [json.loads(s) for s in self.telemetry_json(run_id, since, limit)]

    def telemetry_json(self, run_id: str, since: int = 0, limit: int = 1000) -> builtins.list[str]:
        """The same records, each already encoded as JSON (what the HTTP API sends)."""
        return self._get(run_id).store.read(since, limit)

    def recording_path(self, run_id: str) -> str:
        """The run's .rrd path (the file may still be growing while the run is active)."""
        run = self._get(run_id)
        if not self.record:
            raise ConflictError("this service runs without recordings")
        return run.rrd_path

    def flush_recording(self, run_id: str) -> None:
        """Send a live run's buffered steps to its file (before a download of a growing file)."""
        rec = self._get(run_id).recorder
        if rec is not None:
            rec.flush()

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
            w.stopping = True
            w.q.put(_Command("noop", cancelled=True))   # wake a waiting worker
        deadline = time.monotonic() + timeout
        for w in workers:
            w.join(max(0.0, deadline - time.monotonic()))
        with self._lock:
            runs = list(self._runs.values())
        for r in runs:
            if r.state in ACTIVE:   # a worker that did not stop in time (a long step): close anyway
                r.set_state("stopped", "service stopped",
                            before_publish=functools.partial(self._close_files, r, "stopped"))
