"""Closed-loop properties on recorded runs: CFI bound, the Theorem-1 bound, ablations, golden runs."""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from cfdash.core import get_scenario, run_closed_loop
from cfdash.core.adaptation import AdaptConfig
from cfdash.core.metrics import METRIC_KEYS
from cfdash.core.registry import make_loop

GOLDEN = Path(__file__).with_name("golden_runs.json")


def _records(scenario, controller, seed=0, steps=None):
    sc = get_scenario(scenario)
    if steps:
        sc = sc.with_steps(steps)
    recs = []
    run = make_loop(sc, controller, "linear", seed, sinks=[recs.append])
    for _ in range(sc.steps):
        run.step()
    return recs, run.metrics.compute()


@pytest.fixture(scope="module")
def abrupt_cf():
    return _records("abrupt", "cf", seed=1, steps=500)


def test_cfi_is_bounded_at_every_step_and_bursts_at_the_shift(abrupt_cf):
    recs, m = abrupt_cf
    cfi = np.array([r.cfi for r in recs])
    eta = np.array([r.eta for r in recs])
    assert cfi.max() <= 1.0 + 1e-12 and m["cfi_max"] <= 1.0 + 1e-12
    assert np.all(eta <= AdaptConfig().eta_max + 1e-15) and np.all(eta[1:] > 0)
    assert cfi[:300].mean() < 0.05           # quiet regime: the model is left alone
    assert cfi[300:400].max() > 0.5 > cfi[:300].max()  # the shift makes it re-learn, in a burst
    drift = np.array([r.drift for r in recs])
    np.testing.assert_allclose(drift, cfi * AdaptConfig().epsilon, rtol=1e-9, atol=1e-15)


def test_shift_raises_surprise(abrupt_cf):
    recs, _ = abrupt_cf
    s = np.array([r.surprise for r in recs])
    sn = np.array([r.surprise_norm for r in recs])
    assert np.all(sn >= 0)
    assert s[300:320].max() > s[:300].max() + 5


def test_without_rate_limit_cfi_exceeds_one_after_a_shift():
    recs, m = _records("abrupt", "cf-no-ratelimit", seed=1, steps=500)
    cfi = np.array([r.cfi for r in recs])
    assert cfi[:300].max() <= 1.0
    assert cfi[300:].max() > 1.0 and m["cfi_max"] > 1.0


def test_theorem1_bound_holds_on_a_recorded_run():
    """alpha_t <= eta / (1 + S_t) and ||theta[t+1] - theta[t]|| <= eta_max * max ||Delta_t|| (Theorem 1)."""
    recs, _ = _records("abrupt", "cf-theorem1", seed=2, steps=500)
    a = np.array([r.alpha for r in recs])
    eta = np.array([r.eta for r in recs])
    sn = np.array([r.surprise_norm for r in recs])
    drift = np.array([r.drift for r in recs])
    dn = np.array([r.delta_norm for r in recs])
    adapting = eta > 0
    assert adapting.sum() > 400
    assert np.all(a[adapting] <= eta[adapting] / (1 + sn[adapting]) + 1e-15)
    assert np.all(drift <= a * dn + 1e-12)
    assert drift.max() <= AdaptConfig().eta_max * dn.max() + 1e-12
    assert drift.max() > 0


def test_fixed_models_do_not_adapt_and_oracle_tracks():
    recs, m = _records("abrupt", "nominal", seed=0, steps=450)
    assert m["cfi_max"] == 0 and m["drift_max"] == 0
    _, mo = _records("abrupt", "oracle", seed=0, steps=450)
    assert mo["rmse_x1_transient"] < 0.5 * m["rmse_x1_transient"]


def test_records_carry_the_spec_fields(abrupt_cf):
    r = abrupt_cf[0][10]
    d = r.to_dict()
    for k in ("t", "x", "y", "r", "u", "z_mean", "z_cov", "x_hat", "surprise", "surprise_norm", "alpha", "cfi",
              "drift", "beta", "bounds", "violation", "qp_status", "qp_iters", "plan", "timing"):
        assert k in d, k
    assert set(r.to_dict()["timing"]) == {"filter_us", "adapt_us", "qp_build_us", "qp_solve_us", "total_us"}
    assert r.plan is not None and len(r.plan.x) == 10 and len(r.plan.u) == 10
    assert json.loads(r.to_json()) == d and type(r).from_json(r.to_json()) == r   # JSON round trip


def test_safety_active_scenario_needs_tightening():
    """In abrupt-tight the box binds; without tightening the loop leaves it, with it (almost) never."""
    m_nt = run_closed_loop(get_scenario("abrupt-tight"), "cf-no-tightening", seed=0).metrics
    m_cf = run_closed_loop(get_scenario("abrupt-tight"), "cf", seed=0).metrics
    assert m_nt["violations"] >= 5
    assert m_cf["violations"] <= 1 and m_cf["violations"] < m_nt["violations"]


def _golden_runs():
    out = {}
    for sc, ctrl, seed in [("abrupt", "cf", 0), ("obs-drift", "cf", 1), ("gradual", "nominal", 2),
                           ("abrupt", "oracle", 3), ("abrupt-tight", "fixed", 4)]:
        m = run_closed_loop(get_scenario(sc), ctrl, seed=seed, steps=420).metrics
        out[f"{sc}/{ctrl}/{seed}"] = {k: m[k] for k in METRIC_KEYS if not k.startswith("step_us")}
    return out


def test_golden_short_closed_loops():
    """Fixed seeds, 420 steps: the metrics must not move. Regenerate with CFDASH_UPDATE_GOLDEN=1
    after an intended change of the method, and say why in the commit."""
    got = _golden_runs()
    if os.environ.get("CFDASH_UPDATE_GOLDEN") == "1":
        GOLDEN.write_text(json.dumps(got, indent=1, sort_keys=True))
    assert GOLDEN.exists(), f"{GOLDEN} is missing: regenerate it with CFDASH_UPDATE_GOLDEN=1 on purpose"
    want = json.loads(GOLDEN.read_text())
    assert set(want) == set(got)
    for key, wm in want.items():
        for k, v in wm.items():
            g = got[key][k]
            if v is None or isinstance(v, (int, bool)) or isinstance(g, int):
                assert g == v, (key, k, g, v)
            elif isinstance(v, list):
                np.testing.assert_allclose(g, v, rtol=1e-6, atol=1e-9, err_msg=f"{key} {k}")
            else:
                assert math.isclose(g, v, rel_tol=1e-6, abs_tol=1e-9), (key, k, g, v)
