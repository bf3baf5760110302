"""What the live panel costs: one chart+scene push, and its effect on an unpaced run.

    python benchmarks/panel_push.py [--pushes 200]

(1) `Panel._tick` work for the six uPlot charts and the phase plane (no browser connected; viser
    still serialises every message), window N = 300 (default) and 2000 (the slider's maximum),
    compare mode on: median and p99 per push.
(2) Steps per second of an unpaced cf/nominal lockstep pair (RunManager, no recording) for 4 s,
    without and with the panel watching it.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import numpy as np


def _pct(xs: list[float]) -> str:
    a = np.array(xs) * 1e3
    return f"median {np.median(a):.2f} ms  p99 {np.percentile(a, 99):.2f} ms  (n={len(a)})"


def bench_push(pushes: int) -> None:
    from cfdash.core.registry import get_scenario, make_loop
    from server import panel_views as pv
    from server.panel import Panel

    sc = get_scenario("abrupt").with_steps(2000)
    a = make_loop(sc, "cf", sinks=[lambda r: None])
    b = make_loop(sc, "nominal", sinks=[lambda r: None])
    ra = [a.step() for _ in range(2000)]
    rb = [b.step() for _ in range(2000)]

    class _NoManager:
        def list(self) -> list:
            return []

    panel = Panel(_NoManager(), "127.0.0.1", 0)
    panel._stop.set()     # no updater thread: time the push by hand
    panel._show_compare(True)
    try:
        for n in (300, 2000):
            rows, brows = pv.RowCache(), pv.RowCache()
            ts = []
            for i in range(pushes):
                # a new step each push, as in a live run: the window slides by one record
                k = 2000 - pushes + i
                recs, base = ra[max(0, k - n):k], rb[max(0, k - n):k]
                t0 = time.perf_counter()
                with panel.server.atomic():
                    for key, d in pv.all_chart_data(recs, base, [300], rows, brows).items():
                        panel.h_charts[key].data = d
                    panel._draw_scene(recs, base)
                ts.append(time.perf_counter() - t0)
            print(f"push, window {n:>4}: {_pct(ts)}")
    finally:
        panel.server.stop()


def bench_run_rate(seconds: float) -> None:
    from server.commands import Stop
    from server.manager import RunManager
    from server.panel import start_panel

    for watched in (False, True):
        m = RunManager(tempfile.mkdtemp(), record=False)
        panel = start_panel(m, "127.0.0.1", 0) if watched else None
        ids = m.create({"scenario": "abrupt", "controller": "cf", "steps": None}, lockstep_with="nominal")
        time.sleep(1.0)
        t0, s0 = time.monotonic(), m.get(ids[0])["t"]
        time.sleep(seconds)
        rate = (m.get(ids[0])["t"] - s0) / (time.monotonic() - t0)
        m.command(ids[0], Stop())
        if panel is not None:
            panel.stop()
        m.shutdown()
        print(f"unpaced lockstep pair, panel {'watching' if watched else 'off'}: {rate:.0f} steps/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pushes", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=4.0)
    args = ap.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}")
    bench_push(args.pushes)
    bench_run_rate(args.seconds)


if __name__ == "__main__":
    main()
