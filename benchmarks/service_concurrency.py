"""4 concurrent runs at 50 Hz on a real `cfdash serve`: do they keep their pace, and how fast is /health?

    python benchmarks/service_concurrency.py [--runs 4] [--rate 50] [--seconds 12]

Starts the server (uvicorn, no demo, no panel) on a free port, starts the runs (cf, recording on),
reads each run's SSE stream in a client thread (time stamps of `step` events), and meanwhile asks
GET /health every 50 ms. Prints per run the achieved rate (steps / wall time, from the run's `t`)
and the interval between step events (median, p99), and the /health latency (median, p99).
Targets: each run within 2 % of its rate; /health median < 20 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import httpx
import numpy as np
from service_common import machine, stats


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def reader(base: str, rid: str, stamps: list[float], stop: threading.Event) -> None:
    with httpx.Client(base_url=base, timeout=30) as c, c.stream("GET", f"/runs/{rid}/stream") as st:
        ev = None
        for line in st.iter_lines():
            if line.startswith("event:"):
                ev = line.split(":", 1)[1].strip()
            elif line.startswith("data:") and ev == "step":
                stamps.append(time.perf_counter())
            if stop.is_set():
                return


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--controller", default="cf")
    a = ap.parse_args()
    print(machine())
    port = free_port()
    data = tempfile.mkdtemp(prefix="cfdash-bench-")
    proc = subprocess.Popen([sys.executable, "-m", "cfdash.cli", "serve", "--port", str(port), "--no-demo",
                             "--no-panel", "--data-dir", data, "--log-level", "warning"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        c = httpx.Client(base_url=base, timeout=30)
        for _ in range(200):
            try:
                if c.get("/health").status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        # /health with nothing running, for reference
        idle = []
        for _ in range(60):
            t0 = time.perf_counter()
            c.get("/health")
            idle.append((time.perf_counter() - t0) * 1e3)
            time.sleep(0.02)
        ids = [c.post("/runs", json={"scenario": "abrupt", "controller": a.controller, "seed": i, "steps": None,
                                     "rate_hz": a.rate}).json()["id"] for i in range(a.runs)]
        stop = threading.Event()
        stamps: dict[str, list[float]] = {r: [] for r in ids}
        th = [threading.Thread(target=reader, args=(base, r, stamps[r], stop), daemon=True) for r in ids]
        for t in th:
            t.start()
        time.sleep(1.0)   # warm-up
        t_start = {r: c.get(f"/runs/{r}").json()["t"] for r in ids}
        w0 = time.perf_counter()
        lat = []
        while time.perf_counter() - w0 < a.seconds:
            t0 = time.perf_counter()
            h = c.get("/health")
            lat.append((time.perf_counter() - t0) * 1e3)
            assert h.status_code == 200
            time.sleep(0.05)
        wall = time.perf_counter() - w0
        t_end = {r: c.get(f"/runs/{r}").json()["t"] for r in ids}
        health = c.get("/health").json()
        stop.set()
        print(f"{a.runs} runs of {a.controller} at {a.rate:g} Hz for {wall:.1f} s (recording on, SSE reader each); "
              f"workers alive {health['workers_alive']}")
        for r in ids:
            rate = (t_end[r] - t_start[r]) / wall
            iv = np.diff([s for s in stamps[r] if w0 <= s <= w0 + wall]) * 1e3
            print(f"  run {r}: {rate:.2f} Hz ({rate / a.rate - 1:+.1%} of target); "
                  f"SSE step interval {stats(iv, 'ms')}")
        print(f"/health latency idle        : {stats(idle, 'ms')}")
        print(f"/health latency under load  : {stats(lat, 'ms')}  (target median < 20 ms)")
        for r in ids:
            c.post(f"/runs/{r}/stop")
        print(json.dumps({"health_median_ms": float(np.median(lat)), "health_p99_ms": float(np.percentile(lat, 99)),
                          "rates_hz": [(t_end[r] - t_start[r]) / wall for r in ids]}))
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


if __name__ == "__main__":
    main()
