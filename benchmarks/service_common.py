"""Shared bits of the service benchmarks: the machine line, percentiles, RSS."""

from __future__ import annotations

import os
import platform

import numpy as np


def machine() -> str:
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"machine: {cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}")


def stats(a, unit: str = "us") -> str:
    a = np.asarray(a, dtype=float)
    return f"median {np.median(a):.1f} {unit}, p99 {np.percentile(a, 99):.1f} {unit}, n={len(a)}"


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
