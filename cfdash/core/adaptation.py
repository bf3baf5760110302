"""Surprise and the bounded, rate-limited online adaptation (SPEC section 3).

Surprise      S_t = -log p_theta(o[t+1] | z_t, u_t)           (raw; negative for a sharp Gaussian)
Normalised    s_t = S_t - E[S_t] = (e^T S^-1 e - p) / 2          (zero mean, unit variance for p = 2)
              S_norm_t = max(s_t, 0); s_bar_t = EWMA of s_t (the signal used for steps and tightening)

Update        theta[t+1] = theta[t] + alpha_t Delta_t,
              Delta_t = F_t^-1 (grad log p - Lambda (theta_t - theta_0))
where F_t is an exponentially weighted Gauss-Newton information (J^T S^-1 J + Lambda) and Lambda a
weak Gaussian prior around the pre-trained theta_0: it only decides the directions the data leave
free (the similarity transforms that make an A-shift and a C-shift look alike in output space).
With this scaling alpha_t = 1 would be a full recursive-least-squares step; alpha_t is the forgetting.

Step size     eta_t = eta_min + (eta_max - eta_min) / (1 + (t - t_event) / decay_steps),
              t_event = the last step where s_bar exceeded `event_threshold` (a surprise event);
policies      'boost':    alpha_t = eta_t                      (surprise raises eta via events)
              'theorem1': alpha_t = eta_t / (1 + S_norm_t)     (the paper's Theorem 1)
Rate limit    if ||alpha_t Delta_t|| > epsilon it is scaled to epsilon, so
              CFI_t = ||theta[t+1] - theta[t]|| / epsilon <= 1 at every step (all of theta counts).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .models.base import Belief, LatentModel


@dataclass(frozen=True)
class AdaptConfig:
    eta_max: float = 0.15
    eta_min: float = 0.01
    decay_steps: float = 40.0
    policy: str = "boost"
    epsilon: float = 0.01
    rate_limit: bool = True
    surprise_smoothing: float = 0.1
    event_threshold: float = 1.0
    info_smoothing: float = 0.05
    prior: dict = field(default_factory=lambda: {"A": 1.0, "B": 100.0, "C": 5.0})
    scoring: bool = True   # Fisher scoring: the mean part J^T S^-1 e of the gradient (see module doc)

    def __post_init__(self) -> None:
        if not 0.0 < self.eta_min <= self.eta_max <= 0.15 + 1e-12:
            raise ValueError(f"need 0 < eta_min <= eta_max <= 0.15, got {self.eta_min}, {self.eta_max}")
        if self.policy not in ("boost", "theorem1", "constant"):
            raise ValueError(f"policy must be 'boost', 'theorem1' or 'constant', got {self.policy!r}")
        if self.epsilon <= 0:
            raise ValueError(f"epsilon must be > 0, got {self.epsilon}")
        if not 0.0 < self.surprise_smoothing <= 1.0 or not 0.0 < self.info_smoothing <= 1.0:
            raise ValueError("smoothing factors must be in (0, 1]")


@dataclass(frozen=True)
class SurpriseStats:
    raw: float
    norm: float
    centred: float
    smoothed: float


class SurpriseMonitor:
    """Raw, normalised and smoothed surprise from the predictive log-density."""

    def __init__(self, smoothing: float = 0.1):
        self.beta = smoothing
        self.s_bar = 0.0

    def observe(self, logp: float, maha: float, p: int) -> SurpriseStats:
        raw = -logp
        centred = 0.5 * (maha - p)
        self.s_bar = (1.0 - self.beta) * self.s_bar + self.beta * centred
        return SurpriseStats(raw, max(centred, 0.0), centred, self.s_bar)


@dataclass(frozen=True)
class AdaptStep:
    alpha: float
    eta: float
    cfi: float
    drift: float
    grad_norm: float
    limited: bool


class Adapter:
    """Rate-limited, surprise-modulated Gauss-Newton ascent on the predictive log-likelihood.

    `active` names the parameter blocks the step may move; the other blocks are held to the
    pre-trained values by a strong prior (they are pulled back, within the same rate limit).
    """

    FROZEN_PRECISION = 1e6

    def __init__(self, model: LatentModel, cfg: AdaptConfig):
        self.cfg = cfg
        self.theta0 = model.get_params().copy()
        p = len(self.theta0)
        self.blocks = model.param_blocks()
        lam = np.zeros(p)
        for name, sl in self.blocks.items():
            lam[sl] = cfg.prior.get(name, 1.0)
        self.Lam = lam
        self.F: np.ndarray | None = None
        self.t_event = -10**9
        self._p = p
        self._eye = 1e-9 * np.eye(p)

    def eta(self, t: int) -> float:
        c = self.cfg
        return c.eta_min + (c.eta_max - c.eta_min) / (1.0 + max(t - self.t_event, 0) / c.decay_steps)

    def _lam(self, active: tuple[str, ...] | None) -> np.ndarray:
        if active is None:
            return self.Lam
        lam = np.full(self._p, self.FROZEN_PRECISION)
        for name in active:
            lam[self.blocks[name]] = self.Lam[self.blocks[name]]
        return lam

    def step(self, model: LatentModel, belief: Belief, u: float, y: np.ndarray, t: int,
             s: SurpriseStats, active: tuple[str, ...] | None = None) -> AdaptStep:
        c = self.cfg
        if s.smoothed > c.event_threshold:
            self.t_event = t
        gi = model.pred_loglik_grad(belief, u, y, t)
        theta = model.get_params()
        lam = self._lam(active)
        Sinv = np.linalg.inv(gi.o_cov)
        info = gi.jac.T @ Sinv @ gi.jac
        self.F = info if self.F is None else (1 - c.info_smoothing) * self.F + c.info_smoothing * info
        score = gi.jac.T @ (Sinv @ gi.innov) if c.scoring else gi.grad
        if active is not None:
            mask = lam < self.FROZEN_PRECISION
            score = np.where(mask, score, 0.0)
        g = score - lam * (theta - self.theta0)
        delta = np.linalg.solve(self.F + np.diag(lam) + self._eye, g)
        eta = self.eta(t)
        alpha = eta / (1.0 + s.norm) if c.policy == "theorem1" else eta
        step = alpha * delta
        n = float(np.linalg.norm(step))
        limited = False
        if c.rate_limit and n > c.epsilon:
            step *= c.epsilon / n
            n = c.epsilon
            limited = True
        model.set_params(theta + step)
        return AdaptStep(alpha=alpha, eta=eta, cfi=n / c.epsilon, drift=n,
                         grad_norm=float(np.linalg.norm(gi.grad)), limited=limited)


@dataclass(frozen=True)
class HypothesisConfig:
    """Competing structural explanations of a change, scored by predictive likelihood."""

    hypotheses: tuple[tuple[str, tuple[str, ...]], ...] = (("A", ("A",)), ("C", ("C",)))
    shadow_rate: float = 0.05     # constant gain of the shadow estimators (memory ~ 1/rate steps)
    score_smoothing: float = 0.02  # EWMA of the log-likelihood per step (memory ~ 50 steps)
    margin: float = 0.1           # nats/step a hypothesis must gain over the current winner
    separation: float = 0.4       # ... and over every rival hypothesis (else: ambiguous, keep the winner)
    window: int = 200             # the winner may change only this many steps after a surprise event


class _Shadow:
    def __init__(self, model: LatentModel, active: tuple[str, ...] | None, rate: float):
        self.model = model
        self.active = active
        cfg = AdaptConfig(eta_min=rate, eta_max=rate, rate_limit=False)
        self.adapter = Adapter(model, cfg) if active else None
        self.belief: Belief | None = None
        self.score = 0.0
        self.monitor = SurpriseMonitor()


class HypothesisBank:
    """Shadow models, one per hypothesis plus the frozen pre-trained one ("none").

    Each shadow runs its own filter and, for a hypothesis, its own fast adaptation of only that
    hypothesis' blocks; its score is the EWMA of log p(o[t+1] | z_t, u_t). The winner is the
    hypothesis whose score beats the current winner by `margin` and every rival hypothesis by
    `separation` (start: "none"); when two explanations fit about equally well the bank keeps the
    current one rather than reorganise on a guess. The choice is open only for `window` steps after a
    surprise event, so noise in a quiet regime never restructures the model. A dynamics shift
    changes the eigenvalues of the output-space dynamics, which no sensor change (a similarity
    transform) can reproduce, and a sensor change moves the input gain C B, which A alone cannot:
    so the likelihoods separate the two, while the gradient alone cannot.
    """

    def __init__(self, model: LatentModel, cfg: HypothesisConfig):
        from .models.base import predict as _p, update as _u

        self._predict, self._update = _p, _u
        self.cfg = cfg
        self.shadows: dict[str, _Shadow] = {"none": _Shadow(model.clone(), None, cfg.shadow_rate)}
        for name, blocks in cfg.hypotheses:
            self.shadows[name] = _Shadow(model.clone(), blocks, cfg.shadow_rate)
        self.blocks = dict(cfg.hypotheses)
        self.winner = "none"
        self.n = 0

    def active(self) -> tuple[str, ...]:
        return self.blocks.get(self.winner, ())

    def observe(self, y: np.ndarray, u_prev: float, t: int, t_event: int = -10**9) -> str:
        from .models.base import Predictive

        b_ = self.cfg.score_smoothing
        for sh in self.shadows.values():
            m = sh.model
            if sh.belief is None:
                b0 = m.initial_belief()
                C, d = m.observation(b0.mean, t)
                S = C @ b0.cov @ C.T + m.obs_cov()
                sh.belief = self._update(m, Predictive(b0.mean, b0.cov, C @ b0.mean + d, S, C), y)
                continue
            pred = self._predict(m, sh.belief, u_prev, t - 1)
            from .models.base import gauss_logpdf

            lp, _, maha = gauss_logpdf(y - pred.o_mean, pred.o_cov)
            sh.score = lp if self.n == 1 else (1 - b_) * sh.score + b_ * lp
            st = sh.monitor.observe(lp, maha, len(y))
            if sh.adapter is not None:
                sh.adapter.step(m, sh.belief, u_prev, y, t - 1, st, sh.active)
                pred = self._predict(m, sh.belief, u_prev, t - 1)
            sh.belief = self._update(m, pred, y)
        self.n += 1
        sc = {k: v.score for k, v in self.shadows.items()}
        best = max(sc, key=lambda k: sc[k])
        open_ = 0 <= t - t_event <= self.cfg.window
        if open_ and best != self.winner and sc[best] > sc[self.winner] + self.cfg.margin:
            rivals = [v for k, v in sc.items() if k not in (best, "none")]
            if best == "none" or not rivals or sc[best] > max(rivals) + self.cfg.separation:
                self.winner = best
        return self.winner

    def scores(self) -> dict[str, float]:
        return {k: v.score for k, v in self.shadows.items()}
