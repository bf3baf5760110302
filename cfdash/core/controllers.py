"""Controllers: one pipeline, configured by a `ControllerSpec` (the registry is `cfdash.core.registry`).

Every controller runs the same pipeline each step: belief filter (EKF on its model) -> surprise ->
optional adaptation -> tightening -> BMPC. They differ only in their settings:

    oracle            true current matrices and noise (reads the plant), covariance tightening
    nominal           fixed pre-trained model, no tightening
    robust            fixed model, fixed margin (10 % of each state bound)
    fixed             fixed model, uncertainty-aware tightening ("Fixed DeepSSSM" with --model deep)
    cf                adaptation + rate limit + uncertainty/surprise tightening (the full method)
    cf-no-ratelimit   cf without the projection ||dtheta|| <= epsilon
    cf-no-tightening  cf without any tightening
    cf-theorem1       cf with the paper's Theorem-1 step size alpha_t = eta_t / (1 + S_t)

No controller is told the scenario's name, its shifts or their times: it sees y, r and the bounds.
The controller owns the event time t_event (the last surprise event or structural decision) and the
model; the adaptation step is a pure function of both (`adaptation.adapt_step`).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from .adaptation import AdaptConfig, AdaptPrior, AdaptState, adapt_step, carry_sensitivity
from .bank import GAIN_ROWS, HYPOTHESIS_BLOCKS, HypothesisBank, HypothesisConfig
from .bmpc import BMPC, MPCConfig, QPResult
from .models.base import (
    LOG2PI,
    Belief,
    LatentModel,
    Predictive,
    fast_init,
    gauss_logpdf,
    kalman_gain,
    predict,
    update,
    update_memo_hit,
)
from .records import Timing
from .scenario import Scenario
from .sensor_frame import FRAME_GAP, FRAME_SAMPLES, ml_sensor
from .surprise import SurpriseMonitor, SurpriseStats
from .tightening import TighteningConfig, plan_variances, tightening

_dot = np.dot
#: the sensor families whose C decision adapts only that channel's gain (`Controller._sensor_basis`)
ONE_CHANNEL = ("channel1", "channel2")


#: switch for `Controller._sensor_frame` (read when a controller is built)
SENSOR_FRAME = True


@dataclass(frozen=True)
class SafetyConfig:
    """What protects the loop while the model may be wrong (see `Controller`)."""

    harm_rate: float = 0.02       # EWMA rate of the log-likelihood ratio against the starting model (50 steps)
    harm_llr: float = 0.5         # nats per step below which the controller returns to the starting model
    lockup_steps: int = 5         # steps outside the box with |u| at its bound before the recovery plan
    # horizon of the recovery plan: about the time the plant's slowest mode (|lambda| = 0.97) takes to
    # settle to 5 % (98 steps). Chosen on tuning/dynamics-reverse-x2-bound-040, seeds 0-1: 40 steps left
    # the loop locked up (254, 255 violations), 70, 100 and 150 all brought it back (25-28)
    recovery_horizon: int = 100

    def __post_init__(self) -> None:
        if not 0.0 < self.harm_rate <= 1.0:
            raise ValueError(f"harm_rate must be in (0, 1], got {self.harm_rate}")
        if self.harm_llr <= 0 or self.lockup_steps < 1 or self.recovery_horizon < 2:
            raise ValueError(f"need harm_llr > 0, lockup_steps >= 1, recovery_horizon >= 2, got {self.harm_llr}, "
                             f"{self.lockup_steps}, {self.recovery_horizon}")


@dataclass(frozen=True)
class ControllerSpec:
    """A controller's settings: one configuration in every scenario."""

    name: str
    description: str
    oracle: bool = False          # built on the plant's true model (only `oracle`)
    adapt: AdaptConfig | None = None
    tighten: TighteningConfig | None = None
    hypotheses: HypothesisConfig | None = None
    safety: SafetyConfig | None = None   # do-no-harm check and lock-up recovery (adaptive controllers)
    mpc: MPCConfig = MPCConfig()


CF_ADAPT = AdaptConfig()
CF_TIGHT = TighteningConfig(inflate=True)
CF_SAFETY = SafetyConfig()
CF_HYP = HypothesisConfig()

BUILTIN_CONTROLLERS: tuple[ControllerSpec, ...] = (
    ControllerSpec("oracle", "True current matrices and noise, same filter and BMPC, no adaptation.",
                   oracle=True, tighten=TighteningConfig(surprise_gain=0.0)),
    ControllerSpec("nominal", "Fixed pre-trained model, no tightening."),
    ControllerSpec("robust", "Fixed pre-trained model, fixed margin of 10% of each state bound.",
                   tighten=TighteningConfig(use_covariance=False, surprise_gain=0.0, fixed_margin=0.10)),
    ControllerSpec("fixed", "Fixed pre-trained model with uncertainty- and surprise-aware tightening.",
                   tighten=CF_TIGHT),
    ControllerSpec("cf", "CF: surprise-driven rate-limited adaptation + uncertainty/surprise tightening.",
                   adapt=CF_ADAPT, tighten=CF_TIGHT, hypotheses=CF_HYP, safety=CF_SAFETY),
    ControllerSpec("cf-no-ratelimit", "Ablation: cf without the CFI rate limit.",
                   adapt=replace(CF_ADAPT, rate_limit=False), tighten=CF_TIGHT, hypotheses=CF_HYP,
                   safety=CF_SAFETY),
    ControllerSpec("cf-theorem1", "cf with the paper's Theorem-1 step alpha_t = eta_t / (1 + S_t).",
                   adapt=replace(CF_ADAPT, policy="theorem1"), tighten=CF_TIGHT, hypotheses=CF_HYP,
                   safety=CF_SAFETY),
    ControllerSpec("cf-no-tightening", "Ablation: cf without any constraint tightening.",
                   adapt=CF_ADAPT, hypotheses=CF_HYP, safety=CF_SAFETY),
)


@fast_init
@dataclass(frozen=True)
class ControlOutput:
    """What one controller step produced (the controller part of a step record)."""

    u: float
    belief: Belief
    x_hat: np.ndarray
    surprise: SurpriseStats
    alpha: float
    eta: float
    cfi: float
    drift: float
    delta_norm: float
    hypothesis: str | None
    hypothesis_scores: dict[str, float] | None
    beta: np.ndarray          # (N, nx)
    x_plan: np.ndarray        # (N, nx) physical plan x_1..x_N
    u_plan: np.ndarray        # (N,)
    qp_status: str
    qp_ok: bool
    qp_iters: int
    fallback: bool
    timing: Timing


class _Shadow:
    """A fixed copy of a model with its own filter: the reference the adapted model must beat."""

    def __init__(self, model: LatentModel):
        self.model = model.clone()
        self.belief: Belief | None = None
        self._fixed: tuple | None = None   # the filter's covariance fixed point (`_steady_step`)

    def step(self, y: np.ndarray, u_prev: float, t: int) -> float:
        """log p(y[t] | y[..t-1]) under the reference, then its filter update."""
        m = self.model
        b = self.belief
        if b is None:
            b0 = m.initial_belief()
            C, d = m.observation(b0.mean, t)
            S = C @ b0.cov @ C.T + m.obs_cov()
            pred = Predictive(b0.mean, b0.cov, C @ b0.mean + d, 0.5 * (S + S.T), C)
        else:
            fx = self._fixed
            if fx is not None and b.cov is fx[-1]:
                return self._steady_step(fx, b, y, u_prev)
            pred = predict(m, b, u_prev, t - 1)
        logp = gauss_logpdf(y - pred.o_mean, pred.o_cov)[0]
        self.belief = update(m, pred, y)
        if b is not None and self.belief.cov is b.cov and m.memo_covariances:
            self._fixed = self._fixed_point(b, u_prev, t, pred)
        return logp

    def _fixed_point(self, b: Belief, u: float, t: int, pred: Predictive) -> tuple | None:
        """At the filter's fixed point (the memo handed back the covariance it was given: a fixed 2 x 2 linear
        model), what `_steady_step` needs to repeat predict, gauss_logpdf and update on the mean alone."""
        m = self.model
        A, B, c, zm = m.transition_mean(b.mean, u, t - 1)
        C, d = m.observation(pred.z_mean, t)
        S = pred.o_cov
        if (zm is not None or A.shape != (2, 2) or B.shape != (2, 1) or C.shape != (2, 2)
                or S.shape != (2, 2) or C is not pred.C):
            return None
        (sa, sb), (_, sd) = S.tolist()
        det = sa * sd - sb * sb
        hit = update_memo_hit(m, pred)
        if hit is None:
            return None
        return (tuple(A.ravel().tolist()), tuple(B.ravel().tolist()), tuple(c.tolist()), tuple(C.ravel().tolist()),
                tuple(d.tolist()), (sa, sb, sd, det, math.log(det)), hit[0], b.cov)

    def _steady_step(self, fx: tuple, b: Belief, y: np.ndarray, u: float) -> float:
        """`step` at the fixed point: the same float arithmetic as `predict`, `gauss_logpdf` and `update` (so
        the same numbers) on the mean, with the covariances, the gain and the new covariance unchanged."""
        (a0, a1, a2, a3), (b0, b1), (c0, c1), (k0, k1, k2, k3), (d0, d1), (sa, sb, sd, det, logdet), K, cov = fx
        m0, m1 = b.mean.tolist()
        z0, z1 = a0 * m0 + a1 * m1 + b0 * u + c0, a2 * m0 + a3 * m1 + b1 * u + c1
        e = y - np.array([k0 * z0 + k1 * z1 + d0, k2 * z0 + k3 * z1 + d1])
        e0, e1 = e.tolist()
        g0 = (sd * e0 - sb * e1) / det
        g1 = (sa * e1 - sb * e0) / det
        maha = e0 * g0 + e1 * g1
        self.belief = Belief(np.array([z0, z1]) + _dot(K, e), cov)
        return -0.5 * (maha + logdet + 2 * LOG2PI)


class Controller:
    """Filter -> surprise -> adaptation -> tightening -> BMPC, one `step` per sample."""

    def __init__(self, spec: ControllerSpec, model: LatentModel, scenario: Scenario):
        self.spec = spec
        self.model = model
        self.mpc_cfg = spec.mpc
        self.x_max = np.asarray(scenario.x_max, float)
        self._x_max_l = self.x_max.tolist()
        self.u_max = float(scenario.u_max)
        self.mpc = BMPC(self.mpc_cfg, model.nz, model.nx, self.x_max, self.u_max)
        self.monitor = SurpriseMonitor(spec.adapt.surprise_smoothing if spec.adapt else 0.1)
        acfg = model.adapt_config(spec.adapt) if (spec.adapt is not None and model.adaptive) else None
        self.adapt_cfg = acfg
        self.prior = AdaptPrior.from_model(model, acfg) if acfg is not None else None
        self.adapt_state = AdaptState()
        self.t_event = -10**9      # the last surprise event or structural decision (one owner: here)
        self.s_bar_prev = 0.0
        self._calm = 0             # consecutive steps with the smoothed surprise at or under the event threshold
        self.nis = 1.0
        # do no harm: the model the controller started from, filtered alongside (fixed), and the
        # smoothed log-likelihood ratio of the current model against it
        self.ref = _Shadow(model) if (acfg is not None and spec.safety is not None) else None
        self.llr = 0.0
        self.reverting = False
        self._locked = 0           # consecutive steps outside the box with |u| at its bound
        self.backup: BMPC | None = None   # the long-horizon recovery plan, built on the first lock-up      # the smoothed surprise before this step (an abrupt spike restarts the bank)
        # the structural bank needs (A, B, C) in output space
        self.bank = None
        if acfg is not None and spec.hypotheses is not None and model.has_structure:
            # only the hypotheses whose blocks this model has (a family may adapt a subset)
            have = model.param_blocks()
            hyps = tuple(h for h in spec.hypotheses.hypotheses if all(b in have for b in HYPOTHESIS_BLOCKS[h]))
            self.bank = HypothesisBank(replace(spec.hypotheses, hypotheses=hyps))
        self._basis: tuple | None = None   # `_sensor_basis`: (anchor, family, blocks, basis) last built
        # the sensor frame (`_sensor_frame`): the map T from the filter's coordinates to the physical state
        self._frame: np.ndarray | None = None
        self._frame_key: tuple | None = None
        self._frame_dec: tuple | None = None
        # (t, y1, y2, u[t-1]) of the latest steps: the window before an opening, up to 800 steps past it
        self._hist: deque | None = (deque(maxlen=FRAME_SAMPLES + FRAME_GAP + 800)
                                    if SENSOR_FRAME and self.bank is not None and model.family == "linear" else None)
        self.y_prev: np.ndarray | None = None
        self.hypothesis = "none" if self.bank else None
        self.belief: Belief | None = None
        self.u_prev = 0.0
        self.N = self.mpc_cfg.horizon

    @property
    def name(self) -> str:
        return self.spec.name

    def _prior(self, t: int) -> Predictive:
        m = self.model
        if self.belief is None:
            b0 = m.initial_belief()
            C, d = m.observation(b0.mean, t)
            S = C @ b0.cov @ C.T + m.obs_cov()
            return Predictive(b0.mean, b0.cov, C @ b0.mean + d, 0.5 * (S + S.T), C)
        return predict(m, self.belief, self.u_prev, t - 1)

    def _harm_check(self, t: int, y: np.ndarray, logp: float) -> None:
        """Keep an adapted model only while it predicts better than the model it started from:
        llr = EWMA_harm_rate(log p_current(y) - log p_start(y)); below -harm_llr nats per step the
        controller returns to the starting model (rate-limited) and its hypothesis to "none"."""
        sc = self.spec.safety
        assert self.ref is not None and sc is not None
        lr = logp - self.ref.step(y, self.u_prev, t)
        self.llr += sc.harm_rate * (lr - self.llr)
        if self.hypothesis not in (None, "none") and self.llr < -sc.harm_llr and not self.reverting:
            self.reverting = True
            if self.bank is not None:
                self.bank.reset()
            self.hypothesis = "none"

    def _structure(self, t: int, y: np.ndarray, s: SurpriseStats) -> tuple[tuple[str, ...] | None,
                                                                            np.ndarray | None, np.ndarray | None]:
        """Events and the structural bank: which blocks adapt now, where the others go, and where the
        active ones go instead of along the gradient (the A-block guard, `HypothesisBank.block_target`)."""
        assert self.adapt_cfg is not None
        s_prev = max(self.s_bar_prev, 1.0)
        self.s_bar_prev = s.smoothed
        calm = self._calm
        self._calm = calm + 1 if s.smoothed <= self.adapt_cfg.event_threshold else 0
        if s.smoothed > self.adapt_cfg.event_threshold:
            self.t_event = t - 1
        bank = self.bank
        if self.reverting and self.prior is not None:
            if np.linalg.norm(self.model.get_params() - self.prior.theta0) < 1e-9:
                self.reverting = False
            else:
                return (), self.prior.theta0, None
        if bank is None:
            return None, None, None
        if s.smoothed > self.adapt_cfg.event_threshold:
            # open on an event; start afresh on an abrupt one (a spike far above the level that
            # opened the bank), so samples from before it do not mix into the fits, and on the first
            # event after a decision has held (`HypothesisBank.holding`): a new shift is diagnosed
            # against the model as it stands then, not in a window that mixes in the samples the
            # decision was made on (docs/reorganisation.md, "A new event after a decision"); and on
            # trial too on a fresh event in a window that has decided nothing (`_fresh_event`)
            held = bank.holding
            fresh = self._fresh_event(t, calm)
            if not bank.open or held or fresh or (s.centred > bank.cfg.restart_surprise and s.centred > 5.0 * s_prev
                                                  and t - bank.opened_at[-1] > bank.cfg.early_steps):
                bank.start(self.model, self.y_prev, t, trial=held or fresh)
        before = self.hypothesis
        self.hypothesis = bank.observe(y, self.u_prev, t, self.t_event,
                                      s.smoothed > self.adapt_cfg.event_threshold)
        if self.hypothesis != before:
            self.t_event = t - 1   # a structural decision restarts the step schedule
        anchor = bank.target()
        goal = None
        if bank.winner == "A" and anchor is not None and self.prior is not None and "A" in self.prior.blocks:
            ia, nz = self.prior.blocks["A"], self.model.nz
            dA = bank.block_target((self.model.get_params()[ia] - anchor[ia]).reshape(nz, nz))
            if dA is not None:
                goal = anchor.copy()
                goal[ia] += dA.ravel()
        return bank.active(), anchor, goal

    def _fresh_event(self, t: int, calm: int) -> bool:
        """A new event in an open window that has decided nothing: the smoothed surprise crosses the event
        threshold after `fresh_calm` calm steps, more than `early_steps` after the opening, and the window
        backs no bound off (no sensor back-off, no hedge). A chance event shortly before a change otherwise
        anchors the window and its onset term where nothing happened, and the change's own jump is never
        scored as an onset: a uniform sensor loss to 0.7 five steps after such an event stayed `none` for
        450 steps, the loop tracking y = 0.7 x past an x1 bound (tuning/sensor-gain-070-at-315-x1-bound-112
        seed 1, 118 violations; 1 with this rule, C decided at t = 325). The restart is on trial, so the old
        window comes back after `shelf_steps` steps unless the new one switches; without the trial or the
        back-off condition, restarts discarded evidence that was working (tuning/sensor-gain-080-x1-bound-105
        22 -> 128-293 violations); with both, 22 -> 28 (docs/reorganisation.md, "ninth session")."""
        bank = self.bank
        assert bank is not None
        n = bank.cfg.fresh_calm
        return bool(n and bank.open and bank.winner == "none" and calm >= n and bank.opened_at
                    and t - bank.opened_at[-1] > bank.cfg.early_steps
                    and not bank.sensor_backoff() and not bank.hedge())

    def _sensor_basis(self, active: tuple[str, ...] | None) -> np.ndarray | None:
        """Where the bank has put a sensor change in a one-number family, the C block adapts within that
        family: its one free direction scales the observation rows the family scales, from where they
        stood at the event (the other blocks of the decision keep all their directions). Two cases:

        - "B+C" with a one-channel or uniform family, while the bank is open: that is the 3 numbers the
          bank scored (B+C's k), not the 6 of B and C: with G free, the other 3 directions of C are not
          seen in output space, and the gradient let them wander (tuning/combined-bc-constant seed 0:
          C -> [[1.78, 0.23], [-0.53, 1.30]] by t = 400 for a true diag(1, 0.5)). Kept after the bank
          closes too (tried twice), the same case's cost_post rose (1.065 -> 1.149 then, 1.13 -> 1.28 in
          the ninth session): a constant reference excites the one-channel gain poorly.
        - "C" with a one-channel family (channel1, channel2), open or closed: the other three directions of
          C are seen, but they are where the linear model's mismatch with the plant (the tanh term) goes.
          With no sensor change at all, the C that maximises the model's likelihood over 280 pre-shift
          steps is [[1.07, 0.08], [-0.11, 1.00]] (14-20 nats above the true I), so a free C block drifts
          there after any C decision and the estimate reads x1 at 0.92 and x2 at 0.86 of the truth
          (validation/sensor-channel2-050 seeds 0-2: cost_post 1.354 against the oracle's 1.239; the
          true C forced from t = 400 gives 1.238). The one-channel gain alone is unbiased (0.518, 0.511
          for a true 0.5). The uniform family keeps every direction: its one gain is biased too (0.80-0.82
          for a true 0.75) and restricting it cost three tuning cases (docs/reorganisation.md, "ninth
          session"). A rotation ("full") keeps every direction as well.

        None (every direction) otherwise."""
        bank, prior = self.bank, self.prior
        if bank is None or prior is None or not active or bank.anchor is None:
            return None
        if bank.winner == "B+C" and bank.open:
            fam = bank.sensor_family.get("B+C")
        elif bank.winner == "C":
            fam = bank.sensor_family.get("C")
            if fam not in ONE_CHANNEL:
                return None
        else:
            return None
        if fam not in GAIN_ROWS:
            return None
        # the same basis until the bank restarts (a new anchor) or the family or the blocks change
        c = self._basis
        if c is not None and c[0] is bank.anchor and c[1] == fam and c[2] == active:
            return c[3]
        rows = self.model.output_rows()
        v = np.zeros(len(prior.theta0))
        for i in GAIN_ROWS[fam]:
            v[rows[i]] = bank.anchor[rows[i]]
        ia = prior.indices(active)
        in_c = np.zeros(len(v), bool)
        in_c[prior.blocks["C"]] = True
        eye = np.eye(len(ia))
        cols = [eye[:, k] for k, j in enumerate(ia) if not in_c[j]]
        cols.append(v[ia])
        basis = np.array(cols).T
        self._basis = (bank.anchor, fam, active, basis)
        return basis

    def _decoder(self, zm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The model's decoder, followed by the sensor frame T where one stands: x = T (D z + e)."""
        dec = self.model.decoder(zm)
        T = self._frame
        if T is None:
            return dec
        c = self._frame_dec
        if c is None or c[0] is not T or c[1] is not dec[0]:
            D, e, Rx = dec
            c = (T, D, (T @ D, T @ e, T @ Rx @ T.T))
            self._frame_dec = c
        return c[2]

    def _sensor_frame(self, t: int) -> None:
        """The sensor frame: where the C block adapts free in every direction after a sensor decision from
        the model's original sensor (C with the uniform or the general family; B+C once the bank has closed),
        the map T with x = T z that the MPC, the tightening, the back-off and the reported estimate read from
        then on (until the controller reverts to its starting model).

        A C block free in all its directions converges to the sensor that maximises the model's likelihood,
        and that is not the true one even with no sensor change: the linear model's mismatch with the plant
        (the tanh term) leaves C_bias = [[1.07, 0.08], [-0.11, 1.00]] as the likelihood's maximum over 280
        pre-shift steps (14-20 nats above the true I). After a change y = D x the adapted C goes to about
        D C_bias, z to C_bias^-1 x, and the loop tracks a scaled state (tuning/sensor-gain-075: the
        estimate read x1 at 0.92-0.94 and x2 at 0.86-0.89 of the truth). (A, B, C) and (T A T^-1, T B,
        C T^-1) predict y alike, so the filter and the gradient can stay where they are, and only the map
        to the physical state changes: T = C_event^-1 C_bias, C_bias fitted once
        (`sensor_frame.ml_sensor`, ~25 ms) on the `FRAME_SAMPLES` samples before the bank opened, with A
        and B of the model at the event.
        Measured offline: on tuning/sensor-gain-075 the uniform gain's maximum after / before the change is
        0.761 and 0.746 for a true 0.75 (after alone: 0.785-0.792); on tuning/sensor-rotation-15-late the
        general C's C_post C_pre^-1 is within 0.03 of the true rotation (C_post alone: 0.12 off). Only once
        per run, from the original sensor (a window after an earlier sensor adaptation would mix the two),
        and only for the linear model (the deep model's decoder is its own; its estimate's bias after a C
        decision is smaller, 0.97-1.00 on tuning/sensor-gain-075). A one-channel family adapts that channel's gain alone
        (`_sensor_basis`), whose likelihood maximum is unbiased (1.00-1.01 with no change): no frame, nor
        for B+C while the bank is open. B+C after the close (tuning part, linear seeds 0-9):
        `sensor-channel2-050-x2-bound-100` 22 -> 7 violations (seeds that re-decided the channel-2 loss as
        B+C and drifted once C was free), `combined-bc-constant` harm 1.17 -> 1.16, the rest identical."""
        bank = self.bank
        assert bank is not None and self.prior is not None and self._hist is not None
        if self.reverting:
            self._frame, self._frame_key = None, None
            return
        if self._frame is not None or bank.anchor is None or not bank.opened_at:
            return
        w = bank.winner
        if not ((w == "C" and bank.sensor_family.get("C") in ("uniform", "full")) or (w == "B+C" and not bank.open)):
            return           # the C block is not free in every direction (`_sensor_basis`)
        key = (id(bank.anchor), w, bank.sensor_family.get(w))
        if key == self._frame_key:
            return
        self._frame_key = key
        ic = self.prior.blocks["C"]
        if not np.array_equal(bank.anchor[ic], self.prior.theta0[ic]):
            return           # the sensor had moved before this event: no window of the original sensor
        t_open = bank.opened_at[-1]
        rows = [h for h in self._hist if h[0] <= t_open - FRAME_GAP][-FRAME_SAMPLES:]
        if len(rows) < FRAME_SAMPLES // 2:
            return
        m = self.model
        th = bank.anchor
        A = th[self.prior.blocks["A"]].reshape(2, 2)
        B = th[self.prior.blocks["B"]].reshape(2, 1)
        C_ev = th[self.prior.blocks["C"]].reshape(2, 2)
        H = np.array(rows)
        ys, us = H[:, 1:3], H[:, 3]
        C_ml = ml_sensor(C_ev, A, B, m.process_cov(np.zeros(2), 0.0), m.obs_cov(), ys, us)
        T = np.linalg.solve(C_ev, C_ml)
        if np.all(np.isfinite(T)) and np.abs(T - np.eye(2)).max() < 0.25:
            self._frame = T

    def _sensor_backoff(self, beta: np.ndarray) -> np.ndarray:
        """The bound's margin for a sensor gain that the onset supports, or that the bank hedges, and the
        model has not (yet) taken on (`HypothesisBank.backoff_fractions`): where the estimate of x_i reads g / g_now times the true one,
        the box holds the true state while |x_hat_i| <= x_max_i - (1 - g / g_now) x_max_i. Whatever the
        bank's winner: before a decision the data cannot tell this sensor gain from an actuator gain, and
        after a C decision the C block moves at the rate limit. Also for the bank's hedge of a one-channel
        gain loss, which stands after the bank has closed (`HypothesisBank.hedge`). Measured in
        docs/reorganisation.md ("The sensor back-off", "the hedge")."""
        assert self.bank is not None and self.spec.tighten is not None
        frac = self.bank.backoff_fractions(self.model, self._frame)
        if frac is None:
            return beta
        return np.minimum(beta + frac * self.x_max, self.spec.tighten.cap * self.x_max)

    def _recover(self, b: Belief, ref: np.ndarray) -> tuple[QPResult, np.ndarray]:
        """The way out of an input lock-up (state outside the box, |u| at its bound for `lockup_steps`
        steps): the short horizon sees only that pushing harder shrinks the violation now; a plan over
        `recovery_horizon` steps, with the reference beyond the horizon taken as the box's centre, sees
        the detour back into the box. Its first N steps stand for the plan in the record."""
        assert self.spec.safety is not None
        m, NB = self.model, self.spec.safety.recovery_horizon
        if self.backup is None:
            self.backup = BMPC(replace(self.mpc_cfg, horizon=NB), m.nz, m.nx, self.x_max, self.u_max)
        bk = self.backup
        zs, us = bk.linearisation_points(b.mean)
        trans = m.transitions_along(zs, us, 0)
        decs = [self._decoder(b.mean)] * NB if m.constant_decoder else m.decoders_along(zs)
        beta = np.zeros((NB, m.nx))
        if self.spec.tighten is not None:
            beta = tightening(self.spec.tighten, self.x_max, plan_variances(m, b.cov, trans, decs, zs, us),
                              self.monitor.s_bar)
        refl = np.zeros((NB, m.nx))
        refl[:len(ref)] = ref
        res = bk.solve(b.mean, trans, decs, refl, beta, time_invariant=m.time_invariant,
                       constant_decoder=m.constant_decoder)
        N = self.N
        return QPResult(u=res.u, z_plan=res.z_plan[:N], u_plan=res.u_plan[:N], status=res.status, ok=res.ok,
                        iters=res.iters, solve_us=res.solve_us, fallback=res.fallback), beta[:N]

    def step(self, t: int, y: np.ndarray, ref: np.ndarray) -> ControlOutput:
        """y: observation y[t]; ref: (N, nx) physical references for x[t+1..t+N]."""
        t0 = time.perf_counter()
        m = self.model
        if self._hist is not None:
            self._hist.append((t, float(y[0]), float(y[1]), self.u_prev))
        pred = self._prior(t)
        innov = y - pred.o_mean
        s = self.monitor.observe(innov, pred.o_cov)
        # normalised innovation squared e^T S^-1 e / p, smoothed: 1 when the model's predictive is right
        self.nis += self.monitor.smoothing * (1.0 + 2.0 * s.centred / len(y) - self.nis)
        if self.ref is not None:
            self._harm_check(t, y, -s.raw)
        t1 = time.perf_counter()
        alpha = eta = cfi = drift = dnorm = 0.0
        gain = None
        if self.adapt_cfg is not None and self.prior is not None and self.belief is not None:
            active, anchor, goal = self._structure(t, y, s)
            res = adapt_step(self.adapt_cfg, self.prior, self.adapt_state, m, self.belief, self.u_prev, y,
                             t - 1, self.t_event, s.norm, active, anchor, goal, revert=self.reverting,
                             basis=self._sensor_basis(active), innovation=(pred.o_cov, innov))
            m.set_params(res.theta)
            pred = predict(m, self.belief, self.u_prev, t - 1)   # the predictive under theta[t+1]
            gain = kalman_gain(pred) if res.sens is not None else None   # shared with the update below
            self.adapt_state = carry_sensitivity(res.state, res.sens, pred, gain)
            a = res.report
            alpha, eta, cfi, drift, dnorm = a.alpha, a.eta, a.cfi, a.drift, a.delta_norm
        t2 = time.perf_counter()
        self.belief = update(m, pred, y, gain)
        self.y_prev = y
        b = self.belief
        if self._hist is not None:
            self._sensor_frame(t)
        D0, e0, _ = self._decoder(b.mean)
        x_hat = np.dot(D0, b.mean) + e0
        t3 = time.perf_counter()
        # linearise along the previous plan, propagate the covariance, tighten, solve
        zs, us = self.mpc.linearisation_points(b.mean)
        trans = m.transitions_along(zs, us, t)
        if m.constant_decoder:
            decs = [self._decoder(b.mean)] * self.N
        else:
            z_nom = np.empty((self.N, m.nz))
            z = b.mean
            As = getattr(trans, "A", None)   # the stacked form of an `Along` (the same numbers)
            if As is not None and As.shape[1:] == (2, 2):
                # z_{k+1} = A_k z_k + B_k u_k + c_k in Python floats (2 x 2: the filter's arithmetic)
                bu = (trans.B[:, :, 0] * us[:, None]).tolist()  # type: ignore[attr-defined]
                z0, z1 = z.tolist()
                zl = []
                for (a0, a1), (a2, a3), (u0, u1), (c0, c1) in zip(As[:, 0].tolist(), As[:, 1].tolist(), bu,
                                                                    trans.c.tolist()):  # type: ignore[attr-defined]
                    z0, z1 = a0 * z0 + a1 * z1 + u0 + c0, a2 * z0 + a3 * z1 + u1 + c1
                    zl.append((z0, z1))
                z_nom = np.array(zl)
            elif As is not None:
                Bu, cs = trans.B[:, :, 0] * us[:, None], trans.c  # type: ignore[attr-defined]
                for k in range(self.N):
                    z = np.dot(As[k], z) + Bu[k] + cs[k]
                    z_nom[k] = z
            else:
                for k in range(self.N):
                    A, B, c = trans[k]
                    z = np.dot(A, z) + B[:, 0] * us[k] + c
                    z_nom[k] = z
            decs = m.decoders_along(z_nom)
        if self.spec.tighten is not None:
            pv = plan_variances(m, b.cov, trans, decs, zs, us)
            if self.spec.tighten.inflate:
                pv = pv * max(self.nis, 1.0)
            beta = tightening(self.spec.tighten, self.x_max, pv, self.monitor.s_bar)
            if self.bank is not None:
                beta = self._sensor_backoff(beta)
        else:
            beta = np.zeros((self.N, m.nx))
        outside = any(abs(v) > xm for v, xm in zip(x_hat.tolist(), self._x_max_l))
        saturated = abs(self.u_prev) >= self.u_max * (1.0 - 1e-2)
        self._locked = self._locked + 1 if (outside and saturated) else 0
        if self.spec.safety is not None and self._locked >= self.spec.safety.lockup_steps:
            res_qp, beta = self._recover(b, ref)
        else:
            res_qp = self.mpc.solve(b.mean, trans, decs, ref, beta, time_invariant=m.time_invariant,
                                    constant_decoder=m.constant_decoder)
        if m.constant_decoder:
            D, e, _ = decs[0]
            x_plan = np.dot(res_qp.z_plan, D.T) + e
        elif getattr(decs, "D", None) is not None and len(decs) == len(res_qp.z_plan):
            # D_k z_k + e_k over the horizon in one stacked product (the same per-k products)
            x_plan = np.matmul(decs.D, res_qp.z_plan[:, :, None])[:, :, 0] + decs.e  # type: ignore[attr-defined]
        else:
            x_plan = np.array([D @ zk + e for (D, e, _), zk in zip(decs, res_qp.z_plan)])
        t4 = time.perf_counter()
        self.u_prev = res_qp.u
        timing = Timing(filter_us=(t1 - t0 + t3 - t2) * 1e6, adapt_us=(t2 - t1) * 1e6,
                        qp_build_us=(t4 - t3) * 1e6 - res_qp.solve_us, qp_solve_us=res_qp.solve_us,
                        total_us=(t4 - t0) * 1e6)
        scores = self.bank.posterior() if self.bank is not None else None
        return ControlOutput(u=res_qp.u, belief=b, x_hat=x_hat, surprise=s, alpha=alpha, eta=eta, cfi=cfi,
                             drift=drift, delta_norm=dnorm, hypothesis=self.hypothesis, hypothesis_scores=scores,
                             beta=beta, x_plan=x_plan, u_plan=res_qp.u_plan, qp_status=res_qp.status,
                             qp_ok=res_qp.ok, qp_iters=res_qp.iters, fallback=res_qp.fallback, timing=timing)
