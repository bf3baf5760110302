"""The structural bank: which block of the model should reorganise after a surprise, decided by data."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .models.base import LOG2PI, LatentModel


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
        A, B, C = model.structural_matrices()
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
        """The latest penalised log-likelihoods (nats) of the hypotheses, {} before the first fit."""
        return dict(self._scores)

    def posterior(self) -> dict[str, float]:
        """P(hypothesis | window) from the penalised log-likelihoods (BIC weights, flat prior): sums
        to 1. Before a fit or while closed: all mass on the current winner."""
        sc = self._scores
        if not self.open or not sc:
            return {self.winner: 1.0}
        m = max(sc.values())
        w = {k: float(np.exp(v - m)) for k, v in sc.items()}
        tot = sum(w.values())
        return {k: v / tot for k, v in w.items()}
