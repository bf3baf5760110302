"""Mixed traffic against a running service, as a careless user and a few scripts would send it:
live SSE readers, telemetry pages, recording downloads, pauses, resumes, shifts, and runs at full
speed solving their QPs on several threads at once (which is what left OSQP's SIGINT handler
installed). Used by the signal tests and benchmarks/service_faults.py."""

from __future__ import annotations

import threading
import time

import httpx

A2 = [[0.90, 0.24], [-0.18, 0.91]]


def mixed_traffic(base: str, seconds: float = 2.0, headers: dict | None = None) -> dict:
    """Send traffic for about `seconds`; returns {"rid": a paced run left running, "streams": n}.
    The SSE readers are daemon threads left reading (the stop signal must end them)."""
    h = headers or {}
    c = httpx.Client(base_url=base, timeout=30, headers=h)
    rid = c.post("/runs", json={"scenario": "abrupt", "steps": None, "rate_hz": 100}).json()["id"]

    def sse() -> None:
        try:
            with httpx.stream("GET", f"{base}/runs/{rid}/stream", timeout=60, headers=h) as r:
                for _ in r.iter_lines():
                    pass
        except httpx.HTTPError:
            pass

    for _ in range(3):
        threading.Thread(target=sse, daemon=True).start()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        fast = [c.post("/runs", json={"scenario": "nominal", "controller": "cf", "steps": 150}).json().get("id")
                for _ in range(2)]                              # two runs solving at once
        c.get("/runs")
        c.get(f"/runs/{rid}/telemetry", params={"since": 0, "limit": 50})
        c.post(f"/runs/{rid}/pause")
        c.post(f"/runs/{rid}/resume")
        c.post(f"/runs/{rid}/shifts", json={"target": "A", "add": [[0, 1e-4], [0, 0]]})
        c.get(f"/runs/{rid}/recording.rrd")
        c.post(f"/runs/{rid}/shifts", content=b'{"target": "A", "to": [[NaN, 0], [0, 1]]}',
               headers={"content-type": "application/json"})
        c.get("/runs/nope/telemetry")
        for f in fast:
            if f:
                for _ in range(200):
                    if c.get(f"/runs/{f}").json()["state"] != "running":
                        break
                    time.sleep(0.02)
    c.close()
    return {"rid": rid, "streams": 3}


def stop_with(proc, sig: int, ceiling: float = 10.0) -> float | None:
    """Send `sig`; the seconds until the process has exited, or None if it had not by `ceiling`."""
    import os

    t0 = time.monotonic()
    os.kill(proc.pid, sig)
    try:
        proc.wait(ceiling)
    except Exception:
        return None
    return time.monotonic() - t0
