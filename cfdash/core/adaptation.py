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

from .models.base import Belief, LatentModel, gauss_logpdf, inv_sym, predict, update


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
    delta_norm: float   # ||Delta_t||, the update direction before alpha and the rate limit
    limited: bool


class Adapter:
    """Rate-limited, surprise-modulated Gauss-Newton ascent on the predictive log-likelihood.

    `active` names the parameter blocks the step may move (None: every block); the others hold
    their values, or return towards `anchor` when it is given (within the same rate limit).
    """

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
        self._idx_cache: dict[tuple, np.ndarray] = {}

    def eta(self, t: int) -> float:
        c = self.cfg
        return c.eta_min + (c.eta_max - c.eta_min) / (1.0 + max(t - self.t_event, 0) / c.decay_steps)

    def _active_idx(self, active: tuple[str, ...]) -> np.ndarray:
        key = tuple(active)
        idx = self._idx_cache.get(key)
        if idx is None:
            idx = np.array(sorted(i for name in active for i in range(self._p)[self.blocks[name]]), dtype=int)
            self._idx_cache[key] = idx
        return idx

    def step(self, model: LatentModel, belief: Belief, u: float, y: np.ndarray, t: int,
             s: SurpriseStats, active: tuple[str, ...] | None = None,
             anchor: np.ndarray | None = None) -> AdaptStep:
        c = self.cfg
        if s.smoothed > c.event_threshold:
            self.t_event = t
        try:
            gi = model.pred_loglik_grad(belief, u, y, t, full=not c.scoring)
        except TypeError:  # a model without the `full` switch
            gi = model.pred_loglik_grad(belief, u, y, t)
        theta = model.get_params()
        Sinv = inv_sym(gi.o_cov)
        JtS = gi.jac.T @ Sinv
        info = JtS @ gi.jac
        self.F = info if self.F is None else (1 - c.info_smoothing) * self.F + c.info_smoothing * info
        score = JtS @ gi.innov if c.scoring else gi.grad
        if active is None:
            g = score - self.Lam * (theta - self.theta0)
            delta = np.linalg.solve(self.F + np.diag(self.Lam) + self._eye, g)
        else:
            # Only the active blocks move (Gauss-Newton on their sub-block); the others hold.
            ia = self._active_idx(active)
            delta = np.zeros(self._p) if anchor is None else anchor - theta
            if len(ia):
                Fa = self.F[np.ix_(ia, ia)] + np.diag(self.Lam[ia])
                ga = score[ia] - self.Lam[ia] * (theta[ia] - self.theta0[ia])
                delta[ia] = np.linalg.solve(Fa, ga)
        eta = self.eta(t)
        alpha = eta / (1.0 + s.norm) if c.policy == "theorem1" else eta
        step = alpha * delta
        dn = float(np.linalg.norm(delta))
        n = alpha * dn
        limited = False
        if c.rate_limit and n > c.epsilon:
            step *= c.epsilon / n
            n = c.epsilon
            limited = True
        model.set_params(theta + step)
        return AdaptStep(alpha=alpha, eta=eta, cfi=n / c.epsilon, drift=n,
                         grad_norm=float(np.linalg.norm(gi.grad)), delta_norm=dn, limited=limited)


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
    def __init__(self, model: LatentModel, active: tuple[str, ...] | None, rate: float, belief: Belief):
        self.model = model
        self.active = active
        cfg = AdaptConfig(eta_min=rate, eta_max=rate, rate_limit=False)
        self.adapter = Adapter(model, cfg) if active else None
        self.belief = belief
        self.score = 0.0
        self.monitor = SurpriseMonitor()


class HypothesisBank:
    """Competing explanations of a surprise, spawned at a surprise event and scored for `window` steps.

    At an event each hypothesis gets a shadow copy of the current model and belief: "none" keeps the
    model as it is, "A" adapts only the dynamics, "C" only the sensor map. Each shadow runs its own
    filter and fast adaptation; its score is the EWMA of log p(o[t+1] | z_t, u_t). The winner (start:
    the current one) changes to a hypothesis whose score beats it by `margin` and every rival
    hypothesis by `separation`; when two explanations fit about equally well the bank keeps the
    current one rather than reorganise on a guess. The bank closes `window` steps after the last
    event, so a quiet regime costs nothing and noise never restructures the model. A dynamics shift
    changes the eigenvalues of the output-space dynamics, which no sensor change (a similarity
    transform) can reproduce, and a sensor change moves the input gain C B, which A alone cannot:
    so the likelihoods separate the two, while the one-step gradient alone cannot.
    """

    def __init__(self, cfg: HypothesisConfig):
        self.cfg = cfg
        self.blocks = dict(cfg.hypotheses)
        self.shadows: dict[str, _Shadow] = {}
        self.winner = "none"
        self.open = False
        self.n = 0
        self.opened_at: list[int] = []
        self.anchor: np.ndarray | None = None

    def active(self) -> tuple[str, ...]:
        return self.blocks.get(self.winner, ())

    def target(self) -> np.ndarray | None:
        """Where the blocks outside the winner go: back to the model at the event, while the bank is
        open and "none" (no reorganisation) explains the data best; otherwise they hold."""
        return self.anchor if (self.open and self.winner == "none") else None

    def start(self, model: LatentModel, belief: Belief, t: int) -> None:
        r = self.cfg.shadow_rate
        self.shadows = {"none": _Shadow(model.clone(), None, r, belief)}
        for name, blocks in self.cfg.hypotheses:
            self.shadows[name] = _Shadow(model.clone(), blocks, r, belief)
        self.open = True
        self.n = 0
        self.opened_at.append(t)
        self.anchor = model.get_params().copy()

    def observe(self, y: np.ndarray, u_prev: float, t: int, t_event: int) -> str:
        if not self.open:
            return self.winner
        if t - t_event > self.cfg.window:
            self.open = False
            self.shadows = {}
            return self.winner
        b_ = self.cfg.score_smoothing
        for sh in self.shadows.values():
            m = sh.model
            pred = predict(m, sh.belief, u_prev, t - 1)
            lp, _, maha = gauss_logpdf(y - pred.o_mean, pred.o_cov)
            sh.score = lp if self.n == 0 else (1 - b_) * sh.score + b_ * lp
            st = sh.monitor.observe(lp, maha, len(y))
            if sh.adapter is not None:
                sh.adapter.step(m, sh.belief, u_prev, y, t - 1, st, sh.active)
                pred = predict(m, sh.belief, u_prev, t - 1)
            sh.belief = update(m, pred, y)
        self.n += 1
        sc = {k: v.score for k, v in self.shadows.items()}
        best = max(sc, key=lambda k: sc[k])
        current = self.winner if self.winner in sc else "none"
        if best != current and sc[best] > sc[current] + self.cfg.margin:
            rivals = [v for k, v in sc.items() if k not in (best, "none")]
            if best == "none" or not rivals or sc[best] > max(rivals) + self.cfg.separation:
                self.winner = best
        return self.winner

    def scores(self) -> dict[str, float]:
        return {k: v.score for k, v in self.shadows.items()}
