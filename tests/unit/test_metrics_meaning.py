"""The SPEC section-4 metrics by their meaning, on synthetic columns whose answers are known: the
windows [0, t_s), [t_s, t_s + 100), [t_s + 100, n), the recovery threshold where its two branches
disagree, the recovery search, and the violation count."""

import numpy as np
import pytest

from cfdash.core.metrics import RECOVERY_WINDOW, TRANSIENT, MetricsAccumulator, compute_metrics, recovery_threshold
from cfdash.core.scenario import BUILTIN_SCENARIOS, Scenario

Q = np.array([8.0, 3.0])
R = 0.05


def _scenario() -> Scenario:
    return BUILTIN_SCENARIOS["nominal"]()    # the metrics read only the columns and the shift times


def _cols(n, **over):
    c = {k: np.zeros(n) for k in ("x1", "x2", "u", "r", "cfi", "drift", "surprise", "us")}
    c["viol"] = np.zeros(n, bool)
    c["qp_ok"] = np.ones(n, bool)
    c.update(over)
    return c


def test_recovery_threshold_where_its_branches_disagree():
    assert recovery_threshold(0.2) == pytest.approx(0.25)     # 1.25 pre (0.25) > pre + 0.02 (0.22)
    assert recovery_threshold(0.04) == pytest.approx(0.06)    # pre + 0.02 (0.06) > 1.25 pre (0.05)
    assert recovery_threshold(0.08) == pytest.approx(0.10)    # the branches meet
    assert recovery_threshold(0.0) == pytest.approx(0.02)


def test_windows_start_exactly_where_specified():
    n, ts = 600, 200
    sc = _scenario()
    post_n = n - ts - TRANSIENT

    def metrics(k, v=1.0):
        x1 = np.zeros(n)
        x1[k] = v
        return compute_metrics(_cols(n, x1=x1), sc, [ts], Q, R)

    m = metrics(ts + TRANSIENT - 1)          # the last transient step
    assert m["rmse_x1_post"] == 0.0 and m["cost_post"] == 0.0
    assert m["rmse_x1_transient"] == pytest.approx(np.sqrt(1 / TRANSIENT))
    m = metrics(ts + TRANSIENT)              # the first post step
    assert m["rmse_x1_transient"] == 0.0
    assert m["rmse_x1_post"] == pytest.approx(np.sqrt(1 / post_n))
    assert m["cost_post"] == pytest.approx(Q[0] / post_n)
    m = metrics(ts - 1)                      # the last pre step
    assert m["rmse_x1_pre"] == pytest.approx(np.sqrt(1 / ts))
    assert m["rmse_x1_transient"] == 0.0
    m = metrics(ts)                          # the first transient step
    assert m["rmse_x1_pre"] == 0.0
    assert m["rmse_x1_transient"] == pytest.approx(np.sqrt(1 / TRANSIENT))
    m = metrics(n - 1)                       # the post window runs to the end
    assert m["rmse_x1_post"] == pytest.approx(np.sqrt(1 / post_n))


def test_post_cost_and_x2_use_the_tracking_error_and_the_input():
    n, ts = 600, 200
    rng = np.random.default_rng(0)
    x1, x2, u, r = (rng.standard_normal(n) for _ in range(4))
    m = compute_metrics(_cols(n, x1=x1, x2=x2, u=u, r=r), _scenario(), [ts], Q, R)
    p = slice(ts + TRANSIENT, n)
    e1 = x1 - r
    assert m["rmse_x1_post"] == pytest.approx(np.sqrt(np.mean(e1[p] ** 2)))
    assert m["rmse_x2_post"] == pytest.approx(np.sqrt(np.mean(x2[p] ** 2)))
    assert m["cost_post"] == pytest.approx(np.mean(Q[0] * e1[p] ** 2 + Q[1] * x2[p] ** 2 + R * u[p] ** 2))
    assert m["rmse_x1_pre"] == pytest.approx(np.sqrt(np.mean(e1[:ts] ** 2)))


def test_the_first_shift_sets_the_windows_and_no_shift_means_a_third():
    n = 600
    x1 = np.zeros(n)
    x1[150] = 1.0
    sc = _scenario()
    m = compute_metrics(_cols(n, x1=x1), sc, [400, 160], Q, R)       # t_s = min = 160
    assert m["rmse_x1_pre"] == pytest.approx(np.sqrt(1 / 160))
    m = compute_metrics(_cols(n, x1=x1), sc, [], Q, R)                # t_s = 600 // 3 = 200
    assert m["rmse_x1_pre"] == pytest.approx(np.sqrt(1 / 200))
    assert m["surprise_pre_mean"] == 0.0


@pytest.mark.parametrize("pre,after", [(0.2, 0.24), (0.04, 0.055)])
def test_recovery_uses_the_larger_branch_of_the_threshold(pre, after):
    """Post-shift error between min and max of the two branches: recovered only under the max."""
    n, ts, K = 700, 200, 37
    e = np.full(n, pre)                    # rmse_pre = pre exactly
    e[ts:ts + K] = 1.0                     # a transient of K steps
    e[ts + K:] = after                     # then an error between the two branches
    assert min(1.25 * pre, pre + 0.02) < after <= recovery_threshold(pre)
    m = compute_metrics(_cols(n, x1=e), _scenario(), [ts], Q, R)
    assert m["rmse_x1_pre"] == pytest.approx(pre)
    assert m["recovery_steps"] == K        # the first window that holds none of the transient
    # above the threshold: never recovered
    e[ts + K:] = recovery_threshold(pre) + 0.005
    assert compute_metrics(_cols(n, x1=e), _scenario(), [ts], Q, R)["recovery_steps"] is None


def test_recovery_window_length_and_search_start():
    n, ts = 700, 200
    e = np.zeros(n)
    e[:ts] = 0.1
    e[ts:] = 0.0
    m = compute_metrics(_cols(n, x1=e), _scenario(), [ts], Q, R)
    assert m["recovery_steps"] == 0        # recovered at once
    # one bad sample keeps every window that contains it unrecovered
    e[ts + 10] = 2.0
    m = compute_metrics(_cols(n, x1=e), _scenario(), [ts], Q, R)
    assert m["recovery_steps"] == 11       # windows [ts+k, ts+k+50) with k <= 10 contain it
    # the last window must fit: a run that ends before a clean 50-step window has no recovery
    e2 = np.full(ts + 40 + RECOVERY_WINDOW - 1, 0.1)
    e2[ts:ts + 40] = 1.0
    e2[ts + 40:] = 0.0
    assert compute_metrics(_cols(len(e2), x1=e2), _scenario(), [ts], Q, R)["recovery_steps"] is None


def test_violations_are_counted_and_extremes_reported():
    n = 300
    viol = np.zeros(n, bool)
    viol[[3, 50, 51, 299]] = True
    qp_ok = np.ones(n, bool)
    qp_ok[[10, 20]] = False
    x1 = np.zeros(n)
    x1[7] = -4.0
    u = np.zeros(n)
    u[9] = 1.5
    m = compute_metrics(_cols(n, viol=viol, qp_ok=qp_ok, x1=x1, u=u), _scenario(), [100], Q, R)
    assert m["violations"] == 4
    assert m["qp_failures"] == 2
    assert m["max_abs_x"] == [4.0, 0.0]
    assert m["max_abs_u"] == 1.5


def test_accumulator_feeds_the_same_columns():
    sc = _scenario()
    acc = MetricsAccumulator(sc)
    rng = np.random.default_rng(1)
    rows = []
    for t in range(400):
        x = rng.standard_normal(2)
        rows.append((x, rng.standard_normal(), float(rng.standard_normal()), bool(t % 37 == 0)))
        acc.add(t=t, x=x, u=rows[-1][1], r=rows[-1][2], cfi=0.5, drift=0.01, surprise=1.0,
                violation=rows[-1][3], qp_ok=True, step_us=100.0)
    acc.note_shift(150)
    m = acc.compute()
    x = np.array([r[0] for r in rows])
    c = _cols(400, x1=x[:, 0], x2=x[:, 1], u=np.array([r[1] for r in rows]), r=np.array([r[2] for r in rows]),
              viol=np.array([r[3] for r in rows]), cfi=np.full(400, 0.5), drift=np.full(400, 0.01),
              surprise=np.ones(400), us=np.full(400, 100.0))
    ref = compute_metrics(c, sc, [150], np.array(MetricsAccumulator(sc).Q), MetricsAccumulator(sc).R)
    assert m == ref
    assert m["violations"] == len(range(0, 400, 37))
