"""The latent-model interface shared by the linear and the deep family, and the belief filter.

A model gives, around a point, the affine pieces the filter and the BMPC need:

    z[t+1] ~ N(f(z, u), Q(z, u)),   f(z, u) ~= A z + B u + c        (transition)
    o[t]   ~ N(h(z), R),            h(z)    ~= C z + d              (observation)
    x[t]   ~ N(g(z), Rx),           g(z)    ~= D z + e              (decoder to physical space)

Adaptive models expose a flat parameter vector theta and the gradient of the one-step predictive
log-likelihood log p_theta(o[t+1] | z_t, u_t) with the belief (z_t, P_t) held fixed; optional features
are declared on the interface (see `LatentModel`).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import MISSING, dataclass, fields
from typing import TypeVar

import numpy as np

AdaptConfigLike = TypeVar("AdaptConfigLike")
_T = TypeVar("_T")


def fast_init(cls: type[_T]) -> type[_T]:
    """Give a frozen dataclass an __init__ that fills the instance dict directly (the generated one
    goes through object.__setattr__ per field, about 2.5x slower; these are built several times per
    step). Same signature and defaults (plain defaults only), still frozen, same eq/repr/hash."""
    fs = fields(cls)  # type: ignore[arg-type]
    if any(f.default_factory is not MISSING or not f.init for f in fs) or hasattr(cls, "__post_init__"):
        raise TypeError(f"fast_init: {cls.__name__} needs plain fields")
    args = ", ".join(f.name if f.default is MISSING else f"{f.name}=__dflt_{f.name}" for f in fs)
    body = "".join(f"    __d[{f.name!r}] = {f.name}\n" for f in fs)
    ns: dict = {f"__dflt_{f.name}": f.default for f in fs if f.default is not MISSING}
    exec(f"def __init__(self, {args}):\n    __d = self.__dict__\n{body}", ns)
    init = ns["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    cls.__init__ = init  # type: ignore[misc,method-assign]
    return cls

LOG2PI = float(np.log(2.0 * np.pi))


@fast_init
@dataclass(frozen=True)
class Belief:
    """Gaussian belief over the latent state: mean (nz,), cov (nz, nz)."""

    mean: np.ndarray
    cov: np.ndarray


@fast_init
@dataclass(frozen=True)
class Predictive:
    """One-step predictive: latent prior (z_mean, z_cov) and observation density N(o_mean, o_cov)."""

    z_mean: np.ndarray
    z_cov: np.ndarray
    o_mean: np.ndarray
    o_cov: np.ndarray
    C: np.ndarray  # observation Jacobian at z_mean


@fast_init
@dataclass(frozen=True)
class GradInfo:
    """log p(o | z_prev, u_prev) with its gradient (p,) and the Jacobian (ny, p) of the predicted
    observation mean with respect to theta (for Gauss-Newton preconditioning)."""

    logp: float
    grad: np.ndarray
    jac: np.ndarray
    o_cov: np.ndarray
    innov: np.ndarray  # o - predicted mean


class Along(list):
    """A list of per-step tuples along a plan (what `transitions_along` / `decoders_along` return) that also
    carries the same numbers stacked, for consumers that work on the whole horizon at once: keyword
    arrays, e.g. A (N, nz, nz), B (N, nz, 1), c (N, nz), qvar (N, nz) (the diagonal of Q at each point)
    and `at` = (zs, us), the points they were evaluated at; or D (N, nx, nz), e (N, nx), rxvar (N, nx)."""

    def __init__(self, items, **stacked):
        super().__init__(items)
        self.__dict__.update(stacked)


class LatentModel(ABC):
    """A latent state-space model the filter, the surprise and the BMPC can use.

    Declared features (class attributes; the controller reads these, never probes with hasattr):
        adaptive          theta can be read and set (get_params / set_params / pred_loglik_grad)
        time_invariant    the transition's linearisation (A, B, c) and Q are the same everywhere, so
                          `transitions_along` may return one tuple N times (the linear family)
        constant_decoder  the decoder (D, e, Rx) does not depend on z
        memo_covariances  A, Q, C and R do not depend on the state, so covariances may be memoised on
                          their values (a fixed model's filter reaches a fixed point: every step a hit)
        has_sensitivities / has_structure   true when the model implements `sensitivities` /
                          `structural_matrices` (the recursive gradient / the structural bank)
    """

    family: str = "abstract"
    nz: int = 2
    ny: int = 2
    nx: int = 2
    adaptive: bool = False
    time_invariant: bool = False
    constant_decoder: bool = False
    # the filter's covariance recursion depends on the model's matrices and the covariance only (a
    # linear model): the filter and the tightening may memoise it on those numbers (read-only results)
    memo_covariances: bool = False
    # the model has `predict_point(z, u)` -> (A, B, f(z, u), diag of Q, C, d, R) for `predict` (the deep family)
    fused_predict: bool = False

    @property
    def has_sensitivities(self) -> bool:
        return type(self).sensitivities is not LatentModel.sensitivities

    @property
    def has_structure(self) -> bool:
        return type(self).structural_matrices is not LatentModel.structural_matrices

    @abstractmethod
    def transition(self, z: np.ndarray, u: float, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, c) with f(z', u') ~= A z' + B u' + c near (z, u); f(z, u) exact at the point."""

    def transition_mean(self, z: np.ndarray, u: float, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                     np.ndarray | None]:
        """(A, B, c, f(z, u)): `transition` and the mean at the point where the model has it exactly (the deep
        family's head output, which its other calls at that point read too); None: the filter forms
        A z + B u + c itself."""
        A, B, c = self.transition(z, u, t)
        return A, B, c, None

    @abstractmethod
    def process_cov(self, z: np.ndarray, u: float) -> np.ndarray:
        """Latent process-noise covariance Q (nz, nz)."""

    @abstractmethod
    def observation(self, z: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(C, d) with h(z') ~= C z' + d near z."""

    @abstractmethod
    def obs_cov(self) -> np.ndarray:
        """Observation-noise covariance R (ny, ny)."""

    @abstractmethod
    def decoder(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(D, e, Rx): x ~= D z + e with decoder covariance Rx (nx, nx)."""

    def initial_belief(self) -> Belief:
        return Belief(np.zeros(self.nz), 0.01 * np.eye(self.nz))

    def transitions_along(self, zs: np.ndarray, us: np.ndarray, t: int) -> list:
        """Linearisations along a plan: zs (N, nz), us (N,). Models may batch this."""
        return [self.transition(zs[k], float(us[k]), t + k) for k in range(len(us))]

    def decoders_along(self, zs: np.ndarray) -> list:
        return [self.decoder(zs[k]) for k in range(len(zs))]

    # ---- adaptation (adaptive models only)
    def get_params(self) -> np.ndarray:
        raise NotImplementedError

    def set_params(self, theta: np.ndarray) -> None:
        raise NotImplementedError

    def param_blocks(self) -> dict[str, slice]:
        """Named groups of theta (for the prior and the reporting)."""
        raise NotImplementedError

    def pred_loglik_grad(self, belief: Belief, u: float, y: np.ndarray, t: int, full: bool = True) -> GradInfo:
        """`full=False` lets a model skip the covariance part of the gradient (Fisher scoring)."""
        raise NotImplementedError

    def pred_innovation(self, belief: Belief, u: float, y: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(o_cov, innov) of `pred_loglik_grad` (all the recursive Fisher-scoring step needs of it); a
        model may compute them without the Jacobian, with the same arithmetic."""
        gi = self.pred_loglik_grad(belief, u, y, t, full=False)
        return gi.o_cov, gi.innov

    def sensitivities(self, belief: Belief, u: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                                np.ndarray]:
        """(z_pred, d z_pred/d theta at fixed belief, d(C z)/d theta at fixed z, A, C) for the recursive
        prediction-error gradient (`adaptation.adapt_step`)."""
        raise NotImplementedError

    def structural_matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C) of the model in output-space terms, for the structural bank."""
        raise NotImplementedError

    def structural_sensor(self) -> np.ndarray:
        """The C of `structural_matrices` alone (the bank's back-off reads it every step it backs off; a
        family whose A and B cost more to find can skip them)."""
        return self.structural_matrices()[2]

    def output_rows(self) -> list[np.ndarray]:
        """For each output channel i, the indices of theta (in the "C" block) that scale it: multiplying
        them by g multiplies that channel's predicted observation by g. Default: the C block is the
        (ny, k) observation map, row-major."""
        sl = self.param_blocks()["C"]
        return list(np.arange(sl.start, sl.stop).reshape(self.ny, -1))

    def adapt_config(self, base: AdaptConfigLike) -> AdaptConfigLike:
        """A family may rescale the shared adaptation settings for its own theta (default: unchanged)."""
        return base

    def clone(self) -> LatentModel:
        import copy

        return copy.deepcopy(self)


_dot = np.dot   # == `@` bit for bit on 1-D/2-D operands (the same BLAS call), without matmul's dispatch cost
_EYE: dict[int, np.ndarray] = {}


def _eye(n: int) -> np.ndarray:
    """A shared read-only identity (the filter uses one every update)."""
    e = _EYE.get(n)
    if e is None:
        e = np.eye(n)
        e.flags.writeable = False
        _EYE[n] = e
    return e


def inv_sym(S: np.ndarray) -> np.ndarray:
    """Inverse of a small SPD matrix (closed form for 2x2: this runs several times per step)."""
    if S.shape == (2, 2):
        (a, b), (_, d) = S.tolist()   # Python floats: the same IEEE arithmetic as numpy scalars, cheaper
        det = a * d - b * b
        if det != 0.0:
            return np.array([[d / det, -b / det], [-b / det, a / det]])
        a, b, d = S[0, 0], S[0, 1], S[1, 1]   # numpy's division-by-zero semantics (inf/nan, a warning)
        return np.array([[d, -b], [-b, a]]) / det
    return np.linalg.inv(S)


def gauss_logpdf(e: np.ndarray, S: np.ndarray) -> tuple[float, np.ndarray, float]:
    """log N(e; 0, S), S^{-1} e, and e^T S^{-1} e."""
    if S.shape == (2, 2):
        (a, b), (_, d) = S.tolist()
        det = a * d - b * b
        if det <= 0 or a <= 0:
            raise np.linalg.LinAlgError("predictive covariance is not positive definite")
        e0, e1 = e.tolist()
        g0 = (d * e0 - b * e1) / det
        g1 = (a * e1 - b * e0) / det
        maha = e0 * g0 + e1 * g1
        return -0.5 * (maha + math.log(det) + 2 * LOG2PI), np.array([g0, g1]), maha
    L = np.linalg.cholesky(S)
    a = np.linalg.solve(L, e)
    maha = float(a @ a)
    logdet = 2.0 * float(np.sum(np.log(np.diag(L))))
    Sinv_e = np.linalg.solve(L.T, a)
    return -0.5 * (maha + logdet + len(e) * LOG2PI), Sinv_e, maha


def _memo(model: LatentModel) -> dict:
    d = model.__dict__.get("_cov_memo")
    if d is None:
        d = model.__dict__["_cov_memo"] = {}
    elif len(d) > 16:
        d.clear()
    return d


def _steady(model: LatentModel, slot: str, M: np.ndarray) -> bool:
    """True when M is the very array this slot saw last time (a model that is not being adapted hands
    out the same matrices every step): only then is a memo lookup worth its key. An adapted model's
    matrices are new arrays every step, so it skips the memo (which is always safe to skip)."""
    d = model.__dict__
    same = d.get(slot) is M
    d[slot] = M
    return same


def _frozen(*arrs: np.ndarray) -> tuple:
    for a in arrs:
        a.setflags(write=False)
    return arrs


def _sandwich2(a: float, b: float, c: float, d: float, p: float, q: float,
               s: float) -> tuple[float, float, float]:
    """Entries (00, 01, 11) of M P M^T for M = [[a, b], [c, d]] and a symmetric P = [[p, q], [q, s]], in
    Python floats (the filter's and the tightening's 2 x 2 arithmetic; the tightening's loops inline it)."""
    r0, r1, r2, r3 = a * p + b * q, a * q + b * s, c * p + d * q, c * q + d * s
    return r0 * a + r1 * b, r0 * c + r1 * d, r2 * c + r3 * d


def _pred_covs(A: np.ndarray, P: np.ndarray, Q: np.ndarray, C: np.ndarray,
               R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P', S) of the time update: P' = sym(A P A^T + Q), S = sym(C P' C^T + R). For 2 x 2 matrices in Python
    floats with the symmetric entries computed once (P symmetric, as every belief covariance here is):
    about a third of numpy's time on these sizes; the last bits differ from BLAS's (fused multiply-adds)."""
    if A.shape == (2, 2) and C.shape == (2, 2):
        (a, b), (c, d) = A.tolist()
        (p, q), (_, s) = P.tolist()
        (q00, q01), (q10, q11) = Q.tolist()
        x00, x01, x11 = _sandwich2(a, b, c, d, p, q, s)
        p00, p01, p11 = x00 + q00, x01 + 0.5 * (q01 + q10), x11 + q11
        (a, b), (c, d) = C.tolist()
        (q00, q01), (q10, q11) = R.tolist()
        x00, x01, x11 = _sandwich2(a, b, c, d, p00, p01, p11)
        s00, s01, s11 = x00 + q00, x01 + 0.5 * (q01 + q10), x11 + q11
        return np.array([[p00, p01], [p01, p11]]), np.array([[s00, s01], [s01, s11]])
    Pp = _dot(_dot(A, P), A.T) + Q
    Pp = 0.5 * (Pp + Pp.T)
    S = _dot(_dot(C, Pp), C.T) + R
    return Pp, 0.5 * (S + S.T)


def _predict_fused(model: LatentModel, b: Belief, u: float) -> Predictive | None:
    """`predict` for a model with `predict_point` (diagonal Q and R, the mean from the model): the same float
    arithmetic as the general path below with Q = diag(qvar), R = diag(rvar) (their zero off-diagonal entries
    added as there, so the same numbers, signed zeros included), without building Q or the offset c.
    None when a matrix is not 2 x 2 (the caller takes the general path)."""
    A, B, zm, qv, C, d, R = model.predict_point(b.mean, u)  # type: ignore[attr-defined]
    if A.shape != (2, 2) or B.shape != (2, 1) or C.shape != (2, 2) or R.shape != (2, 2) or len(qv) != 2:
        return None
    (a, b_), (c, d_) = A.tolist()
    (p, q), (_, s) = b.cov.tolist()
    q00, q11 = qv.tolist()
    x00, x01, x11 = _sandwich2(a, b_, c, d_, p, q, s)
    p00, p01, p11 = x00 + q00, x01 + 0.5 * (0.0 + 0.0), x11 + q11
    (c0, c1), (c2, c3) = C.tolist()
    (r00, r01), (r10, r11) = R.tolist()
    x00, x01, x11 = _sandwich2(c0, c1, c2, c3, p00, p01, p11)
    s00, s01, s11 = x00 + r00, x01 + 0.5 * (r01 + r10), x11 + r11
    z0, z1 = zm.tolist()
    d0, d1 = d.tolist()
    return Predictive(zm, np.array([[p00, p01], [p01, p11]]),
                      np.array([c0 * z0 + c1 * z1 + d0, c2 * z0 + c3 * z1 + d1]),
                      np.array([[s00, s01], [s01, s11]]), C)


def predict(model: LatentModel, b: Belief, u: float, t: int) -> Predictive:
    """EKF time update and observation predictive: z' = f(z,u), P' = A P A^T + Q, S = C P' C^T + R."""
    if model.fused_predict:
        pr = _predict_fused(model, b, u)
        if pr is not None:
            return pr
    A, B, c, zm = model.transition_mean(b.mean, u, t)
    two = A.shape == (2, 2) and B.shape == (2, 1)
    if zm is not None:
        if two:
            z0, z1 = zm.tolist()
    elif two:   # z' = A z + B u + c in Python floats (the covariances below likewise)
        (a0, a1), (a2, a3) = A.tolist()
        m0, m1 = b.mean.tolist()
        (b0,), (b1,) = B.tolist()
        c0, c1 = c.tolist()
        z0, z1 = a0 * m0 + a1 * m1 + b0 * u + c0, a2 * m0 + a3 * m1 + b1 * u + c1
        zm = np.array([z0, z1])
    else:
        zm = _dot(A, b.mean) + B[:, 0] * u + c
    Q = model.process_cov(b.mean, u)
    C, d = model.observation(zm, t + 1)
    R = model.obs_cov()
    if model.memo_covariances and not b.cov.flags.writeable and _steady(model, "_memo_A", A):
        # the same arithmetic as below, on the same numbers, done once per distinct (A, Q, C, R, P). Only for
        # a covariance the memo produced (read-only: `update`'s memo, entered while C is steady): a filter at
        # its fixed point hands those back every step, while the filter of a model adapted at the last step
        # hands a new one, for which the key would cost without a hit (skipping is always safe)
        key = (b"p", A.tobytes(), Q.tobytes(), C.tobytes(), R.tobytes(), b.cov.tobytes())
        memo = _memo(model)
        hit = memo.get(key)
        if hit is None:
            hit = memo[key] = _frozen(*_pred_covs(A, b.cov, Q, C, R))
        P, S = hit
    else:
        P, S = _pred_covs(A, b.cov, Q, C, R)
    if two and C.shape == (2, 2):
        (c0, c1), (c2, c3) = C.tolist()
        d0, d1 = d.tolist()
        return Predictive(zm, P, np.array([c0 * z0 + c1 * z1 + d0, c2 * z0 + c3 * z1 + d1]), S, C)
    return Predictive(zm, P, _dot(C, zm) + d, S, C)


def kalman_gain(pred: Predictive) -> tuple[np.ndarray, np.ndarray]:
    """(K, I - K C) of the EKF update with this predictive (what `update` computes)."""
    C, P, S = pred.C, pred.z_cov, pred.o_cov
    if C.shape == (2, 2) and P.shape == (2, 2):
        (s0, s1), (_, s3) = S.tolist()
        det = s0 * s3 - s1 * s1
        if det != 0.0:
            (c0, c1), (c2, c3) = C.tolist()
            (p0, p1), (_, p3) = P.tolist()
            i0, i1, i3 = s3 / det, -s1 / det, s0 / det
            # K = P C^T S^-1 (P, S symmetric)
            w0, w1, w2, w3 = p0 * c0 + p1 * c1, p0 * c2 + p1 * c3, p1 * c0 + p3 * c1, p1 * c2 + p3 * c3
            k0, k1, k2, k3 = w0 * i0 + w1 * i1, w0 * i1 + w1 * i3, w2 * i0 + w3 * i1, w2 * i1 + w3 * i3
            return (np.array([[k0, k1], [k2, k3]]),
                    np.array([[1.0 - (k0 * c0 + k1 * c2), -(k0 * c1 + k1 * c3)],
                              [-(k2 * c0 + k3 * c2), 1.0 - (k2 * c1 + k3 * c3)]]))
    K = _dot(inv_sym(S), _dot(C, P)).T
    return K, _eye(len(P)) - _dot(K, C)


def _joseph(K: np.ndarray, IKC: np.ndarray, P: np.ndarray, R: np.ndarray) -> np.ndarray:
    """sym((I - K C) P (I - K C)^T + K R K^T); 2 x 2 in floats (symmetric entries once)."""
    if P.shape == (2, 2) and K.shape == (2, 2):
        (l0, l1), (l2, l3) = IKC.tolist()
        (p0, p1), (_, p3) = P.tolist()
        (k0, k1), (k2, k3) = K.tolist()
        (r0, r1), (r2, r3) = R.tolist()
        a00, a01, a11 = _sandwich2(l0, l1, l2, l3, p0, p1, p3)
        b00, b01, b11 = _sandwich2(k0, k1, k2, k3, r0, 0.5 * (r1 + r2), r3)
        n00, n01, n11 = a00 + b00, a01 + b01, a11 + b11
        return np.array([[n00, n01], [n01, n11]])
    Pn = _dot(_dot(IKC, P), IKC.T) + _dot(_dot(K, R), K.T)
    return 0.5 * (Pn + Pn.T)


def _update_key(C: np.ndarray, P: np.ndarray, S: np.ndarray, R: np.ndarray) -> tuple:
    return (b"u", C.tobytes(), P.tobytes(), S.tobytes(), R.tobytes())


def update_memo_hit(model: LatentModel, pred: Predictive) -> tuple | None:
    """`update`'s memoised (K, P_new) for this predictive, if it holds one (None otherwise)."""
    d = model.__dict__.get("_cov_memo")
    if d is None:
        return None
    return d.get(_update_key(pred.C, pred.z_cov, pred.o_cov, model.obs_cov()))


def update(model: LatentModel, pred: Predictive, y: np.ndarray,
           gain: tuple[np.ndarray, np.ndarray] | None = None) -> Belief:
    """EKF measurement update (Joseph form). `gain`: `kalman_gain(pred)` when the caller has it."""
    C, P, S = pred.C, pred.z_cov, pred.o_cov
    if model.memo_covariances and _steady(model, "_memo_C", C):
        R = model.obs_cov()
        key = _update_key(C, P, S, R)
        memo = _memo(model)
        hit = memo.get(key)
        if hit is None:
            K, IKC = gain if gain is not None else kalman_gain(pred)
            hit = memo[key] = _frozen(K, _joseph(K, IKC, P, R))
        return Belief(pred.z_mean + _dot(hit[0], y - pred.o_mean), hit[1])
    K, IKC = gain if gain is not None else kalman_gain(pred)
    m = pred.z_mean + _dot(K, y - pred.o_mean)
    return Belief(m, _joseph(K, IKC, P, model.obs_cov()))
