"""Deep SSSM: the paper's MLP latent model, adapted online (`--model deep`); numpy inference only.

Four heads, each a multi-layer perceptron with two ReLU hidden layers producing a mean and a diagonal
covariance, plus a linear skip path K (the "linear part" of the same network):

    transition   p(z' | z, u) = N(K_f [z; u] + m_f([z; u]),  diag exp lv_f([z; u]))
    observation  p(o | z)     = N(K_o z + m_o(z),            diag exp lv_o(z))
    decoder      p(x | z)     = N(K_d z + m_d(z),            diag exp lv_d(z))
    encoder      q(z_t | z_{t-1}, u_{t-1}, o_t) = N(K_q [z; u; o] + m_q(.), diag exp lv_q(.))
                 (t = 0 of a window: q0(z_0 | o_0) = N(K_0 o_0, diag exp lv_0))

with [m, lv] = W3 relu(W2 relu(W1 a + b1) + b2) + b3 and lv clamped to [LV_MIN, LV_MAX].

The weights come from a checkpoint (`deep_checkpoint.py`); they are trained offline by SVI on the
filtering ELBO in `cfdash.training.svi`. The core only loads and runs them: it never trains.

Online (`DeepModel`): the EKF of models/base.py runs on exact local linearisations. A ReLU MLP is
piecewise linear, so its Jacobian is W3 diag(mask2) W2 diag(mask1) W1, batched over the horizon. The
encoder is the amortised inference network of the ELBO; online the belief comes from the EKF on the
same transition and observation model (it gives the covariance the tightening needs).

Recursive prediction error: the belief mean depends on theta through the filter. `sensitivities`
gives the partials the core Adapter (AdaptConfig.recursive) needs to carry d mu / d theta itself.

theta (the online-adapted subset, `adapt`):
    'skip' (default)  the linear skips of transition and observation: K_f = [A | B] (nz^2 + nz) and
                      K_o = C (ny nz); 10 numbers for nz = 2, blocks 'A', 'B', 'C'.
    'head'            the mean rows of the last layer (W3, b3) of transition and observation
                      ((nz + ny)(H + 1) numbers), blocks 'A' (transition head), 'C' (observation).
"""

from __future__ import annotations

import math

import numpy as np

from .._fastnp import clip as _clip
from .._fastnp import einsum as _einsum
from .base import LOG2PI, Along, Belief, GradInfo, LatentModel, gauss_logpdf

_dot = np.dot   # == `@` on 1-D/2-D operands (the same BLAS call)
_F64 = np.float64
_mul, _exp, _frombuffer = np.multiply, np.exp, np.frombuffer
LV_MIN = math.log(1e-7)
LV_MAX = math.log(1.0)


# ------------------------------------------------------------------------------------- numpy MLPs
def _diag(v: np.ndarray) -> np.ndarray:
    n = len(v)
    out = np.zeros((n, n))
    out.flat[::n + 1] = v
    return out


class _Point:
    """One head evaluated at one point: mean (dm,), var (dm,), Jm = d mean / d a (dm, din),
    J (2 dm, din) = d [mean; lv] / d a before clamping, live (dm,) = lv not clamped, h2 (H,) and
    M = d h2 / d a (H, din). `live` and `Vm` = diag(var) (dm, dm) are computed on first use (only the full
    gradient reads `live`; the filter's R and the decoder's Rx read `Vm`, read-only, shared by the calls)."""

    __slots__ = ("mean", "var", "Jm", "J", "_lv", "_live", "h2", "M", "_Vm")

    def __init__(self, mean, var, Jm, J, lv, h2, M):
        self.mean, self.var, self.Jm, self.J, self._lv, self.h2, self.M = mean, var, Jm, J, lv, h2, M
        self._live = None
        self._Vm = None

    @property
    def live(self) -> np.ndarray:
        if self._live is None:
            lv = self._lv
            live = (lv > LV_MIN) & (lv < LV_MAX)
            live.setflags(write=False)
            self._live = live
        return self._live

    @property
    def Vm(self) -> np.ndarray:
        """_diag(var), once per point (read-only)."""
        V = self._Vm
        if V is None:
            V = self._Vm = _diag(self.var)
            V.setflags(write=False)
        return V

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
        self._points: dict[bytes, _Point] = {}
        self._by_weights: dict[bytes, dict[bytes, _Point]] = {}
        self._X0 = np.zeros((self.din + self.H, 1 + self.din))
        self._X0[:self.din, 1:] = np.eye(self.din)
        # views `batch` reads (of arrays written only in place, so they stay current)
        self._views = (self.W1.T, self.W2.T, self.W3.T, self.K.T, self.W3[:self.dm][None], self.K[None])
        self.refresh()

    def refresh(self) -> None:
        """Rebuild the stacked output weights after K, W3 or b3 changed. The point memo is the one of these
        output weights (`_by_weights`, shared with the head's clones: a copy of the model at the same theta,
        the do-no-harm reference before the first adaptation, meets the same points)."""
        dm, din = self.dm, self.din
        Wa = np.zeros((2 * dm, din + self.H))
        Wa[:dm, :din] = self.K
        Wa[:, din:] = self.W3
        self._Wa = Wa
        wkey = Wa.tobytes() + self.b3.tobytes()
        pts = self._by_weights.get(wkey)
        if pts is None:
            if len(self._by_weights) > 8:
                self._by_weights.clear()
            pts = self._by_weights[wkey] = {}
        self._points = pts

    def share_memos(self, other: _Head) -> None:
        """Use other's memos (a head of a clone: the same W1, b1, W2, b2, so the same features at a point, and
        points keyed by their output weights)."""
        self._memo = other._memo
        self._by_weights = other._by_weights
        self.refresh()

    def features(self, a: np.ndarray) -> np.ndarray:
        """X = [[a, I], [h2, M]] (din + H, 1 + din), memoised."""
        key = a.tobytes()
        X = self._memo.get(key)
        if X is not None:
            return X
        return self._features(a, key)

    def _features(self, a: np.ndarray, key: bytes) -> np.ndarray:
        din = self.din
        # the arithmetic of W1 a + b1, relu, W2 h1 + b2, relu, diag(m2) W2 diag(m1) W1 (the same BLAS
        # calls and products: a {0, 1} mask as floats multiplies as the boolean one does), fewer temporaries
        a1 = _dot(self.W1, a)
        a1 += self.b1
        m1 = (a1 > 0.0).astype(_F64)
        a2 = _dot(self.W2, a1 * m1)
        a2 += self.b2
        m2 = (a2 > 0.0).astype(_F64)
        X = self._X0.copy()                     # [[., I], [., .]]
        X[:din, 0] = a
        _mul(a2, m2, out=X[din:, 0])
        _mul(m2[:, None], _dot(self.W2, m1[:, None] * self.W1), out=X[din:, 1:])
        X.setflags(write=False)
        if len(self._memo) > 256:
            self._memo.clear()
        self._memo[key] = X
        return X

    def point(self, a: np.ndarray) -> _Point:
        """The head at a, memoised until the output weights change (`refresh`): the filter, the gradient
        and the sensitivities meet the same points within a step. Its arrays are read-only."""
        key = a.tobytes()
        pt = self._points.get(key)
        if pt is not None:
            return pt
        dm, din = self.dm, self.din
        X = self._memo.get(key)
        if X is None:
            X = self._features(a, key)
        R = _dot(self._Wa, X)                   # == self._Wa @ X (the same BLAS call, 2-D)
        out = R[:, 0] + self.b3
        lv = out[dm:]
        var = _exp(_clip(lv, LV_MIN, LV_MAX))   # == exp(minimum(maximum(lv, LV_MIN), LV_MAX))
        R.setflags(write=False)
        out.setflags(write=False)
        var.setflags(write=False)
        pt = _Point(out[:dm], var, R[:dm, 1:], R[:, 1:], lv, X[din:, 0], X[din:, 1:])
        pts = self._points
        if len(pts) > 64:
            pts.clear()
        pts[key] = pt
        return pt

    def var(self, a: np.ndarray) -> np.ndarray:
        X = self.features(a)
        lv = self.W3[self.dm:] @ X[self.din:, 0] + self.b3[self.dm:]
        return np.exp(np.minimum(np.maximum(lv, LV_MIN), LV_MAX))

    def batch(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """a (n, din) -> mean (n, dm), var (n, dm), Jm (n, dm, din)."""
        dm = self.dm
        # the products of the plain form (in comments), with {0, 1} float masks and in-place sums; np.dot is
        # `@`'s BLAS call on 2-D operands (11760 of 11760 random cases, n = 1..400, these shapes), without
        # matmul's dispatch; the weights' transposed views are taken once (`_views`: K, W1, W2, W3 are only
        # ever written in place)
        W1T, W2T, W3T, KT, W3m, K3 = self._views
        a1 = _dot(a, W1T)                       # a1 = a @ W1.T + b1
        a1 += self.b1
        m1 = (a1 > 0.0).astype(_F64)
        a2 = _dot(a1 * m1, W2T)                 # a2 = relu(a1) @ W2.T + b2
        a2 += self.b2
        m2 = (a2 > 0.0).astype(_F64)
        out = _dot(a2 * m2, W3T)                # out = relu(a2) @ W3.T + b3
        out += self.b3
        # Jm_k = K + W3m diag(m2_k) W2 diag(m1_k) W1, batched over the n points
        T0 = W3m * m2[:, None, :]
        # one (n dm, H) @ (H, H) product instead of n stacked (dm, H) ones: the same numbers (OpenBLAS's
        # rows do not depend on their neighbours here: 2160 of 2160 random masks, n = 1..400), 4 -> 1.6 us
        T = _dot(T0.reshape(-1, self.H), self.W2).reshape(T0.shape)
        T *= m1[:, None, :]
        J = T @ self.W1
        J += K3                                 # == K[None] + J (the same sums, one order: commutative)
        var = _exp(_clip(out[:, dm:], LV_MIN, LV_MAX))
        mean = _dot(a, KT)
        mean += out[:, :dm]                     # == a @ K.T + out[:, :dm]
        return mean, var, J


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
    fused_predict = True

    def __init__(self, params: dict[str, np.ndarray], meta: dict, adapt: str = "skip"):
        if adapt not in ("skip", "head"):
            raise ValueError(f"adapt must be 'skip' or 'head', got {adapt!r}")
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
        self._set_b: bytes | None = None   # theta's bytes as `set_params` last wrote them (get_params' bytes)
        self._R_last: np.ndarray | None = None
        # `structural_matrices`' fixed cloud of operating points, and its two fits keyed by the bytes of the
        # part of theta each depends on (the transition head's, the observation head's: the C block)
        self._cloud: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._fit_t: tuple[bytes, np.ndarray] | None = None
        self._fit_o: tuple[bytes, np.ndarray] | None = None
        nz, ny, H = self.nz, self.ny, self.hidden
        if adapt == "skip":
            self._blocks = {"A": slice(0, nz * nz), "B": slice(nz * nz, nz * nz + nz),
                            "C": slice(nz * nz + nz, nz * nz + nz + ny * nz)}
        else:
            nA = nz * (H + 1)
            self._blocks = {"A": slice(0, nA), "C": slice(nA, nA + ny * (H + 1))}
        self._p = max(s.stop for s in self._blocks.values())

    def _za(self, z, u) -> np.ndarray:
        a = np.empty(self.nz + 1)
        a[:self.nz] = z
        a[self.nz] = u
        return a

    # ---------------------------------------------------------------- LatentModel: local models
    def transition(self, z, u, t):
        return self.transition_mean(z, u, t)[:3]

    def transition_mean(self, z, u, t):
        """The transition with the head's mean f(z, u) itself (not A z + B u + c, which rounds differently):
        the observation head then meets, at the predicted mean, the very point `sensitivities` reads."""
        a = self._za(z, u)
        r = self.f.point(a)
        A = r.Jm[:, :self.nz]
        B = r.Jm[:, self.nz:]
        c = r.mean - np.dot(A, z) - B[:, 0] * u
        self._qcache[a.tobytes()] = r.var
        return A, B, c, r.mean

    def process_cov(self, z, u):
        a = self._za(z, u)
        var = self._qcache.get(a.tobytes())
        if var is None:
            var = self.f.var(a)
        return _diag(var)

    def observation(self, z, t):
        z = np.asarray(z, float)
        r = self.o.point(z)
        self._R_last = r.Vm
        return r.Jm, r.mean - np.dot(r.Jm, z)

    def predict_point(self, z: np.ndarray, u: float) -> tuple:
        """What `predict` reads of `transition_mean(z, u)`, `process_cov(z, u)`, `observation(zm)` and
        `obs_cov()`, with the same numbers, in one call: (A, B, zm, qvar, C, d, R), Q = diag(qvar). The offset c
        of the transition (which the filter does not read when it has the mean) is not formed."""
        a = self._za(z, u)
        rf = self.f.point(a)
        Jf = rf.Jm
        zm = rf.mean
        ro = self.o.point(zm)
        C = ro.Jm
        R = self._R_last = ro.Vm
        return Jf[:, :self.nz], Jf[:, self.nz:], zm, rf.var, C, ro.mean - np.dot(C, zm), R

    def obs_cov(self):
        """R at the point of the last `observation` call (the EKF always calls them in that order)."""
        if self._R_last is None:
            self.observation(np.zeros(self.nz), 0)
        return self._R_last

    def decoder(self, z):
        z = np.asarray(z, float)
        r = self.d.point(z)
        return r.Jm, r.mean - np.dot(r.Jm, z), r.Vm

    def transitions_along(self, zs, us, t):
        n, nz = len(us), self.nz
        a = np.empty((n, nz + 1))
        a[:, :nz] = zs[:n]
        a[:, nz] = us
        mean, var, Jm = self.f.batch(a)
        A = Jm[:, :, :nz]
        B = Jm[:, :, nz:]
        c = mean - _einsum("kij,kj->ki", A, a[:, :nz])
        c -= B[:, :, 0] * a[:, nz:]             # == mean - einsum(...) - B[:, :, 0] * a[:, nz:]
        # (Q at these points travels as qvar; process_cov's cache is the filter's: its points are transition's,
        # which stores them, and no process_cov call read a plan point's entry, 0 of 2697 on abrupt seed 0)
        if len(self._qcache) > 256:
            self._qcache.clear()
        return Along(zip(A, B, c), A=A, B=B, c=c, qvar=var, at=(zs, us))   # items: views A[k], B[k], c[k]

    def decoders_along(self, zs):
        zs = np.asarray(zs, float)
        mean, var, Jm = self.d.batch(zs)
        e = mean
        e -= _einsum("kij,kj->ki", Jm, zs)      # == mean - einsum(...) (mean is batch's own array)
        n, d = var.shape
        Rx = np.zeros((n, d, d))
        Rx.reshape(n, d * d)[:, ::d + 1] = var  # _diag(var[k]) for every k at once
        return Along(zip(Jm, e, Rx), D=Jm, e=e, rxvar=var)   # items: views Jm[k], e[k], Rx[k]

    def initial_belief(self) -> Belief:
        """The latent point that decodes to the origin (Newton on the decoder), covariance 0.01 I."""
        z = np.zeros(self.nz)
        for _ in range(5):
            D, e, _ = self.decoder(z)
            z = np.linalg.lstsq(D, -e, rcond=None)[0]
        return Belief(z, 0.01 * np.eye(self.nz))

    def clone(self) -> DeepModel:
        m = DeepModel(self.params, self.meta, self.adapt)
        for mine, theirs in ((self.f, m.f), (self.o, m.o), (self.d, m.d)):
            theirs.share_memos(mine)
        return m

    # ---------------------------------------------------------------- adaptation
    def get_params(self) -> np.ndarray:
        if self._set_b is not None:   # theta as set_params last wrote it (its entries change nowhere else)
            return _frombuffer(self._set_b).copy()
        f, o, nz, ny = self.f, self.o, self.nz, self.ny
        if self.adapt == "skip":
            return np.concatenate((f.K[:, :nz], f.K[:, nz], o.K), axis=None)   # each flattened, row-major
        return np.concatenate([f.W3[:nz].ravel(), f.b3[:nz], o.W3[:ny].ravel(), o.b3[:ny]])

    def set_params(self, theta: np.ndarray) -> None:
        """Writes theta into the live arrays (the memoised hidden features stay valid: theta never
        touches W1, b1, W2, b2)."""
        theta = np.asarray(theta, float)
        if theta.shape != (self._p,):
            raise ValueError(f"theta must have shape ({self._p},), got {theta.shape}")
        tb = theta.tobytes()
        last = self._set_b
        if tb == (last if last is not None else self.get_params().tobytes()):
            self._set_b = tb
            return   # the same bits: the heads' point memos stay valid (a step that moved nothing)
        self._set_b = tb   # what this call writes (theta's entries are only ever written here)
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

    def output_rows(self) -> list[np.ndarray]:
        """'skip': the rows of the skip map K (the default layout); 'head': row i of the head's last layer
        and its bias i (W3[:ny] row-major, then b3[:ny])."""
        if self.adapt == "skip":
            return super().output_rows()
        off, H, ny = self._blocks["C"].start, self.hidden, self.ny
        return [np.r_[off + i * H + np.arange(H), off + ny * H + i] for i in range(ny)]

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
        nz, ny, p = self.nz, self.ny, self._p
        if self.adapt == "skip" and nz == 2 and ny == 2:
            # the loop below for nz = ny = 2 (p = 10), the same entries from one nested list each
            m0, m1 = mu.tolist()
            z0, z1 = zp.tolist()
            u = float(u)
            dzp = np.array([[m0, m1, 0.0, 0.0, u, 0.0, 0.0, 0.0, 0.0, 0.0],
                            [0.0, 0.0, m0, m1, 0.0, u, 0.0, 0.0, 0.0, 0.0]])
            dod = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, z0, z1, 0.0, 0.0],
                            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, z0, z1]])
        elif self.adapt == "skip":
            # the two of `_dtheta`'s four this needs, the same entries (d A and d C are not built)
            dzp = np.zeros((nz, p))
            dod = np.zeros((ny, p))
            for i in range(nz):
                dzp[i, i * nz:(i + 1) * nz] = mu
                dzp[i, nz * nz + i] = u
            off = nz * nz + nz
            for i in range(ny):
                dod[i, off + i * nz:off + (i + 1) * nz] = zp
        else:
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
        z, a, one = self._fit_cloud()
        # each fit again only when the part of theta it reads has moved (an adapting step moves one block)
        theta, c = self.get_params(), self._blocks["C"]
        kt = theta[:c.start].tobytes() + theta[c.stop:].tobytes()
        if self._fit_t is None or self._fit_t[0] != kt:
            fz, _, _ = self.f.batch(a)
            self._fit_t = (kt, np.linalg.lstsq(np.hstack([a, one]), fz, rcond=None)[0])
        W = self._fit_t[1]
        return W[:nz].T.copy(), W[nz:nz + 1].T.copy(), self._sensor_fit(theta)

    def structural_sensor(self) -> np.ndarray:
        """The C of `structural_matrices` (region 'fit') alone: the observation head's fit, without the
        transition head's 400-point batch."""
        return self._sensor_fit(self.get_params())

    def _sensor_fit(self, theta: np.ndarray) -> np.ndarray:
        z, _, one = self._fit_cloud()
        ko = theta[self._blocks["C"]].tobytes()
        if self._fit_o is None or self._fit_o[0] != ko:
            hz, _, _ = self.o.batch(z)
            self._fit_o = (ko, np.linalg.lstsq(np.hstack([z, one]), hz, rcond=None)[0])
        return self._fit_o[1][:self.nz].T.copy()

    def _fit_cloud(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`structural_matrices`' cloud of operating points (z, [z u], ones)."""
        if self._cloud is None:      # the decoder's skip is not adapted: the cloud is fixed for the model
            rng = np.random.default_rng(12345)
            n = 400
            x = rng.uniform(-1.2, 1.2, (n, self.nx))
            z = x @ np.linalg.pinv(self.d.K).T
            u_max = float(self.meta.get("plant_key", [2.0])[-1])
            u = rng.uniform(-0.9, 0.9, n) * u_max
            a = np.hstack([z, u[:, None]])
            one = np.ones((n, 1))
            self._cloud = (z, a, one)
        return self._cloud

    def pred_innovation(self, belief: Belief, u: float, y: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(S, e) exactly as `pred_loglik_grad` computes them."""
        mu, P = belief.mean, belief.cov
        rf = self.f.point(self._za(mu, u))
        A = rf.Jm[:, :self.nz]
        Pp = A @ P @ A.T + _diag(rf.var)
        Pp = 0.5 * (Pp + Pp.T)
        ro = self.o.point(rf.mean)
        C = ro.Jm
        S = C @ Pp @ C.T + _diag(ro.var)
        return 0.5 * (S + S.T), y - ro.mean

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
        if self.adapt == "skip":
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
        do = dod + C @ dzp
        if not full:
            return GradInfo(float(logp), g @ do, do, S, e)
        dR = r[:, None] * (Jlv @ dzp)                           # (ny, p)
        grad = g @ do + np.diag(W) @ dR
        grad += 2.0 * np.einsum("ack,ca->k", dA, P @ A.T @ G)
        grad += 2.0 * np.einsum("iak,ai->k", dC, Pp @ C.T @ W)
        return GradInfo(float(logp), grad, do, S, e)


