"""The structural bank on synthetic output-space data with a known answer per hypothesis."""

from __future__ import annotations

import numpy as np
import pytest

from cfdash.core.bank import HYPOTHESIS_BLOCKS, HypothesisBank, HypothesisConfig
from cfdash.core.models.linear import LinearModel

A0 = np.array([[0.97, 0.08], [-0.12, 0.96]])
B0 = np.array([[0.05], [0.10]])
C0 = np.eye(2)


def _model() -> LinearModel:
    return LinearModel(A0.copy(), B0.copy(), C0.copy(), 1e-4 * np.eye(2), 4e-4 * np.eye(2))


def _data(A: np.ndarray, B: np.ndarray, C: np.ndarray, n: int = 200, seed: int = 0):
    """y[t+1] = C (A x + B u + w), y = C x + v, with an exciting input (open loop)."""
    rng = np.random.default_rng(seed)
    x = np.zeros(2)
    ys, us = [C @ x], []
    for _ in range(n):
        u = float(rng.uniform(-1.5, 1.5))
        x = A @ x + B[:, 0] * u + 0.01 * rng.standard_normal(2)
        us.append(u)
        ys.append(C @ x + 0.005 * rng.standard_normal(2))
    return np.array(ys), np.array(us)


def _decide(ys: np.ndarray, us: np.ndarray, cfg: HypothesisConfig) -> tuple[str, dict[str, float]]:
    bank = HypothesisBank(cfg)
    bank.start(_model(), ys[0], 1)
    for t in range(1, len(ys)):
        bank.observe(ys[t], us[t - 1], t + 1, 1)
    return bank.winner, bank.posterior()


A2 = np.array([[0.90, 0.24], [-0.18, 0.91]])
CASES = {
    "none": (A0, B0, C0),
    "A": (A2, B0, C0),
    "B": (A0, np.array([[0.10], [0.04]]), C0),          # actuator routing
    "C": (A0, B0, np.array([[0.6, 0.0], [0.0, 1.0]])),  # one sensor channel loses gain
    "A+B": (A2, np.array([[0.03], [0.06]]), C0),
}


@pytest.mark.parametrize("truth", list(CASES))
def test_bank_recovers_the_true_block_set(truth: str) -> None:
    # every family, and no risk prior on C (c_prior: see test_sensor_hypothesis_needs_overwhelming_odds);
    # the data start after the change, so there is no onset to carry a sensor decision (sensor_onset:
    # see test_a_sensor_decision_needs_one_decisive_piece_of_evidence)
    cfg = HypothesisConfig(hypotheses=("none", "gain", "B", "A", "C", "A+B"), c_prior=0.0, sensor_onset=0.0)
    winner, post = _decide(*_data(*CASES[truth]), cfg)
    assert winner == truth, (truth, post)
    assert abs(sum(post.values()) - 1.0) < 1e-9 and max(post, key=post.get) == truth


@pytest.mark.parametrize("seed", range(5))
def test_no_shift_no_reorganisation(seed: int) -> None:
    winner, _ = _decide(*_data(A0, B0, C0, seed=seed), HypothesisConfig())
    assert winner == "none"


def test_uniform_sensor_gain_and_actuator_gain_are_one_hypothesis() -> None:
    """C = k I and B = k B0 give the same output-space model: both are diagnosed as a loop "gain"
    change (1 number), which adapts no block (the two explanations ask for opposite corrections)."""
    sensor, ps = _decide(*_data(A0, B0, 0.7 * np.eye(2)), HypothesisConfig())
    actuator, pa = _decide(*_data(A0, 0.7 * B0, C0), HypothesisConfig())
    assert sensor == actuator == "gain", (ps, pa)
    assert HYPOTHESIS_BLOCKS["gain"] == ()


def test_sensor_hypothesis_needs_overwhelming_odds() -> None:
    """With c_prior the C score starts that many nats behind: the same data, a lower C score."""
    ys, us = _data(*CASES["C"])
    bank0, bank8 = HypothesisBank(HypothesisConfig(c_prior=0.0)), HypothesisBank(HypothesisConfig(c_prior=8.0))
    for b in (bank0, bank8):
        b.start(_model(), ys[0], 1)
    y0, y1 = ys[:-1], ys[1:]
    s0, s8 = bank0.fit(y0, us, y1), bank8.fit(y0, us, y1)
    assert s0["C"] - s8["C"] == pytest.approx(8.0) and s0["A"] == s8["A"]


def test_margin_must_be_exceeded() -> None:
    bank = HypothesisBank(HypothesisConfig(margin=2.0, separation=2.0))
    n = 100   # past min_steps: the plain margin applies
    assert bank.decide({"none": 0.0, "A": 1.9, "C": -5.0, "B": -5.0}, "none", n) == "none"
    assert bank.decide({"none": 0.0, "A": 2.1, "C": -5.0, "B": -5.0}, "none", n) == "A"
    # a close rival (within the separation) keeps the current winner
    assert bank.decide({"none": 0.0, "A": 5.0, "C": 4.0, "B": -5.0}, "none", n) == "none"
    # before min_steps the margin is four times as large
    assert bank.decide({"none": 0.0, "A": 5.0, "C": -9.0, "B": -9.0}, "none", 15) == "none"
    # and the separation twice as large (early_rivals): far ahead of the current one, 4.5 ahead of a rival
    assert bank.decide({"none": 0.0, "B": 30.0, "A": 25.5, "C": -9.0}, "none", 15) == "B"
    assert bank.decide({"none": 0.0, "B": 30.0, "A": 26.5, "C": -9.0}, "none", 15) == "none"
    assert bank.decide({"none": 0.0, "B": 30.0, "A": 26.5, "C": -9.0}, "none", n) == "B"
    four = HypothesisBank(HypothesisConfig(margin=2.0, separation=2.0, early_rivals=4.0))
    assert four.decide({"none": 0.0, "B": 30.0, "A": 25.5, "C": -9.0}, "none", 15) == "none"


def test_hypothesis_blocks_cover_every_hypothesis() -> None:
    assert set(HypothesisConfig().hypotheses) <= set(HYPOTHESIS_BLOCKS)
    with pytest.raises(ValueError, match="hypotheses"):
        HypothesisConfig(hypotheses=("A", "C"))


def test_a_sensor_decision_needs_one_decisive_piece_of_evidence() -> None:
    """After the change an eigenvalue-keeping A change is a one-channel sensor change in output space: the
    window's scores may favour C by a few nats (fewer free numbers), the onset at a zero crossing by a few
    more. C is decided only where the window alone or the onset alone puts it `sensor_onset` nats ahead of
    the best hypothesis that keeps the sensor; else the best of those is the candidate."""
    bank = HypothesisBank(HypothesisConfig())
    with_onset = {"none": -30.0, "gain": -20.0, "B": -20.0, "A": 0.0, "C": 5.0, "B+C": -5.0}
    window = {"none": -30.0, "gain": -20.0, "B": -20.0, "A": 0.0, "C": 3.0, "B+C": -5.0}   # 3 + onset 2
    assert bank.decide(with_onset, "none", 100) == "C"                 # no window scores: no test
    assert bank.decide(with_onset, "none", 100, window) == "A"         # neither carries C
    by_onset = dict(window, C=-4.0)                                    # the onset adds 9 nats
    assert bank.decide(with_onset, "none", 100, by_onset) == "C"
    by_window = dict(with_onset, C=13.0, A=4.0)                        # the window alone: 9 nats
    assert bank.decide(dict(with_onset, C=13.0, A=4.0), "none", 100, by_window) == "C"
    assert bank.decide(with_onset, "C", 100, window) == "C"            # a sensor decision already made stays
    assert HypothesisBank(HypothesisConfig(sensor_onset=0.0)).decide(with_onset, "none", 100, window) == "C"


def test_the_onset_scores_come_with_the_window_scores() -> None:
    """A fit on a window that starts at the event: its scores without the onset term are stored beside
    them, equal to the fit of the same bank with its pre-event samples dropped (no onset term)."""
    import copy
    ys, us = _data(A0, B0, np.array([[0.6, 0.0], [0.0, 1.0]]), n=120)
    ys[:41] = _data(A0, B0, C0, n=120)[0][:41]
    bank = HypothesisBank(HypothesisConfig())
    for t in range(1, 100):
        if t == 42:
            bank.start(_model(), ys[t - 1], t)
        bank.observe(ys[t], us[t - 1], t, 42)
    bank._job = None                                                  # a refit in progress: not needed here
    blind = copy.deepcopy(bank)
    blind._pre = blind._pre[:0]
    s1, s0 = bank.fit(bank.window()), dict(bank._scores0)
    s_blind = blind.fit(blind.window())
    assert set(s0) == set(s1) == set(s_blind)
    assert s1["C"] - s0["C"] > 20.0                                  # the onset of a sensor change: C's term
    for k in s0:
        assert abs(s0[k] - s_blind[k]) < 1e-9, (k, s0[k], s_blind[k])
    assert blind._scores0 == s_blind                                  # no onset: the two are one
