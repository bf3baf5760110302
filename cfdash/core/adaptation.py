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
    """Rate-limited, surprise-modulated Gauss-Newton ascent on the predictive log-likelihood."""

    def __init__(self, model: LatentModel, cfg: AdaptConfig):
        self.cfg = cfg
        self.theta0 = model.get_params().copy()
        p = len(self.theta0)
        lam = np.zeros(p)
        for name, sl in model.param_blocks().items():
            lam[sl] = cfg.prior.get(name, 1.0)
        self.Lam = lam
        self.F: np.ndarray | None = None
        self.t_event = -10**9
        self._p = p

    def eta(self, t: int) -> float:
        c = self.cfg
        return c.eta_min + (c.eta_max - c.eta_min) / (1.0 + max(t - self.t_event, 0) / c.decay_steps)

    def step(self, model: LatentModel, belief: Belief, u: float, y: np.ndarray, t: int,
             s: SurpriseStats) -> AdaptStep:
        c = self.cfg
        if s.smoothed > c.event_threshold:
            self.t_event = t
        gi = model.pred_loglik_grad(belief, u, y, t)
        theta = model.get_params()
        Sinv = np.linalg.inv(gi.o_cov)
        info = gi.jac.T @ Sinv @ gi.jac + np.diag(self.Lam)
        self.F = info if self.F is None else (1 - c.info_smoothing) * self.F + c.info_smoothing * info
        g = gi.grad - self.Lam * (theta - self.theta0)
        delta = np.linalg.solve(self.F + 1e-9 * np.eye(self._p), g)
        eta = self.eta(t)
        if c.policy == "theorem1":
            alpha = eta / (1.0 + s.norm)
        else:
            alpha = eta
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
