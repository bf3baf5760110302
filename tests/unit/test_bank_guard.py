"""The structural bank's guard on the A block (`HypothesisBank.block_target`): when the recursive gradient
has taken the A block to a model whose slowest mode is slower than both the model at the event and the
window's batch fit, the bank hands the controller the batch fit to move toward; otherwise nothing."""

from __future__ import annotations

import numpy as np

from cfdash.core.bank import HypothesisBank, HypothesisConfig
from cfdash.core.models.linear import LinearModel

A0 = np.array([[0.97, 0.08], [-0.12, 0.96]])
A_NEW = np.array([[0.97, 0.04], [-0.24, 0.96]])   # the same eigenvalues, another coupling
B0 = np.array([[0.05], [0.10]])


def _rho(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def _bank_after_change(n: int = 80, seed: int = 0) -> HypothesisBank:
    rng = np.random.default_rng(seed)
    model = LinearModel(A0.copy(), B0.copy(), np.eye(2), 1e-4 * np.eye(2), 4e-4 * np.eye(2))
    bank = HypothesisBank(HypothesisConfig())
    x = np.array([1.0, 0.5])
    y_prev, u_prev = x.copy(), 0.0
    bank.start(model, y_prev, 0)
    for t in range(1, n):
        u = float(rng.uniform(-1.0, 1.0))
        x = A_NEW @ x + B0[:, 0] * u_prev + 0.01 * rng.standard_normal(2)
        y = x + 0.02 * rng.standard_normal(2)
        bank.observe(y, u_prev, t, 0)
        u_prev = u
    return bank


def test_the_guard_returns_the_batch_fit_when_the_gradient_went_unstable() -> None:
    bank = _bank_after_change()
    assert bank.winner == "A", bank.scores()
    unstable = np.array([[0.05, -0.03], [-0.06, 0.05]])       # A0 + this: spectral radius > 1
    assert _rho(A0 + unstable) > 1.0
    dA = bank.block_target(unstable)
    assert dA is not None
    assert np.abs(A0 + dA - A_NEW).max() < 0.03, A0 + dA


def test_the_guard_leaves_a_stable_estimate_to_the_gradient() -> None:
    bank = _bank_after_change()
    halfway = 0.5 * (A_NEW - A0)
    assert bank.block_target(halfway) is None
    assert bank.block_target(np.zeros((2, 2))) is None


def test_no_guard_while_the_winner_is_not_A_or_the_bank_is_closed() -> None:
    bank = HypothesisBank(HypothesisConfig())
    assert bank.block_target(np.eye(2)) is None          # never opened
    bank = _bank_after_change()
    bank.reset()
    assert bank.block_target(np.eye(2)) is None


def test_a_working_decision_holds_against_an_equivalent_rival_but_not_a_refinement() -> None:
    bank = HypothesisBank(HypothesisConfig())
    sc = {"none": -50.0, "gain": -40.0, "B": -30.0, "A": 0.0, "C": 5.0, "A+B": -10.0, "B+C": -20.0}
    assert bank.decide(sc, "A", 100) == "C"          # no hold: the plain margin decides
    bank._hold = True
    assert bank.decide(sc, "A", 100) == "A"          # held: C adapts another block
    refine = dict(sc, C=-5.0, **{"A+B": 5.0})
    assert bank.decide(refine, "A", 100) == "A+B"    # A+B only adds a block: not held
    back = dict(sc, C=-5.0, none=5.0)
    assert bank.decide(back, "A", 100) == "none"     # a return to keeping the model: not held


def test_the_hold_starts_after_min_steps_without_surprise() -> None:
    bank = _bank_after_change(n=40)
    assert bank.winner == "A"
    y = np.array([0.1, 0.1])
    bank.observe(y, 0.0, 40, 0, surprised=True)
    for t in range(41, 41 + bank.cfg.min_steps):
        bank.observe(y, 0.0, t, 0, surprised=False)
        assert not bank._hold
    bank.observe(y, 0.0, 41 + bank.cfg.min_steps, 0, surprised=False)
    assert bank._hold
    bank.observe(y, 0.0, 42 + bank.cfg.min_steps, 0, surprised=True)
    assert not bank._hold


def test_the_guard_holds_from_the_first_early_decision() -> None:
    # a decision taken before min_steps (at 4 x the margin, from early_steps samples on) is guarded too:
    # the gradient's first steps after it are where it overshoots (tuning/dynamics-similarity-450, seed 7:
    # decided at 20 samples, spectral radius 1.019 five steps later, u saturated, x2 past its bound)
    bank = _bank_after_change(n=25)
    assert bank.cfg.early_steps <= len(bank._buf) < bank.cfg.min_steps
    assert bank.winner == "A", bank.scores()
    unstable = np.array([[0.05, -0.03], [-0.06, 0.05]])
    dA = bank.block_target(unstable)
    assert dA is not None
    assert np.abs(A0 + dA - A_NEW).max() < 0.05, A0 + dA
    bank._buf = type(bank._buf)(list(bank._buf)[: bank.cfg.early_steps - 1])
    assert bank.block_target(unstable) is None                  # fewer samples than any decision needs
