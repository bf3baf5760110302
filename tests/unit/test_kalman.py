"""The belief filter against a brute-force joint Gaussian (not against itself)."""

import numpy as np

from cfdash.core.models.base import Belief, predict, update
from cfdash.core.models.linear import LinearModel


def _model():
    A = np.array([[0.97, 0.08], [-0.12, 0.96]])
    B = np.array([[0.05], [0.10]])
    C = np.array([[1.1, 0.2], [-0.1, 0.9]])
    return LinearModel(A, B, C, np.diag([1e-3, 2e-3]), np.diag([4e-3, 1e-3]))


def test_filter_matches_joint_gaussian_conditioning():
    rng = np.random.default_rng(0)
    m = _model()
    T = 6
    us = rng.uniform(-1, 1, T)
    m0, P0 = np.array([0.3, -0.2]), np.diag([0.05, 0.02])
    # joint Gaussian of (z_0..z_T, y_0..y_T) built from the linear map of the independent noises
    nz = 2
    # z_k = A^k z0 + sum A^{k-1-j} (B u_j + w_j)
    Z_mean = [m0]
    for k in range(T):
        Z_mean.append(m.A @ Z_mean[-1] + m.B[:, 0] * us[k])
    n_src = nz * (T + 1)  # z0 and w_0..w_{T-1}
    L = np.zeros((nz * (T + 1), n_src))
    for k in range(T + 1):
        L[k * 2:(k + 1) * 2, 0:2] = np.linalg.matrix_power(m.A, k)
        for j in range(k):
            L[k * 2:(k + 1) * 2, 2 + j * 2:2 + (j + 1) * 2] = np.linalg.matrix_power(m.A, k - 1 - j)
    S_src = np.zeros((n_src, n_src))
    S_src[0:2, 0:2] = P0
    for j in range(T):
        S_src[2 + 2 * j:4 + 2 * j, 2 + 2 * j:4 + 2 * j] = m.Q
    Szz = L @ S_src @ L.T
    Cbig = np.kron(np.eye(T + 1), m.C)
    Syy = Cbig @ Szz @ Cbig.T + np.kron(np.eye(T + 1), m.R)
    Szy = Szz @ Cbig.T
    zmean = np.concatenate(Z_mean)
    ymean = Cbig @ zmean
    y = rng.multivariate_normal(ymean, Syy)
    cond_mean = zmean + Szy @ np.linalg.solve(Syy, y - ymean)
    cond_cov = Szz - Szy @ np.linalg.solve(Syy, Szy.T)
    # filter
    b = Belief(m0, P0)
    from cfdash.core.models.base import Predictive

    pred = Predictive(b.mean, b.cov, m.C @ b.mean, m.C @ b.cov @ m.C.T + m.R, m.C)
    b = update(m, pred, y[0:2])
    for k in range(1, T + 1):
        pred = predict(m, b, us[k - 1], k - 1)
        b = update(m, pred, y[2 * k:2 * k + 2])
    np.testing.assert_allclose(b.mean, cond_mean[-2:], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(b.cov, cond_cov[-2:, -2:], rtol=1e-7, atol=1e-12)


def test_predictive_density_is_the_marginal_of_the_joint():
    """The surprise uses N(y; C(A mu + B u), C (A P A^T + Q) C^T + R): check it against sampling."""
    rng = np.random.default_rng(1)
    m = _model()
    b = Belief(np.array([0.5, -0.1]), np.diag([0.01, 0.02]))
    pred = predict(m, b, 0.7, 0)
    z = rng.multivariate_normal(b.mean, b.cov, 200_000)
    z1 = z @ m.A.T + m.B[:, 0] * 0.7 + rng.multivariate_normal(np.zeros(2), m.Q, len(z))
    y = z1 @ m.C.T + rng.multivariate_normal(np.zeros(2), m.R, len(z))
    np.testing.assert_allclose(y.mean(0), pred.o_mean, atol=2e-3)
    np.testing.assert_allclose(np.cov(y.T), pred.o_cov, rtol=0, atol=3e-4)  # ~5 MC standard errors
