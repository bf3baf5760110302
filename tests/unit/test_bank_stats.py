"""The bank's recursive sufficient statistics give the stacked-sample least-squares fits (up to rounding)."""

from __future__ import annotations

import numpy as np

from cfdash.core.bank import HYPOTHESIS_DOF, HypothesisBank, HypothesisConfig, WindowStats, gaussian_loglik
from cfdash.core.models.linear import LinearModel

A0 = np.array([[0.97, 0.08], [-0.12, 0.96]])
B0 = np.array([[0.05], [0.10]])
C0 = np.array([[1.1, 0.2], [-0.1, 0.9]])
A2 = np.array([[0.90, 0.24], [-0.18, 0.91]])


def _stacked_scores(bank: HypothesisBank, y0, u, y1, c_start) -> dict[str, float]:
    """The windowed fit as it was written on the stacked samples (lstsq, Gauss-Newton on the residual)."""
    n = len(u)
    A, B, C = bank._A0, bank._B0, bank._C0
    F0, G0 = C @ A @ np.linalg.inv(C), C @ B
    pen = 0.5 * np.log(n)
    out = {"none": gaussian_loglik(y1 - y0 @ F0.T - np.outer(u, G0))}
    Z = y1 - y0 @ F0.T
    v = np.outer(u, G0)
    out["gain"] = gaussian_loglik(Z - float(np.sum(v * Z) / np.sum(v * v)) * v) - pen
    out["B"] = gaussian_loglik(Z - np.outer(u, (u @ Z) / (u @ u))) - 2 * pen
    Za = y1 - np.outer(u, G0)
    F, *_ = np.linalg.lstsq(y0, Za, rcond=None)
    out["A"] = gaussian_loglik(Za - y0 @ F) - 4 * pen
    X = np.hstack([y0, u[:, None]])
    W, *_ = np.linalg.lstsq(X, y1, rcond=None)
    out["A+B"] = gaussian_loglik(y1 - X @ W) - 6 * pen

    def res(c):
        Cc = c.reshape(2, 2)
        return (y1 - y0 @ (Cc @ A @ np.linalg.inv(Cc)).T - np.outer(u, Cc @ B)).ravel()

    c = c_start.ravel().copy()
    for _ in range(bank.cfg.warm_iters):   # the bank's refit is warm-started (c_start)
        r = res(c)
        J = np.empty((len(r), 4))
        for i in range(4):
            cp = c.copy()
            cp[i] += 1e-6
            J[:, i] = (res(cp) - r) / 1e-6
        c = c + np.linalg.lstsq(J, -r, rcond=None)[0]
    out["C"] = gaussian_loglik(res(c).reshape(n, 2)) - HYPOTHESIS_DOF["C"] * pen - bank.cfg.c_prior
    return out


def _bank_on(A, C, n, seed=0):
    # the general sensor family alone: the stacked fit below is that family's
    cfg = HypothesisConfig(hypotheses=("none", "gain", "B", "A", "C", "A+B"), sensor_families=("full",))
    bank = HypothesisBank(cfg)
    bank.start(LinearModel(A0, B0, C0, 1e-4 * np.eye(2), 1e-4 * np.eye(2)), np.zeros(2), 0)
    rng = np.random.default_rng(seed)
    x = np.zeros(2)
    ys, us = [C @ x], []
    for t in range(1, n + 1):
        u = float(rng.uniform(-1.5, 1.5))
        x = A @ x + B0[:, 0] * u + 0.01 * rng.standard_normal(2)
        ys.append(C @ x + 0.005 * rng.standard_normal(2))
        us.append(u)
        bank.observe(ys[-1], us[-1], t, t - 1)
    return bank, np.array(ys), np.array(us)


def test_sliding_window_statistics_match_the_samples():
    bank, ys, us = _bank_on(A2, C0, 700)          # the window slides 400 times (one rebuild)
    m = bank.cfg.max_samples
    assert len(bank._buf) == m
    y0, u, y1 = ys[-m - 1:-1], us[-m:], ys[-m:]
    want = WindowStats.of(y0, u, y1)
    got = bank.window()
    assert got.n == want.n
    np.testing.assert_allclose(got.M, want.M, rtol=1e-11, atol=1e-11)


def test_scores_equal_the_stacked_least_squares_fits():
    for A, C in ((A0, C0), (A2, C0), (A0, np.diag([0.6, 1.0]) @ C0)):
        bank, ys, us = _bank_on(A, C, 120)
        m = len(bank._buf)
        y0, u, y1 = ys[-m - 1:-1], us[-m:], ys[-m:]
        c_start = bank._c_est.copy()
        want = _stacked_scores(bank, y0, u, y1, c_start)
        bank._theta = {"full": c_start.ravel().copy()}
        got = bank.fit(bank.window())
        bank._theta = {"full": c_start.ravel().copy()}
        got_arrays = bank.fit(y0, u, y1)
        for k in want:
            assert abs(got[k] - want[k]) < 1e-6, (k, got[k], want[k])
            assert abs(got_arrays[k] - got[k]) < 1e-6, k
