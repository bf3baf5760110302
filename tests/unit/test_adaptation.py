"""The adaptation step by its meaning (SPEC section 3): the rate limit is a 2-norm ball, CFI is the
step's 2-norm over epsilon, the eta schedule and the policies are the formulas of the module docstring,
only the active blocks move, and the step is the Gauss-Newton / Fisher-scoring step computed here by
hand (finite-difference Jacobians, no call into the model's own gradient code)."""

from dataclasses import replace

import numpy as np
import pytest

from cfdash.core.adaptation import (
    AdaptConfig,
    AdaptPrior,
    AdaptState,
    adapt_step,
    carry_sensitivity,
    rate_limit,
    step_size,
)
from cfdash.core.models.base import Belief, predict, update
from cfdash.core.models.linear import LinearModel

PRIOR = {"A": 2.0, "B": 50.0, "C": 0.5}
LAM = np.array([2.0] * 4 + [50.0] * 2 + [0.5] * 4)   # theta = (vec A, vec B, vec C), row-major


def _model():
    A = np.array([[0.97, 0.08], [-0.12, 0.96]])
    B = np.array([[0.05], [0.10]])
    C = np.array([[1.1, 0.2], [-0.1, 0.9]])
    return LinearModel(A, B, C, np.diag([1e-3, 2e-3]), np.array([[4e-3, 1e-3], [1e-3, 2e-3]]))


def _setup(**kw):
    """A model whose theta differs from the prior's theta0, a belief, an input and an observation."""
    cfg = AdaptConfig(prior=PRIOR, **kw)
    m = _model()
    prior = AdaptPrior.from_model(m, cfg)
    th = m.get_params() + 0.02 * np.array([1, -2, 0.5, 1, 3, -1, 0.7, -0.4, 0.2, 1.1])
    m.set_params(th)
    b = Belief(np.array([0.4, -0.3]), np.array([[0.02, 0.004], [0.004, 0.01]]))
    u = 0.6
    y = m.C @ (m.A @ b.mean + m.B[:, 0] * u) + np.array([0.08, -0.05])
    return cfg, prior, m, b, u, y


def _mean_obs(m, mu, u):
    return m.C @ (m.A @ mu + m.B[:, 0] * u)


def _fd_jac(m, f, h=1e-6):
    th = m.get_params()
    cols = []
    for i in range(len(th)):
        tp, tm = th.copy(), th.copy()
        tp[i] += h
        tm[i] -= h
        m.set_params(tp)
        hi = f()
        m.set_params(tm)
        lo = f()
        cols.append((hi - lo) / (2 * h))
    m.set_params(th)
    return np.array(cols).T


def _pred_cov(m, b):
    return m.C @ (m.A @ b.cov @ m.A.T + m.Q) @ m.C.T + m.R


# ---------------------------------------------------------------- rate limit and CFI

def test_rate_limit_is_the_two_norm_ball_where_the_inf_norm_disagrees():
    step = np.array([0.02, 0.02, 0.02])      # inf-norm 0.02 < 0.03 < 2-norm 0.0346
    out, n, limited = rate_limit(step, 0.03)
    assert limited
    assert np.linalg.norm(out) == pytest.approx(0.03, rel=1e-12)
    assert n == pytest.approx(0.03, rel=1e-12)
    np.testing.assert_allclose(out / np.linalg.norm(out), step / np.linalg.norm(step))   # direction kept
    small = np.array([0.01, -0.01, 0.01])    # inside the ball: untouched
    out, n, limited = rate_limit(small, 0.03)
    assert not limited and n == pytest.approx(np.linalg.norm(small)) and np.array_equal(out, small)


def test_adapt_step_limits_the_two_norm_and_cfi_is_one_when_limited():
    cfg, prior, m, b, u, y = _setup(rate_limit=False, epsilon=0.05)
    free = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 0, 0, 0.0)
    step = free.theta - m.get_params()
    n2, ninf = np.linalg.norm(step), np.linalg.norm(step, np.inf)
    assert ninf < 0.8 * n2                   # the norms disagree enough to tell them apart
    eps = 0.5 * (ninf + n2)                  # inf-norm under epsilon, 2-norm over
    lim = adapt_step(replace(cfg, rate_limit=True, epsilon=eps), prior, AdaptState(), m, b, u, y, 0, 0, 0.0)
    ls = lim.theta - m.get_params()
    assert lim.report.limited
    assert np.linalg.norm(ls) == pytest.approx(eps, rel=1e-9)
    assert lim.report.cfi == pytest.approx(1.0, rel=1e-9)
    assert lim.report.drift == pytest.approx(eps, rel=1e-9)
    np.testing.assert_allclose(ls, step * (eps / n2), rtol=1e-9)
    # without the limit CFI is the unlimited 2-norm over epsilon (> 1 here)
    assert free.report.cfi == pytest.approx(n2 / 0.05, rel=1e-9)
    assert free.report.drift == pytest.approx(n2, rel=1e-9)
    assert not free.report.limited


def test_cfi_is_the_step_two_norm_over_this_configs_epsilon():
    for eps in (0.011, 0.07, 5.0):
        cfg, prior, m, b, u, y = _setup(epsilon=eps)
        res = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 3, 0, 0.0)
        n = np.linalg.norm(res.theta - m.get_params())
        assert n <= eps * (1 + 1e-12)
        assert res.report.cfi == pytest.approx(n / eps, rel=1e-9)
        assert res.report.cfi <= 1.0 + 1e-12


# ---------------------------------------------------------------- eta schedule and policies

def test_eta_schedule_values():
    cfg = AdaptConfig(eta_max=0.12, eta_min=0.02, decay_steps=25.0)
    te = 40
    eta = lambda t: step_size(cfg, t, te, 0.0)[0]
    assert eta(te) == pytest.approx(0.12)
    for dt in (1, 7, 25, 50, 300):
        assert eta(te + dt) == pytest.approx(0.02 + 0.10 / (1 + dt / 25.0), rel=1e-12)
    assert eta(te + 25) == pytest.approx(0.07)           # half-way after one decay time
    assert eta(te + 10**7) == pytest.approx(0.02, abs=1e-6)
    seq = [eta(t) for t in range(0, te + 500)]
    assert max(seq) <= 0.12 + 1e-15 and min(seq) >= 0.02
    assert all(a >= b for a, b in zip(seq, seq[1:]))     # never rises without a new event
    assert eta(te - 5) == pytest.approx(0.12)            # before the event: no negative age
    # a new event resets the schedule
    assert step_size(cfg, te + 200, te + 200, 0.0)[0] == pytest.approx(0.12)
    assert step_size(cfg, te + 201, te + 200, 0.0)[0] == pytest.approx(eta(te + 1))


def test_policies():
    base = AdaptConfig(eta_max=0.12, eta_min=0.02, decay_steps=25.0)
    for dt, s in [(0, 0.0), (10, 3.0), (80, 0.5)]:
        eta_ref = 0.02 + 0.10 / (1 + dt / 25.0)
        assert step_size(base, 5 + dt, 5, s) == pytest.approx((eta_ref, eta_ref))          # boost
        th = replace(base, policy="theorem1")
        assert step_size(th, 5 + dt, 5, s) == pytest.approx((eta_ref, eta_ref / (1 + s)))  # Theorem 1
        const = replace(base, policy="constant")
        assert step_size(const, 5 + dt, 5, s) == pytest.approx((0.12, 0.12))               # no schedule


def test_theorem1_alpha_reaches_the_step():
    cfg, prior, m, b, u, y = _setup(rate_limit=False, policy="theorem1")
    r0 = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 10, 0, 0.0)
    r3 = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 10, 0, 3.0)
    assert r3.report.alpha == pytest.approx(r0.report.alpha / 4)
    th = m.get_params()
    np.testing.assert_allclose(r3.theta - th, (r0.theta - th) / 4, rtol=1e-9)


@pytest.mark.parametrize("kw", [dict(eta_min=0.2, eta_max=0.2), dict(eta_min=0.1, eta_max=0.05),
                                dict(policy="bogus"), dict(epsilon=0.0), dict(decay_steps=0.0),
                                dict(surprise_smoothing=0.0), dict(info_smoothing=1.5)])
def test_config_rejects_out_of_range(kw):
    with pytest.raises(ValueError):
        AdaptConfig(**kw)


# ---------------------------------------------------------------- the step itself

def test_step_is_the_hand_computed_gauss_newton_step():
    cfg, prior, m, b, u, y = _setup(rate_limit=False, recursive=False)
    th = m.get_params()
    J = _fd_jac(m, lambda: _mean_obs(m, b.mean, u))
    S = _pred_cov(m, b)
    e = y - _mean_obs(m, b.mean, u)
    Si = np.linalg.inv(S)
    F = J.T @ Si @ J
    g = J.T @ Si @ e - LAM * (th - prior.theta0)
    delta = np.linalg.solve(F + np.diag(LAM) + 1e-9 * np.eye(10), g)
    res = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 7, 7, 0.0)
    assert res.report.alpha == pytest.approx(cfg.eta_max)
    np.testing.assert_allclose(res.theta, th + cfg.eta_max * delta, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(res.state.F, F, rtol=1e-6, atol=1e-8)
    assert res.report.delta_norm == pytest.approx(np.linalg.norm(delta), rel=1e-6)
    np.testing.assert_array_equal(m.get_params(), th)       # pure: the model is not changed
    # a second step smooths the information: F' = (1 - a) F + a J'S^-1 J
    res2 = adapt_step(cfg, prior, res.state, m, b, u, y, 8, 7, 0.0)
    a = cfg.info_smoothing
    F2 = (1 - a) * F + a * F
    np.testing.assert_allclose(res2.state.F, F2, rtol=1e-6, atol=1e-8)
    prev = AdaptState(F=np.diag(np.arange(1.0, 11.0)))
    res3 = adapt_step(cfg, prior, prev, m, b, u, y, 8, 7, 0.0)
    F3 = (1 - a) * prev.F + a * F
    np.testing.assert_allclose(res3.state.F, F3, rtol=1e-6, atol=1e-8)
    d3 = np.linalg.solve(F3 + np.diag(LAM) + 1e-9 * np.eye(10), g)
    np.testing.assert_allclose(res3.theta - th, res3.report.alpha * d3, rtol=1e-6, atol=1e-10)


def test_full_gradient_path_without_scoring():
    cfg, prior, m, b, u, y = _setup(rate_limit=False, recursive=False, scoring=False)
    th = m.get_params()
    S = _pred_cov(m, b)

    def logp():
        e = y - _mean_obs(m, b.mean, u)
        Sc = _pred_cov(m, b)
        return -0.5 * (e @ np.linalg.solve(Sc, e) + np.linalg.slogdet(Sc)[1] + 2 * np.log(2 * np.pi))

    grad = _fd_jac(m, lambda: np.array([logp()]))[0]
    J = _fd_jac(m, lambda: _mean_obs(m, b.mean, u))
    F = J.T @ np.linalg.solve(S, J)
    delta = np.linalg.solve(F + np.diag(LAM) + 1e-9 * np.eye(10), grad - LAM * (th - prior.theta0))
    res = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 0, 0, 0.0)
    np.testing.assert_allclose(res.theta - th, cfg.eta_max * delta, rtol=1e-5, atol=1e-9)


def test_prior_pulls_towards_theta0():
    """With a zero innovation the only force is the prior: every coordinate moves towards theta0."""
    cfg, prior, m, b, u, _ = _setup(rate_limit=False, recursive=False)
    th = m.get_params()
    y = _mean_obs(m, b.mean, u)
    res = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 0, 0, 0.0)
    step = res.theta - th
    gap = prior.theta0 - th
    assert step @ gap > 0
    assert np.linalg.norm(res.theta - prior.theta0) < np.linalg.norm(gap)
    # the B block (prior precision 50, tiny information) goes almost exactly alpha of the way
    np.testing.assert_allclose(step[4:6], cfg.eta_max * gap[4:6], rtol=0.05)


def test_recursive_jacobian_matches_finite_differences_through_the_filter():
    """J_t = d/dtheta of the predicted observation C(A mu_t + B u_t), where mu_t itself came out of the
    filter's last update, with its Kalman gain held fixed (recursive prediction error)."""
    cfg, prior, m, b0, u0, y1 = _setup(rate_limit=False, recursive=True)
    th = m.get_params()
    # step 1 at t = 0 (psi = 0), then the filter update, then step 2 at t = 1
    r1 = adapt_step(cfg, prior, AdaptState(), m, b0, u0, y1, 0, 0, 0.0)
    pred = predict(m, b0, u0, 0)
    st1 = carry_sensitivity(r1.state, r1.sens, pred)
    b1 = update(m, pred, y1)
    u1 = -0.4
    y2 = _mean_obs(m, b1.mean, u1) + np.array([-0.06, 0.09])
    r2 = adapt_step(cfg, prior, st1, m, b1, u1, y2, 1, 0, 0.0)
    # reference: mu_1(theta) = zp + K (y1 - C zp) with zp = A mu_0 + B u0 and K fixed at theta
    K = pred.z_cov @ pred.C.T @ np.linalg.inv(pred.o_cov)

    def mu1():
        zp = m.A @ b0.mean + m.B[:, 0] * u0
        return zp + K @ (y1 - m.C @ zp)

    np.testing.assert_allclose(mu1(), b1.mean, rtol=1e-10)
    np.testing.assert_allclose(st1.psi, _fd_jac(m, mu1), rtol=1e-5, atol=1e-8)
    J = _fd_jac(m, lambda: _mean_obs(m, mu1(), u1))
    J_fixed = _fd_jac(m, lambda: _mean_obs(m, b1.mean, u1))
    assert np.max(np.abs(J - J_fixed)) > 1e-2       # the recursion matters here
    S = _pred_cov(m, b1)
    Si = np.linalg.inv(S)
    a = cfg.info_smoothing
    F = (1 - a) * r1.state.F + a * J.T @ Si @ J
    np.testing.assert_allclose(r2.state.F, F, rtol=1e-5, atol=1e-7)
    e2 = y2 - _mean_obs(m, b1.mean, u1)
    delta = np.linalg.solve(F + np.diag(LAM) + 1e-9 * np.eye(10), J.T @ Si @ e2 - LAM * (th - prior.theta0))
    np.testing.assert_allclose(r2.theta - th, r2.report.alpha * delta, rtol=1e-5, atol=1e-9)


# ---------------------------------------------------------------- the active-block mask

def test_only_active_blocks_move_without_anchor():
    cfg, prior, m, b, u, y = _setup(rate_limit=False, recursive=False)
    th = m.get_params()
    res = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 0, 0, 0.0, active=("A",))
    np.testing.assert_array_equal(res.theta[4:], th[4:])
    # the A block takes the Gauss-Newton step of its own sub-block
    J = _fd_jac(m, lambda: _mean_obs(m, b.mean, u))[:, :4]
    Si = np.linalg.inv(_pred_cov(m, b))
    g = J.T @ Si @ (y - _mean_obs(m, b.mean, u)) - LAM[:4] * (th[:4] - prior.theta0[:4])
    d = np.linalg.solve(J.T @ Si @ J + np.diag(LAM[:4]), g)
    np.testing.assert_allclose(res.theta[:4] - th[:4], cfg.eta_max * d, rtol=1e-6, atol=1e-10)
    none = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 0, 0, 0.0, active=())
    np.testing.assert_array_equal(none.theta, th)


def test_inactive_blocks_return_towards_the_anchor():
    cfg, prior, m, b, u, y = _setup(rate_limit=False, recursive=False)
    th = m.get_params()
    anchor = th + 0.05 * np.linspace(-1, 1, 10)
    res = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 0, 0, 0.0, active=("C",), anchor=anchor)
    alpha = res.report.alpha
    np.testing.assert_allclose(res.theta[:6], th[:6] + alpha * (anchor[:6] - th[:6]), rtol=1e-12)
    free = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 0, 0, 0.0, active=("C",))
    np.testing.assert_allclose(res.theta[6:], free.theta[6:], rtol=1e-12)   # the active block is unaffected
    # within the rate limit, the whole step (anchor return included) stays in the 2-norm ball
    lim = adapt_step(replace(cfg, rate_limit=True, epsilon=1e-3), prior, AdaptState(), m, b, u, y, 0, 0, 0.0,
                     active=("C",), anchor=anchor)
    assert np.linalg.norm(lim.theta - th) == pytest.approx(1e-3, rel=1e-9)
    assert np.linalg.norm(lim.theta[:6] - anchor[:6]) < np.linalg.norm(th[:6] - anchor[:6])


@pytest.mark.parametrize("rate_limit_on", [True, False])
def test_revert_returns_to_theta0_in_a_straight_line_at_the_rate_limit(rate_limit_on):
    """The do-no-harm return: alpha = 1 along theta0 - theta, each step of length epsilon, and the last
    one lands on theta0 exactly (the schedule's geometric approach never would); at once without the
    rate limit. Whatever the bank's blocks or the gradient say."""
    cfg, prior, m, b, u, y = _setup(epsilon=0.01, rate_limit=rate_limit_on)
    d0 = m.get_params() - prior.theta0
    dist = float(np.linalg.norm(d0))
    steps = int(np.ceil(dist / 0.01)) if rate_limit_on else 1
    for _ in range(steps):
        before = m.get_params()
        res = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 5, 0, 1.0, ("A",), None, revert=True)
        step = res.theta - before
        remaining = float(np.linalg.norm(before - prior.theta0))
        assert res.report.alpha == 1.0
        # along the straight line back, of length min(epsilon, what is left)
        np.testing.assert_allclose(step / np.linalg.norm(step), -d0 / dist, atol=1e-12)
        assert res.report.drift == pytest.approx(min(0.01, remaining) if rate_limit_on else remaining, rel=1e-12)
        m.set_params(res.theta)
    np.testing.assert_allclose(m.get_params(), prior.theta0, atol=1e-15)


def test_a_basis_restricts_the_step_to_its_span_and_is_gauss_newton_there():
    """basis T (active indices x k): delta_active = T (T' (F + Lambda) T)^-1 T' g, the Gauss-Newton step
    in the coordinates of T; nothing moves outside its span (here: B free, C along one direction)."""
    cfg, prior, m, b, u, y = _setup(rate_limit=False, recursive=False)
    free = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 0, 0, 0.0, active=("B", "C"))
    ia = prior.indices(("B", "C"))                       # 4, 5 (B) and 6..9 (C)
    v = np.zeros(len(ia))
    v[2:4] = m.get_params()[6:8]                         # scale C's first row
    T = np.column_stack([np.eye(len(ia))[:, 0], np.eye(len(ia))[:, 1], v])
    res = adapt_step(cfg, prior, AdaptState(), m, b, u, y, 0, 0, 0.0, active=("B", "C"), basis=T)
    step = (res.theta - m.get_params())[ia] / res.report.alpha
    coef = np.linalg.lstsq(T, step, rcond=None)[0]
    np.testing.assert_allclose(T @ coef, step, atol=1e-12)          # in the span
    assert np.all(res.theta[[8, 9]] == m.get_params()[[8, 9]])      # C's second row holds
    # the reduced normal equations, by hand from the model's Jacobian: T' (F + L) T coef = T' g
    gi = m.pred_loglik_grad(b, u, y, 0, full=False)
    Sinv = np.linalg.inv(gi.o_cov)
    F = gi.jac.T @ Sinv @ gi.jac
    g = gi.jac.T @ Sinv @ gi.innov - LAM * (m.get_params() - prior.theta0)
    Fa, ga = F[np.ix_(ia, ia)] + np.diag(LAM[ia]), g[ia]
    np.testing.assert_allclose(T.T @ Fa @ T @ coef, T.T @ ga, rtol=1e-9, atol=1e-12)
    assert not np.allclose(step, (free.theta - m.get_params())[ia] / free.report.alpha)
