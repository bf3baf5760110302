"""Plan variances and beta by their meaning: diag(D_k Sigma_k D_k^T + Rx_k) computed directly along the
plan with an asymmetric decoder Jacobian that changes from step to step, the Boole-split quantile of
`statistics.NormalDist`, the surprise term c * s_bar * x_max and the cap."""

from statistics import NormalDist

import numpy as np
import pytest

from cfdash.core.models.base import LatentModel
from cfdash.core.tightening import TighteningConfig, plan_variances, tightening


class _Varying(LatentModel):
    """A nonlinear toy model: transition, process noise and decoder all depend on where they are taken."""

    family = "toy"
    time_invariant = False
    constant_decoder = False

    def __init__(self, nz=2, nx=2):
        self.nz, self.ny, self.nx = nz, nx, nx
        rng = np.random.default_rng(nz * 10 + nx)
        self.A0 = 0.9 * np.eye(nz) + 0.1 * rng.standard_normal((nz, nz))
        self.D0 = rng.standard_normal((nx, nz))
        self.D1 = rng.standard_normal((nx, nz))

    def transition(self, z, u, t):
        A = self.A0 + 0.1 * np.outer(np.tanh(z), np.ones(self.nz)) + 0.02 * u * np.eye(self.nz)
        return A, np.ones((self.nz, 1)) * 0.1, np.zeros(self.nz)

    def process_cov(self, z, u):
        return np.diag(1e-3 * (1 + np.arange(self.nz)) * (1 + z @ z + u * u))

    def observation(self, z, t):
        return np.eye(self.ny, self.nz), np.zeros(self.ny)

    def obs_cov(self):
        return 1e-3 * np.eye(self.ny)

    def decoder(self, z):
        D = self.D0 + np.sin(z[0]) * self.D1               # asymmetric, and a different D at every z
        Rx = np.diag(1e-4 * (1 + np.arange(self.nx)) * (1 + abs(z[-1])))
        return D, np.zeros(self.nx), Rx


class _Constant(_Varying):
    """Time-invariant dynamics and one constant (asymmetric) decoder: the shortcut paths."""

    time_invariant = True
    constant_decoder = True

    def transition(self, z, u, t):
        return self.A0, np.ones((self.nz, 1)) * 0.1, np.zeros(self.nz)

    def process_cov(self, z, u):
        return np.diag(1e-3 * (1 + np.arange(self.nz)))

    def decoder(self, z):
        return self.D0, np.zeros(self.nx), np.diag(1e-4 * (1 + np.arange(self.nx)))


def _plan(model, N=8):
    rng = np.random.default_rng(7)
    zs = rng.uniform(-1, 1, (N, model.nz))
    us = rng.uniform(-1, 1, N)
    trans = model.transitions_along(zs, us, 0)
    z_nom = zs + 0.3                                          # decoder points z_1..z_N, not the z_k of trans
    decs = model.decoders_along(z_nom)
    L = rng.standard_normal((model.nz, model.nz))
    cov0 = 0.01 * L @ L.T + 1e-3 * np.eye(model.nz)
    return cov0, trans, decs, zs, us


def _direct(model, cov0, trans, decs, zs, us):
    """Sigma_{k+1} = A_k Sigma_k A_k^T + Q(z_k, u_k); var_k = diag(D_k Sigma_{k+1} D_k^T + Rx_k)."""
    out = []
    S = cov0
    for k in range(len(trans)):
        S = trans[k][0] @ S @ trans[k][0].T + model.process_cov(zs[k], float(us[k]))
        D, _, Rx = decs[k]
        out.append(np.diag(D @ S @ D.T + Rx))
    return np.array(out)


@pytest.mark.parametrize("nz,nx", [(2, 2), (3, 2)])
def test_plan_variances_with_a_varying_asymmetric_decoder(nz, nx):
    model = _Varying(nz, nx)
    cov0, trans, decs, zs, us = _plan(model)
    D = decs[0][0]
    assert nz != nx or not np.allclose(D, D.T)               # asymmetric
    assert not np.allclose(decs[0][0], decs[1][0])           # and different at every step
    pv = plan_variances(model, cov0, trans, decs, zs, us)
    np.testing.assert_allclose(pv, _direct(model, cov0, trans, decs, zs, us), rtol=1e-12, atol=1e-15)
    # Monte Carlo of the same linear-Gaussian propagation (an independent route to the same numbers)
    rng = np.random.default_rng(3)
    n = 20_000
    e = rng.multivariate_normal(np.zeros(nz), cov0, n)
    for k in range(len(trans)):
        e = e @ trans[k][0].T + rng.multivariate_normal(np.zeros(nz), model.process_cov(zs[k], float(us[k])), n)
        Dk, _, Rx = decs[k]
        x = e @ Dk.T + rng.multivariate_normal(np.zeros(nx), Rx, n)
        np.testing.assert_allclose(x.var(0), pv[k], rtol=0.06)


@pytest.mark.parametrize("nz,nx", [(2, 2), (3, 2)])
def test_plan_variances_on_the_time_invariant_constant_decoder_path(nz, nx):
    model = _Constant(nz, nx)
    cov0, trans, decs, zs, us = _plan(model)
    pv = plan_variances(model, cov0, trans, decs, zs, us)
    np.testing.assert_allclose(pv, _direct(model, cov0, trans, decs, zs, us), rtol=1e-12, atol=1e-15)


def test_quantile_is_the_boole_split_normal_quantile():
    for delta in (0.05, 0.01, 0.2):
        for nx, N in ((2, 10), (3, 7)):
            joint = TighteningConfig(delta=delta)
            single = TighteningConfig(delta=delta, joint=False)
            assert joint.quantile_for(nx, N) == pytest.approx(NormalDist().inv_cdf(1 - delta / (2 * nx * N)),
                                                               rel=1e-12)
            assert single.quantile_for(nx, N) == pytest.approx(NormalDist().inv_cdf(1 - delta), rel=1e-12)
    assert TighteningConfig().quantile_for(2, 10) == pytest.approx(3.023, abs=1e-3)


def test_beta_is_quantile_times_sigma_plus_surprise_term_and_capped():
    rng = np.random.default_rng(0)
    N, nx = 10, 2
    pv = rng.uniform(1e-4, 4e-3, (N, nx))
    x_max = np.array([3.0, 1.5])
    cfg = TighteningConfig(surprise_gain=0.02, surprise_cap=10.0, delta=0.05)
    q = NormalDist().inv_cdf(1 - 0.05 / (2 * nx * N))
    np.testing.assert_allclose(tightening(cfg, x_max, pv, 0.0), q * np.sqrt(pv), rtol=1e-12)
    for s_bar, s_used in ((1.7, 1.7), (-3.0, 0.0), (25.0, 10.0)):
        beta = tightening(cfg, x_max, pv, s_bar)
        ref = np.minimum(q * np.sqrt(pv) + 0.02 * s_used * x_max[None, :], 0.9 * x_max[None, :])
        np.testing.assert_allclose(beta, ref, rtol=1e-12)
    # the cap binds exactly: beta = cap * x_max, never more
    big = tightening(cfg, x_max, np.full((N, nx), 50.0), 0.0)
    np.testing.assert_allclose(big, np.broadcast_to(0.9 * x_max, (N, nx)))
    cap = TighteningConfig(cap=0.5)
    assert np.all(tightening(cap, x_max, np.full((N, nx), 50.0), 9.0) == 0.5 * x_max)
    # fixed margin alone, and no covariance term when switched off
    fixed = TighteningConfig(use_covariance=False, surprise_gain=0.0, fixed_margin=0.1)
    np.testing.assert_allclose(tightening(fixed, x_max, pv, 5.0), np.broadcast_to(0.1 * x_max, (N, nx)))
    assert not np.any(tightening(None, x_max, pv, 5.0))


def test_per_step_variance_order_reaches_beta():
    """beta_k uses the k-th step's own variance (growing along the plan here)."""
    model = _Constant(2, 2)
    cov0, trans, decs, zs, us = _plan(model, N=10)
    pv = plan_variances(model, cov0, trans, decs, zs, us)
    beta = tightening(TighteningConfig(surprise_gain=0.0), np.array([30.0, 30.0]), pv, 0.0)
    np.testing.assert_allclose(beta / np.sqrt(pv), TighteningConfig().quantile_for(2, 10), rtol=1e-12)
