"""Linear-Gaussian latent SSM (the paper's simulation variant) and its offline pre-training.

    z[t+1] = A z[t] + B u[t] + w,  w ~ N(0, Q)
    o[t]   = C z[t] + v,           v ~ N(0, R)
    x[t]   = D z[t]                (decoder; D = I because physical states supervise it offline)

theta = (vec A, vec B, vec C), row-major: 4 + 2 + 4 = 10 numbers, the parameters the paper adapts.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..scenario import Scenario
from .base import Belief, GradInfo, LatentModel, gauss_logpdf, inv_sym

_dot = np.dot


class LinearModel(LatentModel):
    family = "linear"
    adaptive = True
    time_invariant = True
    constant_decoder = True
    memo_covariances = True

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray):
        self.A, self.B, self.C = A.astype(float).copy(), B.astype(float).copy(), C.astype(float).copy()
        self.Q, self.R = Q.astype(float).copy(), R.astype(float).copy()
        self._zero2 = np.zeros(2)
        self._eye = np.eye(2)
        self._Rx = np.zeros((2, 2))
        self._set: tuple[bytes, np.ndarray, np.ndarray, np.ndarray] | None = None   # the last `set_params`

    def transition(self, z, u, t):
        return self.A, self.B, self._zero2

    def process_cov(self, z, u):
        return self.Q

    def observation(self, z, t):
        return self.C, self._zero2

    def obs_cov(self):
        return self.R

    def decoder(self, z):
        return self._eye, self._zero2, self._Rx

    def transitions_along(self, zs, us, t):
        item = (self.A, self.B, self._zero2)
        return [item] * len(us)

    def decoders_along(self, zs):
        item = (self._eye, self._zero2, self._Rx)
        return [item] * len(zs)

    def get_params(self) -> np.ndarray:
        return np.concatenate((self.A, self.B, self.C), axis=None)   # each flattened, row-major

    def set_params(self, theta: np.ndarray) -> None:
        """A theta with the same bits as the model's keeps its arrays: a step that moves nothing (no
        block active, 35-70 % of a cf run's steps) then leaves the model steady for the filter's and the
        tightening's memos (`base._steady`, keyed on the arrays' identity), the same numbers either way."""
        tb = theta.tobytes()
        last = self._set
        if last is not None and last[0] == tb and last[1] is self.A and last[2] is self.B and last[3] is self.C:
            return
        if last is None and tb == self.get_params().tobytes():
            self._set = (tb, self.A, self.B, self.C)   # (so later calls compare bytes, not a new concatenation)
            return
        self.A = theta[0:4].reshape(2, 2).copy()
        self.B = theta[4:6].reshape(2, 1).copy()
        self.C = theta[6:10].reshape(2, 2).copy()
        self._set = (tb, self.A, self.B, self.C)   # what this call wrote (a later assignment shows as new arrays)

    def param_blocks(self) -> dict[str, slice]:
        return {"A": slice(0, 4), "B": slice(4, 6), "C": slice(6, 10)}

    def structural_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.A, self.B, self.C

    def sensitivities(self, belief: Belief, u: float):
        """zp = A mu + B u with d zp/d theta (belief fixed) and d(C z)/d theta at z = zp; and A, C."""
        mu = belief.mean
        zp = _dot(self.A, mu) + self.B[:, 0] * u
        dzp = np.zeros((2, 10))
        dzp[0, 0:2] = mu
        dzp[1, 2:4] = mu
        dzp[0, 4] = u
        dzp[1, 5] = u
        dCz = np.zeros((2, 10))
        dCz[0, 6:8] = zp
        dCz[1, 8:10] = zp
        return zp, dzp, dCz, self.A, self.C

    def pred_innovation(self, belief: Belief, u: float, y: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(S, e) exactly as `pred_loglik_grad` computes them."""
        A, C = self.A, self.C
        zp = _dot(A, belief.mean) + self.B[:, 0] * u
        S = _dot(_dot(C, _dot(_dot(A, belief.cov), A.T) + self.Q), C.T) + self.R
        return S, y - _dot(C, zp)

    def pred_loglik_grad(self, belief: Belief, u: float, y: np.ndarray, t: int, full: bool = True) -> GradInfo:
        """Exact gradient of log N(y; C(A mu + B u), C (A P A^T + Q) C^T + R) in theta.

        With zp = A mu + B u, Sp = A P A^T + Q, S = C Sp C^T + R, e = y - C zp, g = S^-1 e and
        W = (g g^T - S^-1) / 2:  d/dC = g zp^T + 2 W C Sp,  d/dA = C^T g mu^T + 2 C^T W C A P,
        d/dB = C^T g u.
        """
        A, B, C = self.A, self.B, self.C
        mu, P = belief.mean, belief.cov
        zp = A @ mu + B[:, 0] * u
        Sp = A @ P @ A.T + self.Q
        S = C @ Sp @ C.T + self.R
        e = y - C @ zp
        logp, g, _ = gauss_logpdf(e, S)
        # Jacobian of the predicted mean m = C (A mu + B u) in theta (row-major vec):
        # dm/dA_ij = C[:, i] mu_j, dm/dB_i = C[:, i] u, dm/dC_ij = e_i zp_j
        jac = np.zeros((2, 10))
        jac[:, 0:4] = np.einsum("ai,j->aij", C, mu).reshape(2, 4)
        jac[:, 4:6] = C * u
        jac[0, 6:8] = zp
        jac[1, 8:10] = zp
        if not full:
            return GradInfo(logp, jac.T @ g, jac, S, e)
        Sinv = inv_sym(S)
        W = 0.5 * (np.outer(g, g) - Sinv)
        CtW = C.T @ W
        gA = np.outer(C.T @ g, mu) + 2.0 * CtW @ C @ A @ P
        gB = (C.T @ g) * u
        gC = np.outer(g, zp) + 2.0 * W @ C @ Sp
        grad = np.concatenate([gA.ravel(), gB.ravel(), gC.ravel()])
        return GradInfo(logp, grad, jac, S, e)


@dataclass(frozen=True)
class TrainingData:
    """Nominal-regime trajectories: x (T+1, 2), y (T+1, 2), u (T,)."""

    x: np.ndarray
    y: np.ndarray
    u: np.ndarray


def simulate_nominal(scenario: Scenario, steps: int = 4000, seed: int = 12345, u_frac: float = 0.5) -> TrainingData:
    """Drive the scenario's base plant (before any shift) with a random multi-level input.

    Levels are uniform in +-u_frac u_max, held 1-20 steps: rich in frequency. The default 0.5 keeps the
    states in the range the tracking task uses, where the linear fit absorbs the tanh term best
    (nominal pre-shift RMSE 0.063 against 0.074 with 0.9). The noise and nonlinearity are the plant's own.
    """
    rng = np.random.default_rng(seed)
    A, B, C = scenario.A, scenario.B, scenario.C
    x = np.zeros(2)
    xs, ys, us = [x.copy()], [], []
    u, hold = 0.0, 0
    for _ in range(steps):
        if hold <= 0:
            u = rng.uniform(-u_frac, u_frac) * scenario.u_max
            hold = int(rng.integers(1, 21))
        hold -= 1
        ys.append(C @ x + scenario.sigma_v * rng.standard_normal(2))
        us.append(u)
        x = A @ x + B[:, 0] * u + np.array([scenario.rho * np.tanh(x[0]), 0.0]) \
            + scenario.sigma_w * rng.standard_normal(2)
        xs.append(x.copy())
    ys.append(C @ x + scenario.sigma_v * rng.standard_normal(2))
    return TrainingData(np.array(xs), np.array(ys), np.array(us))


def fit_linear(data: TrainingData) -> LinearModel:
    """Maximum-likelihood fit with the physical states supervising the latent coordinates (z = x).

    With z observed, the ELBO of the linear-Gaussian SSM is maximised in closed form: least squares
    for (A, B) and C, and the residual covariances for Q and R (the M-step of EM).
    """
    X, Y, U = data.x, data.y, data.u
    Phi = np.hstack([X[:-1], U[:, None]])
    W, *_ = np.linalg.lstsq(Phi, X[1:], rcond=None)
    A, B = W[:2].T, W[2:3].T
    res = X[1:] - Phi @ W
    Q = np.cov(res.T) + 1e-8 * np.eye(2)
    Cw, *_ = np.linalg.lstsq(X, Y, rcond=None)
    C = Cw.T
    ro = Y - X @ Cw
    R = np.cov(ro.T) + 1e-8 * np.eye(2)
    return LinearModel(A, B, C, Q, R)


@lru_cache(maxsize=32)
def _pretrained(key: tuple, scenario_json: str) -> LinearModel:
    import json

    from ..scenario import parse_scenario

    sc = parse_scenario(json.loads(scenario_json))
    return fit_linear(simulate_nominal(sc))


def pretrained_linear(scenario: Scenario) -> LinearModel:
    """The pre-trained model for a scenario's base plant (cached; a fresh copy each call).

    The fit reads only the base plant and u_max (`simulate_nominal`), so the same plant under another
    name, length, reference or shifts reuses it (the same numbers; `simulate(..., steps=n)` no longer refits)."""
    import json

    key = scenario.plant_key() + (scenario.u_max,)
    d = scenario.to_dict()
    d["shifts"] = []  # the model never sees data from after a shift
    # the name, length and reference as fixed stand-ins: they do not reach the fit
    d.update(name="base-plant", steps=1, reference={"kind": "constant", "value": 0.0})
    return _pretrained(key, json.dumps(d)).clone()  # type: ignore[return-value]
