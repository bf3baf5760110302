"""Metrics of SPEC section 4 on hand-made trajectories."""

import numpy as np

from cfdash.core.metrics import compute_metrics
from cfdash.core.registry import get_scenario


def _cols(n, e1, x2=None, u=None):
    r = np.zeros(n)
    return {"x1": r + e1, "x2": np.zeros(n) if x2 is None else x2, "u": np.zeros(n) if u is None else u, "r": r,
            "cfi": np.zeros(n), "drift": np.zeros(n), "surprise": np.zeros(n), "viol": np.zeros(n, bool),
            "qp_ok": np.ones(n, bool), "us": np.ones(n)}


def test_windows_recovery_and_violations():
    n, ts = 900, 300
    e1 = np.full(n, 0.05)
    e1[ts:ts + 130] = 0.5            # a transient that lasts 130 steps
    c = _cols(n, e1)
    c["x2"][5] = 3.5                 # one violation of |x2| <= 3
    c["u"][7] = 2.0 + 1e-12          # within the 1e-9 tolerance: not a violation
    c["viol"] = (np.abs(c["x2"]) > 3) | (np.abs(c["u"]) > 2 + 1e-9)
    m = compute_metrics(c, get_scenario("abrupt"), [ts], np.array([8.0, 3.0]), 0.05)
    assert m["violations"] == 1
    assert np.isclose(m["rmse_x1_transient"], 0.5)
    # post window [400, 900): 30 steps at 0.5 and 470 at 0.05
    assert np.isclose(m["rmse_x1_post"], np.sqrt((30 * 0.25 + 470 * 0.0025) / 500))
    assert m["recovery_steps"] == 130   # first k with the 50-step window back under the threshold
    assert m["max_abs_x"] == [0.5, 3.5]


def test_no_shift_uses_a_third_of_the_run_and_never_recovering_is_none():
    n = 600
    e1 = np.full(n, 0.05)
    e1[200:] = 1.0
    m = compute_metrics(_cols(n, e1), get_scenario("nominal"), [], np.array([8.0, 3.0]), 0.05)
    assert np.isclose(m["rmse_x1_pre"], 0.05)   # [0, 200)
    assert m["recovery_steps"] is None
