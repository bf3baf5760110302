"""The bank's hedge (`HypothesisBank.hedge`): a one-channel sensor gain loss that the data cannot tell from an
eigenvalue-keeping dynamics change stays a possibility for the bound, after the bank has decided and closed."""

from __future__ import annotations

import numpy as np
import pytest
from test_bank_onset import A0, B0, C0, T_CHANGE, _data, _model

from cfdash.core.bank import HypothesisBank, HypothesisConfig
from cfdash.core.models.linear import LinearModel

# no onset term: a change at a zero crossing of the channel, where the sensor change makes no jump
NO_ONSET = HypothesisConfig(onset_steps=0)
D = np.diag([0.7, 1.0])


def _run(A: np.ndarray, B: np.ndarray, C: np.ndarray, cfg: HypothesisConfig = NO_ONSET, seed: int = 0,
         steps: int = 120) -> HypothesisBank:
    ys, us = _data(A, B, C, n=max(260, T_CHANGE + 2 + steps), seed=seed)
    bank = HypothesisBank(cfg)
    t_open = T_CHANGE + 2
    for t in range(t_open + steps):
        if t == t_open:
            bank.start(_model(), ys[t - 1], t)
        bank.observe(ys[t], us[t - 1] if t else 0.0, t, t_open)
    return bank


@pytest.mark.parametrize("seed", range(3))
def test_a_channel_gain_loss_is_hedged_with_its_gain(seed: int) -> None:
    bank = _run(A0, B0, D @ C0, seed=seed)
    (row, g, C_ref), = bank.hedge()
    assert row == 0 and abs(g - 0.7) < 0.05, bank.hedge()
    assert np.array_equal(C_ref, C0)


@pytest.mark.parametrize("seed", range(3))
def test_the_eigenvalue_keeping_dynamics_change_is_hedged_too(seed: int) -> None:
    # the same F after the change (D A0 D^-1); only G (D B0 against B0) differs: the documented ambiguity
    bank = _run(D @ A0 @ np.linalg.inv(D), B0, C0, seed=seed)
    assert bank.winner == "A", bank.scores()
    (row, g, _), = bank.hedge()
    assert row == 0 and abs(g - 0.7) < 0.05, bank.hedge()


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("change", ["none", "a2", "actuator", "gain-up"])
def test_no_hedge_where_no_channel_lost_gain(seed: int, change: str) -> None:
    A2 = np.array([[0.9, 0.24], [-0.18, 0.91]])
    args = {"none": (A0, B0, C0), "a2": (A2, B0, C0), "actuator": (A0, 0.7 * B0, C0),
            "gain-up": (A0, B0, np.diag([1.3, 1.0]) @ C0)}[change]
    bank = _run(*args, seed=seed)
    assert bank.hedge() == [], (bank.hedge(), bank.scores())


def test_the_hedge_can_be_switched_off() -> None:
    bank = _run(A0, B0, D @ C0, cfg=HypothesisConfig(onset_steps=0, hedge_nats=-1.0))
    assert bank.hedge() == []


def test_the_hedge_outlives_the_bank_and_ends_once_the_model_reads_the_gain() -> None:
    bank = _run(A0, B0, D @ C0, steps=HypothesisConfig().window + 20)
    assert not bank.open and bank.hedge()
    frac = bank.backoff_fractions(_model())      # the model still reads the channel through C0
    assert frac is not None and abs(frac[0] - 0.3) < 0.05 and frac[1] == 0.0
    taken = LinearModel(A0.copy(), B0.copy(), D @ C0, 1e-4 * np.eye(2), 4e-4 * np.eye(2))
    left = bank.backoff_fractions(taken)         # the model's sensor has the gain: the estimate is right
    assert left is None or left.max() < 0.03, left   # (but for the fit's error on g)


def test_hedge_nats_is_part_of_the_config() -> None:
    assert HypothesisConfig().hedge_nats == 3.0
