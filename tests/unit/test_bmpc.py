"""The OSQP BMPC against an independent dense solve of the same QP."""

import numpy as np
import pytest
from scipy.optimize import LinearConstraint, minimize

from cfdash.core.bmpc import BMPC, MPCConfig


def _problem(seed=0, r_amp=1.0, u_max=2.0, x_max=(3.0, 3.0)):
    rng = np.random.default_rng(seed)
    cfg = MPCConfig()
    N = cfg.horizon
    mpc = BMPC(cfg, 2, 2, np.array(x_max), u_max)
    A = np.array([[0.97, 0.08], [-0.12, 0.96]])
    B = np.array([[0.05], [0.10]])
    trans = [(A + 0.01 * k * np.eye(2), B, 0.001 * rng.standard_normal(2)) for k in range(N)]
    D = np.array([[1.0, 0.1], [0.0, 0.9]])
    decs = [(D, np.array([0.01, -0.02]), np.zeros((2, 2)))] * N
    r = np.zeros((N, 2))
    r[:, 0] = r_amp * np.sin(0.2 * np.arange(1, N + 1))
    beta = np.full((N, 2), 0.1)
    z0 = np.array([0.2, -0.1])
    return mpc, z0, trans, decs, r, beta


def _dense_objective(mpc, P, q):
    return lambda v: 0.5 * v @ P @ v + q @ v, lambda v: P @ v + q


def test_qp_matches_kkt_solution_when_no_inequality_is_active():
    mpc, z0, trans, decs, r, beta = _problem(r_amp=0.2)
    res = mpc.solve(z0, trans, decs, r, beta)
    assert res.ok
    P, q, A, l, u = mpc.dense_problem()
    neq = mpc.N * mpc.nz
    Aeq, beq = A[:neq], l[:neq]
    # inactive inequalities: slacks are 0, so solve the equality-constrained QP over (z, u) only
    nzu = mpc.is_
    Pz, qz, Ae = P[:nzu, :nzu], q[:nzu], Aeq[:, :nzu]
    assert np.max(np.abs(res.u_plan)) < mpc.u_max - 0.1
    K = np.block([[Pz, Ae.T], [Ae, np.zeros((neq, neq))]])
    sol = np.linalg.solve(K, np.concatenate([-qz, beq]))
    np.testing.assert_allclose(res.u_plan, sol[mpc.iu:mpc.iu + mpc.N], atol=2e-3)
    np.testing.assert_allclose(res.z_plan.ravel(), sol[:neq], atol=2e-3)


def test_qp_matches_dense_solver_with_active_input_and_state_bounds():
    mpc, z0, trans, decs, r, beta = _problem(r_amp=6.0, u_max=0.8, x_max=(1.0, 3.0))
    res = mpc.solve(z0, trans, decs, r, beta)
    assert res.ok
    P, q, A, l, u = mpc.dense_problem()
    f, g = _dense_objective(mpc, P, q)
    lo, hi = np.where(l < -1e20, -np.inf, l), np.where(u > 1e20, np.inf, u)
    ref = minimize(f, np.zeros(mpc.nv), jac=g, hess=lambda v: P, method="trust-constr",
                   constraints=[LinearConstraint(A, lo, hi)], options={"gtol": 1e-10, "xtol": 1e-12, "maxiter": 5000})
    assert ref.success, ref.message
    u_ref = ref.x[mpc.iu:mpc.iu + mpc.N]
    assert np.max(np.abs(u_ref)) == pytest.approx(0.8, abs=1e-6)  # the input bound is active
    np.testing.assert_allclose(res.u_plan, u_ref, atol=5e-3)
    assert f(np.concatenate([res.z_plan.ravel(), res.u_plan, np.zeros(mpc.N * 2)])) <= ref.fun + 1e-2 * abs(ref.fun) + 1e-3


def test_infeasible_looking_bounds_stay_feasible_through_slack():
    """Tightening larger than the box (lb > ub) is absorbed by the slack: OSQP still solves."""
    mpc, z0, trans, decs, r, beta = _problem()
    beta = np.full_like(beta, 5.0)
    res = mpc.solve(z0, trans, decs, r, beta)
    assert res.ok and not res.fallback
    assert abs(res.u) <= 2.0 + 1e-9


def test_solver_failure_falls_back_to_the_shifted_previous_plan():
    mpc, z0, trans, decs, r, beta = _problem()
    first = mpc.solve(z0, trans, decs, r, beta)
    assert first.ok
    mpc.prob.update_settings(max_iter=1)
    second = mpc.solve(z0 + 0.5, trans, decs, r, beta)
    assert second.fallback and not second.ok
    np.testing.assert_allclose(second.u_plan[:-1], first.u_plan[1:])
