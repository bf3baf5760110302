"""Typed commands, the once-only conversion of a POST /runs body, and limits defined once."""

from __future__ import annotations

import dataclasses
import inspect
import threading

import pytest
from srv_helpers import A2, wait_for

import server.manager
import server.schemas
from cfdash.core.records import RunSpec
from cfdash.core.registry import get_scenario
from cfdash.core.scenario import parse_shift
from server import limits
from server.commands import COMMANDS, InjectShift, Pause, Resume, Stop
from server.errors import ConflictError
from server.manager import RunManager, default_loop
from server.schemas import RunCreate, ShiftCreate, run_spec
from server.worker import Cycle, Pending, Worker

SHIFT = parse_shift({"target": "A", "to": A2}, "", default_at=0)


# ----------------------------------------------------------------------------- typed commands

class _FakeLoop:
    def __init__(self) -> None:
        self.t = 7
        self.injected: list = []

    def inject(self, shift):
        self.injected.append(shift)
        return max(shift.at, self.t)


class _FakeRun:
    """What the worker reads and writes of a run, without files or a loop thread."""

    def __init__(self, rid: str) -> None:
        self.id = rid
        self.spec = RunSpec(get_scenario("nominal"), steps=10)
        self.state = "running"
        self.states: list[str] = []
        self.lock = threading.RLock()
        self.loop = _FakeLoop()

    def set_state(self, state: str, error=None, before_publish=None) -> None:
        self.state = state
        self.states.append(state)


def _worker(*runs) -> Worker:
    return Worker(list(runs), lambda r: r.loop, None, close_files=lambda r, s: None, on_exit=lambda w: None)


def _apply(w: Worker, cmd) -> Pending:
    p = Pending(cmd)
    w.apply(p)
    assert p.done.is_set()
    return p


def test_commands_are_small_frozen_types() -> None:
    assert COMMANDS == (Pause, Resume, Stop, InjectShift)
    for cmd in (Pause(), Resume(), Stop(), InjectShift(SHIFT)):
        assert dataclasses.is_dataclass(cmd) and type(cmd).__dataclass_params__.frozen  # type: ignore[attr-defined]
    with pytest.raises(dataclasses.FrozenInstanceError):
        InjectShift(SHIFT).shift = SHIFT  # type: ignore[misc]
    assert Pause() == Pause() and InjectShift(SHIFT).shift is SHIFT


def test_worker_dispatches_each_command_by_type_to_every_run_of_a_pair() -> None:
    a, b = _FakeRun("a"), _FakeRun("b")
    w = _worker(a, b)
    assert _apply(w, Pause()).result == {"state": "paused"} and w.paused
    assert a.states == b.states == ["paused"]
    p = _apply(w, Pause())
    assert isinstance(p.error, ConflictError) and "only a running run can be paused" in str(p.error)
    assert _apply(w, InjectShift(SHIFT)).result == {"applies_at": 7}     # `at` 0 is in the past: now
    assert a.loop.injected == b.loop.injected == [SHIFT]
    assert _apply(w, Resume()).result == {"state": "running"} and not w.paused
    assert isinstance(_apply(w, Resume()).error, ConflictError)
    assert _apply(w, Stop()).result == {"state": "stopped"} and w.stopping
    a.state = "stopped"
    for cmd in (Stop(), Pause(), InjectShift(SHIFT)):
        assert isinstance(_apply(w, cmd).error, ConflictError)


def test_a_string_is_not_a_command(tmp_path) -> None:
    w = _worker(_FakeRun("a"))
    p = _apply(w, "pause")   # type: ignore[arg-type]
    assert isinstance(p.error, TypeError) and not w.paused
    cancelled = Pending(Pause(), cancelled=True)
    w.apply(cancelled)
    assert not cancelled.done.is_set() and not w.paused      # a caller that gave up: not applied
    m = RunManager(str(tmp_path), record=False)
    try:
        rid = m.create({"scenario": "nominal", "steps": None, "rate_hz": 100})[0]
        with pytest.raises(TypeError, match="^command:"):
            m.command(rid, "pause")   # type: ignore[arg-type]
        assert m.command(rid, Pause()) == {"state": "paused"}
        assert m.command(rid, Stop()) == {"state": "stopped"}
        with pytest.raises(ConflictError, match="stopped"):
            m.command(rid, Resume())
    finally:
        m.shutdown()


def test_cycle_is_checked_when_built() -> None:
    with pytest.raises(ValueError, match="^cycle:"):
        Cycle(0, (SHIFT,))
    with pytest.raises(ValueError, match="^cycle:"):
        Cycle(10, ())
    assert Cycle(10, (SHIFT,)).period == 10


# ----------------------------------------------------------------------------- validation once

def test_run_create_converts_once_to_the_core_run_spec() -> None:
    spec = RunCreate.model_validate({"scenario": "gradual", "controller": "robust", "seed": 4}).to_run_spec()
    assert isinstance(spec, RunSpec) and spec.scenario.name == "gradual" and spec.steps == 900
    assert spec.public() == {"scenario": "gradual", "controller": "robust", "model": "linear", "seed": 4,
                             "steps": 900, "rate_hz": None}
    until_stopped = RunCreate.model_validate({"steps": None, "rate_hz": 5}).to_run_spec()
    assert until_stopped.steps is None and until_stopped.rate_hz == 5.0 and until_stopped.scenario.name == "abrupt"
    short = RunCreate.model_validate({"scenario": "nominal", "steps": 40}).to_run_spec()
    assert short.steps == short.scenario.steps == 40
    with pytest.raises(ValueError, match=r"^controller: must be one of \[.*\], got 'magic'$"):
        RunCreate.model_validate({"controller": "magic"}).to_run_spec()
    with pytest.raises(ValueError, match="^model: must be one of"):
        run_spec({"model": "quantum"})
    with pytest.raises(ValueError, match="^seed: "):         # pydantic's refusal, named like the HTTP answer
        run_spec({"seed": -1})
    with pytest.raises(ValueError, match="^scenario_spec.plant: "):
        run_spec({"scenario_spec": {"steps": 5}})
    assert ShiftCreate.model_validate({"target": "A", "to": A2}).to_shift().at == 0


def test_no_second_validation_in_the_manager(tmp_path) -> None:
    assert not hasattr(server.manager, "normalise_spec") and not hasattr(server.manager, "parse_live_shift")
    seen: list = []

    def loop_factory(run):
        seen.append(run.spec)
        return default_loop(run)

    m = RunManager(str(tmp_path), record=False, loop_factory=loop_factory)
    try:
        spec = RunSpec(get_scenario("nominal").with_steps(5), "nominal", steps=5)
        rid = m.create(spec)[0]
        wait_for(lambda: m.get(rid)["state"] == "finished")
        assert seen == [spec] and seen[0] is spec    # taken as it is, not re-validated or rebuilt
    finally:
        m.shutdown()


def test_post_runs_converts_the_body_exactly_once(client, monkeypatch) -> None:
    calls = {"to_run_spec": 0, "parse_scenario": 0}
    to_run_spec, parse_scenario = RunCreate.to_run_spec, server.schemas.parse_scenario

    def counted_to_run_spec(self):
        calls["to_run_spec"] += 1
        return to_run_spec(self)

    def counted_parse_scenario(d):
        calls["parse_scenario"] += 1
        return parse_scenario(d)

    monkeypatch.setattr(RunCreate, "to_run_spec", counted_to_run_spec)
    monkeypatch.setattr(server.schemas, "parse_scenario", counted_parse_scenario)
    body = {"scenario_spec": {**get_scenario("nominal").to_dict(), "steps": 20}, "controller": "nominal"}
    r = client.post("/runs", json=body, params={"lockstep_with": "robust"})
    assert r.status_code == 201, r.text
    assert calls == {"to_run_spec": 1, "parse_scenario": 1}        # the baseline shares the converted spec
    bad = client.post("/runs", json={"controller": "magic"})
    assert bad.status_code == 422 and bad.json()["field"] == "controller"
    assert bad.json()["detail"].startswith("controller: must be one of")
    bad = client.post("/runs", json={"scenario": "nominal"}, params={"lockstep_with": "magic"})
    assert bad.status_code == 422 and bad.json()["detail"].startswith("lockstep_with: controller: must be one of")


# ----------------------------------------------------------------------------- limits once

def test_request_schemas_read_their_limits_from_server_limits(client) -> None:
    props = RunCreate.model_json_schema()["properties"]

    def bound(name: str, key: str):
        p = props[name]
        return p.get(key, next((a.get(key) for a in p.get("anyOf", []) if key in a), None))

    assert bound("steps", "maximum") == limits.MAX_STEPS and bound("seed", "maximum") == limits.MAX_SEED
    assert bound("rate_hz", "maximum") == limits.MAX_RATE_HZ
    assert bound("controller", "maxLength") == limits.MAX_CONTROLLER_NAME
    r = client.post("/runs", json={"steps": limits.MAX_STEPS + 1})
    assert r.status_code == 422 and r.json()["field"] == "steps"
    assert inspect.signature(RunManager).parameters["max_runs"].default == limits.DEFAULT_MAX_RUNS
