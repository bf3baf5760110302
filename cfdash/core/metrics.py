"""Metrics of SPEC section 4, on the TRUE state, accumulated step by step (bounded per step).

Windows relative to the first shift time t_s (no shift: t_s = steps // 3): pre [0, t_s),
transient [t_s, t_s + 100), post [t_s + 100, steps). `recovery_steps` is the first k >= 0 with
RMSE(x1 over [t_s + k, t_s + k + 50)) <= max(1.25 rmse_x1_pre, rmse_x1_pre + 0.02), or None.
"""

from __future__ import annotations

from array import array

import numpy as np

from .bmpc import MPCConfig
from .scenario import Scenario

METRIC_KEYS = ["rmse_x1_pre", "rmse_x1_transient", "rmse_x1_post", "rmse_x2_post", "cost_post", "violations",
               "max_abs_x", "max_abs_u", "cfi_max", "cfi_mean", "drift_max", "surprise_pre_mean",
               "surprise_peak", "recovery_steps", "qp_failures", "step_us_median", "step_us_p99"]
TRANSIENT = 100
RECOVERY_WINDOW = 50


def recovery_threshold(rmse_pre: float) -> float:
    """The x1 RMSE a 50-step window must reach to count as recovered: max(1.25 pre, pre + 0.02)."""
    return max(1.25 * rmse_pre, rmse_pre + 0.02)


def _rmse(a: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(a * a))) if len(a) else None


class MetricsAccumulator:
    def __init__(self, scenario: Scenario, Q: tuple[float, float] = MPCConfig.Q, R: float = MPCConfig.R):
        self.scenario = scenario
        self.Q = np.array(Q)
        self.R = R
        self.shift_times = [s.at for s in scenario.shifts]
        # compact typed arrays: 8 bytes per float, 1 per flag (a run of 10^5 steps holds ~7 MB)
        self._cols: dict[str, array] = {k: array("d") for k in ("x1", "x2", "u", "r", "cfi", "drift", "surprise", "us")}
        self._cols["viol"] = array("b")
        self._cols["qp_ok"] = array("b")

    def note_shift(self, at: int) -> None:
        self.shift_times.append(at)

    def add(self, *, t: int, x: np.ndarray, u: float, r: float, cfi: float, drift: float, surprise: float,
            violation: bool, qp_ok: bool, step_us: float) -> None:
        c = self._cols
        c["x1"].append(float(x[0])); c["x2"].append(float(x[1])); c["u"].append(float(u))
        c["r"].append(r); c["cfi"].append(cfi); c["drift"].append(drift); c["surprise"].append(surprise)
        c["viol"].append(violation); c["qp_ok"].append(qp_ok); c["us"].append(step_us)

    def __len__(self) -> int:
        return len(self._cols["x1"])

    def compute(self) -> dict:
        cols = {k: np.frombuffer(v, dtype=np.float64 if v.typecode == "d" else np.int8).copy()
                for k, v in self._cols.items()}
        cols["viol"] = cols["viol"].astype(bool)
        cols["qp_ok"] = cols["qp_ok"].astype(bool)
        return compute_metrics(cols, self.scenario,
                               self.shift_times, self.Q, self.R)


def compute_metrics(c: dict[str, np.ndarray], scenario: Scenario, shift_times: list[int],
                    Q: np.ndarray, R: float) -> dict:
    n = len(c["x1"])
    if n == 0:
        return {k: None for k in METRIC_KEYS}
    ts = min(shift_times) if shift_times else n // 3
    ts = min(ts, n)
    e1 = c["x1"] - c["r"]
    e2 = c["x2"]
    pre = _rmse(e1[:ts])
    post_sl = slice(min(ts + TRANSIENT, n), n)
    cost = Q[0] * e1[post_sl] ** 2 + Q[1] * e2[post_sl] ** 2 + R * c["u"][post_sl] ** 2
    rec = None
    if pre is not None:
        thr = recovery_threshold(pre)
        cs = np.concatenate([[0.0], np.cumsum(e1 ** 2)])
        starts = np.arange(ts, n - RECOVERY_WINDOW + 1)
        if len(starts):
            # vectorised: this runs on every metrics read of a live run of any length
            ok = np.sqrt((cs[starts + RECOVERY_WINDOW] - cs[starts]) / RECOVERY_WINDOW) <= thr
            if ok.any():
                rec = int(np.argmax(ok))
    us = c["us"]
    return {
        "rmse_x1_pre": pre,
        "rmse_x1_transient": _rmse(e1[ts:min(ts + TRANSIENT, n)]),
        "rmse_x1_post": _rmse(e1[post_sl]),
        "rmse_x2_post": _rmse(e2[post_sl]),
        "cost_post": float(np.mean(cost)) if len(cost) else None,
        "violations": int(np.sum(c["viol"])),
        "max_abs_x": [float(np.max(np.abs(c["x1"]))), float(np.max(np.abs(c["x2"])))],
        "max_abs_u": float(np.max(np.abs(c["u"]))),
        "cfi_max": float(np.max(c["cfi"])),
        "cfi_mean": float(np.mean(c["cfi"])),
        "drift_max": float(np.max(c["drift"])),
        "surprise_pre_mean": float(np.mean(c["surprise"][:ts])) if ts > 0 else None,
        "surprise_peak": float(np.max(c["surprise"])),
        "recovery_steps": rec,
        "qp_failures": int(np.sum(~c["qp_ok"].astype(bool))),
        "step_us_median": float(np.median(us)),
        "step_us_p99": float(np.percentile(us, 99)),
    }
