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
    # every family, and no risk prior on C (c_prior: see test_sensor_hypothesis_needs_overwhelming_odds)
    cfg = HypothesisConfig(hypotheses=("none", "gain", "B", "A", "C", "A+B"), c_prior=0.0)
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


def test_hypothesis_blocks_cover_every_hypothesis() -> None:
    assert set(HypothesisConfig().hypotheses) <= set(HYPOTHESIS_BLOCKS)
    with pytest.raises(ValueError, match="hypotheses"):
        HypothesisConfig(hypotheses=("A", "C"))
