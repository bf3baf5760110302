"""The reorganisation's safety mechanisms, each against the controller without it (issue 10)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cfdash.core import registry
from cfdash.core.controllers import CF_TIGHT
from cfdash.core.scenario import load_scenario_file

SUITE = Path(__file__).resolve().parents[2] / "scenarios" / "suite" / "tuning"


@pytest.fixture
def variants() -> Iterator[list[str]]:
    """Controllers registered by a test are removed after it (the registry is process-wide)."""
    names: list[str] = []
    yield names
    for n in names:
        registry.unregister_controller(n)


def _variant(names: list[str], name: str, **changes) -> str:
    spec = replace(registry.get_controller("cf"), name=name, **changes)
    registry.register_controller(spec, replace=True)
    names.append(name)
    return name


def _estimate_gains(xs: list[np.ndarray], xh: list[np.ndarray], t0: int) -> list[float]:
    """Per state, the least-squares gain of the estimate on the true state over t >= t0."""
    x, h = np.array(xs)[t0:], np.array(xh)[t0:]
    return [float(h[:, i] @ x[:, i] / (x[:, i] @ x[:, i])) for i in range(2)]


def _within_family(ctrl, rows: list[int]) -> list[float]:
    """The C block's rows outside `rows` hold at the bank's anchor, the rows in it are the anchor's scaled;
    returns their gains."""
    sl = ctrl.prior.blocks["C"]
    C, C0 = ctrl.model.get_params()[sl].reshape(2, 2), ctrl.bank.anchor[sl].reshape(2, 2)
    for i in range(2):
        if i not in rows:
            np.testing.assert_allclose(C[i], C0[i], atol=1e-12)     # an unscaled row holds
    g = [float(C[i] @ C0[i] / (C0[i] @ C0[i])) for i in rows]
    np.testing.assert_allclose(C[rows], np.array(g)[:, None] * C0[rows], atol=1e-9)
    return g


@pytest.mark.slow
def test_lockup_recovery_plan_cuts_the_violations_of_a_reversed_dynamics_shift(variants):
    """A2 -> A1 with |x2| <= 0.4: the wrong model drives x2 out of the box and u to its bound; the
    10-step plan then only pushes harder. With the long-horizon recovery plan the loop gets back."""
    sc = load_scenario_file(str(SUITE / "dynamics-reverse-x2-bound-040.json"))
    base = registry.get_controller("cf")
    off = _variant(variants, "cf-no-recovery", safety=replace(base.safety, lockup_steps=10**9))
    v_on = sum(registry.run_closed_loop(sc, "cf", seed=s).metrics["violations"] for s in (0, 1))
    v_off = sum(registry.run_closed_loop(sc, off, seed=s).metrics["violations"] for s in (0, 1))
    assert v_on < 0.6 * v_off, (v_on, v_off)


@pytest.mark.slow
def test_innovation_inflation_tightens_while_the_model_is_wrong(variants):
    """After the reversed shift the smoothed normalised innovation squared rises, and with it the
    margins. (What that does to the violations is measured, not asserted: seeds 0-3 after the A-block guard and the hold,
    this case 128 with inflation against 105 without, sensor-gain-080-x1-bound-105 74 against 78;
    docs/reorganisation.md. The lock-up recovery test above is the safety outcome that holds.)"""
    sc = load_scenario_file(str(SUITE / "dynamics-reverse-x2-bound-040.json"))
    off = _variant(variants, "cf-no-inflation", tighten=replace(CF_TIGHT, inflate=False))
    betas: dict[str, list[float]] = {"cf": [], off: []}
    for name in betas:
        loop = registry.make_loop(sc, name, seed=0, sinks=[lambda r, n=name: betas[n].append(r.beta[1])],
                                  plan_in_record=False)
        loop.run()
    on, no = np.array(betas["cf"]), np.array(betas[off])
    assert np.allclose(on[:290], no[:290], rtol=0.3)          # quiet before the shift: about the same margins
    assert on[300:340].mean() > 1.2 * no[300:340].mean()      # larger margins once the innovations grow


@pytest.mark.slow
def test_the_sensor_backoff_keeps_a_sensor_gain_loss_off_the_bound(variants):
    """C -> 0.8 I at a zero crossing of x1, |x1| <= 1.05: the filter reads 0.8 x and the plan rides the
    first reference peak to x1 = 1.16 before the bank can decide C (4.5-9.6 nats of onset, 16 needed).
    With the back-off the onset's gain (0.797-0.804) holds x1_hat under 0.8 x_max meanwhile."""
    sc = load_scenario_file(str(SUITE / "sensor-gain-080-x1-bound-105.json"))
    base = registry.get_controller("cf")
    # the fresh-event restart (which reads the back-off) off in both, so that only the back-off differs
    hyp = replace(base.hypotheses, fresh_calm=0)
    cf = _variant(variants, "cf-backoff", hypotheses=hyp)
    off = _variant(variants, "cf-no-backoff", hypotheses=replace(hyp, backoff_evidence=0.0))
    seeds = (0, 1)
    on = [registry.run_closed_loop(sc, cf, seed=s).metrics for s in seeds]
    no = [registry.run_closed_loop(sc, off, seed=s).metrics for s in seeds]
    v_on, v_off = sum(m["violations"] for m in on), sum(m["violations"] for m in no)
    assert v_off > 40 and v_on < 0.2 * v_off, (v_on, v_off)
    # not bought with tracking: x1 no worse than without it
    assert np.mean([m["rmse_x1_post"] for m in on]) < 1.05 * np.mean([m["rmse_x1_post"] for m in no])


@pytest.mark.slow
def test_the_hedge_keeps_a_channel_gain_loss_at_a_zero_crossing_off_the_bound(variants):
    """C -> diag(0.65, 1) at a zero crossing of x1 (no jump: no onset, so no back-off), |x1| <= 1.05: the
    bank decides A (the same F as the sensor change; G does not tell them apart in closed loop) and the
    filter reads 0.65 x1, so without the hedge the plan rides every peak at x1 ~ 1.45. With it the bound on
    x1_hat is backed off by 1 - g from the first fit that has A on top, and stays so after the bank closes."""
    sc = load_scenario_file(str(SUITE / "sensor-channel1-065-x1-bound-105.json"))
    base = registry.get_controller("cf")
    off = _variant(variants, "cf-no-hedge", hypotheses=replace(base.hypotheses, hedge_nats=-1.0))
    seeds = (0, 1)
    on = [registry.run_closed_loop(sc, "cf", seed=s).metrics for s in seeds]
    no = [registry.run_closed_loop(sc, off, seed=s).metrics for s in seeds]
    v_on, v_off = sum(m["violations"] for m in on), sum(m["violations"] for m in no)
    assert v_off > 200 and v_on < 0.2 * v_off, (v_on, v_off)
    assert np.mean([m["rmse_x1_post"] for m in on]) < np.mean([m["rmse_x1_post"] for m in no])


def test_a_wrong_adaptation_is_undone_when_it_predicts_worse_than_the_start():
    """Do no harm: corrupt the adapted model (A far off, hypothesis A) on a plant that never shifts;
    the shadow filter of the starting model predicts better, so the controller returns to it."""
    sc = registry.get_scenario("nominal").with_steps(400)
    loop = registry.make_loop(sc, "cf", seed=0, plan_in_record=False)
    for _ in range(50):
        loop.step()
    ctrl = loop.ctrl
    theta0 = ctrl.prior.theta0.copy()
    bad = theta0.copy()
    bad[0:4] = [0.85, 0.3, -0.3, 0.85]            # a wrong A
    ctrl.model.set_params(bad)
    ctrl.hypothesis = "A"
    ctrl.bank.winner = "A"
    hyps = [loop.step().hypothesis for _ in range(350)]
    assert "none" in hyps and ctrl.reverting is False
    assert np.linalg.norm(ctrl.model.get_params() - theta0) < 1e-6


def test_no_shift_no_reorganisation_in_closed_loop():
    """A false alarm must not reorganise the model: on the unshifted plant the bank stays at none."""
    for name in ("no-shift-square", "no-shift-amp15"):
        sc = load_scenario_file(str(SUITE / f"{name}.json")).with_steps(600)
        hyps: set[str | None] = set()
        registry.make_loop(sc, "cf", seed=0, sinks=[lambda r, h=hyps: h.add(r.hypothesis)], plan_in_record=False).run()
        assert hyps == {"none"}, (name, hyps)


def test_b_plus_c_adapts_the_sensor_only_within_its_one_number_family():
    """tuning/combined-bc-constant (B -> 0.6 B, C -> diag(1, 0.5) at t = 300): while B+C wins with a
    one-channel or uniform sensor family and the bank is open, C moves only by scaling the rows that family
    scales, from where they stood at the event (B freely), and stays nearer the true sensor than the
    unrestricted gradient took it (which let C's unseen directions wander: C[1, 0] to -0.53 by t = 400)."""
    sc = load_scenario_file(str(SUITE / "combined-bc-constant.json"))
    loop = registry.make_loop(sc, "cf", "linear", 0, [], plan_in_record=False)
    ctrl = loop.ctrl
    sl = ctrl.prior.blocks["C"]
    checked = 0
    while loop.t < 600:
        loop.step()
        bank = ctrl.bank
        fam = bank.sensor_family.get("B+C")
        if bank.winner == "B+C" and bank.open and fam in ("uniform", "channel1", "channel2"):
            rows = [0, 1] if fam == "uniform" else [int(fam[-1]) - 1]
            g = _within_family(ctrl, rows)
            if fam == "uniform":
                assert abs(g[0] - g[1]) < 1e-9
            checked += 1
        if loop.t == 400:
            C400 = ctrl.model.get_params()[sl].reshape(2, 2)
    assert checked > 100
    # by t = 400 the unrestricted gradient had C at [[1.78, 0.23], [-0.53, 1.30]]
    assert np.abs(C400 - np.diag([1.0, 0.5])).max() < 0.4, C400


@pytest.mark.slow
def test_a_new_shift_after_a_held_decision_is_diagnosed_against_the_model_as_it_stands(variants):
    """tuning/seq-routing-then-coupling-120: B's routing changes at t = 300, A's coupling at t = 420, while
    the bank is still open from the first. Without the restart the second shift is scored in a window
    that mixes in the samples B was decided on (and against the model before B adapted): it is taken
    for C, then B+C, and x1 drifts (post RMSE ~0.15). With it the bank starts afresh on the first event
    after B's decision has held and decides A within ~40 steps."""
    sc = load_scenario_file(str(SUITE / "seq-routing-then-coupling-120.json"))
    base = registry.get_controller("cf")
    off = _variant(variants, "cf-no-restart", hypotheses=replace(base.hypotheses, restart_held=False))
    for name, want in (("cf", True), (off, False)):
        for seed in (0, 1):
            changes: list[tuple[int, str | None]] = []
            sink = lambda r, c=changes: c.append((r.t, r.hypothesis)) if not c or c[-1][1] != r.hypothesis else None  # noqa: E731
            res = registry.run_closed_loop(sc, name, seed=seed, sinks=[sink])
            first = dict((h, t) for t, h in reversed(changes))
            assert "B" in first and 300 < first["B"] < 360, (name, seed, changes)
            got_a = "A" in first and 420 < first["A"] < 480
            assert got_a == want, (name, seed, changes)
            x1 = res.metrics["rmse_x1_post"]
            assert (x1 < 0.08) == want, (name, seed, x1)


@pytest.mark.slow
def test_a_one_channel_sensor_decision_adapts_only_that_channels_gain(monkeypatch):
    """tuning/sensor-channel2-050-x2-bound-100 (channel 2's gain 1 -> 0.5 at t = 300): while "C" wins
    with the channel-2 family, C's first row holds at the event's and its second row only scales, so
    the estimate stays on the true state. With every direction free (the rule switched off) the C block
    drifts to where the linear model's mismatch with the plant puts it (C[0, 0] ~ 1.04-1.10) and the
    estimate reads x1 at ~0.92-0.94 of the truth."""
    import cfdash.core.controllers as controllers

    sc = load_scenario_file(str(SUITE / "sensor-channel2-050-x2-bound-100.json")).with_steps(700)

    def run(seed: int, check: bool) -> tuple[np.ndarray, list[float], int]:
        xs: list[np.ndarray] = []
        xh: list[np.ndarray] = []
        loop = registry.make_loop(sc, "cf", "linear", seed, [lambda r: (xs.append(r.x), xh.append(r.x_hat))],
                                  plan_in_record=False)
        ctrl = loop.ctrl
        sl = ctrl.prior.blocks["C"]
        held = 0
        while loop.t < 700:
            loop.step()
            bank = ctrl.bank
            if check and bank.winner == "C" and bank.sensor_family.get("C") == "channel2":
                _within_family(ctrl, [1])
                held += 1
        return ctrl.model.get_params()[sl].reshape(2, 2), _estimate_gains(xs, xh, 400), held

    C, gains, held = run(0, True)
    assert held > 300
    assert abs(C[1, 1] - 0.5) < 0.05, C
    assert abs(gains[0] - 1.0) < 0.02 and abs(gains[1] - 1.0) < 0.05, gains
    monkeypatch.setattr(controllers, "ONE_CHANNEL", ())
    C_free, gains_free, _ = run(0, False)
    assert C_free[0, 0] > 1.04 and gains_free[0] < 0.95, (C_free, gains_free)


@pytest.mark.slow
def test_the_sensor_frame_puts_the_estimate_back_on_the_true_state_after_a_uniform_gain_loss(monkeypatch):
    """tuning/sensor-gain-075 (C -> 0.75 C at t = 300): after the C decision the C block, free in every
    direction, goes where the linear model's likelihood is highest, which is not the true sensor; the
    frame fitted on the samples before the event maps the filter's state back (x = T z). The estimate's
    gain against the true state over t = 400-700, seeds 1 and 2: 0.93-0.95 (x1) and 0.88-0.91 (x2)
    without the frame, within 0.03 of 1 with it."""
    import cfdash.core.controllers as controllers

    sc = load_scenario_file(str(SUITE / "sensor-gain-075.json")).with_steps(700)

    def run(seed: int) -> tuple[list[float], int | None, np.ndarray | None]:
        xs: list[np.ndarray] = []
        xh: list[np.ndarray] = []
        loop = registry.make_loop(sc, "cf", "linear", seed, [lambda r: (xs.append(r.x), xh.append(r.x_hat))],
                                  plan_in_record=False)
        first = None
        while loop.t < 700:
            loop.step()
            if first is None and loop.ctrl._frame is not None:
                first = loop.t
                assert loop.ctrl.hypothesis == "C"
        return _estimate_gains(xs, xh, 400), first, loop.ctrl._frame

    for seed in (1, 2):
        gains, first, T = run(seed)
        assert first is not None and 300 < first < 400 and T is not None
        assert np.abs(T - np.eye(2)).max() < 0.25
        assert all(abs(g - 1.0) < 0.03 for g in gains), (seed, gains)
    monkeypatch.setattr(controllers, "SENSOR_FRAME", False)
    for seed in (1, 2):
        gains, first, _ = run(seed)
        assert first is None
        assert gains[0] < 0.96 and gains[1] < 0.93, (seed, gains)


def test_no_sensor_frame_without_a_sensor_decision():
    """On the unshifted plant (and before any C decision) the map to the physical state stays the model's."""
    sc = load_scenario_file(str(SUITE / "no-shift-square.json")).with_steps(500)
    loop = registry.make_loop(sc, "cf", "linear", 0, [], plan_in_record=False)
    loop.run(500)
    assert loop.ctrl._frame is None


@pytest.mark.slow
def test_the_sensor_frame_follows_b_plus_c_once_its_sensor_is_free(monkeypatch):
    """tuning/sensor-channel2-050-x2-bound-100 seed 7 (channel 2's gain 0.5 at t = 300, |x2| <= 1): the
    bank decides C (channel 2) and later B+C; once the bank closes, B+C's C block is free in every
    direction, and without a frame it drifts to where the model's likelihood is highest and x2 leaves its
    bound late in the run (15 violations). With the frame, fitted when the bank closes, none."""
    import cfdash.core.controllers as controllers

    sc = load_scenario_file(str(SUITE / "sensor-channel2-050-x2-bound-100.json"))

    def run() -> tuple[int, tuple[str, bool] | None]:
        loop = registry.make_loop(sc, "cf", "linear", 7, [], plan_in_record=False)
        at = None
        while loop.t < sc.steps:
            loop.step()
            if at is None and loop.ctrl._frame is not None:
                at = (loop.ctrl.bank.winner, loop.ctrl.bank.open)
        return int(loop.metrics.compute()["violations"]), at

    viol, at = run()
    assert at == ("B+C", False) and viol == 0, (viol, at)
    monkeypatch.setattr(controllers, "SENSOR_FRAME", False)
    viol_free, at_free = run()
    assert at_free is None and viol_free >= 10, viol_free


@pytest.mark.slow
def test_a_fresh_event_in_an_undecided_window_restarts_it_on_trial(variants):
    """tuning/sensor-gain-070-at-315-x1-bound-112 seed 1: a chance event at t ~ 300 had opened the bank
    when the sensor lost 30 % of its gain at t = 315; the window, anchored where nothing happened, never
    scored the change's jump as an onset and stayed at none while the loop tracked y = 0.7 x past the x1
    bound. The fresh event restarts the window on trial: C is decided at the reference peak."""
    sc = load_scenario_file(str(SUITE / "sensor-gain-070-at-315-x1-bound-112.json")).with_steps(450)
    base = registry.get_controller("cf")
    off = _variant(variants, "cf-no-fresh", hypotheses=replace(base.hypotheses, fresh_calm=0))

    def run(ctrl: str) -> tuple[int, list[tuple[int, str]], int]:
        changes: list[tuple[int, str]] = []
        last = ["none"]

        def sink(r) -> None:
            if r.hypothesis != last[0]:
                changes.append((r.t, r.hypothesis))
                last[0] = r.hypothesis

        loop = registry.make_loop(sc, ctrl, "linear", 1, [sink], plan_in_record=False)
        loop.run(450)
        return int(loop.metrics.compute()["violations"]), changes, len(loop.ctrl.bank.opened_at)

    viol, changes, opened = run("cf")
    assert changes and changes[0][1] == "C" and 315 < changes[0][0] <= 330, changes
    assert viol <= 5, viol
    viol_off, changes_off, opened_off = run(off)
    assert all(h != "C" for _, h in changes_off) and viol_off >= 20, (viol_off, changes_off)
    assert opened > opened_off
