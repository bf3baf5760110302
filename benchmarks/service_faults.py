"""Faults of a real `cfdash serve` (issue 11), measured: what the tests check with generous
ceilings, this prints as figures.

    python benchmarks/service_faults.py --runs 1000        # recorded runs started and stopped:
                                                           # the server's threads and RSS before/after
    python benchmarks/service_faults.py --signals 20       # SIGINT and SIGTERM after mixed traffic,
                                                           # 20 tries each: stopped, max stop time
    --src DIR   run the service from another source tree (e.g. `git archive REV | tar -x -C DIR`)

Targets: threads back within 10 and RSS within 60 MB of where they started after 1000 runs;
20 of 20 stops within 2 s with no traceback.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests" / "server"))

from service_common import machine  # noqa: E402
from srv_helpers import free_port  # noqa: E402
from srv_traffic import mixed_traffic, stop_with  # noqa: E402


def start(src: Path, data: Path, *extra: str) -> tuple[subprocess.Popen, str, Path]:
    port = free_port()
    log = data.parent / f"serve-{port}.log"
    p = subprocess.Popen([sys.executable, "-m", "cfdash.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
                          "--data-dir", str(data), *extra], cwd=src, stdout=subprocess.DEVNULL,
                         stderr=open(log, "w"), start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if httpx.get(base + "/health", timeout=1).status_code == 200:
                return p, base, log
        except httpx.HTTPError:
            pass
        if p.poll() is not None:
            raise SystemExit(f"the server exited: {log.read_text()[-2000:]}")
        time.sleep(0.1)
    raise SystemExit("the server never answered")


def threads_rss(pid: int) -> tuple[int, float]:
    th = rss = 0
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("Threads:"):
            th = int(line.split()[1])
        elif line.startswith("VmRSS:"):
            rss = int(line.split()[1]) / 1024
    return th, rss


def bench_runs(src: Path, n: int, workers: int = 4) -> None:
    with tempfile.TemporaryDirectory(prefix="cfdash-faults-") as tmp:
        p, base, _log = start(src, Path(tmp) / "data", "--no-demo", "--no-panel", "--max-runs", str(workers))
        c = httpx.Client(base_url=base, timeout=60)

        def one(_: int) -> None:
            r = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": None})
            rid = r.json()["id"]
            while c.get(f"/runs/{rid}").json()["t"] < 20:
                time.sleep(0.005)
            c.post(f"/runs/{rid}/stop")

        with ThreadPoolExecutor(workers) as ex:
            list(ex.map(one, range(40)))              # warm-up: models, caches, pools
            time.sleep(3)
            th0, rss0 = threads_rss(p.pid)
            t0 = time.monotonic()
            done = 0
            for k in range(0, n, 100):
                list(ex.map(one, range(min(100, n - k))))
                done += min(100, n - k)
                th, rss = threads_rss(p.pid)
                print(f"  {done:5d} runs: {th} threads, RSS {rss:.0f} MB", flush=True)
            wall = time.monotonic() - t0
        time.sleep(3)
        th1, rss1 = threads_rss(p.pid)
        print(f"{n} recorded runs started and stopped in {wall:.0f} s: threads {th0} -> {th1} ({th1 - th0:+d}), "
              f"RSS {rss0:.0f} -> {rss1:.0f} MB ({rss1 - rss0:+.0f} MB); target within 10 threads and 60 MB")
        stop_with(p, signal.SIGTERM, 20)


def bench_signals(src: Path, tries: int) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        times: list[float] = []
        failures: list[str] = []
        for i in range(tries):
            with tempfile.TemporaryDirectory(prefix="cfdash-sig-") as tmp:
                p, base, log = start(src, Path(tmp) / "data", "--panel-port", str(free_port()))  # demo + panel
                mixed_traffic(base, seconds=2.0)
                took = stop_with(p, sig, ceiling=15.0)
                text = log.read_text()
                if took is None:
                    failures.append(f"try {i}: not stopped in 15 s")
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
                else:
                    times.append(took)
                    if "Traceback" in text:
                        failures.append(f"try {i}: a traceback in the log")
                    if p.returncode != 0:
                        failures.append(f"try {i}: exit {p.returncode}")
        ok = sum(1 for t in times if t <= 2.0)
        print(f"{signal.Signals(sig).name}: {len(times)}/{tries} stopped, {ok}/{tries} within 2 s, "
              f"max {max(times, default=float('nan')):.2f} s, median {sorted(times)[len(times) // 2] if times else float('nan'):.2f} s"
              + (f"; {'; '.join(failures)}" if failures else ""), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=0, help="recorded runs to start and stop (1000 for the target)")
    ap.add_argument("--signals", type=int, default=0, help="tries of each of SIGINT and SIGTERM (20 for the target)")
    ap.add_argument("--src", type=Path, default=HERE.parent, help="source tree of the service to run")
    a = ap.parse_args()
    print(machine())
    print(f"service from {a.src}")
    if a.runs:
        bench_runs(a.src, a.runs)
    if a.signals:
        bench_signals(a.src, a.signals)


if __name__ == "__main__":
    main()
