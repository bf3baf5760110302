"""Faults against a real `cfdash serve` (uvicorn on 127.0.0.1, a separate process): a full disk, a
removed data dir, ... (issue 11). Each test failed on the code before its fix."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from srv_helpers import start_server, stop_server, tmpfs_wrap, wait_for

STORAGE = (503, 507)


def _no_500(srv) -> None:
    log = srv.log.read_text()
    assert '" 500' not in log and "Exception in ASGI application" not in log, log[-3000:]


def _stops_cleanly(srv) -> None:
    t0 = time.monotonic()
    rc = stop_server(srv, signal.SIGTERM)
    assert time.monotonic() - t0 < 10 and rc in (0, -signal.SIGTERM), srv.log.read_text()[-3000:]
    assert "Application shutdown complete" in srv.log.read_text()


def test_full_disk_fails_the_run_refuses_new_ones_with_507_and_stops_cleanly(tmp_path):
    """Items 3 and 13 (targets): a real 3 MiB tmpfs as the data dir; a full-speed recorded run fills it."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    wrap = tmpfs_wrap(mnt, "3m")
    if wrap is None:
        pytest.skip("no unshare/tmpfs here")
    srv = start_server(mnt / "data", "--no-demo", wrap=wrap)
    try:
        c = srv.client()
        r = c.post("/runs", json={"scenario": "abrupt", "controller": "nominal", "steps": None, "rate_hz": None})
        assert r.status_code == 201, r.text
        rid = r.json()["id"]
        run = wait_for(lambda: (j := c.get(f"/runs/{rid}").json())["state"] != "running" and j, timeout=60)
        assert run["state"] == "failed" and "disk full" in run["error"], run
        r = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": 20})
        assert r.status_code == 507 and r.json()["field"] == "data_dir" and "disk full" in r.json()["detail"], r.text
        assert c.get("/health").json()["storage"] == "full"
        assert c.get("/runs").status_code == 200 and c.get(f"/runs/{rid}").status_code == 200
        for path in (f"/runs/{rid}/telemetry", f"/runs/{rid}/recording.rrd", f"/runs/{rid}/stream?since=0"):
            assert c.get(path).status_code in (200, *STORAGE), path
        assert c.post(f"/runs/{rid}/stop").status_code == 409
        _no_500(srv)
    finally:
        _stops_cleanly(srv)


def test_removed_data_dir_fails_the_run_and_answers_503(tmp_path):
    """Item 4: the data dir removed mid-run: the run fails saying so, routes that need the disk say
    503 naming it, the rest answer, the service stops cleanly."""
    data = tmp_path / "data"
    srv = start_server(data, "--no-demo")
    try:
        c = srv.client()
        rid = c.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 100}).json()["id"]
        wait_for(lambda: c.get(f"/runs/{rid}").json()["t"] > 20)
        shutil.rmtree(data)
        run = wait_for(lambda: (j := c.get(f"/runs/{rid}").json())["state"] != "running" and j, timeout=20)
        assert run["state"] == "failed" and "removed" in run["error"], run
        r = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": 20})
        assert r.status_code == 503 and r.json()["field"] == "data_dir", r.text
        r = c.get(f"/runs/{rid}/recording.rrd")
        assert r.status_code == 503 and "missing" in r.json()["detail"], r.text
        for path in (f"/runs/{rid}/telemetry", f"/runs/{rid}/stream?since=0"):
            assert c.get(path).status_code in (200, 503), path
        assert c.get("/health").json()["storage"] == "unavailable"
        assert c.get("/runs").status_code == 200
        _no_500(srv)
    finally:
        _stops_cleanly(srv)


def test_panel_listens_on_loopback_whatever_the_host(tmp_path):
    """Item 5: with --host 0.0.0.0 and a token, the API listens on every interface but the Viser
    panel (whose websocket takes commands without any token) only on 127.0.0.1."""
    from srv_helpers import LOOPBACK4, listening

    srv = start_server(tmp_path / "data", "--no-demo", host="0.0.0.0", panel=True,
                       env={"CFDASH_TOKEN": "s3cret-test-token"})
    try:
        c = srv.client(headers={"Authorization": "Bearer s3cret-test-token"})
        h = c.get("/health").json()
        assert h["panel_port"], h
        port = int(srv.base.rsplit(":", 1)[1])
        assert listening(port) == ["00000000"]                      # the API: every interface
        assert listening(h["panel_port"]) == [LOOPBACK4], listening(h["panel_port"])
    finally:
        _stops_cleanly(srv)


def test_request_bodies_are_bounded_and_the_token_comes_first(tmp_path):
    """Item 8 (and the order of checks of item 13): bodies over limits.MAX_BODY_BYTES are refused
    with 413 before they are read whole (declared or chunked); names are capped; with a token set
    an unauthenticated request is a 401 whatever its body (never parsed)."""
    import httpx

    from server import limits

    srv = start_server(tmp_path / "data", "--no-demo", env={"CFDASH_TOKEN": "s3cret-test-token"})
    try:
        auth = {"Authorization": "Bearer s3cret-test-token"}
        c = srv.client(headers=auth)
        big = {"scenario_spec": {"name": "x" * (8 << 20), "plant": {"A": [[1, 0], [0, 1]], "B": [[0], [1]],
                                                                 "C": [[1, 0], [0, 1]]}}}
        r = c.post("/runs", json=big)
        assert r.status_code == 413 and r.json()["field"] == "body", r.text[:300]
        assert str(limits.MAX_BODY_BYTES) in r.json()["detail"]

        def chunks():
            for _ in range(64):
                yield b" " * (1 << 15)
        r = c.post("/runs", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413, r.text[:300]
        r = c.post("/runs", json={"scenario_spec": {"name": "n" * (limits.MAX_SCENARIO_NAME + 1), "steps": 10,
                                                    "plant": {"A": [[1, 0], [0, 1]], "B": [[0], [1]],
                                                              "C": [[1, 0], [0, 1]]}}})
        assert r.status_code == 422 and r.json()["field"] == "scenario_spec.name", r.text
        anon = httpx.Client(base_url=srv.base, timeout=30)
        assert anon.post("/runs", json=big).status_code == 401
        assert anon.post("/runs", content=b'{"scenario":', headers={"content-type": "application/json"}).status_code == 401
        assert c.get("/runs").json() == []
        _no_500(srv)
    finally:
        _stops_cleanly(srv)


def _verify(path) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(path)],
                          capture_output=True, text=True, timeout=120)


def test_kill_9_then_restart_repairs_recordings_metrics_shifts_and_paused_state(tmp_path):
    """Item 10: after kill -9, a restarted service rewrites each killed run's .rrd from its readable
    chunks (rerun rrd verify accepts it, blueprint kept), recomputes its metrics from the telemetry
    file, and restores its shifts and paused state from the summary file written as the run went."""
    import json
    import warnings

    from rerun.chunk import RrdReader
    from srv_helpers import A2
    from srv_rrd_read import scalars_by_step

    data = tmp_path / "data"
    srv = start_server(data, "--no-demo")
    c = srv.client()
    a = c.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 200}).json()["id"]
    b = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": None, "rate_hz": 200}).json()["id"]
    wait_for(lambda: c.get(f"/runs/{a}").json()["t"] > 50 and c.get(f"/runs/{b}").json()["t"] > 50)
    at_a = c.post(f"/runs/{a}/shifts", json={"target": "A", "to": A2}).json()["applies_at"]
    at_b = c.post(f"/runs/{b}/shifts", json={"target": "C", "add": [[0.1, 0], [0, 0]]}).json()["applies_at"]
    wait_for(lambda: c.get(f"/runs/{b}").json()["t"] > at_b + 20)
    assert c.post(f"/runs/{b}/pause").json()["state"] == "paused"
    wait_for(lambda: c.get(f"/runs/{a}").json()["t"] > 400, timeout=30)
    time.sleep(0.6)
    stop_server(srv, signal.SIGKILL)
    assert _verify(data / f"{a}.rrd").returncode != 0                    # no footer: what the restart repairs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        before = {rid: len(scalars_by_step(str(data / f"{rid}.rrd"), "/timeseries/state/x")) for rid in (a, b)}

    srv2 = start_server(data, "--no-demo")
    try:
        c2 = srv2.client()
        ra, rb = c2.get(f"/runs/{a}").json(), c2.get(f"/runs/{b}").json()
        for run, rid in ((ra, a), (rb, b)):
            assert run["state"] == "stopped" and "killed" in run["error"], run
            tel = c2.get(f"/runs/{rid}/telemetry", params={"limit": 10000}).json()
            assert run["t"] == len(tel) and run["metrics_t"] == run["t"]
            assert run["metrics"] is not None
            assert run["metrics"]["violations"] == sum(r["violation"] for r in tel)
            assert run["metrics"]["max_abs_u"] == max(abs(r["u"]) for r in tel)
            assert _verify(data / f"{rid}.rrd").returncode == 0, _verify(data / f"{rid}.rrd").stderr[-400:]
            assert len(scalars_by_step(str(data / f"{rid}.rrd"), "/timeseries/state/x")) == before[rid]
            assert RrdReader(str(data / f"{rid}.rrd")).blueprints(), "the blueprint was lost"
        assert [s["at"] for s in ra["shifts"]] == [at_a] and [s["at"] for s in rb["shifts"]] == [at_b]
        assert "paused" in rb["error"] and "paused" not in ra["error"], (ra["error"], rb["error"])
        dl = tmp_path / "dl.rrd"
        dl.write_bytes(c2.get(f"/runs/{a}/recording.rrd").content)
        assert _verify(dl).returncode == 0
        meta = json.loads((data / f"{a}.json").read_text())
        assert meta["state"] == "stopped" and meta["metrics"] == ra["metrics"]   # repaired once, on disk
    finally:
        _stops_cleanly(srv2)
    rrd_bytes = (data / f"{a}.rrd").read_bytes()
    srv3 = start_server(data, "--no-demo")
    try:
        assert srv3.client().get(f"/runs/{a}").json()["error"] == ra["error"]
        assert (data / f"{a}.rrd").read_bytes() == rrd_bytes                  # not repaired again
    finally:
        _stops_cleanly(srv3)


def test_a_live_runs_recording_download_verifies(tmp_path):
    """Item 12: the .rrd of a running run, downloaded, is a complete file (`rerun rrd verify`
    accepts it) holding the steps so far; the run goes on; the files left behind are only its own."""
    from srv_rrd_read import scalars_by_step

    srv = start_server(tmp_path / "data", "--no-demo")
    try:
        c = srv.client()
        rid = c.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 200}).json()["id"]
        for k in range(2):
            wait_for(lambda k=k: c.get(f"/runs/{rid}").json()["t"] > 100 * (k + 1))
            t = c.get(f"/runs/{rid}").json()["t"]
            r = c.get(f"/runs/{rid}/recording.rrd")
            assert r.status_code == 200 and int(r.headers["content-length"]) == len(r.content)
            got = tmp_path / f"live{k}.rrd"
            got.write_bytes(r.content)
            v = _verify(got)
            assert v.returncode == 0, v.stderr[-400:]
            steps = scalars_by_step(str(got), "/timeseries/state/x")
            assert sorted(steps) == list(range(len(steps))) and len(steps) >= t
        assert c.get(f"/runs/{rid}").json()["state"] == "running"
        assert sorted(p.name for p in srv.data_dir.iterdir()) == sorted(f"{rid}{e}" for e in (".json", ".jsonl", ".rrd"))
        c.post(f"/runs/{rid}/stop")
        assert _verify(srv.data_dir / f"{rid}.rrd").returncode == 0
    finally:
        _stops_cleanly(srv)


def _signal_once(tmp_path, sig, name: str) -> tuple[float | None, str, int | None, object]:
    from srv_traffic import mixed_traffic, stop_with

    srv = start_server(tmp_path / name, panel=True, log=tmp_path / f"{name}.log")   # demo and panel on
    info = mixed_traffic(srv.base, seconds=2.0)
    took = stop_with(srv.proc, sig)
    if took is None:
        stop_server(srv, signal.SIGKILL)
    return took, srv.log.read_text(), srv.proc.returncode, (srv, info)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_stop_signal_after_mixed_traffic_stops_promptly_without_a_traceback(tmp_path, sig):
    """Item 11: after mixed traffic (runs solving on several threads, SSE readers left open), SIGINT
    and SIGTERM stop the service (target 2 s; 10 s ceiling here, measured by
    benchmarks/service_faults.py), exit 0, no traceback, every recording closed with its footer.
    Before: SIGINT was ignored (OSQP's handler left installed), or took 5 s for the open streams."""
    took, log, rc, (srv, info) = _signal_once(tmp_path, sig, "sig")
    assert took is not None, f"{signal.Signals(sig).name} ignored: {log[-2000:]}"
    assert rc == 0 and "Traceback" not in log and "Application shutdown complete" in log, log[-3000:]
    assert _verify(srv.data_dir / f"{info['rid']}.rrd").returncode == 0


@pytest.mark.slow
def test_stop_signals_hold_over_several_tries(tmp_path):
    """Item 11, the short version of benchmarks/service_faults.py --signals 20: 3 tries of each."""
    for i, sig in enumerate([signal.SIGINT, signal.SIGTERM] * 3):
        took, log, rc, _ = _signal_once(tmp_path, sig, f"try{i}")
        assert took is not None and took < 10 and rc == 0 and "Traceback" not in log, (i, took, log[-2000:])


def test_concurrent_streams_beyond_the_limit_get_429_never_a_200_with_an_error(tmp_path):
    """Item 13: 70 streams opened at once on one run: exactly limits.MAX_SUBSCRIBERS get a 200 with
    the stream, the others a 429 (before: some got a 200 carrying an error event); once they are
    closed, as many can be opened again."""
    import threading

    import httpx

    from server import limits

    srv = start_server(tmp_path / "data", "--no-demo")
    try:
        c = srv.client()
        rid = c.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 50}).json()["id"]
        for _round in range(2):
            results: list[tuple[int, str]] = []
            go, done = threading.Barrier(70), threading.Event()

            def one(go=go, done=done, results=results):
                with httpx.Client(base_url=srv.base, timeout=30) as cl:
                    go.wait()
                    with cl.stream("GET", f"/runs/{rid}/stream") as r:
                        first = ""
                        lines = r.iter_lines()   # kept: a dropped iterator closes the connection
                        if r.status_code == 200:
                            for line in lines:
                                if line.startswith("event:"):
                                    first = line
                                    break
                        results.append((r.status_code, first))
                        done.wait(30)
                        del lines

            ts = [threading.Thread(target=one, daemon=True) for _ in range(70)]
            for t in ts:
                t.start()
            wait_for(lambda results=results: len(results) == 70, timeout=60)
            codes = sorted(code for code, _ in results)
            assert codes.count(200) == limits.MAX_SUBSCRIBERS and codes.count(429) == 70 - limits.MAX_SUBSCRIBERS, codes
            assert all(first == "event: state" for code, first in results if code == 200), results
            done.set()
            for t in ts:
                t.join(30)
        _no_500(srv)
    finally:
        _stops_cleanly(srv)


def _threads_rss(pid: int) -> tuple[int, float]:
    th = rss = 0.0
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("Threads:"):
            th = int(line.split()[1])
        elif line.startswith("VmRSS:"):
            rss = int(line.split()[1]) / 1024
    return int(th), rss


@pytest.mark.slow
def test_many_recorded_runs_leave_threads_and_memory_where_they_were(tmp_path):
    """Item 2 (target), the short version of benchmarks/service_faults.py --runs 1000: 200 recorded
    runs started and stopped, four at a time, leave the server's threads within 10 and its RSS
    within 60 MB of where they were (before: +4 threads and ~1.7 MB per run)."""
    from concurrent.futures import ThreadPoolExecutor

    srv = start_server(tmp_path / "data", "--no-demo", "--max-runs", "4")
    try:
        c = srv.client()

        def one(_):
            rid = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": None}).json()["id"]
            wait_for(lambda: c.get(f"/runs/{rid}").json()["t"] >= 20, every=0.005)
            assert c.post(f"/runs/{rid}/stop").status_code == 200

        with ThreadPoolExecutor(4) as ex:
            list(ex.map(one, range(40)))   # warm-up: models, caches, pools
            time.sleep(2)
            th0, rss0 = _threads_rss(srv.proc.pid)
            list(ex.map(one, range(200)))
        time.sleep(2)
        th1, rss1 = _threads_rss(srv.proc.pid)
        assert th1 - th0 <= 10 and rss1 - rss0 <= 60, (th0, th1, rss0, rss1)
        _no_500(srv)
    finally:
        _stops_cleanly(srv)
