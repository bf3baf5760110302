"""The structural bank: which blocks of the model should reorganise after a surprise, decided by data.

What data can tell apart lives in output space. With (A0, B0, C0) the model as it stands when the bank
opens (a later shift is diagnosed against the model already adapted to an earlier one), the samples
(y[t], u[t], y[t+1]) that follow are explained by y[t+1] ~= F y[t] + G u[t], and the model at the event
predicts F0 = C0 A0 C0^-1, G0 = C0 B0. The hypotheses and their output-space families:

    name   adapts   family                                       k (free numbers)
    none   -        F = F0,            G = G0                     0
    gain   -        F = F0,            G = g G0 (g scalar)        1   (loop gain: sensor OR actuator)
    B      B        F = F0,            G free                     2   (actuator gain and routing)
    A      A        F free,            G = G0                     4   (dynamics)
    C      C        F = C A0 C^-1,     G = C B0,  C free          4   (sensor)
    A+B    A, B     F free,            G free                     6   (optional: dynamics and actuator)

Equivalences (exact for a linear model, whatever the data): a sensor change commuting with A0
(C = a I + b A0) leaves F = F0 and moves G anywhere in R^2, so B is nested in C, and a uniform sensor
gain C = g I is the same output-space model as an actuator gain B = g B0 ("gain"); "B+C" spans the same
family as C (F on the similarity orbit of F0, any G), "A+C" the same as A+B; and an A change that keeps
the eigenvalues (a similarity transform of A0) is also a C change. B+C and A+C are therefore not scored
separately. The paper's obs-drift change C0 + dC nearly commutes with A1 (F moves by 0.008, G by 0.028),
so it is nearly an actuator change in output space, and so is a sensor rotation.

How the ambiguities are resolved, by what a wrong choice costs (measured on the tuning suite):
- "gain" wins where G only scales (parsimony: 1 number). Its two explanations ask for opposite
  corrections (an actuator gain: keep x = C^-1 y and re-learn B; a sensor gain: rescale the estimate),
  so the controller keeps its model and reports the diagnosis: adapting B under a sensor gain made the
  loop track y more precisely and x worse (harm 1.11 on sensor-gain-075), adapting C under an actuator
  gain rescales the estimate (harm 2 to 3); keeping the model gives the nominal's behaviour in both.
- C starts `c_prior` = 8 nats behind (posterior odds of e^8 needed): a wrong C rescales the state
  estimate, a wrong A or B where the sensor changed behaves like the nominal model. With 0 nats the
  bank took an eigenvalue-keeping dynamics change for a sensor change (x1 RMSE 0.25, A: 0.17).
- Between nested families that fit equally, the smaller wins by its smaller penalty (parsimony).

Scores: each hypothesis is fitted by least squares (C by Gauss-Newton) and scored by its Gaussian
log-likelihood with the fitted residual covariance minus k/2 log n (BIC: the Laplace approximation of
the log marginal likelihood), plus its log prior (0, or -c_prior for C). `posterior()` normalises
exp(score): the number that goes into every step record. The winner changes to a hypothesis that beats
it by `margin` nats and every rival by `separation` (x4 before `min_steps` samples); the bank closes
`window` steps after the last surprise event. The fits only choose which blocks adapt; the adaptation is
the rate-limited gradient step of `adaptation.adapt_step`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .models.base import LOG2PI, LatentModel

#: hypothesis -> the model blocks it adapts
HYPOTHESIS_BLOCKS: dict[str, tuple[str, ...]] = {
    "none": (), "gain": (), "B": ("B",), "A": ("A",), "C": ("C",), "A+B": ("A", "B"),
}
#: free numbers of each output-space family (the BIC penalty is k/2 log n)
HYPOTHESIS_DOF: dict[str, int] = {"none": 0, "gain": 1, "B": 2, "A": 4, "C": 4, "A+B": 6}


@dataclass(frozen=True)
class HypothesisConfig:
    """Competing structural explanations of a surprise, compared by windowed BIC."""

    hypotheses: tuple[str, ...] = ("none", "gain", "B", "A", "C")
    c_prior: float = 8.0          # nats the sensor hypothesis starts behind (module doc)
    margin: float = 2.0           # nats a hypothesis must gain over the current winner (Bayes factor e^2) ...
    separation: float = 2.0       # ... and over every rival hypothesis (else: ambiguous, keep the winner)
    window: int = 200             # the bank stays open this many steps after the last surprise event
    min_steps: int = 30           # samples before a decision at the plain margin ...
    early_steps: int = 10         # ... before that, from this many on, at 4 x the margin
    restart_surprise: float = 25.0  # a normalised surprise this large restarts an open bank
    max_samples: int = 300        # the fit uses at most the latest this many samples
    every: int = 5                # refit every this many steps
    gn_iters: int = 3             # Gauss-Newton iterations per refit of the sensor hypothesis

    def __post_init__(self) -> None:
        unknown = [h for h in self.hypotheses if h not in HYPOTHESIS_BLOCKS]
        if unknown or "none" not in self.hypotheses:
            raise ValueError(f"hypotheses must include 'none' and come from {list(HYPOTHESIS_BLOCKS)}, "
                             f"got {list(self.hypotheses)}")
        if self.margin < 0 or self.separation < 0 or self.c_prior < 0:
            raise ValueError(f"margin, separation and c_prior must be >= 0, got {self.margin}, "
                             f"{self.separation}, {self.c_prior}")
        if not 1 <= self.early_steps <= self.min_steps <= self.max_samples:
            raise ValueError(f"need 1 <= early_steps <= min_steps <= max_samples, got {self.early_steps}, "
                             f"{self.min_steps}, {self.max_samples}")


def gaussian_loglik(res: np.ndarray) -> float:
    """Max log-likelihood of residuals (n, p) under N(0, S) with S their ML covariance."""
    n, p = res.shape
    S = res.T @ res / n + 1e-12 * np.eye(p)
    return -0.5 * n * (float(np.linalg.slogdet(S)[1]) + p * (1.0 + LOG2PI))


class HypothesisBank:
    """Which part of the model should reorganise? Decided by data, in output coordinates (module doc)."""

    def __init__(self, cfg: HypothesisConfig):
        self.cfg = cfg
        self.winner = "none"
        self.open = False
        self.opened_at: list[int] = []
        self.anchor: np.ndarray | None = None
        self._scores: dict[str, float] = {}
        self._buf: list[tuple[np.ndarray, float, np.ndarray]] = []
        self._last_y: np.ndarray | None = None
        self._c_est: np.ndarray | None = None
        self._k = 0
        self._A0 = self._C0 = np.eye(2)
        self._B0 = np.zeros(2)

    def reset(self) -> None:
        """Close and forget: the controller returned to its starting model."""
        self.open = False
        self.winner = "none"
        self._buf = []
        self._scores = {}

    def active(self) -> tuple[str, ...]:
        return HYPOTHESIS_BLOCKS[self.winner]

    def target(self) -> np.ndarray | None:
        """Where the blocks outside the winner go: back to the model at the event while the bank is
        open (so an early wrong guess is undone); once it closes they hold."""
        return self.anchor if self.open else None

    def start(self, model: LatentModel, y_prev: np.ndarray | None, t: int) -> None:
        """Open (or restart) on a surprise event, against the model as it stands now."""
        A, B, C = model.structural_matrices()
        self._A0, self._B0, self._C0 = A.copy(), B[:, 0].copy(), C.copy()
        self.anchor = model.get_params().copy()
        self._buf = []
        self._last_y = None if y_prev is None else y_prev.copy()
        self._c_est = self._C0.copy()
        self._scores = {}
        self._k = 0
        if not self.open:
            self.winner = "none"     # a new event: the winner is relative to the model as it stands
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
            self._scores = self.fit(*self._arrays())
            self.winner = self.decide(self._scores, self.winner, n)
        return self.winner

    def decide(self, sc: dict[str, float], current: str, n: int) -> str:
        """Switch to the best-scoring hypothesis when it beats the current winner by `margin` and every
        other rival by `separation` (x4 before `min_steps` samples); else keep the current one."""
        best = max(sc, key=lambda k: sc[k])
        cur = current if current in sc else "none"
        need = 1.0 if n >= self.cfg.min_steps else 4.0
        if best == cur or sc[best] <= sc[cur] + need * self.cfg.margin:
            return current
        rivals = [v for k, v in sc.items() if k not in (best, cur, "none")]
        if rivals and sc[best] <= max(rivals) + need * self.cfg.separation:
            return current
        return best

    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        y0 = np.array([b[0] for b in self._buf])
        u = np.array([b[1] for b in self._buf])
        y1 = np.array([b[2] for b in self._buf])
        return y0, u, y1

    def fit(self, y0: np.ndarray, u: np.ndarray, y1: np.ndarray) -> dict[str, float]:
        """Score (nats: log-likelihood - BIC penalty + log prior) of each hypothesis on y1 ~ F y0 + G u."""
        n = len(u)
        A0, B0, C0 = self._A0, self._B0, self._C0
        F0 = C0 @ A0 @ np.linalg.inv(C0)
        G0 = C0 @ B0
        pen = 0.5 * np.log(n)
        hyps = self.cfg.hypotheses
        out: dict[str, float] = {"none": gaussian_loglik(y1 - y0 @ F0.T - np.outer(u, G0))}
        if "gain" in hyps:
            Z = y1 - y0 @ F0.T
            v = np.outer(u, G0)
            k = float(np.sum(v * Z) / max(float(np.sum(v * v)), 1e-12))
            out["gain"] = gaussian_loglik(Z - k * v) - HYPOTHESIS_DOF["gain"] * pen
        if "B" in hyps:
            Z = y1 - y0 @ F0.T
            G = (u @ Z) / max(float(u @ u), 1e-12)
            out["B"] = gaussian_loglik(Z - np.outer(u, G)) - HYPOTHESIS_DOF["B"] * pen
        if "A" in hyps:
            Z = y1 - np.outer(u, G0)
            F, *_ = np.linalg.lstsq(y0, Z, rcond=None)
            out["A"] = gaussian_loglik(Z - y0 @ F) - HYPOTHESIS_DOF["A"] * pen
        if "A+B" in hyps:
            X = np.hstack([y0, u[:, None]])
            W, *_ = np.linalg.lstsq(X, y1, rcond=None)
            out["A+B"] = gaussian_loglik(y1 - X @ W) - HYPOTHESIS_DOF["A+B"] * pen
        if "C" in hyps:
            c = self._gauss_newton(y0, u, y1)
            out["C"] = (gaussian_loglik(self._res_c(c, y0, u, y1).reshape(n, 2)) - HYPOTHESIS_DOF["C"] * pen
                        - self.cfg.c_prior)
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
        """The latest scores (nats) of the hypotheses, {} before the first fit."""
        return dict(self._scores)

    def posterior(self) -> dict[str, float]:
        """P(hypothesis | window) from the scores (the BIC approximation of the evidence times the
        prior): sums to 1. Before a fit or while closed: all mass on the current winner."""
        sc = self._scores
        if not self.open or not sc:
            return {self.winner: 1.0}
        m = max(sc.values())
        w = {k: float(np.exp(v - m)) for k, v in sc.items()}
        tot = sum(w.values())
        return {k: v / tot for k, v in w.items()}
