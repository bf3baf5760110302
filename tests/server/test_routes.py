"""Routes through TestClient (lifespan on, real manager, real closed loops, real files)."""

from __future__ import annotations

import json
import threading
from dataclasses import replace

import pytest
from srv_helpers import A2, wait_for

from cfdash.core.scenario import parse_shift
from server.commands import InjectShift, Pause, Resume, Stop
from server.manager import RunManager
from server.settings import Settings

SHIFT = {"target": "A", "to": A2, "profile": "step"}


def _shift(body: dict) -> InjectShift:
    return InjectShift(parse_shift(body, "", default_at=0))


def _no_constants(c):
    raise AssertionError(f"non-JSON constant {c} in a response")


def _state(c, rid):
    return c.get(f"/runs/{rid}").json()["state"]


def _start(c, **over):
    body = {"scenario": "abrupt", "controller": "cf", "seed": 0, "steps": None, "rate_hz": 200}
    body.update(over)
    r = c.post("/runs", json=body)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_health_catalogue_and_index(client):
    h = client.get("/health").json()
    assert h["status"] == "ok" and h["runs"] == 0 and h["workers_alive"] == 0 and h["panel_port"] is None
    names = {s["name"] for s in client.get("/scenarios").json()}
    assert {"abrupt", "obs-drift", "gradual", "nominal"} <= names
    ctrls = {c["name"] for c in client.get("/controllers").json()}
    assert {"oracle", "nominal", "robust", "fixed", "cf", "cf-no-ratelimit", "cf-no-tightening"} <= ctrls
    page = client.get("/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert client.get("/openapi.json").json()["paths"].keys() >= {
        "/health", "/scenarios", "/controllers", "/runs", "/runs/{run_id}", "/runs/{run_id}/shifts",
        "/runs/{run_id}/pause", "/runs/{run_id}/resume", "/runs/{run_id}/stop", "/runs/{run_id}/telemetry",
        "/runs/{run_id}/stream", "/runs/{run_id}/recording.rrd"}


def test_finite_run_finishes_with_metrics_and_paged_telemetry(client):
    rid = _start(client, scenario="nominal", steps=120, rate_hz=None, controller="nominal")
    wait_for(lambda: _state(client, rid) == "finished")
    run = client.get(f"/runs/{rid}").json()
    assert run["t"] == 120 and run["error"] is None and run["steps"] == 120
    assert run["metrics"]["violations"] == 0 and run["metrics"]["rmse_x1_pre"] > 0
    recs = client.get(f"/runs/{rid}/telemetry", params={"since": 0, "limit": 1000}).json()
    assert [r["t"] for r in recs] == list(range(120))
    page = client.get(f"/runs/{rid}/telemetry", params={"since": 100, "limit": 7})
    assert [r["t"] for r in page.json()] == list(range(100, 107)) and page.headers["x-next-since"] == "107"
    assert client.get(f"/runs/{rid}/telemetry", params={"since": 500}).json() == []
    for k in ("x", "y", "r", "u", "z_mean", "z_cov", "x_hat", "surprise", "surprise_norm", "alpha", "cfi", "beta",
              "bounds", "violation", "qp_status", "qp_iters", "plan", "timing"):
        assert k in recs[0], k
    assert client.post(f"/runs/{rid}/stop").status_code == 409          # finished: not stoppable
    assert client.post(f"/runs/{rid}/shifts", json=SHIFT).status_code == 409


def test_live_shift_applies_next_step_and_shows_in_telemetry_and_state(client):
    rid = _start(client)
    wait_for(lambda: client.get(f"/runs/{rid}").json()["t"] > 20)
    r = client.post(f"/runs/{rid}/shifts", json={"target": "C", "add": [[0.3, 0], [0, 0.2]], "profile": "exp", "tau": 40})
    assert r.status_code == 202
    at = r.json()["applies_at"]
    assert at > 20
    wait_for(lambda: client.get(f"/runs/{rid}").json()["t"] > at + 2)
    rec = client.get(f"/runs/{rid}/telemetry", params={"since": at, "limit": 1}).json()[0]
    assert rec["t"] == at and rec["shifts"][0]["target"] == "C" and rec["shifts"][0]["at"] == at
    before = client.get(f"/runs/{rid}/telemetry", params={"since": at - 1, "limit": 1}).json()[0]
    assert "shifts" not in before
    run = client.get(f"/runs/{rid}").json()
    assert run["shifts"][0]["at"] == at and run["shifts"][0]["tau"] == 40
    # a shift in the future applies then
    r = client.post(f"/runs/{rid}/shifts", json={**SHIFT, "at": at + 50})
    assert r.json()["applies_at"] == at + 50


def test_pause_resume_stop_and_409s(client):
    rid = _start(client)
    assert client.post(f"/runs/{rid}/resume").status_code == 409      # running
    r = client.post(f"/runs/{rid}/pause")
    assert r.status_code == 200 and r.json()["state"] == "paused"
    t0 = client.get(f"/runs/{rid}").json()["t"]
    assert client.post(f"/runs/{rid}/pause").status_code == 409
    assert client.post(f"/runs/{rid}/shifts", json=SHIFT).status_code == 202   # queued for the next step
    import time
    time.sleep(0.2)
    assert client.get(f"/runs/{rid}").json()["t"] == t0                # no step while paused
    assert client.post(f"/runs/{rid}/resume").json()["state"] == "running"
    wait_for(lambda: client.get(f"/runs/{rid}").json()["t"] > t0 + 5)
    r = client.post(f"/runs/{rid}/stop")
    assert r.status_code == 200 and r.json()["state"] == "stopped"
    for cmd in ("stop", "pause", "resume"):
        r = client.post(f"/runs/{rid}/{cmd}")
        assert r.status_code == 409 and "stopped" in r.json()["detail"]
    assert client.get(f"/runs/{rid}/recording.rrd").status_code == 200


@pytest.mark.parametrize("body,field", [
    ({"target": "A", "to": [[1, 2]]}, "to"),
    ({"target": "Q", "to": A2}, "target"),
    ({"target": "A", "add": [[0, 0], [0, 0]], "profile": "exp", "tau": 0}, "tau"),
    ({"target": "A", "add": [[0, 0], [0, 0]], "profile": "exp", "tau": -3}, "tau"),
    ({"target": "A", "to": A2, "bogus": 1}, "bogus"),
    ({"target": "A"}, "to"),
    ({"target": "A", "to": A2, "add": A2}, "to"),
    ({"target": "A", "to": [["a", 0], [0, 0]]}, "to[0][0]"),
    ({"target": "B", "to": [[0.1, 0.2]]}, "to"),
    ({"target": "A", "to": A2, "profile": "ramp"}, "profile"),
    ({"target": "A", "to": A2, "at": -1}, "at"),
])
def test_bad_shifts_are_refused_naming_the_field_and_the_run_goes_on(client, body, field):
    rid = _start(client)
    r = client.post(f"/runs/{rid}/shifts", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith(field), r.json()
    t0 = client.get(f"/runs/{rid}").json()["t"]
    wait_for(lambda: client.get(f"/runs/{rid}").json()["t"] > t0)
    assert _state(client, rid) == "running"


def test_nan_and_broken_json_are_422_without_echo(client):
    rid = _start(client)
    for raw, field in [(b'{"target":"C","add":[[NaN,0],[0,0]],"profile":"step"}', "add"),
                       (b'{"target":"A","to":[[Infinity,0],[0,1]]}', "to"),
                       (b'{"target":"A","to":', "body"),
                       (b'[1, 2]', "body")]:
        r = client.post(f"/runs/{rid}/shifts", content=raw, headers={"content-type": "application/json"})
        assert r.status_code == 422, (raw, r.text)
        assert r.json()["detail"].startswith(field), (raw, r.json())
        json.loads(r.text, parse_constant=_no_constants)                  # strict JSON, no echoed NaN
    r = client.post("/runs", content=b'{"scenario":"abrupt","rate_hz":NaN}', headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["field"] == "rate_hz"
    json.loads(r.text, parse_constant=_no_constants)
    assert _state(client, rid) == "running"


@pytest.mark.parametrize("body,field", [
    ({"scenario": "nope"}, "scenario"),
    ({"controller": "magic"}, "controller"),
    ({"model": "quantum"}, "model"),
    ({"steps": 0}, "steps"),
    ({"rate_hz": -1}, "rate_hz"),
    ({"seed": -1}, "seed"),
    ({"bogus": True}, "bogus"),
    ({"scenario": "abrupt", "scenario_spec": {"plant": {}}}, "scenario"),
    ({"scenario_spec": {"plant": {"A": [[1, 0]], "B": [[0.05], [0.1]], "C": [[1, 0], [0, 1]]}}}, "scenario_spec.plant.A"),
    ({"scenario_spec": {"plant": {"A": [[1, 0], [0, 1]], "B": [[0.05], [0.1]], "C": [[1, 0], [0, 1]]}, "bogus": 1}},
     "scenario_spec.bogus"),
    ({"scenario_spec": {"plant": {"A": [[1, 0], [0, 1]], "B": [[0.05], [0.1]], "C": [[1, 0], [0, 1]]},
                        "shifts": [{"at": 3, "target": "A", "add": [[0, 0], [0, 0]], "profile": "exp", "tau": 0}]}},
     "scenario_spec.shifts[0].tau"),
])
def test_bad_run_specs_are_refused_naming_the_field(client, body, field):
    r = client.post("/runs", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith(field), r.json()
    assert client.get("/runs").json() == []


def test_scenario_spec_run(client):
    spec = {"name": "mine", "steps": 50, "plant": {"A": [[0.97, 0.08], [-0.12, 0.96]], "B": [[0.05], [0.1]],
                                                  "C": [[1, 0], [0, 1]]},
            "reference": {"kind": "square", "amplitude": 0.5, "period": 20},
            "shifts": [{"at": 20, "target": "B", "to": [[0.03], [0.06]], "profile": "step"}]}
    rid = client.post("/runs", json={"scenario_spec": spec, "controller": "robust"}).json()["id"]
    wait_for(lambda: _state(client, rid) == "finished")
    run = client.get(f"/runs/{rid}").json()
    assert run["scenario"] == "mine" and run["t"] == 50


def test_unknown_run_is_404_everywhere(client):
    for method, path in [("get", "/runs/nope"), ("get", "/runs/nope/telemetry"), ("get", "/runs/nope/stream"),
                         ("get", "/runs/nope/recording.rrd"), ("post", "/runs/nope/pause"),
                         ("post", "/runs/nope/resume"), ("post", "/runs/nope/stop")]:
        r = getattr(client, method)(path)
        assert r.status_code == 404 and r.json()["field"] == "run_id", (path, r.text)
    assert client.post("/runs/nope/shifts", json=SHIFT).status_code == 404


def test_limit_of_concurrent_runs_is_a_clear_429(make_client):
    c = make_client(max_runs=2)
    a, b = _start(c, rate_hz=50), _start(c, rate_hz=50)
    r = c.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 50})
    assert r.status_code == 429 and "limit" in r.json()["detail"]
    assert c.post(f"/runs/{a}/stop").status_code == 200
    assert c.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 50}).status_code == 201
    assert _state(c, b) == "running"


def test_token_guards_every_request(make_client):
    c = make_client(token="s3cret-token")
    body = {"scenario": "abrupt", "steps": 30}
    assert c.post("/runs", json=body).status_code == 401
    assert c.post("/runs", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401
    r = c.post("/runs", json=body, headers={"Authorization": "Bearer s3cret-token"})
    assert r.status_code == 201
    rid = r.json()["id"]
    assert c.get(f"/runs/{rid}").status_code == 401                      # reads need it too
    assert c.get(f"/runs/{rid}", headers={"Authorization": "Bearer s3cret-token"}).status_code == 200
    assert c.post(f"/runs/{rid}/stop").status_code == 401
    assert c.get("/health").json()["auth"] is True                        # the one open route


def test_non_loopback_bind_without_token_is_refused():
    with pytest.raises(ValueError, match="host: refusing to bind"):
        Settings(host="0.0.0.0", token=None)
    assert Settings(host="0.0.0.0", token="t").host == "0.0.0.0"
    assert Settings(host="::1").host == "::1" and Settings(host="localhost").host == "localhost"


def test_cli_refuses_public_bind_without_token(tmp_path):
    import os
    import subprocess
    import sys
    env = {k: v for k, v in os.environ.items() if k != "CFDASH_TOKEN"}
    p = subprocess.run([sys.executable, "-m", "cfdash.cli", "serve", "--host", "0.0.0.0", "--port", "0",
                        "--data-dir", str(tmp_path)], capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 2 and "CFDASH_TOKEN" in p.stderr
    import socket
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        p = subprocess.run([sys.executable, "-m", "cfdash.cli", "serve", "--port", str(port), "--data-dir",
                            str(tmp_path)], capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 2 and p.stderr.startswith("cfdash serve: error: --port:")
    (tmp_path / "file").write_text("")
    p = subprocess.run([sys.executable, "-m", "cfdash.cli", "serve", "--data-dir", str(tmp_path / "file" / "d")],
                       capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 2 and p.stderr.startswith("cfdash serve: error: --data-dir:")


def test_sse_stream_sends_state_steps_shift_and_ends_with_final_state(client):
    rid = _start(client, steps=None, rate_hz=400)
    events: list[tuple[str, dict]] = []
    sent = set()
    with client.stream("GET", f"/runs/{rid}/stream") as s:
        ev = None
        for line in s.iter_lines():
            if line.startswith("event:"):
                ev = line.split(":", 1)[1].strip()
            elif line.startswith("data:"):
                events.append((ev, json.loads(line[5:])))
                steps = [d for e, d in events if e == "step"]
                # once each: a shift or state event can arrive while the step count is still 30 or 60
                if len(steps) >= 30 and "shift" not in sent:
                    sent.add("shift")
                    client.post(f"/runs/{rid}/shifts", json=SHIFT)
                if len(steps) >= 60 and "stop" not in sent:
                    sent.add("stop")
                    client.post(f"/runs/{rid}/stop")
    kinds = [e for e, _ in events]
    assert kinds[0] == "state" and events[0][1]["state"] == "running"
    assert [d.get("replayed") for e, d in events if e == "shift"] == [None]      # live, once
    assert "shift" in kinds and kinds[-1] == "state" and events[-1][1]["state"] == "stopped"
    ts = [d["t"] for e, d in events if e == "step"]
    assert ts == list(range(ts[0], ts[0] + len(ts)))                      # consecutive, none lost
    tel = client.get(f"/runs/{rid}/telemetry", params={"since": ts[0], "limit": len(ts)}).json()
    assert [d for e, d in events if e == "step"] == tel[:len(ts)]        # the same records


def test_sse_replay_with_since_for_a_finished_run(client):
    # paced at 500 Hz (0.8 s in all) so the shift at t=390 is posted well before the run gets there:
    # at full speed a 400-step run can finish before the request lands (a CI run did)
    rid = _start(client, steps=400, rate_hz=500)
    assert client.post(f"/runs/{rid}/shifts", json={**SHIFT, "at": 390}).json() == {"applies_at": 390}
    wait_for(lambda: _state(client, rid) == "finished")
    with client.stream("GET", f"/runs/{rid}/stream", params={"since": 10}) as s:
        body = s.read().decode()
    ts = [json.loads(line[5:])["t"] for line in body.splitlines() if line.startswith("data:") and '"x"' in line]
    assert ts == list(range(10, 400))
    shifts = [json.loads(line[5:]) for line in body.splitlines() if line.startswith("data:") and '"replayed"' in line]
    assert [(s["at"], s["replayed"]) for s in shifts] == [(390, True)]


def test_failed_run_is_marked_with_its_error_and_closes_its_recording(tmp_path):
    from cfdash.core.registry import make_loop

    class Boom:
        def __init__(self, run):
            self.loop = make_loop(run.spec.scenario, "nominal", sinks=[run])
            self.t = 0
            self.metrics = self.loop.metrics

        def step(self):
            if self.loop.t == 25:
                raise FloatingPointError("plant diverged")
            return self.loop.step()

        def inject(self, s):
            return self.loop.inject(s)

    m = RunManager(str(tmp_path), loop_factory=Boom)
    try:
        rid = m.create({"scenario": "abrupt", "steps": None})[0]
        wait_for(lambda: m.get(rid)["state"] == "failed")
        info = m.get(rid)
        assert "FloatingPointError: plant diverged" in info["error"] and info["t"] == 25
        from srv_rrd_read import scalars_by_step
        assert sorted(scalars_by_step(m.recording_path(rid), "/timeseries/state/x")) == list(range(25))
        assert len(m.telemetry(rid, 0, 100)) == 25
        with pytest.raises(Exception, match="failed"):
            m.command(rid, Pause())
        wait_for(lambda: m.workers_alive() == 0)
    finally:
        m.shutdown()


def test_a_crashing_subscriber_never_stops_the_loop(tmp_path):
    m = RunManager(str(tmp_path), record=False)
    try:
        rid = m.create({"scenario": "abrupt", "steps": None, "rate_hz": 500})[0]
        good: list[int] = []
        m.subscribe(rid, lambda e, d: (_ for _ in ()).throw(RuntimeError("bad subscriber")))
        m.subscribe(rid, lambda e, d: good.append(d.record.t) if e == "step" else None)
        wait_for(lambda: len(good) > 30)
        assert m.get(rid)["state"] == "running"
    finally:
        m.shutdown()


def test_lockstep_pair_steps_together_and_shares_commands(tmp_path):
    m = RunManager(str(tmp_path))
    try:
        main, base = m.create({"scenario": "abrupt", "controller": "cf", "seed": 3, "steps": None, "rate_hz": 300},
                              lockstep_with="nominal")
        assert m.get(main)["paired_with"] == base and m.get(base)["paired_with"] == main
        assert m.get(base)["controller"] == "nominal" and m.get(base)["seed"] == 3
        wait_for(lambda: m.get(main)["t"] > 10)
        at = m.command(base, _shift({"target": "A", "to": A2}))["applies_at"]
        m.command(main, Pause())
        assert m.get(base)["state"] == "paused"
        assert m.get(main)["t"] == m.get(base)["t"]
        m.command(base, Resume())
        wait_for(lambda: m.get(main)["t"] > at + 3)
        m.command(main, Stop())
        a, b = m.get(main), m.get(base)
        assert a["state"] == b["state"] == "stopped" and a["t"] == b["t"]
        assert m.telemetry(main, at, 1)[0]["shifts"][0]["at"] == at == m.telemetry(base, at, 1)[0]["shifts"][0]["at"]
        # same plant noise: the first observation is identical under both controllers
        assert m.telemetry(main, 0, 1)[0]["y"] == m.telemetry(base, 0, 1)[0]["y"]
    finally:
        m.shutdown()


def test_many_concurrent_requests_do_not_disturb_a_run(client):
    rid = _start(client, rate_hz=300)
    errors: list[int] = []

    def hammer():
        for _ in range(15):
            for r in (client.get(f"/runs/{rid}"), client.get(f"/runs/{rid}/telemetry", params={"since": 0, "limit": 50}),
                      client.post(f"/runs/{rid}/shifts", json={"target": "A", "to": [[1]]})):
                if r.status_code >= 500:
                    errors.append(r.status_code)

    th = [threading.Thread(target=hammer) for _ in range(4)]
    for t in th:
        t.start()
    for t in th:
        t.join()
    assert errors == [] and _state(client, rid) == "running"


def test_live_grpc_stream_binds_loopback_and_frees_its_port(tmp_path):
    import socket

    from srv_helpers import free_port
    port = free_port()
    m = RunManager(str(tmp_path), max_runs=1, rerun_grpc_port=port)
    try:
        rid = m.create({"scenario": "abrupt", "steps": None, "rate_hz": 100})[0]
        assert m.get(rid)["rerun_live_url"] == f"rerun+http://127.0.0.1:{port}/proxy"
        with socket.create_connection(("127.0.0.1", port), timeout=2):
            pass
        m.command(rid, Stop())
        rid2 = m.create({"scenario": "abrupt", "steps": 20})[0]     # the port went back to the pool
        assert m.get(rid2)["rerun_live_url"] == f"rerun+http://127.0.0.1:{port}/proxy"
    finally:
        m.shutdown()


def test_demo_cycle_flips_A_back_and_forth(tmp_path):
    from server.app import demo_spec
    spec, cycle = demo_spec(Settings(data_dir=str(tmp_path)))
    assert spec.public() == {"scenario": "abrupt", "controller": "cf", "model": "linear", "seed": 0, "steps": None,
                             "rate_hz": 20.0}
    m = RunManager(str(tmp_path), record=False)
    try:
        rid = m.create({**spec.public(), "rate_hz": None, "steps": 620}, cycle=replace(cycle, period=100))[0]
        wait_for(lambda: m.get(rid)["state"] == "finished", timeout=60)
        got = [(s["at"], s["to"][0][1]) for s in m.get(rid)["shifts"]]
        assert got == [(400, 0.08), (500, 0.24), (600, 0.08)]           # A1, A2, A1 after the scenario's own shift
        assert m.telemetry(rid, 500, 1)[0]["shifts"][0]["at"] == 500
    finally:
        m.shutdown()


def test_missing_page_and_failing_panel_do_not_stop_the_service(tmp_path, monkeypatch):
    import sys
    import types

    from fastapi.testclient import TestClient

    from server.app import create_app
    monkeypatch.setenv("CFDASH_STATIC_DIR", str(tmp_path / "nowhere"))
    fake = types.ModuleType("server.panel")

    def boom(*a, **k):
        raise RuntimeError("viser exploded")

    fake.start_panel = boom
    monkeypatch.setitem(sys.modules, "server.panel", fake)
    import server
    monkeypatch.setattr(server, "panel", fake, raising=False)
    app = create_app(Settings(data_dir=str(tmp_path / "d"), demo=True, panel_port=free_port_()))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        h = c.get("/health").json()
        assert h["status"] == "ok" and h["panel_port"] is None and h["workers_alive"] == 1   # demo runs
        page = c.get("/")
        assert page.status_code == 200 and "cfdash service" in page.text


def free_port_() -> int:
    from srv_helpers import free_port
    return free_port()


def test_a_subscriber_may_command_its_own_run(tmp_path):
    m = RunManager(str(tmp_path), record=False)
    try:
        rid = m.create({"scenario": "abrupt", "steps": None, "rate_hz": None})[0]
        answers: list[dict] = []
        seen: list[int] = []

        def on(ev, d):
            if ev == "step" and d.record.t >= 40 and not seen:
                seen.append(d.record.t)
                answers.append(m.command(rid, _shift({"target": "A", "to": A2})))
                answers.append(m.command(rid, Stop()))

        m.subscribe(rid, on)
        wait_for(lambda: m.get(rid)["state"] == "stopped", timeout=30)
        assert answers == [{"applies_at": seen[0] + 1}, {"state": "stopped"}]
        assert m.get(rid)["t"] == seen[0] + 1
    finally:
        m.shutdown()
