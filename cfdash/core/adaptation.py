"""Bounded, rate-limited online adaptation (SPEC section 3), as a pure step.

Update        theta[t+1] = theta[t] + alpha_t Delta_t,
              Delta_t = F_t^-1 (J_t^T S^-1 e_t - Lambda (theta_t - theta_0))      (Fisher scoring)
where e_t is the innovation, J_t = d(predicted o)/d(theta) is the TOTAL derivative through the belief
(psi_t = d mu_t / d theta is carried by the filter with its gain held fixed: recursive prediction
error), F_t an exponentially weighted Gauss-Newton information J^T S^-1 J, and Lambda a weak
Gaussian prior around the pre-trained theta_0. With this scaling alpha_t = 1 would be a full
recursive-least-squares step; alpha_t acts as the forgetting. Only the `active` blocks move (the
structural bank's choice); the others hold, or return towards `anchor` within the same rate limit.

Step size     eta_t = eta_min + (eta_max - eta_min) / (1 + (t - t_event) / decay_steps),
              t_event is owned by the controller (the last surprise event or structural decision);
policies      'boost':    alpha_t = eta_t                      (surprise raises eta via events)
              'theorem1': alpha_t = eta_t / (1 + S_norm_t)     (the paper's Theorem 1)
              'constant': alpha_t = eta_max                    (no schedule: an ablation)
Rate limit    if ||alpha_t Delta_t||_2 > epsilon it is scaled to epsilon, so
              CFI_t = ||theta[t+1] - theta[t]||_2 / epsilon <= 1 at every step (all of theta counts).

`adapt_step` reads the model at its current theta and returns the new theta, the new adapter state
and the step's report; it changes nothing. The controller applies theta, predicts under it, and
closes the step with `carry_sensitivity`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ._fastnp import ul as _ul
from .models.base import Belief, LatentModel, Predictive, fast_init, inv_sym, kalman_gain

_dot = np.dot
_solve1 = getattr(_ul, "solve1", None)


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.linalg.solve(a, b) for a square a and a vector b, bit for bit; a singular or non-finite
    system goes through np.linalg.solve itself (its LinAlgError)."""
    if _solve1 is not None:
        x = _solve1(a, b, signature="dd->d")
        if math.isfinite(x.sum()):   # every entry finite (else np.linalg.solve decides, as before)
            return x
    return np.linalg.solve(a, b)

POLICIES = ("boost", "theorem1", "constant")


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
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {list(POLICIES)}, got {self.policy!r}")
        if self.epsilon <= 0:
            raise ValueError(f"epsilon must be > 0, got {self.epsilon}")
        if self.decay_steps <= 0:
            raise ValueError(f"decay_steps must be > 0, got {self.decay_steps}")
        if not 0.0 < self.surprise_smoothing <= 1.0 or not 0.0 < self.info_smoothing <= 1.0:
            raise ValueError(f"smoothing factors must be in (0, 1], got {self.surprise_smoothing}, "
                             f"{self.info_smoothing}")


@dataclass(frozen=True)
class AdaptPrior:
    """theta_0 (p,), the prior precision diagonal Lambda (p,) and the named blocks of theta."""

    theta0: np.ndarray
    lam: np.ndarray
    blocks: dict[str, slice]
    _idx: dict = field(default_factory=dict, compare=False, repr=False)

    @staticmethod
    def from_model(model: LatentModel, cfg: AdaptConfig) -> AdaptPrior:
        theta0 = model.get_params().copy()
        blocks = model.param_blocks()
        lam = np.zeros(len(theta0))
        for name, sl in blocks.items():
            lam[sl] = cfg.prior.get(name, 1.0)
        return AdaptPrior(theta0, lam, blocks)

    def indices(self, active: tuple[str, ...]) -> np.ndarray:
        """Indices of theta in the named blocks (cached: the same few tuples recur every step)."""
        return self._sub(active)[0]

    def _sub(self, active: tuple[str, ...]) -> tuple:
        """(indices, their sub-block selector, diag(lam) on them, lam and theta0 on them, their selector in a
        vector), cached per tuple. Contiguous indices (every block tuple of the families here) select by
        slices (views of the same numbers), others by np.ix_ and the index array."""
        got = self._idx.get(active)
        if got is None:
            p = len(self.theta0)
            idx = np.array(sorted(i for name in active for i in range(p)[self.blocks[name]]), dtype=int)
            if len(idx) and idx[-1] - idx[0] + 1 == len(idx):
                sel: slice | np.ndarray = slice(int(idx[0]), int(idx[-1]) + 1)
                ix: tuple = (sel, sel)
            else:
                sel, ix = idx, np.ix_(idx, idx)
            got = (idx, ix, np.diag(self.lam[idx]), self.lam[idx], self.theta0[idx], sel)
            self._idx[active] = got
        return got


@fast_init
@dataclass(frozen=True)
class AdaptState:
    """What the adaptation carries between steps."""

    F: np.ndarray | None = None     # smoothed Gauss-Newton information (p, p)
    psi: np.ndarray | None = None   # d mu_t / d theta (nz, p), the belief's sensitivity


@fast_init
@dataclass(frozen=True)
class AdaptReport:
    alpha: float
    eta: float
    cfi: float
    drift: float        # ||theta[t+1] - theta[t]||_2
    delta_norm: float   # ||Delta_t||_2, the direction before alpha and the rate limit
    limited: bool       # the rate limit scaled the step


@fast_init
@dataclass(frozen=True)
class AdaptResult:
    theta: np.ndarray
    state: AdaptState
    report: AdaptReport
    sens: tuple[np.ndarray, np.ndarray] | None   # (d zpred/d theta, d(C z)/d theta) for carry_sensitivity


def step_size(cfg: AdaptConfig, t: int, t_event: int, s_norm: float) -> tuple[float, float]:
    """(eta_t, alpha_t) of the module docstring."""
    eta = cfg.eta_min + (cfg.eta_max - cfg.eta_min) / (1.0 + max(t - t_event, 0) / cfg.decay_steps)
    if cfg.policy == "theorem1":
        return eta, eta / (1.0 + s_norm)
    if cfg.policy == "constant":
        return cfg.eta_max, cfg.eta_max
    return eta, eta


def _norm(v: np.ndarray) -> float:
    """np.linalg.norm of a vector, bit for bit (it is sqrt(v.dot(v)) there too)."""
    return math.sqrt(float(v.dot(v)))


def rate_limit(step: np.ndarray, epsilon: float) -> tuple[np.ndarray, float, bool]:
    """Scale `step` onto the 2-norm ball of radius epsilon if it lies outside: (step, norm, limited)."""
    n = _norm(step)
    if n > epsilon:
        return step * (epsilon / n), epsilon, True
    return step, n, False


def adapt_step(cfg: AdaptConfig, prior: AdaptPrior, state: AdaptState, model: LatentModel, belief: Belief,
               u: float, y: np.ndarray, t: int, t_event: int, s_norm: float,
               active: tuple[str, ...] | None = None, anchor: np.ndarray | None = None,
               goal: np.ndarray | None = None, revert: bool = False,
               basis: np.ndarray | None = None,
               innovation: tuple[np.ndarray, np.ndarray] | None = None) -> AdaptResult:
    """One adaptation step at time t (belief over z_t, input u_t, observation y = o[t+1]).
    `goal` (p,), where given: the active blocks move toward it (the structural bank's batch fit)
    instead of along the Gauss-Newton direction, within the same step size and rate limit.
    `revert`: the do-no-harm return. All of theta goes back to theta_0 along a straight line at the
    rate limit (alpha = 1: it arrives exactly, in ceil(||theta - theta_0|| / epsilon) steps, or at once
    without the rate limit; the step-size schedule would make the approach geometric, with no end).
    `innovation`: (S, e) of the filter's predictive of y under the current theta from this belief and u, when
    the caller has it (the controller's prior): then the model's `pred_innovation` is not recomputed."""
    theta = model.get_params()
    p = len(theta)
    sens = None
    if cfg.recursive and cfg.scoring and model.has_sensitivities:
        # Recursive prediction error: the belief mu_t itself depends on theta; carry
        # psi_t = dmu_t/dtheta through the filter (Kalman gain held fixed, as in RPEM).
        # (Only the predictive covariance and the innovation of pred_loglik_grad are needed here.)
        o_cov, innov = innovation if innovation is not None else model.pred_innovation(belief, u, y, t)
        Sinv = inv_sym(o_cov)
        zp, dzp, dCz, A, C = model.sensitivities(belief, u)
        psi = state.psi if state.psi is not None else np.zeros((len(zp), p))
        dzp = dzp + _dot(A, psi)
        J = dCz + _dot(C, dzp)
        sens = (dzp, dCz)
        grad = None
    else:
        gi = model.pred_loglik_grad(belief, u, y, t, full=not cfg.scoring)
        o_cov, innov, grad = gi.o_cov, gi.innov, gi.grad
        Sinv = inv_sym(o_cov)
        J = gi.jac
    JtS = _dot(J.T, Sinv)
    info = _dot(JtS, J)
    F = info if state.F is None else (1 - cfg.info_smoothing) * state.F + cfg.info_smoothing * info
    score = _dot(JtS, innov) if cfg.scoring else grad
    lam = prior.lam
    if active is None:
        g = score - lam * (theta - prior.theta0)
        delta = np.linalg.solve(F + np.diag(lam) + 1e-9 * np.eye(p), g)
    else:
        # only the active blocks move (Gauss-Newton on their sub-block); the others hold or go to anchor
        ia, ix, lam_diag, lam_a, theta0_a, sel = prior._sub(tuple(active))
        delta = np.zeros(p) if anchor is None else anchor - theta
        if len(ia) and goal is not None:
            delta[sel] = goal[sel] - theta[sel]
        elif len(ia):
            Fa = F[ix] + lam_diag
            ga = score[sel] - lam_a * (theta[sel] - theta0_a)  # type: ignore[index]
            if basis is None:
                delta[sel] = _solve(Fa, ga)
            else:   # Gauss-Newton within the span of basis' columns (len(ia), k)
                delta[sel] = basis @ np.linalg.solve(basis.T @ Fa @ basis, basis.T @ ga)
    eta, alpha = step_size(cfg, t, t_event, s_norm)
    if revert:
        delta, alpha = prior.theta0 - theta, 1.0
    dn = _norm(delta)
    if cfg.rate_limit:
        step, n, limited = rate_limit(alpha * delta, cfg.epsilon)
    else:
        step, n, limited = alpha * delta, alpha * dn, False
    report = AdaptReport(alpha=alpha, eta=eta, cfi=n / cfg.epsilon, drift=n, delta_norm=dn, limited=limited)
    return AdaptResult(theta + step, AdaptState(F, state.psi), report, sens)


def carry_sensitivity(state: AdaptState, sens: tuple[np.ndarray, np.ndarray] | None,
                      pred: Predictive, gain: tuple[np.ndarray, np.ndarray] | None = None) -> AdaptState:
    """psi_{t+1} = (I - K C) dzpred/dtheta - K d(Cz)/dtheta, with the gain K of the predictive under
    theta[t+1] (the filter's next update uses that same predictive; `gain` = kalman_gain(pred))."""
    if sens is None:
        return state
    K, IKC = gain if gain is not None else kalman_gain(pred)
    psi = _dot(IKC, sens[0]) - _dot(K, sens[1])
    return AdaptState(state.F, psi)
