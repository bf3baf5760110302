"""A small RunManager with the service's interface, over the real closed loop (cfdash.core.loop).

Used only when the service's own `server.manager.RunManager` cannot be imported, so the panel can
still be driven end to end in a browser: every run is a real `ClosedLoop` stepped in a worker
thread, with a lockstep baseline stepped in the same thread.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from cfdash.core.loop import ClosedLoop
from cfdash.core.scenario import get_scenario, parse_scenario, parse_shift


class _Run:
    def __init__(self, rid: str, spec: dict, loop: ClosedLoop, steps: int | None):
        self.id, self.spec, self.loop, self.steps = rid, spec, loop, steps
        self.state, self.error, self.paired_with = "running", None, None
        self.records: list[dict] = []
        self.subs: list[Callable[[str, dict], None]] = []

    def emit(self, ev: str, data: dict) -> None:
        for cb in list(self.subs):
            cb(ev, data)

    def info(self) -> dict:
        return {"id": self.id, "state": self.state, "t": self.loop.t, "metrics": None, "error": self.error,
                "scenario": self.spec.get("scenario") or self.spec.get("scenario_spec"),
                "controller": self.spec["controller"], "model": self.spec.get("model", "linear"),
                "seed": self.spec.get("seed", 0), "steps": self.steps, "rate_hz": self.spec.get("rate_hz"),
                "paired_with": self.paired_with}


class FakeRunManager:
    def __init__(self) -> None:
        self._runs: dict[str, _Run] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()

    def create(self, spec: dict, lockstep_with: str | None = None) -> list[str]:
        sc = parse_scenario(spec["scenario_spec"]) if spec.get("scenario_spec") else get_scenario(spec["scenario"])
        steps = spec.get("steps") or sc.steps
        runs = []
        for ctl in [spec["controller"]] + ([lockstep_with] if lockstep_with else []):
            rid = f"r{next(self._ids)}"
            loop = ClosedLoop(sc, ctl, spec.get("model", "linear"), int(spec.get("seed", 0)))
            runs.append(_Run(rid, {**spec, "controller": ctl}, loop, steps))
        if len(runs) == 2:
            runs[0].paired_with, runs[1].paired_with = runs[1].id, runs[0].id
        cmds: queue.Queue = queue.Queue()
        with self._lock:
            for r in runs:
                r.cmds = cmds  # type: ignore[attr-defined]
                self._runs[r.id] = r
        threading.Thread(target=self._work, args=(runs, cmds, spec.get("rate_hz")), daemon=True).start()
        return [r.id for r in runs]

    def _work(self, runs: list[_Run], cmds: queue.Queue, rate: float | None) -> None:
        period = 1.0 / rate if rate else 0.0
        paused = False
        while True:
            while not cmds.empty():
                name, payload, reply = cmds.get()
                if name == "pause":
                    paused = True
                elif name == "resume":
                    paused = False
                elif name == "stop":
                    for r in runs:
                        r.state = "stopped"
                        r.emit("state", {"state": "stopped"})
                    return
                elif name == "shift":
                    for r in runs:
                        at = r.loop.inject(payload)
                        r.emit("shift", {"t": r.loop.t, "applies_at": at, **payload.to_dict()})
                if name in ("pause", "resume"):
                    for r in runs:
                        r.state = "paused" if paused else "running"
                        r.emit("state", {"state": r.state})
                reply.put(None)
            if paused:
                time.sleep(0.02)
                continue
            if runs[0].loop.t >= (runs[0].steps or 10**9):
                for r in runs:
                    r.state = "finished"
                    r.emit("state", {"state": "finished"})
                return
            for r in runs:
                rec = r.loop.step()
                r.records.append(rec)
                r.emit("step", rec)
            if period:
                time.sleep(period)

    def _get(self, rid: str) -> _Run:
        if rid not in self._runs:
            raise KeyError(rid)
        return self._runs[rid]

    def list(self) -> list[dict]:
        return [r.info() for r in self._runs.values()]

    def get(self, rid: str) -> dict:
        return self._get(rid).info()

    def command(self, rid: str, name: str, payload: dict | None = None) -> dict:
        r = self._get(rid)
        if r.state in ("finished", "stopped"):
            raise ValueError(f"run {rid} is {r.state}")
        if name == "shift":
            sh = parse_shift(payload, "shift", default_at=r.loop.t)
            reply: queue.Queue = queue.Queue()
            r.cmds.put(("shift", sh, reply))  # type: ignore[attr-defined]
            reply.get(timeout=5)
            return {"applies_at": max(sh.at, r.loop.t)}
        reply = queue.Queue()
        r.cmds.put((name, None, reply))  # type: ignore[attr-defined]
        reply.get(timeout=5)
        return {"state": r.state}

    def subscribe(self, rid: str, cb: Callable[[str, dict], None]) -> Callable[[], None]:
        r = self._get(rid)
        r.subs.append(cb)
        return lambda: r.subs.remove(cb) if cb in r.subs else None

    def telemetry(self, rid: str, since: int = 0, limit: int = 1000) -> list[dict[str, Any]]:
        return [x for x in self._get(rid).records if x["t"] >= since][:limit]
