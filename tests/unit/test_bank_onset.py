"""The onset term of the structural bank: a sensor change makes the output jump at the change (the state
is continuous), an actuator or dynamics change does not. After the change the two can be the same model
in output space, so only the onset tells them apart."""

from __future__ import annotations

import numpy as np
import pytest

from cfdash.core.bank import HypothesisBank, HypothesisConfig
from cfdash.core.models.linear import LinearModel

A0 = np.array([[0.97, 0.08], [-0.12, 0.96]])
B0 = np.array([[0.05], [0.10]])
C0 = np.eye(2)
T_CHANGE = 60


def _model() -> LinearModel:
    return LinearModel(A0.copy(), B0.copy(), C0.copy(), 1e-4 * np.eye(2), 4e-4 * np.eye(2))


def _data(A: np.ndarray, B: np.ndarray, C: np.ndarray, n: int = 260, seed: int = 0):
    """(A0, B0, C0) before T_CHANGE, (A, B, C) from it: y[t] = C(t) x[t] + v, x[t+1] = A(t) x[t] + B(t) u[t]
    + w, with an exciting input around an offset (so the state is away from 0 at the change)."""
    rng = np.random.default_rng(seed)
    x = np.array([1.0, 0.5])
    ys, us = [], []
    for t in range(n):
        after = t >= T_CHANGE
        ys.append((C if after else C0) @ x + 0.02 * rng.standard_normal(2))
        u = float(1.0 + rng.uniform(-1.0, 1.0))
        us.append(u)
        x = (A if after else A0) @ x + (B if after else B0)[:, 0] * u + 0.01 * rng.standard_normal(2)
    return np.array(ys), np.array(us)


def _winner(ys: np.ndarray, us: np.ndarray, cfg: HypothesisConfig, lag: int = 2) -> tuple[str, dict[str, float]]:
    """The bank sees every sample; it opens `lag` steps after the change (as a surprise event would)."""
    bank = HypothesisBank(cfg)
    t_open = T_CHANGE + lag
    for t in range(len(ys)):
        if t == t_open:
            bank.start(_model(), ys[t - 1], t)
        bank.observe(ys[t], us[t - 1] if t else 0.0, t, t_open)
    return bank.winner, bank.scores()


SENSOR_GAIN = (A0, B0, 0.75 * C0)            # the same output-space model as ACTUATOR_GAIN after the change
ACTUATOR_GAIN = (A0, 0.75 * B0, C0)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("lag", [0, 3, 7])
def test_a_sensor_gain_is_told_from_an_actuator_gain_by_its_onset(seed: int, lag: int) -> None:
    cfg = HypothesisConfig()
    sensor, sc_s = _winner(*_data(*SENSOR_GAIN, seed=seed), cfg, lag)
    actuator, sc_a = _winner(*_data(*ACTUATOR_GAIN, seed=seed), cfg, lag)
    assert sensor == "C", sc_s
    assert actuator in ("gain", "B"), sc_a


@pytest.mark.parametrize("seed", range(4))
def test_without_the_onset_the_two_gains_are_the_same_model(seed: int) -> None:
    cfg = HypothesisConfig(onset_steps=0)
    sensor, sc_s = _winner(*_data(*SENSOR_GAIN, seed=seed), cfg)
    assert sensor != "C", sc_s
    # and the onset is what moves C: the same data, the onset on, C gains at least 10 nats on "gain"
    _, sc_on = _winner(*_data(*SENSOR_GAIN, seed=seed), HypothesisConfig())
    assert sc_on["C"] - sc_on["gain"] > sc_s["C"] - sc_s["gain"] + 10.0, (sc_s, sc_on)


def test_an_eigenvalue_keeping_dynamics_change_is_not_taken_for_a_sensor() -> None:
    # A -> T A T^-1 with T B0 = B0 (T = diag(1, 1) + a column that leaves B0's direction alone would do;
    # here B0 is not an eigenvector, so take T with T B0 = B0 explicitly): after the change the sensor
    # C = T explains the data exactly (F = T A0 T^-1, G = T B0 = B0); only the onset (no jump) says "A"
    b = B0[:, 0] / np.linalg.norm(B0)
    perp = np.array([-b[1], b[0]])
    T = np.outer(b, b) + 0.6 * np.outer(perp, perp)          # keeps B0, shrinks the orthogonal direction
    A = T @ A0 @ np.linalg.inv(T)
    cfg_no_prior = HypothesisConfig(c_prior=0.0)
    for seed in range(3):
        winner, sc = _winner(*_data(A, B0, C0, seed=seed), cfg_no_prior)
        assert winner == "A", sc
        assert sc["A"] > sc["C"] + 5.0, sc


@pytest.mark.parametrize("row, g", [(0, 0.6), (1, 1.3)])
def test_one_channel_gain_is_fitted_by_its_sub_family(row: int, g: float) -> None:
    C = C0.copy()
    C[row] *= g
    bank_cfg = HypothesisConfig()
    winner, sc = _winner(*_data(A0, B0, C, seed=1), bank_cfg)
    assert winner == "C", sc
    # the same run, inspected: the channel's family found the gain and carries the sensor hypothesis
    bank = HypothesisBank(bank_cfg)
    ys, us = _data(A0, B0, C, seed=1)
    for t in range(len(ys)):
        if t == T_CHANGE + 2:
            bank.start(_model(), ys[t - 1], t)
        bank.observe(ys[t], us[t - 1] if t else 0.0, t, T_CHANGE + 2)
    fam = f"channel{row + 1}"
    assert abs(float(bank._theta[fam][0]) - g) < 0.05, bank._theta
    assert max(bank._family_scores, key=bank._family_scores.get) == fam, bank._family_scores


def test_sensor_families_are_validated() -> None:
    with pytest.raises(ValueError, match="sensor_families"):
        HypothesisConfig(sensor_families=("full", "diagonal"))


def test_a_sensor_and_an_actuator_change_together_are_b_plus_c() -> None:
    # one channel's gain and the actuator at the same step: after the change the general C explains
    # the data alone (any G through the part of C that commutes with A0); the onset says which C
    C = C0.copy()
    C[1] *= 0.5
    for seed in range(3):
        winner, sc = _winner(*_data(A0, 0.6 * B0, C, seed=seed), HypothesisConfig())
        assert winner == "B+C", sc
    # and a sensor change alone stays C
    winner, sc = _winner(*_data(A0, B0, C, seed=0), HypothesisConfig())
    assert winner == "C", sc


@pytest.mark.parametrize("seed", range(3))
def test_the_batched_gain_families_score_as_one_at_a_time(seed: int) -> None:
    C = C0.copy()
    C[1] *= 0.7
    ys, us = _data(A0, 0.8 * B0, C, seed=seed)
    bank = HypothesisBank(HypothesisConfig())
    for t in range(T_CHANGE + 40):
        if t == T_CHANGE + 2:
            bank.start(_model(), ys[t - 1], t)
        bank.observe(ys[t], us[t - 1] if t else 0.0, t, T_CHANGE + 2)
    st = bank.window()
    M, n = st.M, st.n
    Sxx, Sx1, S11 = M[:3, :3], M[:3, 3:], M[3:, 3:]
    A, B, Cm = bank._A0, bank._B0, bank._C0
    W0 = np.hstack([Cm @ A @ np.linalg.inv(Cm), (Cm @ B)[:, None]])
    X = bank._onset_samples()
    pairs = [(f, g) for g in (False, True) for f in ("uniform", "channel1", "channel2")]
    theta = {k: v.copy() for k, v in bank._theta.items()}
    gb = bank._gain_batch(pairs, Sxx, Sx1)
    batched, batched0 = bank._gain_scores(gb, bank._gain_fit(gb, Sxx, Sx1), X, W0, Sxx, Sx1, S11, n)
    for (f, g), got, got0 in zip(pairs, batched, batched0):
        bank._theta = {k: v.copy() for k, v in theta.items()}
        want, want0 = bank._sensor_score(f, g, X, W0, Sxx, Sx1, S11, n)
        assert abs(got - want) < 1e-6, (f, g, got, want)
        assert abs(got0 - want0) < 1e-6, (f, g, got0, want0)   # the window alone, without the onset


def test_a_refit_is_spread_over_steps_and_lands_the_whole_fit() -> None:
    # observe() runs one part of a refit a step; the scores that land equal fit() on the window and the
    # state the refit started from
    import copy

    ys, us = _data(*SENSOR_GAIN, seed=0)
    bank = HypothesisBank(HypothesisConfig())
    started = []
    orig = bank._fit_parts

    def recording(st):
        ref = copy.deepcopy(bank)            # before the job exists: the state the refit starts from
        del ref._fit_parts                   # the class's own, not this recorder
        started.append(ref.fit(st))
        return orig(st)

    bank._fit_parts = recording
    t_open = T_CHANGE + 2
    landed, steps_with_job = [], 0
    for t in range(t_open + 90):
        if t == t_open:
            bank.start(_model(), ys[t - 1], t)
        before = bank._scores
        bank.observe(ys[t], us[t - 1] if t else 0.0, t, t_open)
        steps_with_job += bank._job is not None
        if bank._scores is not before:
            landed.append(dict(bank._scores))
    assert bank.winner == "C" and len(landed) >= 10 and len(landed) == len(started)
    assert steps_with_job >= 3 * 8               # after the first decision each refit took 4 steps
    for got, want in zip(landed, started):
        assert got.keys() == want.keys()
        for k in want:
            assert abs(got[k] - want[k]) < 1e-9, k


def _backoff(ys: np.ndarray, us: np.ndarray, lag: int = 2, upto: int = 30,
             cfg: HypothesisConfig | None = None) -> tuple[list[list[tuple[str, float]]], float]:
    """`sensor_backoff` after each of the first `upto` samples after the bank opens, and the largest
    evidence the onset gave a one-number sensor gain below 1 over that time."""
    bank = HypothesisBank(cfg or HypothesisConfig())
    t_open = T_CHANGE + lag
    out, best = [], -np.inf
    for t in range(t_open + upto):
        if t == t_open:
            bank.start(_model(), ys[t - 1], t)
        bank.observe(ys[t], us[t - 1] if t else 0.0, t, t_open)
        if t >= t_open:
            out.append(bank.sensor_backoff())
            best = max([best] + [ev for g, ev in bank._backoff.values() if g is not None and g < 1.0])
    return out, best


@pytest.mark.parametrize("seed", range(4))
def test_the_sensor_backoff_reads_the_gain_from_the_jump(seed: int) -> None:
    # a uniform sensor gain: from the first fit on (10 samples) the onset supports a gain of ~0.75,
    # whatever the winner (the window's own fit of the gain is far weaker: the scale of C shows only in G)
    got, _ = _backoff(*_data(*SENSOR_GAIN, seed=seed))
    assert not any(got[:9])                                  # no fit before early_steps samples
    uniform = [dict(step).get("uniform") for step in got[10:]]
    assert all(g is not None and abs(g - 0.75) < 0.05 for g in uniform), got[10:]


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("change", ["actuator", "dynamics"])
def test_the_backoff_evidence_is_the_jump(seed: int, change: str) -> None:
    # the same output-space model after the change (an actuator gain) or a dynamics change: no jump, so
    # what the onset gives a sensor gain is chance (up to 7.9 nats here) against 26-83 nats for the
    # sensor gain of the same size on the same noise
    A2 = np.array([[0.9, 0.24], [-0.18, 0.91]])
    args = ACTUATOR_GAIN if change == "actuator" else (A2, B0, C0)
    _, other = _backoff(*_data(*args, seed=seed))
    _, sensor = _backoff(*_data(*SENSOR_GAIN, seed=seed))
    assert sensor > other + 20.0, (sensor, other)
    # and with the onset term off there is nothing to back off for
    got, _ = _backoff(*_data(*SENSOR_GAIN, seed=seed), cfg=HypothesisConfig(onset_steps=0))
    assert not any(got)
    got, _ = _backoff(*_data(*SENSOR_GAIN, seed=seed), cfg=HypothesisConfig(backoff_evidence=0.0))
    assert not any(got)


def test_a_sensor_gain_above_one_is_not_backed_off_for() -> None:
    # a sensor reading high makes the estimate read high: the bound holds with room to spare; what the
    # onset supports is a gain of 1.3 (the 0.9 of one channel at 3 samples is chance, below)
    bank = HypothesisBank(HypothesisConfig())
    ys, us = _data(A0, B0, 1.3 * C0, seed=1)
    t_open = T_CHANGE + 2
    for t in range(t_open + 30):
        if t == t_open:
            bank.start(_model(), ys[t - 1], t)
        bank.observe(ys[t], us[t - 1] if t else 0.0, t, t_open)
    g, ev = bank._backoff["uniform"]
    assert g is not None and abs(g - 1.3) < 0.05 and ev > 10.0
    assert bank.sensor_backoff() == []
