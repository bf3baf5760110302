"""Tightening against Monte Carlo frequencies of the propagated predictive distribution."""

from statistics import NormalDist

import numpy as np

from cfdash.core.tightening import TighteningConfig, propagate_cov, tightening


def test_per_constraint_tightening_matches_monte_carlo_frequency():
    rng = np.random.default_rng(0)
    A = np.array([[0.97, 0.08], [-0.12, 0.96]])
    Q = np.diag([1e-4, 2e-4])
    S0 = np.array([[4e-4, 1e-4], [1e-4, 3e-4]])
    N = 10
    covs = propagate_cov(S0, [A] * N, [Q] * N)
    pv = np.array([np.diag(P) for P in covs])
    cfg = TighteningConfig(joint=False, surprise_gain=0.0)
    beta = tightening(cfg, np.array([3.0, 3.0]), pv, 0.0)
    # simulate the error dynamics e_{k+1} = A e_k + w_k, e_0 ~ N(0, S0)
    n = 200_000
    e = rng.multivariate_normal(np.zeros(2), S0, n)
    freq = []
    for k in range(N):
        e = e @ A.T + rng.multivariate_normal(np.zeros(2), Q, n)
        freq.append(np.mean(e > beta[k], axis=0))   # P(x_k,i exceeds mean + beta) = delta
    freq = np.array(freq)
    se = np.sqrt(0.05 * 0.95 / n)
    assert np.all(np.abs(freq - 0.05) < 5 * se), freq


def test_joint_tightening_bounds_the_probability_of_leaving_the_box_along_the_plan():
    rng = np.random.default_rng(1)
    A = np.array([[0.9, 0.2], [-0.1, 0.95]])
    Q = np.diag([2e-4, 1e-4])
    N = 10
    covs = propagate_cov(np.zeros((2, 2)), [A] * N, [Q] * N)
    pv = np.array([np.diag(P) for P in covs])
    cfg = TighteningConfig(surprise_gain=0.0)  # joint: delta split over 2 nx N half-spaces
    assert abs(cfg.quantile_for(2, N) - NormalDist().inv_cdf(1 - 0.05 / 40)) < 1e-12
    beta = tightening(cfg, np.array([3.0, 3.0]), pv, 0.0)
    n = 100_000
    e = np.zeros((n, 2))
    out = np.zeros(n, bool)
    for k in range(N):
        e = e @ A.T + rng.multivariate_normal(np.zeros(2), Q, n)
        out |= np.any(np.abs(e) > beta[k], axis=1)
    p = out.mean()
    assert p <= 0.05          # Boole's bound holds
    assert p > 0.005          # and is not absurdly loose (the errors are correlated along the plan)


def test_surprise_grows_the_margin_and_the_cap_keeps_the_box():
    pv = np.full((10, 2), 1e-4)
    cfg = TighteningConfig()
    x_max = np.array([3.0, 1.0])
    b0 = tightening(cfg, x_max, pv, 0.0)
    b1 = tightening(cfg, x_max, pv, 2.0)
    assert np.all(b1 > b0)
    np.testing.assert_allclose(b1 - b0, cfg.surprise_gain * 2.0 * x_max[None, :].repeat(10, 0))
    big = tightening(cfg, x_max, np.full((10, 2), 100.0), 100.0)
    assert np.all(big <= cfg.cap * x_max + 1e-12)
    assert not np.any(tightening(None, x_max, pv, 5.0))
