"""Chance-constraint tightening from the propagated predictive covariance and from surprise.

For the box |x_i| <= x_max_i each side is a linear constraint G(x) = +-x_i - x_max_i with Lipschitz
constant L_g = 1, so P(G <= 0) >= 1 - delta holds when the predicted mean satisfies
G(x_hat) <= -beta with

    beta_{i,k} = q_{1-delta} sqrt([D_k Sigma_k D_k^T + Rx]_{ii}) + c_i * s_bar,

where Sigma_{k+1} = A_k Sigma_k A_k^T + Q_k (Sigma_0 = current belief covariance), q the standard
normal quantile, and s_bar the smoothed normalised surprise. The paper's safety requirement is on the
joint event (x, u) in S with probability 1 - delta; we ask it of the whole planned trajectory, so by
Boole's inequality each of the 2 nx N half-spaces gets delta / (2 nx N) (q = 3.02 for delta = 0.05,
nx = 2, N = 10); `joint=False` gives the per-constraint, per-step 1.645. The marginal standard deviation is the
exact sigma for a single linear constraint; it is never larger than sqrt(lambda_max) (the paper's
Lemma 1 uses the latter). beta is capped at `cap` * x_max so the tightened box never vanishes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from statistics import NormalDist

import numpy as np

from .models.base import LatentModel


@dataclass(frozen=True)
class TighteningConfig:
    delta: float = 0.05
    use_covariance: bool = True
    surprise_gain: float = 0.02     # c_i, in units of the bound, per unit of normalised surprise
    surprise_cap: float = 10.0      # s_bar is clipped here before it enters beta
    fixed_margin: float = 0.0       # robust MPC: a constant fraction of x_max
    cap: float = 0.9

    joint: bool = True              # split delta over the 2 nx N half-spaces of the plan (Boole)
    inflate: bool = False           # scale the variances by the innovations' evidence of model error

    def __post_init__(self) -> None:
        if not 0.0 < self.delta < 0.5:
            raise ValueError(f"delta must be in (0, 0.5), got {self.delta}")
        if self.surprise_gain < 0 or self.fixed_margin < 0:
            raise ValueError(f"surprise_gain and fixed_margin must be >= 0, got {self.surprise_gain}, "
                             f"{self.fixed_margin}")
        if not 0.0 < self.cap < 1.0:
            raise ValueError(f"cap must be in (0, 1), got {self.cap}")

    def quantile_for(self, nx: int, horizon: int) -> float:
        d = self.delta / (2 * nx * horizon) if self.joint else self.delta
        return _quantile(d)


@lru_cache(maxsize=64)
def _quantile(d: float) -> float:
    return NormalDist().inv_cdf(1.0 - d)


def propagate_cov(Sigma0: np.ndarray, As: Sequence[np.ndarray] | np.ndarray,
                  Qs: Sequence[np.ndarray] | np.ndarray) -> list[np.ndarray]:
    """[Sigma_1, ..., Sigma_N] with Sigma_{k+1} = A_k Sigma_k A_k^T + Q_k."""
    out = []
    S = Sigma0
    for A, Q in zip(As, Qs):
        S = np.dot(np.dot(A, S), A.T) + Q   # == A @ S @ A.T bit for bit, cheaper for 2 x 2
        out.append(S)
    return out


def _propagate_into(Sigma0: np.ndarray, As: Sequence[np.ndarray] | np.ndarray,
                    Qs: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    """np.array(propagate_cov(Sigma0, As, Qs)) written into one array (N, n, n) (the same products:
    np.dot into `out` is the same BLAS call); a time-invariant plan passes (A,) * N and (Q,) * N."""
    P = np.empty((len(As),) + Sigma0.shape)
    S = Sigma0
    dot, add = np.dot, np.add
    for A, Q, Pk in zip(As, Qs, P):
        dot(dot(A, S), A.T, out=Pk)
        add(Pk, Q, out=Pk)
        S = Pk
    return P


def _decoded_variances(D: np.ndarray, P: np.ndarray, Rx: np.ndarray) -> np.ndarray:
    """diag(D P_k D^T) + diag(Rx) for a constant decoder. D = I (the linear family): the einsum's sum
    for entry i has the single nonzero term P_kii (the others are 0 * P, exactly 0 for finite P), so
    the diagonal is the same number."""
    n = D.shape[0]
    if D.shape == P.shape[1:] and D.tobytes() == _eye_bytes(n) and np.isfinite(P).all():
        return np.diagonal(P, 0, 1, 2) + np.diag(Rx)   # P[:, i, i] for each i (a view, the same numbers)
    return np.einsum("ij,kjl,il->ki", D, P, D) + np.diag(Rx)


@lru_cache(maxsize=8)
def _eye_bytes(n: int) -> bytes:
    return np.eye(n).tobytes()


def _vars2(cov0: np.ndarray, As: Sequence, Qs: Sequence, Ds: Sequence, rx: Sequence) -> np.ndarray:
    """diag(D_k Sigma_k D_k^T) + rx_k (N, 2) along the recursion Sigma_{k+1} = A_k Sigma_k A_k^T + Q_k for
    2 x 2 matrices, in Python floats with the symmetric entries computed once: As, Ds sequences of 4-tuples
    (row-major; a D of None is the identity), Qs of (q00, q01, q11), rx of pairs. The same formulas as
    `_propagate_into` and `_decoded_variances`, rounded without BLAS's fused multiply-adds (last bits)."""
    (p, q), (q_, s) = cov0.tolist()
    q = 0.5 * (q + q_)
    out = []
    for (a, b, c, d), (q0, q1, q2), D, (x0, x1) in zip(As, Qs, Ds, rx):
        r0, r1, r2, r3 = a * p + b * q, a * q + b * s, c * p + d * q, c * q + d * s
        p, q, s = r0 * a + r1 * b + q0, r0 * c + r1 * d + q1, r2 * c + r3 * d + q2
        if D is None:
            out.append((p + x0, s + x1))
        else:
            e0, e1, e2, e3 = D
            out.append((e0 * (e0 * p + e1 * q) + e1 * (e0 * q + e1 * s) + x0,
                        e2 * (e2 * p + e3 * q) + e3 * (e2 * q + e3 * s) + x1))
    return np.array(out)


def _flat2(M: np.ndarray) -> tuple[float, float, float, float]:
    (a, b), (c, d) = M.tolist()
    return a, b, c, d


def _sym2(Q: np.ndarray) -> tuple[float, float, float]:
    (a, b), (c, d) = Q.tolist()
    return a, 0.5 * (b + c), d


def _ti_variances(D: np.ndarray, cov0: np.ndarray, A: np.ndarray, Q: np.ndarray, Rx: np.ndarray,
                  N: int) -> np.ndarray:
    """The time-invariant, constant-decoder plan's variances: closed-form 2 x 2 (`_vars2`) when every matrix
    is 2 x 2, else the stacked numpy recursion."""
    if A.shape == (2, 2) and D.shape == (2, 2) and cov0.shape == (2, 2):
        rx = np.diag(Rx).tolist()
        if D.tobytes() == _eye_bytes(2):
            # `_vars2` with every A_k, Q_k the same and D = I, the constants out of the loop (the same numbers)
            a, b, c, d = _flat2(A)
            q0, q1, q2 = _sym2(Q)
            x0, x1 = rx
            (p, q), (q_, s) = cov0.tolist()
            q = 0.5 * (q + q_)
            out = []
            for _ in range(N):
                r0, r1, r2, r3 = a * p + b * q, a * q + b * s, c * p + d * q, c * q + d * s
                p, q, s = r0 * a + r1 * b + q0, r0 * c + r1 * d + q1, r2 * c + r3 * d + q2
                out.append((p + x0, s + x1))
            return np.array(out)
        return _vars2(cov0, (_flat2(A),) * N, (_sym2(Q),) * N, (_flat2(D),) * N, (rx,) * N)
    return _decoded_variances(D, _propagate_into(cov0, (A,) * N, (Q,) * N), Rx)


def plan_variances(model: LatentModel, cov0: np.ndarray, trans: list, decs: list, zs: np.ndarray,
                   us: np.ndarray) -> np.ndarray:
    """Physical marginal variances (N, nx) along the plan: diag(D_k Sigma_k D_k^T + Rx_k), with
    Sigma_k propagated from the belief covariance cov0 through the plan's linearisations `trans`
    (N tuples (A_k, B_k, c_k)) and the model's process covariance at (zs[k], us[k])."""
    N = len(trans)
    if model.time_invariant:
        A = trans[0][0]
        Q = model.process_cov(zs[0], float(us[0]))
        if model.constant_decoder:
            D, _, Rx = decs[0]
            steady = model.memo_covariances and model.__dict__.get("_pv_A") is A
            if model.memo_covariances:
                model.__dict__["_pv_A"] = A
            if steady:
                # a function of (A, Q, cov0, D, Rx) only: memoised on those numbers (see LatentModel)
                key = (b"v", N, A.tobytes(), Q.tobytes(), cov0.tobytes(), D.tobytes(), Rx.tobytes())
                memo = model.__dict__.setdefault("_pv_memo", {})
                pv = memo.get(key)
                if pv is None:
                    pv = _ti_variances(D, cov0, A, Q, Rx, N)
                    pv.setflags(write=False)
                    if len(memo) > 16:
                        memo.clear()
                    memo[key] = pv
                return pv
            return _ti_variances(D, cov0, A, Q, Rx, N)
        P = _propagate_into(cov0, (A,) * N, (Q,) * N)
    else:
        at = getattr(trans, "at", None)
        qvar = getattr(trans, "qvar", None)
        As = getattr(trans, "A", None)
        if qvar is not None and at is not None and at[0] is zs and at[1] is us and len(qvar) == N:
            # the model evaluated Q at these very points with the transitions (`Along`): diag(qvar[k])
            Ds = getattr(decs, "D", None)
            rxvar = getattr(decs, "rxvar", None)
            if (As is not None and Ds is not None and rxvar is not None and not model.constant_decoder
                    and len(As) == N and len(Ds) == N and As.shape[1:] == (2, 2) and Ds.shape[1:] == (2, 2)
                    and cov0.shape == (2, 2)):
                # the stacked plan with a diagonal Q: the closed-form 2 x 2 recursion and decoding
                return _vars2(cov0, As.reshape(N, 4).tolist(), [(q0, 0.0, q1) for q0, q1 in qvar.tolist()],
                              Ds.reshape(N, 4).tolist(), rxvar.tolist())
            nz = qvar.shape[1]
            Qd = np.zeros((N, nz, nz))
            Qd.reshape(N, nz * nz)[:, ::nz + 1] = qvar
            Qs: Sequence[np.ndarray] | np.ndarray = Qd
        else:
            Qs = [model.process_cov(zs[k], float(us[k])) for k in range(N)]
        if As is not None and len(As) == N and len(Qs) == N:
            P = _propagate_into(cov0, As, Qs)
        else:
            P = np.array(propagate_cov(cov0, As if As is not None else [tr[0] for tr in trans], Qs))
    if model.constant_decoder:
        D, _, Rx = decs[0]
        return np.einsum("ij,kjl,il->ki", D, P, D) + np.diag(Rx)
    Ds = getattr(decs, "D", None)
    rxvar = getattr(decs, "rxvar", None)
    if Ds is None or rxvar is None:
        Ds = np.array([d[0] for d in decs])
        rxvar = np.array([np.diag(d[2]) for d in decs])
    return np.einsum("kij,kjl,kil->ki", Ds, P, Ds) + rxvar


def tightening(cfg: TighteningConfig | None, x_max: np.ndarray, phys_vars: np.ndarray,
               s_bar: float) -> np.ndarray:
    """beta (N, nx) from the physical marginal variances phys_vars (N, nx)."""
    N, nx = phys_vars.shape
    if cfg is None:
        return np.zeros((N, nx))
    beta = np.zeros((N, nx))
    if cfg.use_covariance:
        v = np.sqrt(np.maximum(phys_vars, 0.0))
        v *= _quantile(cfg.delta / (2 * nx * N) if cfg.joint else cfg.delta)   # == quantile_for(nx, N) * v
        beta += v
    xm = x_max.tolist()
    if cfg.surprise_gain > 0:
        g = cfg.surprise_gain * min(max(s_bar, 0.0), cfg.surprise_cap)
        beta += np.array([g * x for x in xm])   # == g * x_max[None, :] (the same products, broadcast)
    if cfg.fixed_margin > 0:
        beta += np.array([cfg.fixed_margin * x for x in xm])
    return np.minimum(beta, np.array([cfg.cap * x for x in xm]), out=beta)
