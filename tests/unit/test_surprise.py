"""The surprise by its meaning: -log of the predictive density, centred so that its mean is 0 under the
model, and smoothed by the EWMA of SPEC section 3 (references: scipy and Monte Carlo, not frozen numbers)."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from cfdash.core.surprise import SurpriseMonitor, expected_raw_surprise, surprise_step

# non-diagonal covariances: the 2x2 closed form and the general (Cholesky) path
S2 = np.array([[0.04, 0.015], [0.015, 0.02]])
S3 = np.array([[0.05, 0.02, -0.01], [0.02, 0.03, 0.004], [-0.01, 0.004, 0.02]])


@pytest.mark.parametrize("S", [S2, S3], ids=["2x2", "3x3"])
def test_raw_surprise_is_minus_log_density(S):
    rng = np.random.default_rng(0)
    ref = multivariate_normal(np.zeros(len(S)), S)
    for _ in range(20):
        e = rng.multivariate_normal(np.zeros(len(S)), 4 * S)
        st = surprise_step(0.0, e, S, 0.1)
        assert st.raw == pytest.approx(-ref.logpdf(e), rel=1e-10, abs=1e-10)
        # centred = raw minus its expectation under the model
        assert st.centred == pytest.approx(st.raw - expected_raw_surprise(S), rel=1e-9, abs=1e-9)
        assert st.norm == max(st.centred, 0.0)


@pytest.mark.parametrize("S", [S2, S3], ids=["2x2", "3x3"])
def test_expected_values_under_the_model_by_monte_carlo(S):
    rng = np.random.default_rng(1)
    n = 20_000
    p = len(S)
    es = rng.multivariate_normal(np.zeros(p), S, n)
    stats = [surprise_step(0.0, e, S, 0.1) for e in es]
    raw = np.array([s.raw for s in stats])
    cen = np.array([s.centred for s in stats])
    se = np.sqrt(p / 2 / n)        # s_t has variance p/2 under the model
    assert abs(cen.mean()) < 5 * se
    assert abs(raw.mean() - expected_raw_surprise(S)) < 5 * se
    assert cen.var() == pytest.approx(p / 2, rel=0.05)
    # E[raw] by an independent route: the differential entropy of N(0, S)
    assert expected_raw_surprise(S) == pytest.approx(multivariate_normal(np.zeros(p), S).entropy(), rel=1e-12)


def test_a_wrong_model_is_surprising_on_average():
    """Innovations twice as wide as the model believes: E[centred] = p (4 - 1) / 2."""
    rng = np.random.default_rng(2)
    es = rng.multivariate_normal(np.zeros(2), 4 * S2, 20_000)
    cen = np.array([surprise_step(0.0, e, S2, 0.1).centred for e in es])
    assert cen.mean() == pytest.approx(3.0, abs=0.1)


def test_ewma_recursion_and_monitor_state():
    rng = np.random.default_rng(3)
    beta = 0.23
    mon = SurpriseMonitor(beta)
    s_bar = 0.0
    for _ in range(30):
        e = rng.multivariate_normal(np.zeros(2), 3 * S2)
        st = mon.observe(e, S2)
        centred = 0.5 * (e @ np.linalg.solve(S2, e) - 2)
        s_bar = (1 - beta) * s_bar + beta * centred
        assert st.centred == pytest.approx(centred, rel=1e-10, abs=1e-12)
        assert st.smoothed == pytest.approx(s_bar, rel=1e-10, abs=1e-12)
        assert mon.s_bar == st.smoothed
    # a single step from a known state, asymmetric weights
    st = surprise_step(2.0, np.zeros(2), S2, 0.25)
    assert st.centred == pytest.approx(-1.0)
    assert st.smoothed == pytest.approx(0.75 * 2.0 + 0.25 * -1.0)
    assert st.norm == 0.0


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5])
def test_monitor_rejects_smoothing_outside_unit_interval(bad):
    with pytest.raises(ValueError):
        SurpriseMonitor(bad)


@pytest.mark.parametrize("name", ["fixed", "cf"])
def test_controller_scores_y_under_its_one_step_prior_predictive(name):
    """The surprise of y[t] is -log N(y[t]; C(A mu + B u), C(A P A^T + Q)C^T + R) with the belief and
    input of t-1 and the model as it was before this step's adaptation."""
    from cfdash.core.controllers import Controller
    from cfdash.core.models.linear import LinearModel
    from cfdash.core.registry import get_controller
    from cfdash.core.scenario import BUILTIN_SCENARIOS

    A = np.array([[0.97, 0.08], [-0.12, 0.96]])
    B = np.array([[0.05], [0.10]])
    C = np.array([[1.1, 0.2], [-0.1, 0.9]])
    model = LinearModel(A, B, C, np.diag([1e-3, 2e-3]), np.array([[4e-3, 1e-3], [1e-3, 2e-3]]))
    spec = get_controller(name)
    if name == "cf":
        spec = replace(spec, hypotheses=None)      # without the bank every block adapts at every step
    ctrl = Controller(spec, model, BUILTIN_SCENARIOS["nominal"]())
    rng = np.random.default_rng(4)
    ref = np.zeros((ctrl.N, 2))
    out = ctrl.step(0, np.array([0.1, -0.05]), ref)
    s_bar = out.surprise.smoothed
    for t in range(1, 6):
        m = ctrl.model
        Am, Bm, Cm = m.A.copy(), m.B.copy(), m.C.copy()
        mu, P, u = out.belief.mean, out.belief.cov, out.u
        mean = Cm @ (Am @ mu + Bm[:, 0] * u)
        S = Cm @ (Am @ P @ Am.T + m.Q) @ Cm.T + m.R
        y = mean + rng.multivariate_normal(np.zeros(2), 30 * S)
        out = ctrl.step(t, y, ref)
        raw = -multivariate_normal(mean, S).logpdf(y)
        assert out.surprise.raw == pytest.approx(raw, rel=1e-9)
        cen = raw - expected_raw_surprise(S)
        assert out.surprise.centred == pytest.approx(cen, rel=1e-8, abs=1e-10)
        s_bar = 0.9 * s_bar + 0.1 * cen          # the default smoothing 0.1
        assert out.surprise.smoothed == pytest.approx(s_bar, rel=1e-8, abs=1e-10)
    if name == "cf":
        assert out.alpha > 0 and not np.array_equal(ctrl.model.A, A)   # it did adapt between steps
