"""End to end against a real `cfdash serve` (uvicorn on a free port, a separate process)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
from srv_helpers import A2, start_server, stop_server, wait_for
from srv_rrd_read import entity_steps, scalars_by_step


def _rerun_verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(path)],
                          capture_output=True, text=True, timeout=60)


def test_run_shift_stream_stop_and_recording_match_the_telemetry(live_server, tmp_path):
    c = live_server.client()
    r = c.post("/runs", json={"scenario": "abrupt", "controller": "cf", "seed": 2, "steps": None, "rate_hz": 250})
    assert r.status_code == 201
    rid = r.json()["id"]
    steps: list[dict] = []
    shifts: list[dict] = []
    applies_at = None
    with c.stream("GET", f"/runs/{rid}/stream") as st:
        assert st.headers["content-type"].startswith("text/event-stream")
        ev = None
        for line in st.iter_lines():
            if line.startswith("event:"):
                ev = line.split(":", 1)[1].strip()
            elif line.startswith("data:"):
                d = json.loads(line[5:])
                if ev == "step":
                    steps.append(d)
                    if len(steps) == 20:
                        s = c.post(f"/runs/{rid}/shifts", json={"target": "A", "to": A2, "profile": "step"})
                        assert s.status_code == 202
                        applies_at = s.json()["applies_at"]
                elif ev == "shift":
                    shifts.append(d)
                if len(steps) >= 150:
                    break
    assert len(steps) >= 150 and applies_at is not None
    assert [s["at"] for s in shifts] == [applies_at]
    assert c.post(f"/runs/{rid}/stop").json()["state"] == "stopped"
    run = c.get(f"/runs/{rid}").json()
    tel = []
    since = 0
    while True:   # page through
        page = c.get(f"/runs/{rid}/telemetry", params={"since": since, "limit": 100})
        tel += page.json()
        since = int(page.headers["x-next-since"])
        if len(page.json()) < 100:
            break
    assert len(tel) == run["t"] and [r["t"] for r in tel] == list(range(run["t"]))
    by_t = {r["t"]: r for r in tel}
    assert all(by_t[s["t"]] == s for s in steps)                          # stream == telemetry
    assert by_t[applies_at]["shifts"][0]["target"] == "A"

    rrd = tmp_path / "got.rrd"
    rrd.write_bytes(c.get(f"/runs/{rid}/recording.rrd").content)
    xs = scalars_by_step(str(rrd), "/timeseries/state/x")
    assert sorted(xs) == list(range(len(tel)))                            # same step count
    assert all(xs[r["t"]] == r["x"] for r in tel)                          # same values, exactly
    surprise = scalars_by_step(str(rrd), "/timeseries/surprise/values")
    assert all(surprise[r["t"]][1] == r["surprise_norm"] for r in tel)
    assert applies_at in entity_steps(str(rrd))["/events/shifts"]
    v = _rerun_verify(rrd)
    assert v.returncode == 0, v.stderr[-400:]


def test_sigterm_stops_runs_and_closes_their_files(tmp_path):
    srv = start_server(tmp_path / "data", "--no-demo")
    try:
        c = srv.client()
        rid = c.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 300}).json()["id"]
        wait_for(lambda: c.get(f"/runs/{rid}").json()["t"] > 50)
    finally:
        rc = stop_server(srv, signal.SIGTERM)
    assert rc in (0, -signal.SIGTERM), srv.log.read_text()[-2000:]   # uvicorn re-raises SIGTERM after its shutdown
    assert "Application shutdown complete" in srv.log.read_text()
    meta = json.loads((srv.data_dir / f"{rid}.json").read_text())
    assert meta["state"] == "stopped" and meta["t"] > 50
    v = _rerun_verify(srv.data_dir / f"{rid}.rrd")
    assert v.returncode == 0, v.stderr[-400:]
    lines = (srv.data_dir / f"{rid}.jsonl").read_text().splitlines()
    assert len(lines) == meta["t"] and json.loads(lines[-1])["t"] == meta["t"] - 1
    assert len(scalars_by_step(str(srv.data_dir / f"{rid}.rrd"), "/timeseries/state/x")) == meta["t"]
    # a new service on the same data dir lists the run, pages its telemetry, serves its recording
    srv2 = start_server(srv.data_dir, "--no-demo")
    try:
        c2 = srv2.client()
        run = c2.get(f"/runs/{rid}").json()
        assert run["state"] == "stopped" and run["t"] == meta["t"] and run["metrics"] == meta["metrics"]
        assert [r["t"] for r in c2.get(f"/runs/{rid}/telemetry", params={"since": 10, "limit": 5}).json()] == \
            list(range(10, 15))
        assert c2.get(f"/runs/{rid}/recording.rrd").content == (srv.data_dir / f"{rid}.rrd").read_bytes()
        assert c2.post(f"/runs/{rid}/resume").status_code == 409
    finally:
        stop_server(srv2)


def test_sigkill_mid_run_leaves_a_readable_recording(tmp_path):
    srv = start_server(tmp_path / "data", "--no-demo")
    c = srv.client()
    rid = c.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 200}).json()["id"]
    wait_for(lambda: c.get(f"/runs/{rid}").json()["t"] > 300, timeout=30)
    time.sleep(0.6)   # past one batcher tick
    stop_server(srv, signal.SIGKILL)
    xs = scalars_by_step(str(srv.data_dir / f"{rid}.rrd"), "/timeseries/state/x")
    assert len(xs) >= 200 and sorted(xs) == list(range(len(xs)))        # a readable, gap-free prefix
    lines = (srv.data_dir / f"{rid}.jsonl").read_bytes().split(b"\n")
    ok = [json.loads(x) for x in lines[:-1]]                             # every complete line parses
    assert len(ok) >= 200 and [r["t"] for r in ok] == list(range(len(ok)))
    for t, x in xs.items():
        if t < len(ok):
            assert ok[t]["x"] == x
    srv2 = start_server(srv.data_dir, "--no-demo")
    try:
        run = srv2.client().get(f"/runs/{rid}").json()
        assert run["state"] == "stopped" and "killed" in run["error"] and run["t"] == len(ok)
    finally:
        stop_server(srv2)


def test_demo_run_starts_by_default_and_is_paced(tmp_path):
    srv = start_server(tmp_path / "data", "--demo-rate", "40")
    try:
        c = srv.client()
        runs = wait_for(lambda: c.get("/runs").json())
        demo = runs[0]
        assert demo["scenario"] == "abrupt" and demo["controller"] == "cf" and demo["steps"] is None
        assert demo["rate_hz"] == 40
        t0, w0 = c.get(f"/runs/{demo['id']}").json()["t"], time.monotonic()
        time.sleep(1.5)
        t1, w1 = c.get(f"/runs/{demo['id']}").json()["t"], time.monotonic()
        rate = (t1 - t0) / (w1 - w0)
        assert 25 < rate < 50, rate          # paced near 40 Hz, not free-running
        assert c.get("/health").json()["workers_alive"] == 1
        assert httpx.get(srv.base + "/").status_code == 200
    finally:
        stop_server(srv)
