"""Deep SSSM: the paper's MLP latent model, trained offline by SVI, adapted online (`--model deep`).

Four heads, each a multi-layer perceptron with two ReLU hidden layers producing a mean and a diagonal
covariance, plus a linear skip path K (the "linear part" of the same network):

    transition   p(z' | z, u) = N(K_f [z; u] + m_f([z; u]),  diag exp lv_f([z; u]))
    observation  p(o | z)     = N(K_o z + m_o(z),            diag exp lv_o(z))
    decoder      p(x | z)     = N(K_d z + m_d(z),            diag exp lv_d(z))
    encoder      q(z_t | z_{t-1}, u_{t-1}, o_t) = N(K_q [z; u; o] + m_q(.), diag exp lv_q(.))
                 (t = 0 of a window: q0(z_0 | o_0) = N(K_0 o_0, diag exp lv_0))

with [m, lv] = W3 relu(W2 relu(W1 a + b1) + b2) + b3 and lv clamped to [LV_MIN, LV_MAX].

Offline (`train_deep`, torch, float64): maximise the filtering ELBO on nominal-regime windows

    sum_t E_q[log p(o_t | z_t) + log p(x_t | z_t)] - beta_k KL(q(z_t | .) || p(z_t | z_{t-1}, u_{t-1}))

with reparameterised samples of z, the physical state x supervising the decoder, and KL annealing
(beta_k ramps 0.1 -> 1). The linear skips start at the least-squares fit and the MLP outputs at 0.
Stage 2 fits the two noise heads on the physical states (the filtering ELBO leaves the split
between process and observation noise unidentified, see `_calibrate_noise`); stage 3 refits only
the encoder q to the final generative model, so the reported ELBO is again a tight bound.

Online (`DeepModel`, numpy only): the EKF of models/base.py runs on exact local linearisations. A
ReLU MLP is piecewise linear, so its Jacobian is W3 diag(mask2) W2 diag(mask1) W1, batched over the
horizon. The encoder is the amortised inference network of the ELBO; online the belief comes from
the EKF on the same transition and observation model (it gives the covariance the tightening needs).

Recursive prediction error: the belief mean depends on theta through the filter. `sensitivities`
gives the partials a core Adapter with AdaptConfig.recursive needs to carry d mu / d theta itself;
for a core without it, `sensitivity=True` makes `pred_loglik_grad` return the total derivative,
carrying S_t = d mu_t / d theta from step to step: d zp = d f|mu + A S_t, S_{t+1} = d zp - K d o
(dK/dtheta and dP/dtheta neglected). `pretrained_deep` picks whichever applies.

theta (the online-adapted subset, `adapt`):
    'skip' (default)  the linear skips of transition and observation: K_f = [A | B] (nz^2 + nz) and
                      K_o = C (ny nz); 10 numbers for nz = 2, blocks 'A', 'B', 'C'.
    'head'            the mean rows of the last layer (W3, b3) of transition and observation
                      ((nz + ny)(H + 1) numbers), blocks 'A' (transition head), 'C' (observation).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..scenario import Scenario
from .base import LOG2PI, Belief, GradInfo, LatentModel, gauss_logpdf, predict, update

LV_MIN = math.log(1e-7)
LV_MAX = math.log(1.0)
ASSET = Path(__file__).resolve().parents[2] / "assets" / "deep_default.npz"
FORMAT = "cfdash-deep-sssm/1"


# --------------------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class TrainConfig:
    """Architecture and offline training settings (all stored in the checkpoint)."""

    nz: int = 2
    hidden: int = 32
    epochs: int = 120
    n_traj: int = 4
    traj_steps: int = 4000
    window: int = 32
    stride: int = 16
    batch: int = 64
    lr: float = 3e-3
    lr_final: float = 3e-4
    kl_start: float = 0.1
    kl_anneal: float = 0.3      # fraction of the iterations over which beta ramps to 1
    noise_iters: int = 300      # stage 2: noise heads fitted on the physical states (0: off)
    encoder_epochs: int = 20    # stage 3: q refitted to the final generative model
    u_frac: float = 0.9         # exciting input levels uniform in +-u_frac u_max
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.u_frac <= 1.0:
            raise ValueError(f"u_frac must be in (0, 1], got {self.u_frac}")
        if self.nz < 1 or self.hidden < 2:
            raise ValueError(f"need nz >= 1 and hidden >= 2, got nz={self.nz}, hidden={self.hidden}")
        if self.epochs < 1 or self.n_traj < 1 or self.batch < 1:
            raise ValueError(f"epochs, n_traj and batch must be >= 1, got {self.epochs}, {self.n_traj}, "
                             f"{self.batch}")
        if not 2 <= self.window <= self.traj_steps:
            raise ValueError(f"window must be in [2, traj_steps], got {self.window}")
        if self.stride < 1:
            raise ValueError(f"stride must be >= 1, got {self.stride}")
        if not 0 < self.lr_final <= self.lr:
            raise ValueError(f"need 0 < lr_final <= lr, got {self.lr_final}, {self.lr}")
        if self.noise_iters < 0 or self.encoder_epochs < 0:
            raise ValueError(f"noise_iters and encoder_epochs must be >= 0, got {self.noise_iters}, "
                             f"{self.encoder_epochs}")
        if not 0.0 <= self.kl_anneal < 1.0 or not 0.0 < self.kl_start <= 1.0:
            raise ValueError("kl_anneal must be in [0, 1) and kl_start in (0, 1]")


DEFAULT_TRAIN = TrainConfig()   # what `pretrained_deep` trains with for a plant it has no checkpoint for


def plant_key(scenario: Scenario) -> list[float]:
    """What the nominal-regime model depends on: A, B, C, rho, sigma_w, sigma_v and u_max."""
    k = scenario.plant_key()
    return [float(v) for v in (*k[0], *k[1], *k[2], *k[3:])] + [float(scenario.u_max)]


# ------------------------------------------------------------------------------------- numpy MLPs
def _diag(v: np.ndarray) -> np.ndarray:
    n = len(v)
    out = np.zeros((n, n))
    out.flat[::n + 1] = v
    return out


class _Point:
    """One head evaluated at one point: mean (dm,), var (dm,), Jm = d mean / d a (dm, din),
    J (2 dm, din) = d [mean; lv] / d a before clamping, live (dm,) = lv not clamped, h2 (H,) and
    M = d h2 / d a (H, din)."""

    __slots__ = ("mean", "var", "Jm", "J", "live", "h2", "M")

    def __init__(self, mean, var, Jm, J, live, h2, M):
        self.mean, self.var, self.Jm, self.J, self.live, self.h2, self.M = mean, var, Jm, J, live, h2, M

    @property
    def Jlv(self) -> np.ndarray:
        """d lv / d a (dm, din), zero where lv is clamped."""
        dm = len(self.mean)
        return self.J[dm:] * self.live[:, None]


class _Head:
    """One head: mean = K a + W3[:dm] h2 + b3[:dm], lv = clamp(W3[dm:] h2 + b3[dm:]).

    The hidden features h2(a) and their Jacobian M(a) = diag(mask2) W2 diag(mask1) W1 depend only on
    W1, b1, W2, b2, which are never adapted online, so they are memoised per input point (the EKF,
    the gradient and the re-prediction after an update meet the same points several times a step).
    A point costs one product: [K W3m; 0 W3v] @ [[a, I], [h2, M]] = [[mean - b3m, Jm], [lv - b3v, Jlv]].
    """

    def __init__(self, p: dict[str, np.ndarray], name: str):
        self.W1, self.b1 = p[f"{name}.W1"], p[f"{name}.b1"]
        self.W2, self.b2 = p[f"{name}.W2"], p[f"{name}.b2"]
        self.W3, self.b3 = p[f"{name}.W3"], p[f"{name}.b3"]
        self.K = p[f"{name}.K"]
        self.dm, self.din = self.K.shape
        self.H = self.W1.shape[0]
        self._memo: dict[bytes, np.ndarray] = {}
        self.refresh()

    def refresh(self) -> None:
        """Rebuild the stacked output weights after K, W3 or b3 changed."""
        dm, din = self.dm, self.din
        Wa = np.zeros((2 * dm, din + self.H))
        Wa[:dm, :din] = self.K
        Wa[:, din:] = self.W3
        self._Wa = Wa

    def features(self, a: np.ndarray) -> np.ndarray:
        """X = [[a, I], [h2, M]] (din + H, 1 + din), memoised."""
        key = a.tobytes()
        X = self._memo.get(key)
        if X is not None:
            return X
        din = self.din
        a1 = self.W1 @ a + self.b1
        m1 = a1 > 0.0
        a2 = self.W2 @ (a1 * m1) + self.b2
        m2 = a2 > 0.0
        X = np.empty((din + self.H, 1 + din))
        X[:din, 0] = a
        X[:din, 1:] = np.eye(din)
        X[din:, 0] = a2 * m2
        X[din:, 1:] = m2[:, None] * (self.W2 @ (m1[:, None] * self.W1))
        if len(self._memo) > 256:
            self._memo.clear()
        self._memo[key] = X
        return X

    def point(self, a: np.ndarray) -> _Point:
        dm, din = self.dm, self.din
        X = self.features(a)
        R = self._Wa @ X
        out = R[:, 0] + self.b3
        lv = out[dm:]
        live = (lv > LV_MIN) & (lv < LV_MAX)
        var = np.exp(np.minimum(np.maximum(lv, LV_MIN), LV_MAX))
        return _Point(out[:dm], var, R[:dm, 1:], R[:, 1:], live, X[din:, 0], X[din:, 1:])

    def var(self, a: np.ndarray) -> np.ndarray:
        X = self.features(a)
        lv = self.W3[self.dm:] @ X[self.din:, 0] + self.b3[self.dm:]
        return np.exp(np.minimum(np.maximum(lv, LV_MIN), LV_MAX))

    def batch(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """a (n, din) -> mean (n, dm), var (n, dm), Jm (n, dm, din)."""
        dm = self.dm
        a1 = a @ self.W1.T + self.b1
        m1 = a1 > 0.0
        a2 = (a1 * m1) @ self.W2.T + self.b2
        m2 = a2 > 0.0
        out = (a2 * m2) @ self.W3.T + self.b3
        # Jm_k = K + W3m diag(m2_k) W2 diag(m1_k) W1, batched over the n points
        J = ((self.W3[:dm][None] * m2[:, None, :]) @ self.W2 * m1[:, None, :]) @ self.W1
        var = np.exp(np.minimum(np.maximum(out[:, dm:], LV_MIN), LV_MAX))
        return a @ self.K.T + out[:, :dm], var, self.K[None] + J


def _logpdf2(e: np.ndarray, S: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """log N(e; 0, S), S^-1 e and S^-1 for a 2 x 2 S (closed form; the general case falls back)."""
    if S.shape != (2, 2):
        logp, g, _ = gauss_logpdf(e, S)
        return logp, g, np.linalg.inv(S)
    a, b, d = S[0, 0], S[0, 1], S[1, 1]
    det = a * d - b * b
    Sinv = np.array([[d, -b], [-b, a]]) / det
    g = Sinv @ e
    return -0.5 * (float(e @ g) + math.log(det) + 2.0 * LOG2PI), g, Sinv


class DeepModel(LatentModel):
    """The deep SSSM behind the LatentModel interface (numpy inference, exact ReLU Jacobians)."""

    family = "deep"
    adaptive = True

    def __init__(self, params: dict[str, np.ndarray], meta: dict, adapt: str = "skip",
                 sensitivity: bool = False):
        if adapt not in ("skip", "head"):
            raise ValueError(f"adapt must be 'skip' or 'head', got {adapt!r}")
        self.sensitivity = sensitivity
        self.params = {k: np.array(v, dtype=float, copy=True) for k, v in params.items()}
        self.meta = meta
        self.adapt = adapt
        self.nz = int(meta["nz"])
        self.ny = 2
        self.nx = 2
        self.hidden = int(meta["hidden"])
        p = self.params
        self.f = _Head(p, "trans")
        self.o = _Head(p, "obs")
        self.d = _Head(p, "dec")
        self._qcache: dict[bytes, np.ndarray] = {}
        self._R_last: np.ndarray | None = None
        nz, ny, H = self.nz, self.ny, self.hidden
        if adapt == "skip":
            self._blocks = {"A": slice(0, nz * nz), "B": slice(nz * nz, nz * nz + nz),
                            "C": slice(nz * nz + nz, nz * nz + nz + ny * nz)}
        else:
            nA = nz * (H + 1)
            self._blocks = {"A": slice(0, nA), "C": slice(nA, nA + ny * (H + 1))}
        self._p = max(s.stop for s in self._blocks.values())
        self._sens = np.zeros((nz, self._p))   # d mu_t / d theta through the filter (sensitivity mode)

    def _za(self, z, u) -> np.ndarray:
        a = np.empty(self.nz + 1)
        a[:self.nz] = z
        a[self.nz] = u
        return a

    # ---------------------------------------------------------------- LatentModel: local models
    def transition(self, z, u, t):
        a = self._za(z, u)
        r = self.f.point(a)
        A = r.Jm[:, :self.nz]
        B = r.Jm[:, self.nz:]
        c = r.mean - A @ z - B[:, 0] * u
        self._qcache[a.tobytes()] = r.var
        return A, B, c

    def process_cov(self, z, u):
        a = self._za(z, u)
        var = self._qcache.get(a.tobytes())
        if var is None:
            var = self.f.var(a)
        return _diag(var)

    def observation(self, z, t):
        z = np.asarray(z, float)
        r = self.o.point(z)
        self._R_last = _diag(r.var)
        return r.Jm, r.mean - r.Jm @ z

    def obs_cov(self):
        """R at the point of the last `observation` call (the EKF always calls them in that order)."""
        if self._R_last is None:
            self.observation(np.zeros(self.nz), 0)
        return self._R_last

    def decoder(self, z):
        z = np.asarray(z, float)
        r = self.d.point(z)
        return r.Jm, r.mean - r.Jm @ z, _diag(r.var)

    def transitions_along(self, zs, us, t):
        n, nz = len(us), self.nz
        a = np.empty((n, nz + 1))
        a[:, :nz] = zs[:n]
        a[:, nz] = us
        mean, var, Jm = self.f.batch(a)
        A = Jm[:, :, :nz]
        B = Jm[:, :, nz:]
        c = mean - np.einsum("kij,kj->ki", A, a[:, :nz]) - B[:, :, 0] * a[:, nz:]
        if len(self._qcache) > 256:
            self._qcache.clear()
        for k in range(n):
            self._qcache[a[k].tobytes()] = var[k]
        return [(A[k], B[k], c[k]) for k in range(n)]

    def decoders_along(self, zs):
        zs = np.asarray(zs, float)
        mean, var, Jm = self.d.batch(zs)
        e = mean - np.einsum("kij,kj->ki", Jm, zs)
        return [(Jm[k], e[k], _diag(var[k])) for k in range(len(zs))]

    def initial_belief(self) -> Belief:
        """The latent point that decodes to the origin (Newton on the decoder), covariance 0.01 I."""
        z = np.zeros(self.nz)
        for _ in range(5):
            D, e, _ = self.decoder(z)
            z = np.linalg.lstsq(D, -e, rcond=None)[0]
        return Belief(z, 0.01 * np.eye(self.nz))

    def clone(self) -> DeepModel:
        m = DeepModel(self.params, self.meta, self.adapt, self.sensitivity)
        m._sens = self._sens.copy()
        return m

    # ---------------------------------------------------------------- adaptation
    def get_params(self) -> np.ndarray:
        f, o, nz, ny = self.f, self.o, self.nz, self.ny
        if self.adapt == "skip":
            return np.concatenate([f.K[:, :nz].ravel(), f.K[:, nz], o.K.ravel()])
        return np.concatenate([f.W3[:nz].ravel(), f.b3[:nz], o.W3[:ny].ravel(), o.b3[:ny]])

    def set_params(self, theta: np.ndarray) -> None:
        """Writes theta into the live arrays (the memoised hidden features stay valid: theta never
        touches W1, b1, W2, b2)."""
        theta = np.asarray(theta, float)
        if theta.shape != (self._p,):
            raise ValueError(f"theta must have shape ({self._p},), got {theta.shape}")
        f, o, nz, ny, H = self.f, self.o, self.nz, self.ny, self.hidden
        if self.adapt == "skip":
            f.K[:, :nz] = theta[:nz * nz].reshape(nz, nz)
            f.K[:, nz] = theta[nz * nz:nz * nz + nz]
            o.K[:] = theta[nz * nz + nz:].reshape(ny, nz)
        else:
            f.W3[:nz] = theta[:nz * H].reshape(nz, H)
            f.b3[:nz] = theta[nz * H:nz * (H + 1)]
            off = nz * (H + 1)
            o.W3[:ny] = theta[off:off + ny * H].reshape(ny, H)
            o.b3[:ny] = theta[off + ny * H:off + ny * (H + 1)]
        f.refresh()
        o.refresh()
        self._qcache.clear()

    def param_blocks(self) -> dict[str, slice]:
        return dict(self._blocks)

    def adapt_config(self, base):
        """The shared AdaptConfig works unchanged for 'skip' (same blocks and scale as the linear
        model's theta); the 'head' subset has ~13x more numbers, so its prior is made stronger."""
        from dataclasses import replace

        if self.adapt == "skip":
            return base
        prior = dict(base.prior)
        prior["A"] = prior.get("A", 1.0) * 10.0
        prior["C"] = prior.get("C", 1.0) * 10.0
        return replace(base, prior=prior)

    def _dtheta(self, mu: np.ndarray, u: float, zp: np.ndarray, rf: _Point, ro: _Point):
        """d zp / d theta (nz, p), d A / d theta (nz, nz, p), d o / d theta at fixed zp (ny, p) and
        d C / d theta at fixed zp (ny, nz, p)."""
        nz, ny, H, p = self.nz, self.ny, self.hidden, self._p
        dzp = np.zeros((nz, p))
        dA = np.zeros((nz, nz, p))
        dod = np.zeros((ny, p))
        dC = np.zeros((ny, nz, p))
        if self.adapt == "skip":
            for i in range(nz):
                dzp[i, i * nz:(i + 1) * nz] = mu
                dA[i, :, i * nz:(i + 1) * nz] = np.eye(nz)
                dzp[i, nz * nz + i] = u
            off = nz * nz + nz
            for i in range(ny):
                dod[i, off + i * nz:off + (i + 1) * nz] = zp
                dC[i, :, off + i * nz:off + (i + 1) * nz] = np.eye(nz)
        else:
            h2f, Mf = rf.h2, rf.M[:, :nz]
            h2o, Mo = ro.h2, ro.M
            for i in range(nz):
                dzp[i, i * H:(i + 1) * H] = h2f
                dzp[i, nz * H + i] = 1.0
                dA[i, :, i * H:(i + 1) * H] = Mf.T
            off = nz * (H + 1)
            for i in range(ny):
                dod[i, off + i * H:off + (i + 1) * H] = h2o
                dod[i, off + ny * H + i] = 1.0
                dC[i, :, off + i * H:off + (i + 1) * H] = Mo.T
        return dzp, dA, dod, dC

    def sensitivities(self, belief: Belief, u: float):
        """For a recursive-prediction-error adapter: (zp, d zp / d theta at fixed belief (nz, p),
        d h / d theta at fixed zp (ny, p), A = df/dz at mu, C = dh/dz at zp)."""
        mu = belief.mean
        rf = self.f.point(self._za(mu, u))
        zp = rf.mean
        ro = self.o.point(zp)
        dzp, _, dod, _ = self._dtheta(mu, u, zp, rf, ro)
        return zp, dzp, dod, rf.Jm[:, :self.nz], ro.Jm

    def structural_matrices(self, region: str = "fit") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C): one linear model standing for the deep one in the nominal regime.

        region='fit' (default): least squares of the mean transition and observation over a fixed
        cloud of operating points (x uniform in +-1.2 per axis, mapped to z by the decoder's skip,
        u uniform in +-0.9 u_max of the training data), so the tanh bend is averaged the way a
        linear fit of the plant averages it. region='origin': the Jacobians at the latent origin.
        """
        nz = self.nz
        if region == "origin":
            z0 = self.initial_belief().mean
            A, B, _ = self.transition(z0, 0.0, 0)
            C, _ = self.observation(z0, 0)
            return A.copy(), B.copy(), C.copy()
        rng = np.random.default_rng(12345)
        n = 400
        x = rng.uniform(-1.2, 1.2, (n, self.nx))
        z = x @ np.linalg.pinv(self.d.K).T
        u_max = float(self.meta.get("plant_key", [2.0])[-1])
        u = rng.uniform(-0.9, 0.9, n) * u_max
        a = np.hstack([z, u[:, None]])
        fz, _, _ = self.f.batch(a)
        hz, _, _ = self.o.batch(z)
        one = np.ones((n, 1))
        W, *_ = np.linalg.lstsq(np.hstack([a, one]), fz, rcond=None)
        V, *_ = np.linalg.lstsq(np.hstack([z, one]), hz, rcond=None)
        return W[:nz].T.copy(), W[nz:nz + 1].T.copy(), V[:nz].T.copy()

    def pred_loglik_grad(self, belief: Belief, u: float, y: np.ndarray, t: int, full: bool = True) -> GradInfo:
        """Exact gradient of the EKF one-step predictive log N(y; h(zp), C Pp C^T + R(zp)), where
        zp = f(mu, u), Pp = A P A^T + Q(mu, u), A = df/dz(mu), C = dh/dz(zp), in theta.

        With e = y - h(zp), g = S^-1 e, W = (g g^T - S^-1)/2:
            d log p = g^T do + tr(W dS),   do = do|zp + C dzp,
            dS = dC Pp C^T + C Pp dC^T + C (dA P A^T + A P dA^T) C^T + diag(R * dlv_o),
        using that C and the masks are locally constant in zp (ReLU). jac = do (ny, p).
        full=False: grad is only the mean part do^T g (what Fisher scoring uses).
        """
        mu, P = belief.mean, belief.cov
        nz = self.nz
        rf = self.f.point(self._za(mu, u))
        A = rf.Jm[:, :nz]
        zp = rf.mean
        Pp = A @ P @ A.T + _diag(rf.var)
        Pp = 0.5 * (Pp + Pp.T)
        ro = self.o.point(zp)
        C = ro.Jm
        r = ro.var
        S = C @ Pp @ C.T + _diag(r)
        S = 0.5 * (S + S.T)
        e = y - ro.mean
        logp, g, Sinv = _logpdf2(e, S)
        W = 0.5 * (np.outer(g, g) - Sinv)
        Jlv = ro.Jlv
        G = C.T @ W @ C
        if self.adapt == "skip" and not self.sensitivity:
            # closed form of the general expression below for theta = (vec A, B, vec C)
            ny = self.ny
            do = np.concatenate([(C[:, :, None] * mu[None, None, :]).reshape(ny, nz * nz), C * u,
                                 np.kron(np.eye(ny), zp)], axis=1)
            if not full:
                return GradInfo(float(logp), do.T @ g, do, S, e)
            w = C.T @ g + Jlv.T @ (np.diag(W) * r)
            gA = np.outer(w, mu) + 2.0 * G @ A @ P
            gC = np.outer(g, zp) + 2.0 * W @ C @ Pp
            grad = np.concatenate([gA.ravel(), w * u, gC.ravel()])
            return GradInfo(float(logp), grad, do, S, e)
        dzp, dA, dod, dC = self._dtheta(mu, u, zp, rf, ro)
        if self.sensitivity:
            # recursive prediction error: the belief mean itself depends on theta through the
            # filter, mu_t = zp_{t-1} + K (y - o); d mu / d theta is carried from step to step
            dzp = dzp + A @ self._sens
        do = dod + C @ dzp
        if self.sensitivity:
            K = Pp @ C.T @ Sinv
            self._sens = dzp - K @ do
        if not full:
            return GradInfo(float(logp), g @ do, do, S, e)
        dR = r[:, None] * (Jlv @ dzp)                           # (ny, p)
        grad = g @ do + np.diag(W) @ dR
        grad += 2.0 * np.einsum("ack,ca->k", dA, P @ A.T @ G)
        grad += 2.0 * np.einsum("iak,ai->k", dC, Pp @ C.T @ W)
        return GradInfo(float(logp), grad, do, S, e)


# ---------------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | os.PathLike, params: dict[str, np.ndarray], meta: dict) -> None:
    """Atomic write of an .npz holding the float64 weights and a JSON `__meta__` string."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in params.items()}
    np.savez_compressed(tmp, __meta__=np.array(json.dumps({"format": FORMAT, **meta})), **arrays)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
        params = {k: z[k].copy() for k in z.files if k != "__meta__"}
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint (format {meta.get('format')!r})")
    for h in ("trans", "obs", "dec"):
        for k in ("W1", "b1", "W2", "b2", "W3", "b3", "K"):
            if f"{h}.{k}" not in params:
                raise ValueError(f"{path}: missing array {h}.{k}")
    return params, meta


def model_from_checkpoint(path: str | os.PathLike, adapt: str = "skip", sensitivity: bool = False) -> DeepModel:
    params, meta = load_checkpoint(path)
    return DeepModel(params, meta, adapt=adapt, sensitivity=sensitivity)


# ----------------------------------------------------------------------------------- pre-training
def cache_dir() -> Path:
    env = os.environ.get("CFDASH_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "cfdash"


def _cache_path(key: list[float], cfg: TrainConfig) -> Path:
    h = hashlib.sha1(json.dumps([key, asdict(cfg), FORMAT]).encode()).hexdigest()[:16]
    return cache_dir() / f"deep-{h}.npz"


@lru_cache(maxsize=16)
def _load_for(key: tuple[float, ...], scenario_json: str) -> tuple[dict[str, np.ndarray], dict]:
    from ..scenario import parse_scenario

    if ASSET.exists():
        params, meta = load_checkpoint(ASSET)
        if np.allclose(meta.get("plant_key", []), key, rtol=0, atol=1e-12) \
                and len(meta["plant_key"]) == len(key):
            return params, meta
    cfg = DEFAULT_TRAIN
    path = _cache_path(list(key), cfg)
    if path.exists():
        return load_checkpoint(path)
    print(f"cfdash: no deep checkpoint for this base plant; training one (cached at {path})",
          file=sys.stderr)
    params, meta = train_deep(parse_scenario(json.loads(scenario_json)), cfg, progress=True)
    save_checkpoint(path, params, meta)
    return params, meta


def _core_has_rpem() -> bool:
    from ..adaptation import AdaptConfig

    return "recursive" in getattr(AdaptConfig, "__dataclass_fields__", {})


def pretrained_deep(scenario: Scenario, adapt: str = "skip", sensitivity: bool | None = None) -> DeepModel:
    """The deep SSSM for a scenario's base plant: the shipped checkpoint for the default plant,
    otherwise trained on first use and cached under $CFDASH_CACHE or ~/.cache/cfdash. A fresh model
    (own parameters) on each call, because adaptation mutates it.

    sensitivity (default: on unless the shared Adapter already carries d mu / d theta itself through
    `sensitivities`, AdaptConfig.recursive): the adaptation Jacobian includes d mu / d theta carried
    through the filter (recursive prediction error). benchmarks/deep_variants.py, cf, seeds
    0-9, post RMSE x1: abrupt 0.0363 -> 0.0292, gradual 0.0320 -> 0.0340, obs-drift 0.1957 -> 0.1852;
    with the belief held fixed, a dynamics shift leaks into spurious C moves (seed 1 of abrupt)."""
    d = scenario.to_dict()
    d["shifts"] = []  # the model never sees data from after a shift
    params, meta = _load_for(tuple(plant_key(scenario)), json.dumps(d))
    if sensitivity is None:
        sensitivity = not _core_has_rpem()
    return DeepModel(params, meta, adapt=adapt, sensitivity=sensitivity)


# ------------------------------------------------------------------------------------ calibration
def one_step_calibration(model: LatentModel, x: np.ndarray, y: np.ndarray, u: np.ndarray) -> dict:
    """Run the EKF open loop along (y, u) and score the one-step predictive N(o_mean, o_cov) of y[t].

    coverage_95: fraction of components with |e_i| <= 1.96 sqrt(S_ii); coverage_95_joint: fraction
    with e^T S^-1 e <= chi2_2(0.95) = 5.991; rmse: of y[t] - o_mean; nll: mean -log p; x_rmse: of the
    filtered physical estimate against the true x.
    """
    b = model.initial_belief()
    C, dd = model.observation(b.mean, 0)
    b = update(model, _pred0(model, b, C, dd), y[0])
    hits = joint = 0
    se, nll, xe = [], [], []
    T = len(u)
    for t in range(1, T + 1):
        pr = predict(model, b, float(u[t - 1]), t - 1)
        e = y[t] - pr.o_mean
        sd = np.sqrt(np.diag(pr.o_cov))
        hits += int(np.sum(np.abs(e) <= 1.959964 * sd))
        lp, _, maha = gauss_logpdf(e, pr.o_cov)
        joint += int(maha <= 5.991465)
        se.append(e * e)
        nll.append(-lp)
        b = update(model, pr, y[t])
        D, e0, _ = model.decoder(b.mean)
        xe.append((D @ b.mean + e0 - x[t]) ** 2)
    return {"coverage_95": hits / (2.0 * T), "coverage_95_joint": joint / T,
            "rmse": float(np.sqrt(np.mean(se))), "rmse_per_output": np.sqrt(np.mean(se, axis=0)).tolist(),
            "nll": float(np.mean(nll)), "x_rmse": float(np.sqrt(np.mean(xe))), "steps": T}


def _pred0(model, b, C, d):
    from .base import Predictive

    S = C @ b.cov @ C.T + model.obs_cov()
    return Predictive(b.mean, b.cov, C @ b.mean + d, 0.5 * (S + S.T), C)


# -------------------------------------------------------------------------------- SVI training
def _calibrate_noise(torch, trans, obs, dec, X, Ob, U, iters: int, lr: float) -> dict:
    """Stage 2: fit the variance outputs of transition and observation on the physical states.

    The filtering ELBO does not identify the split of the one-step variance between process and
    observation noise: its encoder sees o_t but not the future, so q follows the observations and
    the fit inflates Q and shrinks R (here Q ~ 5x, R ~ 0.4x the plant's) with the total, and so the
    one-step calibration, unchanged. An EKF on such a model trusts y too much and absorbs a model
    error into the state instead of into the innovation the adaptation learns from. With the
    physical state x offline, z*(x) = g^-1(x) (decoder inverse, fixed point) is a supervised latent
    and maximum likelihood of z*(x') | z*(x), u and o | z*(x) over the lv rows of both heads (means
    held) identifies each noise. Returns the mean variances before and after.
    """
    with torch.no_grad():
        Xf = X.reshape(-1, X.shape[-1])
        z = Xf @ torch.linalg.pinv(dec.K).T
        Kinv = torch.linalg.pinv(dec.K)
        for _ in range(30):
            md, _ = dec(z)
            z = z - (md - Xf) @ Kinv.T
        Z = z.reshape(X.shape[0], X.shape[1], -1)
        a = torch.cat([Z[:, :-1], U[..., None]], dim=-1)
        zn, za, oo = Z[:, 1:], a, Ob

    def stats():
        with torch.no_grad():
            return {"Q": torch.exp(trans(za)[1]).mean((0, 1)).tolist(), "R": torch.exp(obs(Z)[1]).mean((0, 1)).tolist()}

    before = stats()
    ps = [trans.l3.weight, trans.l3.bias, obs.l3.weight, obs.l3.bias]
    opt = torch.optim.Adam(ps, lr=lr)
    for _ in range(iters):
        opt.zero_grad()
        mf, lvf = trans(za)
        mo, lvo = obs(Z)
        nll = 0.5 * (((zn - mf.detach()) ** 2) / torch.exp(lvf) + lvf).sum(-1).mean() \
            + 0.5 * (((oo - mo.detach()) ** 2) / torch.exp(lvo) + lvo).sum(-1).mean()
        nll.backward()
        for h in (trans, obs):      # only the lv rows move: the means stay the ELBO's
            h.l3.weight.grad[:h.dm] = 0.0
            h.l3.bias.grad[:h.dm] = 0.0
        opt.step()
    return {"before": before, "after": stats(), "iters": iters}


def simulate_exciting(scenario: Scenario, steps: int, seed: int, u_frac: float):
    """The base plant (no shifts) under a random multi-level input, levels uniform in +-u_frac u_max
    held 1-20 steps (linear.simulate_nominal, with the amplitude owned here so the shipped
    checkpoint does not move when the linear family retunes its own data)."""
    from .linear import simulate_nominal

    return simulate_nominal(scenario, steps=steps, seed=seed, u_frac=u_frac)


def _windows(datas, W: int, stride: int):
    Ow, Xw, Uw = [], [], []
    for d in datas:
        T = len(d.u)
        for s in range(0, T + 1 - W, stride):
            Ow.append(d.y[s:s + W])
            Xw.append(d.x[s:s + W])
            Uw.append(d.u[s:s + W - 1])
    return np.array(Ow), np.array(Xw), np.array(Uw)


def train_deep(scenario: Scenario, cfg: TrainConfig = TrainConfig(), progress: bool = True,
               history: list | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """SVI on the scenario's nominal regime; returns (params, meta) ready for `save_checkpoint`.

    Data: cfg.n_traj trajectories of `simulate_exciting` (seeds 1000 seed + i), cut into windows;
    held out: one more trajectory (seed 1000 seed + 999) for the ELBO and calibration figures.
    Deterministic for a given seed (torch and numpy seeded, one thread, float64).
    """
    import torch

    from .linear import fit_linear

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _train(torch, scenario, cfg, progress, history, fit_linear)
    finally:
        torch.set_num_threads(threads)


def _train(torch, scenario, cfg, progress, history, fit_linear):
    import time

    from tqdm import tqdm

    nn = torch.nn
    dt = torch.float64
    g = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    datas = [simulate_exciting(scenario, cfg.traj_steps, 1000 * cfg.seed + i, cfg.u_frac) for i in range(cfg.n_traj)]
    held = simulate_exciting(scenario, min(cfg.traj_steps, 2000), 1000 * cfg.seed + 999, cfg.u_frac)
    lin = fit_linear(datas[0])
    nz, ny, nx, H = cfg.nz, 2, 2, cfg.hidden

    def lin_init(m: nn.Linear) -> None:
        bound = 1.0 / math.sqrt(m.in_features)
        with torch.no_grad():
            m.weight.copy_((torch.rand(m.weight.shape, generator=g, dtype=dt) * 2 - 1) * bound)
            m.bias.copy_((torch.rand(m.bias.shape, generator=g, dtype=dt) * 2 - 1) * bound)

    class Head(nn.Module):
        def __init__(self, din: int, dm: int, K0: np.ndarray, lv0: np.ndarray):
            super().__init__()
            self.l1, self.l2, self.l3 = nn.Linear(din, H, dtype=dt), nn.Linear(H, H, dtype=dt), \
                nn.Linear(H, 2 * dm, dtype=dt)
            for m in (self.l1, self.l2, self.l3):
                lin_init(m)
            with torch.no_grad():
                self.l3.weight.mul_(0.01)   # the MLP starts as a small correction to the skip
                self.l3.bias.zero_()
                self.l3.bias[dm:] = torch.as_tensor(lv0, dtype=dt)
            self.K = nn.Parameter(torch.as_tensor(K0, dtype=dt).clone())
            self.dm = dm

        def forward(self, a):
            out = self.l3(torch.relu(self.l2(torch.relu(self.l1(a)))))
            return a @ self.K.T + out[..., :self.dm], torch.clamp(out[..., self.dm:], LV_MIN, LV_MAX)

    # z starts as the physical coordinates: skips from the least-squares fit (padded if nz > 2)
    Az = np.eye(nz) * 0.9
    Bz = np.zeros((nz, 1))
    Cz = np.zeros((ny, nz))
    Dz = np.zeros((nx, nz))
    k = min(nz, 2)
    Az[:k, :k] = lin.A[:k, :k]
    Bz[:k] = lin.B[:k]
    Cz[:, :k] = lin.C[:, :k]
    Dz[:k, :k] = np.eye(k)
    Cinv = np.linalg.pinv(Cz)
    Kq = np.hstack([0.3 * Az, 0.3 * Bz, 0.7 * Cinv])
    lvq = np.log(np.full(nz, 1e-4))
    trans = Head(nz + 1, nz, np.hstack([Az, Bz]), np.log(np.full(nz, max(np.mean(np.diag(lin.Q)), 1e-6))))
    obs = Head(nz, ny, Cz, np.log(np.maximum(np.diag(lin.R), 1e-6)))
    dec = Head(nz, nx, Dz, np.log(np.full(nx, 1e-4)))
    enc = Head(nz + 1 + ny, nz, Kq, lvq)
    enc0_K = nn.Parameter(torch.as_tensor(Cinv, dtype=dt).clone())
    enc0_lv = nn.Parameter(torch.as_tensor(np.log(np.full(nz, 1e-3)), dtype=dt))
    heads = {"trans": trans, "obs": obs, "dec": dec, "enc": enc}
    params = [p for h in heads.values() for p in h.parameters()] + [enc0_K, enc0_lv]

    Ot, Xt, Ut = (torch.as_tensor(a, dtype=dt) for a in _windows(datas, cfg.window, cfg.stride))
    Oh, Xh, Uh = (torch.as_tensor(a, dtype=dt) for a in _windows([held], cfg.window, cfg.window))
    nwin = Ot.shape[0]
    iters_per_epoch = max(1, nwin // cfg.batch)
    total = cfg.epochs * iters_per_epoch
    bar_total = (cfg.epochs + cfg.encoder_epochs) * iters_per_epoch
    opt = torch.optim.Adam(params, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total, eta_min=cfg.lr_final)

    def gll(v, m, lv):
        return -0.5 * (((v - m) ** 2) / torch.exp(lv) + lv + math.log(2 * math.pi)).sum(-1)

    def kl(mq, lvq, mp, lvp):
        return 0.5 * (lvp - lvq + (torch.exp(lvq) + (mq - mp) ** 2) / torch.exp(lvp) - 1.0).sum(-1)

    def elbo(Ob, Xb, Ub, beta, gen):
        """Per-step ELBO averaged over batch and time; (elbo, recon, kl)."""
        B, W, _ = Ob.shape
        eps = torch.randn((B, W, nz), generator=gen, dtype=dt)
        mq = Ob[:, 0] @ enc0_K.T
        lvq0 = enc0_lv.expand(B, nz)
        z = mq + torch.exp(0.5 * lvq0) * eps[:, 0]
        kls = [kl(mq, lvq0, torch.zeros_like(mq), torch.zeros_like(mq))]
        zs = [z]
        for t in range(1, W):
            a = torch.cat([z, Ub[:, t - 1:t]], dim=-1)
            mp, lvp = trans(a)
            mq, lvq_t = enc(torch.cat([a, Ob[:, t]], dim=-1))
            z = mq + torch.exp(0.5 * lvq_t) * eps[:, t]
            kls.append(kl(mq, lvq_t, mp, lvp))
            zs.append(z)
        Z = torch.stack(zs, dim=1)
        mo, lvo = obs(Z)
        md, lvd = dec(Z)
        rec = gll(Ob, mo, lvo) + gll(Xb, md, lvd)
        K = torch.stack(kls, dim=1)
        return (rec - beta * K).mean(), rec.mean(), K.mean()

    def held_elbo() -> float:
        with torch.no_grad():
            return float(elbo(Oh, Xh, Uh, 1.0, torch.Generator().manual_seed(7))[0])

    hist = history if history is not None else []
    t0 = time.time()
    e0 = held_elbo()
    hist.append({"epoch": 0, "elbo_train": None, "elbo_heldout": e0})
    bar = tqdm(total=bar_total, desc="train deep SSSM", file=sys.stderr, disable=not progress, leave=False)
    it = 0
    for ep in range(1, cfg.epochs + 1):
        perm = rng.permutation(nwin)
        acc = 0.0
        for b in range(iters_per_epoch):
            idx = torch.as_tensor(perm[b * cfg.batch:(b + 1) * cfg.batch])
            frac = it / max(1, total * cfg.kl_anneal) if cfg.kl_anneal > 0 else 1.0
            beta = min(1.0, cfg.kl_start + (1.0 - cfg.kl_start) * frac)
            opt.zero_grad()
            loss_elbo, _, _ = elbo(Ot[idx], Xt[idx], Ut[idx], beta, g)
            (-loss_elbo).backward()
            torch.nn.utils.clip_grad_norm_(params, 100.0)
            opt.step()
            sched.step()
            acc += float(loss_elbo.detach())
            it += 1
            bar.update(1)
        eh = held_elbo()
        hist.append({"epoch": ep, "elbo_train": acc / iters_per_epoch, "elbo_heldout": eh})
        bar.set_postfix(elbo=f"{acc / iters_per_epoch:.3f}", heldout=f"{eh:.3f}")
    noise = _calibrate_noise(torch, trans, obs, dec, Xt, Ot, Ut, cfg.noise_iters, lr=cfg.lr) \
        if cfg.noise_iters > 0 else {}
    # stage 3: the generative model is final; refit only the variational family q to it (beta = 1)
    hist.append({"epoch": cfg.epochs, "stage": "noise", "elbo_train": None, "elbo_heldout": held_elbo()})
    qparams = list(enc.parameters()) + [enc0_K, enc0_lv]
    qopt = torch.optim.Adam(qparams, lr=cfg.lr_final * 3)
    for ep in range(1, cfg.encoder_epochs + 1):
        perm = rng.permutation(nwin)
        acc = 0.0
        for b in range(iters_per_epoch):
            idx = torch.as_tensor(perm[b * cfg.batch:(b + 1) * cfg.batch])
            qopt.zero_grad()
            loss_elbo, _, _ = elbo(Ot[idx], Xt[idx], Ut[idx], 1.0, g)
            (-loss_elbo).backward()
            qopt.step()
            acc += float(loss_elbo.detach())
            bar.update(1)
        hist.append({"epoch": cfg.epochs + ep, "stage": "encoder", "elbo_train": acc / iters_per_epoch,
                     "elbo_heldout": held_elbo()})
        bar.set_postfix(stage="encoder", elbo=f"{acc / iters_per_epoch:.3f}", heldout=f"{hist[-1]['elbo_heldout']:.3f}")
    bar.close()
    out: dict[str, np.ndarray] = {}
    for name, h in heads.items():
        out[f"{name}.W1"] = h.l1.weight.detach().numpy().copy()
        out[f"{name}.b1"] = h.l1.bias.detach().numpy().copy()
        out[f"{name}.W2"] = h.l2.weight.detach().numpy().copy()
        out[f"{name}.b2"] = h.l2.bias.detach().numpy().copy()
        out[f"{name}.W3"] = h.l3.weight.detach().numpy().copy()
        out[f"{name}.b3"] = h.l3.bias.detach().numpy().copy()
        out[f"{name}.K"] = h.K.detach().numpy().copy()
    out["enc0.K"] = enc0_K.detach().numpy().copy()
    out["enc0.lv"] = enc0_lv.detach().numpy().copy()
    meta = {"nz": nz, "hidden": H, "plant_key": plant_key(scenario), "train": asdict(cfg),
            "train_seconds": round(time.time() - t0, 1), "elbo_heldout_initial": e0,
            "elbo_heldout_svi": hist[cfg.epochs]["elbo_heldout"], "elbo_heldout_final": hist[-1]["elbo_heldout"],
            "noise_calibration": noise, "history": hist}
    model = DeepModel(out, meta)
    meta["calibration"] = {"deep": one_step_calibration(model, held.x, held.y, held.u),
                           "linear": one_step_calibration(lin, held.x, held.y, held.u)}
    return out, meta
