"""Compare controllers on the same seeds (SPEC section 5), on a local process pool.

Each (controller, seed) run is independent and deterministic: the plant noise depends only on the
seed, so every controller meets the same noise. Results are ordered by seed whatever the pool does.
"""

from __future__ import annotations

from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from ..core.metrics import METRIC_KEYS
from ..core.registry import run_closed_loop
from ..core.scenario import Scenario
from .workers import progress_bar


def _seed(word: str, part: str) -> int:
    try:
        return int(word)
    except ValueError:
        raise ValueError(f"--seeds: {part!r} is not a seed or a range of seeds; give integers >= 0 "
                         "like 0-9, 0,3,5 or 0-2,7") from None


def parse_seeds(text: str) -> list[int]:
    """'0-9' -> [0..9]; '0,3,5' -> [0, 3, 5]; '2' -> [2]; mixes like '0-2,7' work."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part[1:]:
            a, b = part.split("-", 1) if not part.startswith("-") else (part, part)
            lo, hi = _seed(a, part), _seed(b, part)
            if hi < lo:
                raise ValueError(f"--seeds: range {part!r} is empty")
            out.extend(range(lo, hi + 1))
        else:
            out.append(_seed(part, part))
    if not out:
        raise ValueError("--seeds: no seeds given")
    if any(s < 0 for s in out):
        raise ValueError("--seeds: seeds must be >= 0")
    return out


def _one(args: tuple[Scenario, str, str, int, int | None]) -> dict:
    sc, ctrl, model, seed, steps = args
    return run_closed_loop(sc, ctrl, model, seed, steps).metrics


COUNT_KEYS = ("violations", "qp_failures")


def mean_metrics(per_seed: list[dict]) -> dict:
    """Mean over seeds; lists element-wise; None when any seed has None (e.g. recovery never reached).

    Counts stay integers as the contract wants: `violations` and `qp_failures` are the worst seed's
    count, and `violations_total`, `violations_mean`, `qp_failures_total` are added beside them.
    """
    out: dict[str, Any] = {}
    for k in COUNT_KEYS:
        counts = [int(m.get(k) or 0) for m in per_seed]
        out[k] = max(counts)
        out[f"{k}_total"] = sum(counts)
        if k == "violations":
            out["violations_mean"] = float(np.mean(counts))
    for k in METRIC_KEYS:
        if k in COUNT_KEYS:
            continue
        vals = [m.get(k) for m in per_seed]
        if any(v is None for v in vals):
            out[k] = None  # e.g. a seed that never recovered: no honest mean
            continue
        if isinstance(vals[0], list):
            out[k] = np.mean(np.array(vals, dtype=float), axis=0).tolist()
        else:
            out[k] = float(np.mean(np.asarray(vals, dtype=float)))
    return out


def compare(scenario: Scenario, controllers: Iterable[str], seeds: list[int], model: str = "linear",
            steps: int | None = None, workers: int = 1, progress: bool = True) -> dict:
    """{"scenario", "seeds", "controllers": {NAME: {"mean", "per_seed"}}} (SPEC section 5)."""
    controllers = list(controllers)
    jobs = [(scenario, c, model, s, steps) for c in controllers for s in seeds]
    results: list[dict] = []
    bar = progress_bar(len(jobs), "compare", progress)
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for m in ex.map(_one, jobs):
                results.append(m)
                bar.update(1)
    else:
        for j in jobs:
            results.append(_one(j))
            bar.update(1)
    bar.close()
    out: dict[str, Any] = {"scenario": scenario.name, "model": model, "seeds": list(seeds), "controllers": {}}
    n = len(seeds)
    for i, c in enumerate(controllers):
        per = results[i * n:(i + 1) * n]
        out["controllers"][c] = {"mean": mean_metrics(per), "per_seed": per}
    return out


TABLE_KEYS = ["rmse_x1_pre", "rmse_x1_transient", "rmse_x1_post", "rmse_x2_post", "violations", "cfi_max",
              "cfi_mean", "surprise_peak", "recovery_steps", "qp_failures", "step_us_median"]


def format_table(result: dict, keys: list[str] = TABLE_KEYS) -> str:
    head = ["controller"] + keys
    rows = []
    for name, e in result["controllers"].items():
        m = e["mean"]
        rows.append([name] + [fmt_value(m.get(k)) for k in keys])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = [f"scenario {result['scenario']}  model {result.get('model', 'linear')}  seeds {format_seeds(result['seeds'])}",
             "  ".join(h.ljust(w) for h, w in zip(head, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


def format_seeds(s: list[int]) -> str:
    return f"{s[0]}-{s[-1]}" if s == list(range(s[0], s[-1] + 1)) and len(s) > 1 else ",".join(map(str, s))


def fmt_value(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return "[" + ", ".join(fmt_value(x) for x in v) + "]"
    if isinstance(v, float):
        if abs(v) >= 100:
            return f"{v:.0f}"
        return f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}"
    return str(v)
