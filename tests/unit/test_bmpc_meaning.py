"""The BMPC by its meaning: the QP it solves is the tracking problem of the module docstring (rebuilt
here independently in condensed form and solved by scipy), |u| <= u_max holds and binds, the state
constraints are soft through a non-negative, penalised slack, and the linearisation points are the
previous plan shifted by one step (each point is the previous plan's prediction for the same time)."""

import numpy as np
import pytest
from scipy.optimize import Bounds, LinearConstraint, minimize

from cfdash.core.bmpc import BMPC, MPCConfig

CFG = MPCConfig()
N = CFG.horizon


def _problem(seed=0, r_amp=1.0, x_max=(3.0, 3.0), u_max=2.0, z0=(0.2, -0.1)):
    """Time-varying dynamics and decoders (asymmetric D), varying references and tightening."""
    rng = np.random.default_rng(seed)
    A = np.array([[0.97, 0.08], [-0.12, 0.96]])
    B = np.array([[0.05], [0.10]])
    trans = [(A + 0.01 * k * np.array([[1.0, 0.3], [0.0, -0.5]]), B * (1 + 0.05 * k),
              0.002 * rng.standard_normal(2)) for k in range(N)]
    decs = [(np.array([[1.0, 0.15 + 0.01 * k], [-0.05, 0.9]]), np.array([0.01, -0.02 * k / N]), np.zeros((2, 2)))
            for k in range(N)]
    r = np.zeros((N, 2))
    r[:, 0] = r_amp * np.sin(0.3 * np.arange(1, N + 1) + 0.5)
    beta = np.column_stack([np.linspace(0.05, 0.2, N), np.linspace(0.1, 0.02, N)])
    mpc = BMPC(CFG, 2, 2, np.array(x_max), u_max)
    return mpc, np.array(z0), trans, decs, r, beta


def _precise(mpc):
    """A fresh BMPC with the same settings, solved to a tight tolerance and polished (the comparison
    with the reference is about the formulation, not OSQP's default accuracy)."""
    m = BMPC(CFG, 2, 2, mpc.x_max, mpc.u_max)
    m.prob.update_settings(eps_abs=1e-7, eps_rel=1e-7, max_iter=200_000, polishing=True)
    return m


def _condensed(z0, trans, decs):
    """x_k = M_k u + m_k for k = 1..N (physical states as an affine map of the inputs)."""
    nz = len(z0)
    Zu = np.zeros((nz, N))
    zc = np.array(z0, float)
    Ms, ms, Zus, zcs = [], [], [], []
    for k in range(N):
        A, B, c = trans[k]
        Zu = A @ Zu
        Zu[:, k] += B[:, 0]
        zc = A @ zc + c
        D, e, _ = decs[k]
        Ms.append(D @ Zu)
        ms.append(D @ zc + e)
        Zus.append(Zu.copy())
        zcs.append(zc.copy())
    return np.array(Ms), np.array(ms), np.array(Zus), np.array(zcs)


def _reference_solve(mpc, z0, trans, decs, r, beta):
    """The docstring's QP over (u, s), built from scratch in condensed form, solved by trust-constr."""
    M, m, _, _ = _condensed(z0, trans, decs)
    nx = 2
    ns = N * nx
    Mf, mf = M.reshape(ns, N), m.ravel()
    Qb = np.kron(np.eye(N), np.diag(CFG.Q))
    H = np.zeros((N + ns, N + ns))
    g = np.zeros(N + ns)
    H[:N, :N] = 2 * (Mf.T @ Qb @ Mf + CFG.R * np.eye(N))
    g[:N] = 2 * Mf.T @ Qb @ (mf - r.ravel())
    H[N:, N:] = 2 * CFG.slack_l2 * np.eye(ns)
    g[N:] = CFG.slack_l1
    lim = (mpc.x_max[None, :] - beta).ravel()
    # x - s <= lim and x + s >= -lim, i.e. lim - mf >= Mf u - s and Mf u + s >= -lim - mf
    I = np.eye(ns)
    G = np.vstack([np.hstack([-Mf, I]), np.hstack([Mf, I])])
    lo = np.concatenate([mf - lim, -lim - mf])
    bounds = Bounds(np.concatenate([np.full(N, -mpc.u_max), np.zeros(ns)]),
                    np.concatenate([np.full(N, mpc.u_max), np.full(ns, np.inf)]))
    v0 = np.concatenate([np.zeros(N), np.maximum(np.abs(mf) - lim, 0.0) + 1.0])
    res = minimize(lambda v: 0.5 * v @ H @ v + g @ v, v0, jac=lambda v: H @ v + g, hess=lambda v: H,
                   method="trust-constr", bounds=bounds, constraints=[LinearConstraint(G, lo, np.inf)],
                   options={"gtol": 1e-12, "xtol": 1e-14, "maxiter": 20_000})
    assert res.success, res.message
    u, s = res.x[:N], res.x[N:].reshape(N, nx)
    return u, s, (Mf @ u + mf).reshape(N, nx)


def _check_plan_is_a_trajectory(mpc, z0, trans, res):
    """The returned z plan is the model's trajectory under the returned (hard-bounded) inputs."""
    z = z0
    for k in range(N):
        A, B, c = trans[k]
        z = A @ z + B[:, 0] * res.u_plan[k] + c
        np.testing.assert_allclose(res.z_plan[k], z, atol=2e-3)


def test_input_bound_holds_and_binds_when_the_reference_asks_for_more():
    mpc, z0, trans, decs, r, beta = _problem(r_amp=8.0, x_max=(20.0, 20.0), u_max=0.7)
    # unconstrained in u, the optimum would exceed the bound
    u_free, _, _ = _reference_solve(BMPC(CFG, 2, 2, mpc.x_max, 1e3), z0, trans, decs, r, beta)
    assert np.max(np.abs(u_free)) > 1.5
    res = mpc.solve(z0, trans, decs, r, beta)
    assert res.ok and not res.fallback
    assert np.all(np.abs(res.u_plan) <= 0.7 + 1e-9)
    assert np.max(np.abs(res.u_plan)) == pytest.approx(0.7, abs=1e-4)     # the bound is active
    _check_plan_is_a_trajectory(mpc, z0, trans, res)
    u_ref, _, _ = _reference_solve(mpc, z0, trans, decs, r, beta)
    np.testing.assert_allclose(_precise(mpc).solve(z0, trans, decs, r, beta).u_plan, u_ref, atol=2e-5)
    # and the hard bound is what OSQP was sent
    _, _, _, lo, hi = mpc.dense_problem()
    r_u, r_hi = mpc.rows[0], mpc.rows[1]
    np.testing.assert_array_equal(lo[r_u:r_hi], -0.7)
    np.testing.assert_array_equal(hi[r_u:r_hi], 0.7)


@pytest.mark.parametrize("seed", [0, 1])
def test_plan_matches_the_independent_condensed_solve_with_an_active_state_bound(seed):
    mpc, z0, trans, decs, r, beta = _problem(seed=seed, r_amp=2.5, x_max=(0.9, 3.0), u_max=3.0)
    res = _precise(mpc).solve(z0, trans, decs, r, beta)
    assert res.ok
    u_ref, s_ref, x_ref = _reference_solve(mpc, z0, trans, decs, r, beta)
    assert np.max(np.abs(x_ref[:, 0])) == pytest.approx(0.9 - beta[np.argmax(np.abs(x_ref[:, 0])), 0], abs=1e-3)
    assert np.max(s_ref) < 1e-6                            # feasible: the slack stays at zero
    np.testing.assert_allclose(res.u_plan, u_ref, atol=2e-5)
    x_plan = np.array([D @ z + e for (D, e, _), z in zip(decs, res.z_plan)])
    assert np.all(np.abs(x_plan) <= mpc.x_max - beta + 1e-6)   # the tightened box is respected
    _check_plan_is_a_trajectory(mpc, z0, trans, res)


def test_soft_state_constraint_uses_the_slack_when_the_box_cannot_be_met():
    """Starting far outside the tightened box: the QP stays feasible, the slack is exactly the excess."""
    mpc, z0, trans, decs, r, beta = _problem(r_amp=0.0, x_max=(0.5, 0.5), u_max=0.2, z0=(1.5, -1.2))
    res = mpc.solve(z0, trans, decs, r, beta)
    assert res.ok and not res.fallback
    u_ref, s_ref, x_ref = _reference_solve(mpc, z0, trans, decs, r, beta)
    assert np.max(s_ref) > 0.3
    np.testing.assert_allclose(s_ref, np.maximum(np.abs(x_ref) - (mpc.x_max - beta), 0.0), atol=1e-5)
    np.testing.assert_allclose(res.u_plan, u_ref, atol=5e-3)
    tight = _precise(mpc).solve(z0, trans, decs, r, beta)
    np.testing.assert_allclose(tight.u_plan, u_ref, atol=2e-5)
    # the plan pushes back into the box as hard as the input bound allows
    np.testing.assert_allclose(np.abs(tight.u_plan), 0.2, atol=1e-6)


def test_dense_problem_is_the_documented_objective_and_dynamics():
    mpc, z0, trans, decs, r, beta = _problem(r_amp=1.0)
    mpc.solve(z0, trans, decs, r, beta)
    P, q, A, lo, hi = mpc.dense_problem()
    M, m, Zu, zc = _condensed(z0, trans, decs)
    Qx = np.diag(CFG.Q)
    rng = np.random.default_rng(5)
    vals = []
    for _ in range(4):
        u = rng.uniform(-1, 1, N)
        s = rng.uniform(0, 0.3, (N, 2))
        z = np.einsum("kij,j->ki", Zu, u) + zc
        v = np.concatenate([z.ravel(), u, s.ravel()])
        neq = N * 2
        np.testing.assert_allclose(A[:neq] @ v, lo[:neq], atol=1e-12)      # the dynamics rows
        np.testing.assert_allclose(lo[:neq], hi[:neq])
        x = np.einsum("kij,kj->ki", np.array([d[0] for d in decs]), z) + np.array([d[1] for d in decs])
        d = x - r
        cost = (np.einsum("ki,ij,kj->", d, Qx, d) + CFG.R * u @ u + CFG.slack_l1 * s.sum()
                + CFG.slack_l2 * (s * s).sum())
        vals.append(cost - (0.5 * v @ P @ v + q @ v))
        # the soft bound rows: x - s <= x_max - beta and x + s >= -x_max + beta, s >= 0
        r_u, r_hi, r_lo, r_s, _ = mpc.rows
        # (the decoder offset e moves into the bounds)
        es = np.array([dd[1] for dd in decs])
        np.testing.assert_allclose(A[r_hi:r_lo] @ v, (x - es - s).ravel(), atol=1e-12)
        np.testing.assert_allclose(hi[r_hi:r_lo], (mpc.x_max - beta - es).ravel(), atol=1e-12)
        np.testing.assert_allclose(A[r_lo:r_s] @ v, (x - es + s).ravel(), atol=1e-12)
        np.testing.assert_allclose(lo[r_lo:r_s], (-mpc.x_max + beta - es).ravel(), atol=1e-12)
        np.testing.assert_allclose(A[r_s:] @ v, s.ravel(), atol=1e-12)
        assert np.all(lo[r_s:] == 0.0)
    np.testing.assert_allclose(vals, vals[0], rtol=0, atol=1e-9)   # equal up to the constant r^T Q r


def test_time_invariant_and_constant_decoder_shortcuts_solve_the_same_problem():
    mpc, z0, trans, decs, r, beta = _problem()
    same_t, same_d = [trans[3]] * N, [decs[3]] * N
    a = mpc.solve(z0, same_t, same_d, r, beta)
    b = BMPC(CFG, 2, 2, mpc.x_max, mpc.u_max).solve(z0, same_t, same_d, r, beta, time_invariant=True,
                                                    constant_decoder=True)
    np.testing.assert_allclose(a.u_plan, b.u_plan, atol=1e-6)


def test_linearisation_points_are_the_previous_plan_shifted_by_one():
    mpc, z0, trans, decs, r, beta = _problem()
    zs, us = mpc.linearisation_points(z0)
    np.testing.assert_array_equal(zs, np.tile(z0, (N, 1)))     # no plan yet: hold the belief
    np.testing.assert_array_equal(us, np.zeros(N))
    prev = mpc.solve(z0, trans, decs, r, beta)
    assert np.ptp(prev.u_plan) > 0.05 and np.ptp(prev.z_plan[:, 0]) > 0.01   # a plan that varies
    z_now = prev.z_plan[0] + np.array([0.01, -0.02])           # the belief one step later
    zs, us = mpc.linearisation_points(z_now)
    # plan made at t-1: z_plan[j] predicts z at t+j, u_plan[j] is u at t-1+j.  At t, point k is time t+k.
    np.testing.assert_array_equal(zs[0], z_now)
    for k in range(1, N):
        np.testing.assert_array_equal(zs[k], prev.z_plan[k])
    for k in range(N - 1):
        assert us[k] == prev.u_plan[k + 1]
    assert us[N - 1] == prev.u_plan[N - 1]                     # the last input is held
