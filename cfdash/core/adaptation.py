"""Surprise and the bounded, rate-limited online adaptation (SPEC section 3).

Surprise      S_t = -log p_theta(o[t+1] | z_t, u_t)           (raw; negative for a sharp Gaussian)
Normalised    s_t = S_t - E[S_t] = (e^T S^-1 e - p) / 2          (zero mean, unit variance for p = 2)
              S_norm_t = max(s_t, 0); s_bar_t = EWMA of s_t (the signal used for steps and tightening)

Update        theta[t+1] = theta[t] + alpha_t Delta_t,
              Delta_t = F_t^-1 (J_t^T S^-1 e_t - Lambda (theta_t - theta_0))      (Fisher scoring)
where e_t is the innovation, J_t = d(predicted o)/d(theta) is the TOTAL derivative through the belief
(psi_t = d mu_t / d theta is carried by the filter with its gain held fixed: recursive prediction
error), F_t an exponentially weighted Gauss-Newton information J^T S^-1 J, and Lambda a weak
Gaussian prior around the pre-trained theta_0. With this scaling alpha_t = 1 would be a full
recursive-least-squares step; alpha_t acts as the forgetting. Only the blocks chosen by the
`HypothesisBank` (dynamics A or sensor C) move; the others hold, or return to the model at the
last surprise event while the bank is open.

Step size     eta_t = eta_min + (eta_max - eta_min) / (1 + (t - t_event) / decay_steps),
              t_event = the last surprise event (s_bar > `event_threshold`) or structural decision;
policies      'boost':    alpha_t = eta_t                      (surprise raises eta via events)
              'theorem1': alpha_t = eta_t / (1 + S_norm_t)     (the paper's Theorem 1)
Rate limit    if ||alpha_t Delta_t|| > epsilon it is scaled to epsilon, so
              CFI_t = ||theta[t+1] - theta[t]|| / epsilon <= 1 at every step (all of theta counts).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .models.base import LOG2PI, Belief, LatentModel, Predictive, inv_sym, predict


@dataclass(frozen=True)
class AdaptConfig:
    eta_max: float = 0.15
    eta_min: float = 0.01
    decay_steps: float = 40.0
    policy: str = "boost"
    epsilon: float = 0.03
    rate_limit: bool = True
    surprise_smoothing: float = 0.1
    event_threshold: float = 1.0
    info_smoothing: float = 0.05
    prior: dict = field(default_factory=lambda: {"A": 1.0, "B": 100.0, "C": 0.3})
    scoring: bool = True   # Fisher scoring: the mean part J^T S^-1 e of the gradient (see module doc)
    recursive: bool = True  # total derivative through the belief (dmu/dtheta carried by the filter)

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
    delta_norm: float   # ||Delta_t||, the update direction before alpha and the rate limit
    limited: bool
    pred: Predictive    # one-step predictive of o[t+1] under the updated theta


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
        self.psi: np.ndarray | None = None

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
        gi = model.pred_loglik_grad(belief, u, y, t, full=not c.scoring)
        theta = model.get_params()
        Sinv = inv_sym(gi.o_cov)
        J = gi.jac
        sens = None
        if c.recursive and c.scoring and hasattr(model, "sensitivities"):
            # Recursive prediction error: the belief mu_t itself depends on theta; carry
            # psi_t = dmu_t/dtheta through the filter (Kalman gain held fixed, as in RPEM).
            zp, dzp, dCz, A, C = model.sensitivities(belief, u)
            if self.psi is None:
                self.psi = np.zeros((len(zp), self._p))
            dzp = dzp + A @ self.psi
            J = dCz + C @ dzp
            sens = (dzp, dCz)
        JtS = J.T @ Sinv
        info = JtS @ J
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
        pred = predict(model, belief, u, t)   # the predictive under theta[t+1], for the filter too
        if sens is not None:
            K = (inv_sym(pred.o_cov) @ (pred.C @ pred.z_cov)).T
            self.psi = (np.eye(len(K)) - K @ pred.C) @ sens[0] - K @ sens[1]
        return AdaptStep(alpha=alpha, eta=eta, cfi=n / c.epsilon, drift=n, delta_norm=dn, limited=limited,
                         pred=pred)


@dataclass(frozen=True)
class HypothesisConfig:
    """Competing structural explanations of a surprise, compared by windowed likelihood (BIC)."""

    hypotheses: tuple[tuple[str, tuple[str, ...]], ...] = (("A", ("A",)), ("C", ("C",)))
    margin: float = 2.0           # nats a hypothesis must gain over the current winner (Bayes factor e^2) ...
    separation: float = 2.0       # ... and over every rival hypothesis (else: ambiguous, keep the winner)
    window: int = 200             # the bank stays open this many steps after the last surprise event
    min_steps: int = 30           # samples before the first decision ...
    early_steps: int = 10         # ... unless the evidence is overwhelming (4 x margin) after this many
    restart_surprise: float = 25.0  # a normalised surprise this large restarts an open bank
    max_samples: int = 300        # the fit uses at most the latest this many samples
    every: int = 5                # refit every this many steps
    gn_iters: int = 3             # Gauss-Newton iterations per refit of the sensor hypothesis


class HypothesisBank:
    """Which part of the model should reorganise? Decided by data, in output coordinates.

    At a surprise event the bank opens and keeps the samples (y[t], u[t], y[t+1]) that follow. With
    (A0, B0, C0) the model at the event, each hypothesis is fitted to them by least squares in output
    space, where the prediction is y[t+1] ~= F y[t] + G u[t]:

        none   F = C0 A0 C0^-1,  G = C0 B0                 (0 parameters)
        "A"    F free,           G = C0 B0                 (dynamics changed: 4 parameters)
        "C"    F = C A0 C^-1,    G = C B0,  C free         (sensor changed: 4 parameters)

    and scored by its Gaussian log-likelihood with the fitted residual covariance, minus the BIC
    penalty k/2 log n. A dynamics shift moves the eigenvalues of F, which no sensor change (a
    similarity transform) can reproduce; a sensor change moves the input gain G = C B0, which A alone
    cannot: so the fits separate the two where the one-step gradient cannot. The winner changes to
    a hypothesis that beats it by `margin` nats and every rival by `separation`; the bank closes
    `window` steps after the last event, so a quiet regime costs nothing and noise never
    restructures the model. The fits only choose which blocks adapt; the adaptation itself is the
    rate-limited gradient step of `Adapter`.
    """

    def __init__(self, cfg: HypothesisConfig):
        self.cfg = cfg
        self.blocks = dict(cfg.hypotheses)
        self.winner = "none"
        self.open = False
        self.opened_at: list[int] = []
        self.anchor: np.ndarray | None = None
        self._scores: dict[str, float] = {}
        self._buf: list[tuple[np.ndarray, float, np.ndarray]] = []
        self._last_y: np.ndarray | None = None
        self._c_est: np.ndarray | None = None
        self._k = 0

    def active(self) -> tuple[str, ...]:
        return self.blocks.get(self.winner, ())

    def target(self) -> np.ndarray | None:
        """Where the blocks outside the winner go: back to the model at the event while the bank is
        open (so an early wrong guess is undone); once it closes they hold."""
        return self.anchor if self.open else None

    def start(self, model: LatentModel, y_prev: np.ndarray | None, t: int) -> None:
        A, B, C = model.structural_matrices()  # type: ignore[attr-defined]
        self._A0, self._B0, self._C0 = A.copy(), B[:, 0].copy(), C.copy()
        self.anchor = model.get_params().copy()
        self._buf = []
        self._last_y = None if y_prev is None else y_prev.copy()
        self._c_est = self._C0.copy()
        self._scores = {}
        self._k = 0
        self.open = True
        self.opened_at.append(t)

    def observe(self, y: np.ndarray, u_prev: float, t: int, t_event: int) -> str:
        if not self.open:
            return self.winner
        if t - t_event > self.cfg.window:
            self.open = False
            self._buf = []
            return self.winner
        if self._last_y is not None:
            self._buf.append((self._last_y, u_prev, y.copy()))
            if len(self._buf) > self.cfg.max_samples:
                self._buf.pop(0)
        self._last_y = y.copy()
        self._k += 1
        n = len(self._buf)
        if n >= self.cfg.early_steps and self._k % self.cfg.every == 0:
            self._scores = self._fit()
            sc = self._scores
            best = max(sc, key=lambda k: sc[k])
            cur = self.winner if self.winner in sc else "none"
            need = 1.0 if n >= self.cfg.min_steps else 4.0
            if best != cur and sc[best] > sc[cur] + need * self.cfg.margin:
                rivals = [v for k, v in sc.items() if k not in (best, "none")]
                if best == "none" or not rivals or sc[best] > max(rivals) + need * self.cfg.separation:
                    self.winner = best
        return self.winner

    @staticmethod
    def _loglik(res: np.ndarray) -> float:
        n = len(res)
        S = res.T @ res / n + 1e-12 * np.eye(res.shape[1])
        return -0.5 * n * (float(np.log(np.linalg.det(S))) + res.shape[1] * (1.0 + LOG2PI))

    def _fit(self) -> dict[str, float]:
        y0 = np.array([b[0] for b in self._buf])
        u = np.array([b[1] for b in self._buf])
        y1 = np.array([b[2] for b in self._buf])
        n = len(u)
        A0, B0, C0 = self._A0, self._B0, self._C0
        pen = 0.5 * 4 * np.log(n)
        out: dict[str, float] = {}
        F0 = C0 @ A0 @ np.linalg.inv(C0)
        out["none"] = self._loglik(y1 - y0 @ F0.T - np.outer(u, C0 @ B0))
        if "A" in self.blocks:
            Z = y1 - np.outer(u, C0 @ B0)
            F, *_ = np.linalg.lstsq(y0, Z, rcond=None)
            out["A"] = self._loglik(Z - y0 @ F) - pen
        if "C" in self.blocks:
            c = self._gauss_newton(y0, u, y1)
            out["C"] = self._loglik(self._res_c(c, y0, u, y1).reshape(n, 2)) - pen
        return out

    def _res_c(self, c: np.ndarray, y0: np.ndarray, u: np.ndarray, y1: np.ndarray) -> np.ndarray:
        C = c.reshape(2, 2)
        F = C @ self._A0 @ np.linalg.inv(C)
        return (y1 - y0 @ F.T - np.outer(u, C @ self._B0)).ravel()

    def _gauss_newton(self, y0: np.ndarray, u: np.ndarray, y1: np.ndarray) -> np.ndarray:
        c = self._c_est.ravel().copy() if self._c_est is not None else self._C0.ravel().copy()
        h = 1e-6
        for _ in range(self.cfg.gn_iters):
            r = self._res_c(c, y0, u, y1)
            J = np.empty((len(r), 4))
            for i in range(4):
                cp = c.copy()
                cp[i] += h
                J[:, i] = (self._res_c(cp, y0, u, y1) - r) / h
            step, *_ = np.linalg.lstsq(J, -r, rcond=None)
            c = c + step
            if abs(np.linalg.det(c.reshape(2, 2))) < 1e-3:   # keep C invertible
                c = self._C0.ravel().copy()
                break
        self._c_est = c.reshape(2, 2)
        return c

    def scores(self) -> dict[str, float]:
        return dict(self._scores)
