"""The linear model's predictive log-likelihood gradient against finite differences."""

import numpy as np

from cfdash.core.models.base import Belief
from cfdash.core.models.linear import LinearModel


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    m = LinearModel(np.array([[0.95, 0.1], [-0.1, 0.9]]), np.array([[0.05], [0.1]]),
                    np.array([[1.0, 0.1], [0.05, 1.1]]), np.diag([1e-3, 2e-3]), np.diag([3e-3, 2e-3]))
    b = Belief(np.array([0.4, -0.3]), np.array([[0.02, 0.003], [0.003, 0.01]]))
    y = np.array([0.5, -0.2]) + 0.05 * rng.standard_normal(2)
    gi = m.pred_loglik_grad(b, 0.6, y, 0)
    th = m.get_params()
    fd = np.zeros_like(th)
    h = 1e-6
    for i in range(len(th)):
        for sgn in (1, -1):
            t2 = th.copy()
            t2[i] += sgn * h
            m.set_params(t2)
            fd[i] += sgn * m.pred_loglik_grad(b, 0.6, y, 0).logp / (2 * h)
    m.set_params(th)
    np.testing.assert_allclose(gi.grad, fd, rtol=1e-4, atol=1e-4)
    # the Jacobian of the predicted mean, also by finite differences
    mean = lambda: m.C @ (m.A @ b.mean + m.B[:, 0] * 0.6)
    J = np.zeros((2, len(th)))
    for i in range(len(th)):
        t2 = th.copy(); t2[i] += h; m.set_params(t2); hi = mean()
        t2[i] -= 2 * h; m.set_params(t2); lo = mean()
        J[:, i] = (hi - lo) / (2 * h)
    m.set_params(th)
    np.testing.assert_allclose(gi.jac, J, rtol=1e-6, atol=1e-8)
