"""The structural bank on synthetic output-space data with a known answer, and its decision rule
(margin over the current winner, separation from the rivals) on scores set by hand."""

import numpy as np
import pytest

from cfdash.core.bank import HypothesisBank, HypothesisConfig
from cfdash.core.models.linear import LinearModel
from cfdash.core.scenario import A1, A2, B0, DC_OBS

A0 = np.array(A1)
B = np.array(B0)
C0 = np.array([[1.1, 0.2], [-0.1, 0.9]])


def _model():
    return LinearModel(A0, B, C0, 1e-4 * np.eye(2), 1e-4 * np.eye(2))


def _data(F, G, n, seed, sigma=0.01):
    """y[t+1] = F y[t] + G u[t] + noise, with a rich multi-level input."""
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-1.5, 1.5, n // 4 + 1), 4)[:n]
    y = np.zeros((n + 1, 2))
    y[0] = [0.3, -0.2]
    for t in range(n):
        y[t + 1] = F @ y[t] + G * u[t] + sigma * rng.standard_normal(2)
    return y, u


def _run(F, G, seed, n=150):
    bank = HypothesisBank(HypothesisConfig())
    y, u = _data(F, G, n, seed)
    bank.start(_model(), y[0], 0)
    posts = []
    for t in range(1, n + 1):
        bank.observe(y[t], u[t - 1], t, 0)
        post = bank.posterior()
        assert sum(post.values()) == pytest.approx(1.0, abs=1e-12)
        assert all(0.0 <= p <= 1.0 for p in post.values())
        posts.append(post)
    return bank, posts


@pytest.mark.parametrize("seed", [0, 1])
def test_no_change_keeps_none(seed):
    F0 = C0 @ A0 @ np.linalg.inv(C0)
    bank, _ = _run(F0, C0 @ B[:, 0], seed)
    assert bank.winner == "none"
    assert bank.active() == ()
    assert max(bank.scores(), key=bank.scores().get) == "none"   # BIC prefers no extra parameters


@pytest.mark.parametrize("seed", [0, 1])
def test_dynamics_change_is_explained_by_A(seed):
    bank, posts = _run(C0 @ np.array(A2) @ np.linalg.inv(C0), C0 @ B[:, 0], seed)
    assert bank.winner == "A"
    assert bank.active() == ("A",)
    assert posts[-1]["A"] > 0.99


@pytest.mark.parametrize("seed", [0, 1])
def test_sensor_change_is_explained_by_C(seed):
    # one channel loses gain: F = C A C^-1 moves (0.08), which no input-gain change reproduces. (The
    # paper's obs-drift change C0 + dC nearly commutes with A1: F moves by 0.008 only, and B explains
    # it almost as well; see test_obs_drift_change_is_nearly_an_input_gain_change.)
    C1 = np.diag([0.6, 1.0]) @ C0
    bank, posts = _run(C1 @ A0 @ np.linalg.inv(C1), C1 @ B[:, 0], seed)
    assert bank.winner == "C"
    assert bank.active() == ("C",)
    # B (a free input gain) explains the input-gain part of a sensor change too: C leads, B trails
    assert posts[-1]["C"] > 0.8 and max(posts[-1], key=posts[-1].get) == "C"
    np.testing.assert_allclose(bank._c_est, C1, atol=0.05)   # and the fit finds the new sensor


def test_obs_drift_change_is_nearly_an_input_gain_change():
    """The equivalence the bank cannot resolve from data: C1 = I + dC moves F = C A1 C^-1 ten times less
    than it moves G = C B0, so a free input gain (B, 2 numbers) fits about as well as C (4 numbers)."""
    C1 = np.eye(2) + np.array(DC_OBS)
    F1 = C1 @ A0 @ np.linalg.inv(C1)
    assert np.abs(F1 - A0).max() < 0.01 < np.abs(C1 @ B[:, 0] - B[:, 0]).max()


def _scripted(script, min_steps=30):
    """Feed a bank whose fit returns scores set by hand; script: [(n_samples, scores)]."""
    cfg = HypothesisConfig(min_steps=min_steps)
    bank = HypothesisBank(cfg)
    bank.start(_model(), np.zeros(2), 0)
    scores = {}

    def parts(st):      # a refit with no parts: its scores land at once
        return dict(scores)
        yield

    bank._fit_parts = parts
    t = 0
    out = []
    for n, sc in script:
        scores.clear()
        scores.update(sc)
        while len(bank._buf) < n or bank._k % cfg.every:
            t += 1
            bank.observe(np.zeros(2), 0.0, t, 0)
        out.append(bank.winner)
    return bank, out


def test_margin_over_the_current_winner():
    m = HypothesisConfig().margin
    _, w = _scripted([(40, {"none": 0.0, "A": m - 0.1, "C": -50.0})])
    assert w == ["none"]                         # better, but by less than the margin
    _, w = _scripted([(40, {"none": 0.0, "A": m + 0.1, "C": -50.0})])
    assert w == ["A"]
    # back to "none" needs the margin too
    _, w = _scripted([(40, {"none": 0.0, "A": m + 0.1, "C": -50.0}),
                      (45, {"none": m - 0.1, "A": 0.0, "C": -50.0}),
                      (50, {"none": m + 0.1, "A": 0.0, "C": -50.0})])
    assert w == ["A", "A", "none"]


def test_early_decisions_need_four_margins():
    m = HypothesisConfig().margin
    _, w = _scripted([(15, {"none": 0.0, "A": 4 * m - 0.1, "C": -50.0})])
    assert w == ["none"]
    _, w = _scripted([(15, {"none": 0.0, "A": 4 * m + 0.1, "C": -50.0})])
    assert w == ["A"]


def test_separation_from_rivals():
    s = HypothesisConfig().separation
    _, w = _scripted([(40, {"none": 0.0, "A": 10.0, "C": 10.0 - s + 0.1})])
    assert w == ["none"]                         # ambiguous between A and C: keep the winner
    _, w = _scripted([(40, {"none": 0.0, "A": 10.0, "C": 10.0 - s - 0.1})])
    assert w == ["A"]


def test_posterior_is_the_normalised_bic_weight_and_the_bank_closes():
    bank, _ = _scripted([(40, {"none": 0.0, "A": 1.0, "C": -1.0})])
    post = bank.posterior()
    w = np.exp([0.0, 1.0, -1.0])
    np.testing.assert_allclose([post["none"], post["A"], post["C"]], w / w.sum(), rtol=1e-12)
    assert bank.target() is not None            # open: the inactive blocks return to the anchor
    t_end = bank.cfg.window + 1
    bank.observe(np.zeros(2), 0.0, t_end, 0)
    assert not bank.open
    assert bank.posterior() == {bank.winner: 1.0}
    assert bank.target() is None


def _held_bank(seed):
    """A bank that decided A on a dynamics change and has predicted without surprise since (it holds)."""
    F2 = C0 @ np.array(A2) @ np.linalg.inv(C0)
    G0 = C0 @ B[:, 0]
    y, u = _data(F2, G0, 400, seed)
    bank = HypothesisBank(HypothesisConfig())
    bank.start(_model(), y[0], 0)
    for t in range(1, 151):
        bank.observe(y[t], u[t - 1], t, 0, surprised=t < 100)
    assert bank.winner == "A" and bank.holding
    return bank, y, u


def test_a_trial_restart_that_switches_nothing_brings_the_old_window_back():
    """A new event while a decision holds restarts the window on trial: the old window is shelved and kept
    up to date, and comes back `shelf_steps` steps later if the new window has not switched the winner."""
    bank, y, u = _held_bank(0)
    anchor, n_old = bank.anchor, len(bank._buf)
    adapted = LinearModel(np.array(A2), B, C0, 1e-4 * np.eye(2), 1e-4 * np.eye(2))
    bank.start(adapted, y[150], 150, trial=True)
    assert bank.anchor is not anchor and len(bank._buf) == 0      # a fresh window against the model now
    k = bank.cfg.shelf_steps
    for t in range(151, 151 + k):
        bank.observe(y[t], u[t - 1], t, 150)
        if t == 150 + k - 1:     # the last step on trial: the kept decision carries the trial window's none
            post = bank.posterior()
            assert "none" not in post and max(post, key=post.get) == "A", post
            assert sum(post.values()) == pytest.approx(1.0, abs=1e-12)
    assert bank.winner == "A"
    assert bank.anchor is anchor                                    # the old window is back ...
    assert len(bank._buf) == n_old + k                              # ... with every sample since
    W = np.array(bank._buf)
    np.testing.assert_allclose(bank._M, W.T @ W, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(W[-1, 3:], y[150 + k])


def test_a_trial_restart_that_finds_a_new_change_keeps_the_new_window():
    """The same, but the actuator's routing changes at the event: the new window, fitted against the
    model as it stands (A already adapted), switches, and the shelved window is dropped."""
    bank, y, u = _held_bank(1)
    adapted = LinearModel(np.array(A2), B, C0, 1e-4 * np.eye(2), 1e-4 * np.eye(2))
    F2 = C0 @ np.array(A2) @ np.linalg.inv(C0)
    y2, u2 = _data(F2, C0 @ np.array([0.10, 0.02]), 120, 5)
    y2[0] = y[150]
    bank.start(adapted, y2[0], 150, trial=True)
    anchor = bank.anchor
    for i in range(1, 120):
        bank.observe(y2[i], u2[i - 1], 150 + i, 150)
    assert bank.winner in ("B", "C")       # B is nested in C in output space (a C that commutes with A)
    assert bank.anchor is anchor and bank._shelf is None


def test_a_shelved_window_holds_everything_a_restart_replaces():
    """`start` rebinds the window's state; a trial restart shelves exactly that (`_WINDOW_STATE`), so every
    attribute a restart replaces must be listed there (or be the bank's own bookkeeping)."""
    from cfdash.core.bank import _WINDOW_STATE

    bank, y, _ = _held_bank(2)
    before = dict(vars(bank))
    bank.start(_model(), y[150], 150, trial=True)
    rebound = {k for k, v in vars(bank).items() if k not in before or before[k] is not v}
    assert rebound - set(_WINDOW_STATE) <= {"_shelf", "opened_at", "open", "winner"}, rebound - set(_WINDOW_STATE)
