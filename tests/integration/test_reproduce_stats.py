"""Statistics and claim rules of `cfdash reproduce`, against independent references and synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from cfdash.core.metrics import recovery_threshold
from cfdash.experiments.reproduce import claims
from cfdash.experiments.stats import clopper_pearson, mean_ci, paired_diff_ci
from cfdash.experiments.sweep import metric_columns


@pytest.mark.parametrize("k,n", [(0, 10), (1, 10), (5, 10), (10, 10), (3, 18000), (0, 18000), (97, 400)])
def test_clopper_pearson_matches_scipy_exact_binomial_interval(k, n):
    ref = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    lo, hi = clopper_pearson(k, n)
    assert lo == pytest.approx(ref.low, abs=1e-12)
    assert hi == pytest.approx(ref.high, abs=1e-12)


def test_clopper_pearson_zero_successes_closed_form():
    # k = 0: hi solves (1 - p)^n = alpha / 2
    lo, hi = clopper_pearson(0, 20)
    assert lo == 0.0
    assert hi == pytest.approx(1 - 0.025 ** (1 / 20), rel=1e-10)


def test_clopper_pearson_covers_at_nominal_level():
    rng = np.random.default_rng(0)
    p, n = 0.05, 60
    ks = rng.binomial(n, p, size=2000)
    cover = np.mean([lo <= p <= hi for lo, hi in (clopper_pearson(int(k), n) for k in ks)])
    assert cover >= 0.95  # exact intervals are conservative


def test_clopper_pearson_refuses_bad_counts():
    with pytest.raises(ValueError, match="k must be"):
        clopper_pearson(11, 10)
    with pytest.raises(ValueError, match="n must be"):
        clopper_pearson(0, 0)


def test_mean_ci_matches_scipy_t_interval_and_drops_none():
    v = [0.1, 0.3, 0.25, 0.2, None, 0.15]
    iv = mean_ci(v)
    arr = np.array([x for x in v if x is not None])
    lo, hi = stats.t.interval(0.95, len(arr) - 1, loc=arr.mean(), scale=stats.sem(arr))
    assert iv.n == 5 and iv.mean == pytest.approx(arr.mean())
    assert (iv.lo, iv.hi) == (pytest.approx(lo), pytest.approx(hi))
    assert mean_ci([]).mean is None
    one = mean_ci([2.0])
    assert (one.mean, one.lo, one.hi) == (2.0, 2.0, 2.0)


def test_paired_difference_removes_the_common_noise():
    rng = np.random.default_rng(1)
    common = rng.normal(0, 1.0, 20)          # large seed-to-seed spread shared by both controllers
    a, b = common + 0.05 + rng.normal(0, 0.001, 20), common
    d = paired_diff_ci(list(a), list(b))
    assert d.lo > 0.04 and d.hi < 0.06
    unpaired = mean_ci(list(a))
    assert unpaired.hi - unpaired.lo > 10 * (d.hi - d.lo)
    with pytest.raises(ValueError, match="same length"):
        paired_diff_ci([1.0], [1.0, 2.0])


# ----------------------------------------------------------------------------- claim rules on synthetic data

SEEDS = list(range(6))


def _row(**over):
    row = {c: 0.0 for c in metric_columns()}
    row.update(rmse_x1_pre=0.07, rmse_x1_transient=0.1, rmse_x1_post=0.06, recovery_steps=20, violations=0,
               cfi_max=1.0, cfi_mean=0.3, drift_max=0.01, max_abs_u=1.5)
    row.update(over)
    return row


def _agg(per: dict[str, dict[str, list[dict]]]) -> dict:
    """A minimal `aggregate` result: scenario -> controller -> per-seed rows (+ means, chance)."""
    out = {}
    for scn, ctrls in per.items():
        e = {"shift_time": 300, "steps": 900, "controllers": {}}
        for c, rows in ctrls.items():
            met = {col: mean_ci([r[col] for r in rows]).to_dict() for col in metric_columns()}
            ch = {k: {"freq": 0.0, "lo": 0.0, "hi": 0.01, "verdict": "holds"} for k in ("x1", "x2", "u")}
            e["controllers"][c] = {"metrics": met, "chance": ch, "per_seed": rows}
        out[scn] = e
    return out


def _verdicts(cl, cid, scn):
    return [c["verdict"] for c in cl if c["id"] == cid and c["scenario"] == scn]


def test_claim_rules_follow_the_numbers():
    rng = np.random.default_rng(2)
    good = [_row(rmse_x1_post=0.06 + 0.002 * rng.standard_normal()) for _ in SEEDS]
    biased = [_row(rmse_x1_post=0.20 + 0.002 * rng.standard_normal(), recovery_steps=None) for _ in SEEDS]
    never = [dict(r, recovery_steps=None) for r in good]
    never[0]["recovery_steps"] = 10
    unsafe = [dict(r, violations=3) for r in good]
    agg = _agg({"abrupt": {"cf": good, "nominal": biased, "robust": biased,
                           "cf-no-ratelimit": biased, "cf-no-tightening": good},
                "gradual": {"cf": never, "nominal": good, "robust": unsafe,
                            "cf-no-ratelimit": good, "cf-no-tightening": unsafe}})
    cl = claims(agg, traces={})
    assert _verdicts(cl, "C1", "abrupt") == ["holds"]
    assert _verdicts(cl, "C1", "gradual") == ["does not hold"]          # 5 of 6 seeds never recover
    assert _verdicts(cl, "C2", "abrupt") == ["holds"]
    assert _verdicts(cl, "C2", "gradual") == ["does not hold"]          # nominal is not biased there
    assert _verdicts(cl, "C3", "abrupt") == ["holds"]
    assert _verdicts(cl, "C3", "gradual") == ["does not hold"]          # robust violates
    abl = [c for c in cl if c["id"] == "C10"]
    by = {(c["claim"].split()[1], c["scenario"]): c["verdict"] for c in abl}
    assert by[("ratelimit", "abrupt")] == "holds" and by[("ratelimit", "gradual")] == "does not hold"
    assert by[("tightening", "abrupt")] == "does not hold" and by[("tightening", "gradual")] == "holds"
    assert by[("ratelimit", "all")] == "partly"
    meas = {(c["claim"].split()[1], c["scenario"]): c["measured"] for c in abl}
    assert meas[("tightening", "abrupt")].startswith("identical to cf")   # same rows as cf
    assert not meas[("ratelimit", "abrupt")].startswith("identical")
    assert {c["verdict"] for c in cl} <= {"holds", "does not hold", "inconclusive", "partly",
                                          "does not hold (better than cf)"}


def test_cfi_and_violation_claims():
    rows = [_row() for _ in SEEDS]
    over = [_row(cfi_max=1.7, cfi_mean=1.2) for _ in SEEDS]
    viol = [_row(violations=2) for _ in SEEDS]
    agg = _agg({"abrupt": {"cf": rows}, "obs-drift": {"cf": over}, "abrupt-tight": {"cf": viol}})
    n = 900
    t = np.arange(n)
    burst = np.where((t >= 300) & (t < 400), 0.9, 0.05)[None, :].repeat(len(SEEDS), 0).astype(np.float32)
    flat = np.full((len(SEEDS), n), 0.5, np.float32)
    s_raw = np.full((len(SEEDS), n), -4.0, np.float32) + np.random.default_rng(3).normal(0, 0.5, (len(SEEDS), n))
    s_raw[:, 300:310] = 20.0
    traces = {"abrupt": {"cf": {"cfi": burst, "s_raw": s_raw}}, "obs-drift": {"cf": {"cfi": flat, "s_raw": s_raw}}}
    cl = claims(agg, traces)
    assert _verdicts(cl, "C4", "abrupt") == ["holds"]
    assert _verdicts(cl, "C4", "obs-drift") == ["does not hold"]
    assert _verdicts(cl, "C5", "abrupt") == ["holds"]
    assert _verdicts(cl, "C5", "obs-drift") == ["does not hold"]       # flat CFI is not localised
    assert _verdicts(cl, "C6", "obs-drift") == ["does not hold"]
    assert _verdicts(cl, "C9", "abrupt") == ["holds"]
    assert _verdicts(cl, "C7", "abrupt") == ["holds"]
    assert _verdicts(cl, "C7", "abrupt-tight") == ["does not hold"]


def test_recovery_threshold_is_the_spec_level():
    assert recovery_threshold(0.2) == pytest.approx(0.25)
    assert recovery_threshold(0.04) == pytest.approx(0.06)
    assert not math.isnan(recovery_threshold(0.0))
