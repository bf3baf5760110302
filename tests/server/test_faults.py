"""Faults and hostile input, in process (TestClient with its lifespan, real manager, real files).

Each test here was written against the code before its fix and failed there (issue 11); the item
number is in the test's docstring. The real-server versions are in test_faults_e2e.py.
"""

from __future__ import annotations

import json

from srv_helpers import wait_for

PLANT = {"A": [[0.97, 0.08], [-0.12, 0.96]], "B": [[0.05], [0.1]], "C": [[1, 0], [0, 1]]}


def _raw(c, path, text: str, **kw):
    return c.post(path, content=text.encode("utf-8"), headers={"content-type": "application/json", **kw})


def test_lone_surrogate_registers_no_run_and_holds_no_slot(make_client):
    """Item 1: a name with a lone UTF-16 surrogate is refused (422 naming the field) before any run
    exists: GET /runs keeps working, no slot is held, shutdown is clean."""
    c = make_client(max_runs=2)
    spec = json.dumps({"name": "X", "steps": 20, "plant": PLANT}).replace('"X"', '"\\ud800"')
    for _ in range(2):
        r = _raw(c, "/runs", '{"scenario_spec": ' + spec + "}")
        assert r.status_code == 422, r.text
        assert r.json()["field"] == "scenario_spec.name", r.json()
    r = _raw(c, "/runs", '{"scenario": "\\ud800"}')
    assert r.status_code == 422 and r.json()["field"] == "scenario", r.text
    assert c.get("/runs").status_code == 200 and c.get("/runs").json() == []
    assert c.get("/health").json()["active"] == 0
    ok = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": 20})
    assert ok.status_code == 201, ok.text
    wait_for(lambda: c.get(f"/runs/{ok.json()['id']}").json()["state"] == "finished")


def test_a_run_whose_summary_cannot_be_written_is_never_registered(tmp_path):
    """Item 1, at the manager: whatever fails while creating a run (here: the summary cannot be
    encoded) leaves no run, no slot, no files and no unstarted worker behind."""
    import dataclasses

    import pytest

    from cfdash.core import registry
    from cfdash.core.records import RunSpec
    from server.manager import RunManager

    sc = dataclasses.replace(registry.get_scenario("nominal"), name="\ud800")
    m = RunManager(str(tmp_path), max_runs=1)
    try:
        with pytest.raises(ValueError):
            m.create(RunSpec(sc, "nominal", "linear", seed=0, steps=20, rate_hz=None))
        assert m.list() == [] and m.workers_alive() == 0 and list(tmp_path.iterdir()) == []
        rid = m.create({"scenario": "nominal", "controller": "nominal", "steps": 20})[0]   # the slot is free
        wait_for(lambda: m.get(rid)["state"] == "finished")
    finally:
        m.shutdown()


def _threads() -> int:
    import os

    return len(os.listdir("/proc/self/task"))


def test_recorded_runs_leave_no_threads_behind(tmp_path):
    """Item 2: every run's Rerun stream is closed and released (its RecordingStream and ChunkBatcher
    threads end), with a file sink and with a live gRPC server sink. Before: +2..4 threads per run."""
    import pytest
    from srv_helpers import free_port

    from server.manager import RunManager

    for grpc in (None, free_port()):
        m = RunManager(str(tmp_path / f"d{grpc}"), max_runs=2, rerun_grpc_port=grpc)
        try:
            def one_run(m=m):
                rid = m.create({"scenario": "nominal", "controller": "nominal", "steps": 5})[0]
                wait_for(lambda: m.get(rid)["state"] == "finished")

            one_run()
            base = _threads()
            for _ in range(20):
                one_run()
            try:
                wait_for(lambda b=base: _threads() <= b + 3, timeout=10)
            except AssertionError:
                pytest.fail(f"grpc={grpc}: {_threads() - base} more threads after 20 runs")
        finally:
            m.shutdown()


class _FullFile:
    """A file object that takes `room` writes, then fails as a full disk does (ENOSPC)."""

    def __init__(self, f, room: int):
        self.f, self.room = f, room

    def write(self, data):
        import errno

        self.room -= 1
        if self.room < 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.f.write(data)

    def flush(self):
        if self.room < 0:
            import errno

            raise OSError(errno.ENOSPC, "No space left on device")
        return self.f.flush()

    def __getattr__(self, name):
        return getattr(self.f, name)


def test_enospc_fails_the_run_with_its_error_and_new_runs_get_507(make_client, monkeypatch):
    """Item 3, in process: the telemetry file fails with ENOSPC after 40 records: the run fails
    saying "disk full", its files are closed anyway, and with the disk (seen as) full POST /runs
    is a 507 naming the data dir, not a 500."""
    import os

    from cfdash.telemetry import store as store_mod

    class FullStore(store_mod.TelemetryStore):
        def __init__(self, path, **kw):
            super().__init__(path, **kw)
            self._f = _FullFile(self._f, 40)

    import server.run as run_mod
    monkeypatch.setattr(run_mod, "TelemetryStore", FullStore)
    c = make_client()
    rid = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": None}).json()["id"]
    run = wait_for(lambda: (j := c.get(f"/runs/{rid}").json())["state"] != "running" and j)
    assert run["state"] == "failed" and run["error"].startswith("disk full"), run
    assert c.get(f"/runs/{rid}/telemetry").status_code == 200
    real = os.statvfs

    class Full:
        def __init__(self, st):
            self.f_bavail, self.f_frsize = 3, st.f_frsize

    monkeypatch.setattr(os, "statvfs", lambda p: Full(real(p)))
    r = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": 20})
    assert r.status_code == 507 and r.json()["field"] == "data_dir" and "disk full" in r.json()["detail"], r.text
    assert c.get("/health").json()["storage"] == "full"


def test_a_hanging_recording_close_holds_neither_the_run_nor_the_service(tmp_path, monkeypatch):
    """Item 3: Rerun's disconnect blocking forever (as on a stalled disk): the stop still returns,
    the run ends stopped, shutdown ends. Before: the worker hung in disconnect for good."""
    import threading

    from cfdash.telemetry import rerun_sink
    from server.commands import Stop
    from server.manager import RunManager

    monkeypatch.setattr(rerun_sink.RerunSink, "close_timeout_s", 0.5, raising=False)
    m = RunManager(str(tmp_path))
    rid = m.create({"scenario": "abrupt", "steps": None, "rate_hz": 100})[0]
    wait_for(lambda: m.get(rid)["t"] > 5)
    sink = m._get(rid).recorder
    real = sink._rec

    class Hangs:
        def __getattr__(self, name):
            return getattr(real, name)

        def disconnect(self):
            threading.Event().wait()

    sink._rec = Hangs()
    t = threading.Thread(target=m.command, args=(rid, Stop()), daemon=True)
    t.start()
    t.join(15)
    assert not t.is_alive(), "stop hung in the recording's close"
    assert m.get(rid)["state"] == "stopped"
    s = threading.Thread(target=m.shutdown, daemon=True)
    s.start()
    s.join(15)
    assert not s.is_alive()
    real.disconnect()


def _spec_with_shifts(n: int, steps: int = 1000) -> dict:
    return {"steps": steps, "plant": PLANT,
            "shifts": [{"at": i, "target": "A", "add": [[0, 1e-5], [0, 0]], "profile": "exp", "tau": 5}
                       for i in range(n)]}


def test_number_of_shifts_is_limited_at_creation_and_live(client, monkeypatch):
    """Item 6: a scenario with more than limits.MAX_SCENARIO_SHIFTS shifts is refused at once (422
    naming the field); one at the limit starts and stops promptly; live shifts stop at
    limits.MAX_LIVE_SHIFTS per run (429). Before: 10 000 shifts took minutes to build, stop was 409."""
    import time

    from server import limits

    n = limits.MAX_SCENARIO_SHIFTS
    r = client.post("/runs", json={"scenario_spec": _spec_with_shifts(n + 1), "controller": "nominal"})
    assert r.status_code == 422 and r.json()["field"] == "scenario_spec.shifts", r.text
    t0 = time.monotonic()
    r = client.post("/runs", json={"scenario_spec": _spec_with_shifts(n, steps=10**6), "controller": "nominal",
                                   "rate_hz": 200})
    assert r.status_code == 201, r.text
    rid = r.json()["id"]
    assert client.post(f"/runs/{rid}/stop").status_code == 200
    assert time.monotonic() - t0 < 30
    monkeypatch.setattr(limits, "MAX_LIVE_SHIFTS", 5)
    rid = client.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 200}).json()["id"]
    codes = [client.post(f"/runs/{rid}/shifts", json={"target": "A", "add": [[0, 1e-5], [0, 0]]}).status_code
             for _ in range(7)]
    assert codes == [202] * 5 + [429] * 2, codes
    assert "shifts" in client.post(f"/runs/{rid}/shifts", json={"target": "A", "add": [[0, 0], [0, 0]]}).json()["detail"]


def test_steps_and_rate_are_bounded_everywhere_and_published(client):
    """Item 7: scenario_spec.steps is capped like the top-level steps; rate_hz has a floor (1e-300
    was accepted and the run then failed with an OverflowError); both limits are in the schema."""
    from server import limits

    for steps in (1e300, limits.MAX_STEPS + 1):
        r = client.post("/runs", json={"scenario_spec": {"steps": steps, "plant": PLANT}})
        assert r.status_code == 422 and r.json()["field"] == "scenario_spec.steps", r.text
    r = client.post("/runs", json={"scenario": "nominal", "rate_hz": 1e-300})
    assert r.status_code == 422 and r.json()["field"] == "rate_hz", r.text
    props = client.get("/openapi.json").json()["components"]["schemas"]["RunCreate"]["properties"]
    rate = [s for s in props["rate_hz"]["anyOf"] if s.get("type") == "number"][0]
    assert rate["minimum"] == limits.MIN_RATE_HZ and rate["maximum"] == limits.MAX_RATE_HZ
    r = client.post("/runs", json={"scenario": "nominal", "steps": None, "rate_hz": limits.MIN_RATE_HZ})
    assert r.status_code == 201, r.text
    rid = r.json()["id"]
    wait_for(lambda: client.get(f"/runs/{rid}").json()["t"] >= 1)
    assert client.post(f"/runs/{rid}/stop").json()["state"] == "stopped"
    assert client.get(f"/runs/{rid}").json()["error"] is None


def test_a_finished_run_keeps_no_copy_of_its_scenario_in_memory(tmp_path):
    """Item 8: what a run was given is not kept per run once it has ended (the history holds up to
    limits.MAX_HISTORY runs); its summary file keeps the scenario."""
    from server.manager import RunManager

    m = RunManager(str(tmp_path), record=False)
    try:
        spec = _spec_with_shifts(400, steps=30)
        rid = m.create({"scenario_spec": spec, "controller": "nominal"})[0]
        wait_for(lambda: m.get(rid)["state"] == "finished")
        run = m._get(rid)
        assert run.spec is None and run.scenario_spec == {}
        assert len(json.loads((tmp_path / f"{rid}.json").read_text())["scenario_spec"]["shifts"]) == 400
    finally:
        m.shutdown()


def test_metrics_are_current_and_keep_counting_violations_after_divergence(client):
    """Item 9: a run's metrics describe its current step (`metrics_t`, recomputed as the run goes,
    at a bounded cost) instead of a second-old copy; after the state diverges to NaN every step
    still counts as a violation."""
    import time

    rid = client.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": None}).json()["id"]
    wait_for(lambda: client.get(f"/runs/{rid}").json()["t"] > 300)
    a = client.get(f"/runs/{rid}").json()
    time.sleep(0.2)
    b = client.get(f"/runs/{rid}").json()
    assert b["metrics"] != a["metrics"] and b["metrics_t"] > a["metrics_t"], (a["metrics_t"], b.get("metrics_t"))
    assert 0 < b["metrics_t"] <= b["t"]
    client.post(f"/runs/{rid}/stop")
    done = client.get(f"/runs/{rid}").json()
    assert done["metrics_t"] == done["t"]

    spec = {"steps": 500, "plant": PLANT, "shifts": [{"at": 50, "target": "A", "to": [[10, 0], [0, 10]]}]}
    rid = client.post("/runs", json={"scenario_spec": spec, "controller": "nominal"}).json()["id"]
    run = wait_for(lambda: (j := client.get(f"/runs/{rid}").json())["state"] == "finished" and j, timeout=60)
    recs = client.get(f"/runs/{rid}/telemetry", params={"limit": 1000}).json()
    diverged = [r for r in recs if r["x"][0] is None]
    assert len(diverged) > 20 and all(r["violation"] for r in diverged)
    assert run["metrics"]["violations"] == sum(r["violation"] for r in recs) >= 440


def test_runs_created_and_closed_at_once_do_not_deadlock(tmp_path):
    """Item 2 (its fix): releasing closed Rerun streams while others are being created, on four
    threads at once, never deadlocks (rerun's registry mutex against the GIL; see rerun_sink)."""
    import threading

    from server.manager import RunManager

    m = RunManager(str(tmp_path), max_runs=4)
    errors: list[BaseException] = []

    def loop():
        try:
            for _ in range(25):
                rid = m.create({"scenario": "nominal", "controller": "nominal", "steps": None})[0]
                wait_for(lambda rid=rid: m.get(rid)["t"] >= 10)
                m.command(rid, __import__("server.commands", fromlist=["Stop"]).Stop())
        except BaseException as e:   # noqa: BLE001 - reported below
            errors.append(e)

    ts = [threading.Thread(target=loop, daemon=True) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(120)
    assert not any(t.is_alive() for t in ts), "deadlocked"
    assert errors == []
    m.shutdown()


import pytest  # noqa: E402

A2 = [[0.90, 0.24], [-0.18, 0.91]]


@pytest.mark.parametrize("body,field", [
    ({"scenario": "nominal", "steps": "10"}, "steps"),
    ({"scenario": "nominal", "steps": True}, "steps"),
    ({"scenario": "nominal", "seed": "1"}, "seed"),
    ({"scenario": "nominal", "rate_hz": "5"}, "rate_hz"),
    ({"scenario": "nominal", "rate_hz": True}, "rate_hz"),
    ({"scenario": ""}, "scenario"),
    ({"scenario_spec": {"plant": {**PLANT, "A": [["0.9", 0], [0, 1]]}}}, "scenario_spec.plant.A[0][0]"),
    ({"scenario_spec": {"plant": {**PLANT, "B": [[True], [0.1]]}}}, "scenario_spec.plant.B[0][0]"),
    ({"scenario_spec": {"steps": "50", "plant": PLANT}}, "scenario_spec.steps"),
    ({"scenario_spec": {"plant": PLANT, "reference": {"kind": "square", "period": "20"}}},
     "scenario_spec.reference.period"),
])
def test_numbers_are_numbers_and_names_are_known(client, body, field):
    """Item 13: numeric strings and booleans (also in matrices) are refused, naming the field; an
    empty or unknown name too. Before: "steps": "10" and true were taken for 10 and 1."""
    r = client.post("/runs", json=body)
    assert r.status_code == 422 and r.json()["field"] == field, r.text
    assert client.get("/runs").json() == []


@pytest.mark.parametrize("body,field", [
    ({"target": "A", "to": [["0.9", 0.24], [-0.18, 0.91]]}, "to[0][0]"),
    ({"target": "A", "add": [[True, 0], [0, 0]]}, "add[0][0]"),
    ({"target": "A", "add": A2, "at": "5"}, "at"),
    ({"target": "A", "add": A2, "profile": "exp", "tau": "3"}, "tau"),
    ({"target": "", "to": A2}, "target"),
])
def test_shift_numbers_are_numbers(client, body, field):
    rid = client.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 100}).json()["id"]
    r = client.post(f"/runs/{rid}/shifts", json=body)
    assert r.status_code == 422 and r.json()["field"] == field, r.text


def test_the_schema_lists_the_names_and_the_shapes(client):
    """Item 13 (schemathesis): names are enums, matrices have their shapes, so schema-valid input
    is accepted input."""
    from cfdash.core import registry

    comp = client.get("/openapi.json").json()["components"]["schemas"]
    run = comp["RunCreate"]["properties"]
    assert run["scenario"]["enum"] == registry.scenario_names()
    assert run["controller"]["enum"] == registry.controller_names()
    assert set(comp["ShiftCreate"]["properties"]["target"]["enum"]) == {"A", "B", "C"}
    assert comp["PlantSpec"]["properties"]["B"]["items"]["maxItems"] == 1


TOKEN = "s3cret-test-token"


def test_with_a_token_every_route_but_health_needs_it_and_it_comes_first(make_client):
    """Item 13: with a token set, reads (runs, telemetry, stream, recording, schema, page) need it
    too, and it is checked before anything else: an unknown run or bad JSON is a 401, not a
    404/422. It can come as a bearer header, as the cookie set by opening /?token=..., or as a
    ?token= on a GET (the panel's links)."""
    c = make_client(token=TOKEN)
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert c.get("/health").status_code == 200
    for path in ("/runs", "/runs/nope", "/runs/nope/telemetry", "/runs/nope/stream", "/runs/nope/recording.rrd",
                 "/scenarios", "/controllers", "/openapi.json", "/docs", "/"):
        r = c.get(path)
        assert r.status_code == 401, (path, r.status_code)
    assert c.post("/runs", content=b'{"scenario":', headers={"content-type": "application/json"}).status_code == 401
    assert c.get("/runs/nope", headers={"Authorization": "Bearer wrong-token"}).status_code == 401
    assert c.get("/runs/nope", headers=auth).status_code == 404
    assert c.get("/runs", headers=auth).json() == []
    assert c.get("/runs", params={"token": TOKEN}).status_code == 200
    assert "form" in c.get("/", headers={"accept": "text/html"}).text       # says how to get in
    r = c.get("/", params={"token": TOKEN}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/"
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie.replace("Strict", "strict")
    c.cookies.set("cfdash_token", TOKEN)
    assert c.get("/").status_code == 200 and c.get("/runs").status_code == 200
    rid = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": 20}).json()["id"]
    wait_for(lambda: c.get(f"/runs/{rid}").json()["state"] == "finished")
    c.cookies.clear()
    assert c.get(f"/runs/{rid}/telemetry").status_code == 401


def test_host_header_must_name_this_service_on_loopback(make_client):
    """Item 13 (DNS rebinding): bound to loopback, a request whose Host is another name is refused."""
    c = make_client()
    for host in ("127.0.0.1:8000", "localhost:8000", "[::1]:8000", "localhost"):
        assert c.get("/health", headers={"host": host}).status_code == 200, host
    r = c.get("/runs", headers={"host": "evil.example:8000"})
    assert r.status_code == 400 and r.json()["field"] == "host", r.text


@pytest.mark.parametrize("token", [" ", "a b", "tøken", "tab\there", "semi;colon"])
def test_a_token_that_cannot_be_sent_is_refused_at_startup(token):
    """Item 13: a token of spaces, with whitespace, non-ASCII or a character a header or cookie
    cannot carry as it is, is refused when the service starts (before: accepted)."""
    from server.settings import Settings

    with pytest.raises(ValueError, match="token"):
        Settings(token=token)


def test_the_panels_links_carry_the_token():
    """Item 13: the panel (loopback-only, no authentication of its own) links the run's recording and
    the control page with the service's token; without one, plain links."""
    from server.panel import api_links

    assert api_links("http://127.0.0.1:8000", "abc", None) == ("http://127.0.0.1:8000/runs/abc/recording.rrd",
                                                               "http://127.0.0.1:8000/")
    rrd, page = api_links("http://h:1", "abc", "t+k/=")
    assert rrd == "http://h:1/runs/abc/recording.rrd?token=t%2Bk%2F%3D" and page == "http://h:1/?token=t%2Bk%2F%3D"


def test_docs_page_and_its_assets_come_from_the_service(client):
    """Item 13: /docs names no other host; its script and style are served here."""
    import re

    page = client.get("/docs")
    assert page.status_code == 200
    urls = re.findall(r'(?:src|href)=["\']([^"\']+)', page.text) + re.findall(r"url: ?'([^']+)'", page.text)
    assert urls and all(u.startswith("/") for u in urls), urls
    for u in urls:
        r = client.get(u)
        assert r.status_code == 200 and len(r.content) > 100, u
    assert client.get("/redoc").status_code == 200
