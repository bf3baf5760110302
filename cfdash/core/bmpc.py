"""Bayesian MPC as one sparse convex QP per step, solved by OSQP (set up once, updated in place).

Decision vector v = [z_1..z_N (N nz), u_0..u_{N-1} (N), s_1..s_N (N nx)], with the affine model
linearised along the previous plan:

    min  sum_k (D_k z_k + e_k - r_k)^T Q (D_k z_k + e_k - r_k) + R u_k^2 + w1 1^T s_k + w2 |s_k|^2
    s.t. z_{k+1} = A_k z_k + B_k u_k + c_k                (z_0 = belief mean)
         |u_k| <= u_max                                   (hard)
         -x_max + beta_k - s_k <= D_k z_k + e_k <= x_max - beta_k + s_k,   s_k >= 0

The slack makes the state constraints soft with an exact L1 penalty (w1 far above any multiplier
seen here), so the QP is feasible for every belief; |u| <= u_max stays hard. The sparsity pattern
is fixed at setup: every A_k, B_k, D_k block is stored dense, and each step only writes new values
(`update(Ax=...)`, `update(Px=...)` when the decoder changes, `update(q, l, u)`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from ._fastnp import clip as _clip
from ._fastnp import einsum as _einsum
from .models.base import fast_init

INF = 1e30
_take = np.take
_OK = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_ALGEBRA: list[dict] = []


def _algebra_kw() -> dict:
    """{"algebra": OSQP's default algebra}, looked up once per process: `osqp.OSQP()` otherwise tries to
    import each optional algebra (cuda, mkl) on every construction, about 0.3 ms of failed imports."""
    if not _ALGEBRA:
        try:
            from osqp.interface import default_algebra

            _ALGEBRA.append({"algebra": default_algebra()})
        except (ImportError, RuntimeError):   # another osqp layout: let OSQP() choose each time
            _ALGEBRA.append({})
    return _ALGEBRA[0]


@dataclass(frozen=True)
class MPCConfig:
    horizon: int = 10
    Q: tuple[float, float] = (8.0, 3.0)
    R: float = 0.05
    slack_l1: float = 1e3
    slack_l2: float = 10.0
    eps: float = 1e-4
    max_iter: int = 4000

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.R <= 0 or min(self.Q) < 0:
            raise ValueError("R must be > 0 and Q >= 0")


@fast_init
@dataclass
class QPResult:
    u: float
    z_plan: np.ndarray   # (N, nz) predicted latent states z_1..z_N
    u_plan: np.ndarray   # (N,)
    status: str
    ok: bool
    iters: int
    solve_us: float
    fallback: bool


class _Pattern:
    """COO entries with stable slots, so values can be rewritten in CSC order."""

    def __init__(self, shape: tuple[int, int]):
        self.shape = shape
        self.rows: list[int] = []
        self.cols: list[int] = []

    def add(self, r0: int, c0: int, nr: int, nc: int) -> np.ndarray:
        """Reserve a dense nr x nc block; returns its slot ids (nr, nc)."""
        n0 = len(self.rows)
        if nr == 1 and nc == 1:
            self.rows.append(r0)
            self.cols.append(c0)
            return np.array([[n0]])
        ids = np.arange(n0, n0 + nr * nc).reshape(nr, nc)
        self.rows.extend([r0 + i for i in range(nr) for _ in range(nc)])   # row-major, as ids
        self.cols.extend([c0 + j for _ in range(nr) for j in range(nc)])
        return ids

    def finish(self) -> tuple[sp.csc_matrix, np.ndarray]:
        """CSC with placeholder data, and perm such that csc.data[k] holds slot perm[k]."""
        n = len(self.rows)
        M = sp.csc_matrix((np.arange(1, n + 1, dtype=float), (self.rows, self.cols)), shape=self.shape)
        M.sort_indices()
        perm = M.data.astype(int) - 1
        assert len(perm) == n, "duplicate entries in the QP pattern"
        return M, perm


class BMPC:
    """Sparse tracking MPC with soft, tightened state constraints."""

    def __init__(self, cfg: MPCConfig, nz: int, nx: int, x_max: np.ndarray, u_max: float):
        self.cfg, self.nz, self.nx = cfg, nz, nx
        self.x_max, self.u_max = np.asarray(x_max, float), float(u_max)
        self._neg_x_max = -self.x_max     # the lower bounds' -x_max + beta (the same sums)
        N = cfg.horizon
        self.N = N
        self.iz = lambda k: k * nz                      # z_{k+1} offset, k = 0..N-1
        self.iu = N * nz
        self.is_ = N * nz + N
        self.nv = N * nz + N + N * nx
        self.Qx = np.diag(cfg.Q)
        # --- constraint pattern
        nrow = N * nz + N + 3 * N * nx
        pa = _Pattern((nrow, self.nv))
        self.slot_I, self.slot_A, self.slot_B = [], [], []
        for k in range(N):
            r = k * nz
            self.slot_I.append(pa.add(r, self.iz(k), nz, nz))
            self.slot_B.append(pa.add(r, self.iu + k, nz, 1))
            if k > 0:
                self.slot_A.append(pa.add(r, self.iz(k - 1), nz, nz))
        r_u = N * nz
        self.slot_u = [pa.add(r_u + k, self.iu + k, 1, 1) for k in range(N)]
        r_hi = r_u + N
        r_lo = r_hi + N * nx
        r_s = r_lo + N * nx
        self.slot_Dhi, self.slot_Dlo, self.slot_shi, self.slot_slo, self.slot_s = [], [], [], [], []
        for k in range(N):
            self.slot_Dhi.append(pa.add(r_hi + k * nx, self.iz(k), nx, nz))
            self.slot_shi.append([pa.add(r_hi + k * nx + i, self.is_ + k * nx + i, 1, 1) for i in range(nx)])
            self.slot_Dlo.append(pa.add(r_lo + k * nx, self.iz(k), nx, nz))
            self.slot_slo.append([pa.add(r_lo + k * nx + i, self.is_ + k * nx + i, 1, 1) for i in range(nx)])
            self.slot_s.append([pa.add(r_s + k * nx + i, self.is_ + k * nx + i, 1, 1) for i in range(nx)])
        self.rows = (r_u, r_hi, r_lo, r_s, nrow)
        Amat, self.permA = pa.finish()
        self._pa = (np.array(pa.rows), np.array(pa.cols))
        self.slotvalA = np.zeros(len(self.permA))
        # constant entries
        for k in range(N):
            self.slotvalA[self.slot_I[k]] = np.eye(nz)
            self.slotvalA[self.slot_u[k]] = 1.0
            for i in range(nx):
                self.slotvalA[self.slot_shi[k][i]] = -1.0
                self.slotvalA[self.slot_slo[k][i]] = 1.0
                self.slotvalA[self.slot_s[k][i]] = 1.0
        # --- cost pattern (upper triangle)
        pp = _Pattern((self.nv, self.nv))
        self.slot_Pz = []
        for k in range(N):
            ids = np.full((nz, nz), -1)
            for i in range(nz):
                for j in range(i, nz):
                    ids[i, j] = pp.add(self.iz(k) + i, self.iz(k) + j, 1, 1)[0, 0]
            self.slot_Pz.append(ids)
        self.slot_Pu = [pp.add(self.iu + k, self.iu + k, 1, 1)[0, 0] for k in range(N)]
        self.slot_Ps = [pp.add(self.is_ + i, self.is_ + i, 1, 1)[0, 0] for i in range(N * nx)]
        Pmat, self.permP = pp.finish()
        self._pp = (np.array(pp.rows), np.array(pp.cols))
        self.slotvalP = np.zeros(len(self.permP))
        self.slotvalP[self.slot_Pu] = 2.0 * cfg.R
        self.slotvalP[self.slot_Ps] = 2.0 * cfg.slack_l2
        self.triu = np.triu_indices(nz)
        self._triu_flat = self.triu[0] * nz + self.triu[1]   # the same entries of each k's flattened (nz, nz)
        self.l = np.full(nrow, -INF)
        self.u = np.full(nrow, INF)
        self.q = np.zeros(self.nv)
        self.q[self.is_:] = cfg.slack_l1
        self.l[r_u:r_hi] = -self.u_max
        self.u[r_u:r_hi] = self.u_max
        self.l[r_s:] = 0.0
        # initial numeric values (identity dynamics) so setup sees a valid problem
        for k in range(N):
            self._set_A(k, np.eye(nz), np.zeros((nz, 1)))
            self._set_D(k, np.eye(nx, nz))
        Amat.data = self.slotvalA[self.permA]
        Pmat.data = self.slotvalP[self.permP]
        self._slots = {
            "B": np.array(self.slot_B)[:, :, 0],                       # (N, nz)
            "A": np.array(self.slot_A) if N > 1 else np.zeros((0, nz, nz), int),  # (N-1, nz, nz)
            "Dhi": np.array(self.slot_Dhi), "Dlo": np.array(self.slot_Dlo),  # (N, nx, nz)
            "Pz": np.array(self.slot_Pz)[:, self.triu[0], self.triu[1]],   # (N, nz(nz+1)/2)
        }
        self.prob = osqp.OSQP(**_algebra_kw())
        self.prob.setup(Pmat, self.q, Amat, self.l, self.u, eps_abs=cfg.eps, eps_rel=cfg.eps,
                        max_iter=cfg.max_iter, warm_starting=True, polishing=False, verbose=False)
        self.prev_z: np.ndarray | None = None
        self.prev_u: np.ndarray | None = None
        # --- the hot path writes straight into the CSC data OSQP gets (no per-step permutation):
        # csc position of every slot, and the varying slots' positions in the shapes `solve` writes
        posA = np.empty(len(self.permA), int)
        posA[self.permA] = np.arange(len(self.permA))
        posP = np.empty(len(self.permP), int)
        posP[self.permP] = np.arange(len(self.permP))
        self._posA, self._posP = posA, posP
        self._pos = {"B": posA[self._slots["B"]], "A": posA[self._slots["A"]],
                     "D": np.stack([posA[self._slots["Dhi"]], posA[self._slots["Dlo"]]]),  # (2, N, nx, nz)
                     "Pz": posP[self._slots["Pz"]]}
        self._Ax = self.slotvalA[self.permA]
        self._pz_now = self.slotvalP[self._slots["Pz"]]   # the cost's z-block values OSQP has (a copy)
        self._Px = self.slotvalP[self.permP]
        # views of the bound vectors by block (rows of the dynamics, of the upper and the lower bound)
        self._beq_l = self.l[:N * nz].reshape(N, nz)
        self._beq_u = self.u[:N * nz].reshape(N, nz)
        self._hi = self.u[r_hi:r_lo].reshape(N, nx)
        self._lo = self.l[r_lo:r_s].reshape(N, nx)
        self._q_z = self.q[:N * nz].reshape(N, nz)
        self._lbuf = np.empty(nrow)
        self._ubuf = np.empty(nrow)
        self._dec_key: tuple[bytes, bytes] | None = None   # the constant decoder the cached QD/H belong to
        self._ab_key: tuple[bytes, bytes] | None = None    # the time-invariant (A, B) the A entries hold
        self._ax_sent = self._Ax.tobytes()                  # the constraint matrix OSQP has (from setup)
        self._QD: np.ndarray | None = None
        self._qd_diag: np.ndarray | None = None
        self._H_first = True
        # OSQP's solver object: the python wrapper's update()/solve() add about 25 us a step of argument
        # handling around it (bound clipping, a results namespace); `solve` calls it directly and does
        # the one thing of the wrapper that matters, clipping l and u at OSQP_INFTY
        self._solver = getattr(self.prob, "_solver", None)
        self._osqp_inf = float(self.prob.constant("OSQP_INFTY"))

    def _set_A(self, k: int, A: np.ndarray, B: np.ndarray) -> None:
        self.slotvalA[self.slot_B[k]] = -B
        if k > 0:
            self.slotvalA[self.slot_A[k - 1]] = -A

    def _set_D(self, k: int, D: np.ndarray) -> None:
        self.slotvalA[self.slot_Dhi[k]] = D
        self.slotvalA[self.slot_Dlo[k]] = D

    def linearisation_points(self, z0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The previous plan shifted by one step (z_0..z_{N-1}, u_0..u_{N-1})."""
        N = self.N
        if self.prev_z is None or self.prev_u is None:
            return np.tile(z0, (N, 1)), np.zeros(N)
        zs = np.concatenate((z0[None], self.prev_z[1:N]))
        us = np.concatenate((self.prev_u[1:], self.prev_u[-1:]))
        return zs, us

    def solve(self, z0: np.ndarray, trans: list, decs: list, r: np.ndarray, beta: np.ndarray,
              time_invariant: bool = False, constant_decoder: bool = False) -> QPResult:
        """trans: N tuples (A_k, B_k, c_k) for k = 0..N-1; decs: N tuples (D_k, e_k, Rx) for z_1..z_N;
        r: (N, nx) physical references for x_1..x_N; beta: (N, nx) tightening. `time_invariant` /
        `constant_decoder`: every trans / decs entry is the same (the model declares it)."""
        N, nz, nx = self.N, self.nz, self.nx
        pos = self._pos
        Ax = self._Ax
        if time_invariant:
            A, B, c = trans[0]   # time-invariant model over the horizon (linear family)
            ab = (A.tobytes(), B.tobytes())
            if ab != self._ab_key:   # (the entries hold these numbers already otherwise)
                Ax[pos["B"]] = -B[:, 0]
                Ax[pos["A"]] = -A
                self._ab_key = ab
            self._beq_l[:] = c
            self._beq_l[0] = np.dot(A, z0) + c
        else:
            As = getattr(trans, "A", None)   # the stacked form of an `Along` (the same numbers)
            if As is not None:
                Bs, cs = trans.B[:, :, 0], trans.c  # type: ignore[attr-defined]
            else:
                As = np.array([tr[0] for tr in trans])
                Bs = np.array([tr[1][:, 0] for tr in trans])
                cs = [tr[2] for tr in trans]
            Ax[pos["B"]] = -Bs
            Ax[pos["A"]] = -As[1:]
            self._ab_key = None
            self._beq_l[:] = cs
            self._beq_l[0] = np.dot(As[0], z0) + trans[0][2]
        self._beq_u[:] = self._beq_l
        if constant_decoder:
            D, e, _ = decs[0]
            key = (D.tobytes(), e.tobytes())
            if key != self._dec_key or self._QD is None:
                Ds = np.broadcast_to(D, (N, nx, nz))
                Ax[pos["D"]] = D
                QD = np.einsum("ij,kjz->kiz", self.Qx, Ds)
                H = 2.0 * np.einsum("kiz,kiw->kzw", Ds, QD)
                vals = H[:, self.triu[0], self.triu[1]]
                D_changed = not np.array_equal(self.slotvalP[self._slots["Pz"]], vals)
                self._QD, self._dec_key = QD, key
                # Q D diagonal (D = I, Q diagonal): each q entry has one nonzero product
                self._qd_diag = (np.diagonal(QD, axis1=1, axis2=2).copy()
                                 if nx == nz and not np.any(QD - np.einsum("kii->ki", QD)[:, :, None]
                                                            * np.eye(nx)) else None)
            else:
                D_changed = False
            QD = self._QD
            es = e
        else:
            Ds, es = getattr(decs, "D", None), getattr(decs, "e", None)  # type: ignore[assignment]
            if Ds is None or es is None:
                Ds = np.array([d[0] for d in decs])
                es = np.array([d[1] for d in decs])
            Ax[pos["D"]] = Ds
            QD = _einsum("ij,kjz->kiz", self.Qx, Ds)
            H = _einsum("kiz,kiw->kzw", Ds, QD)
            H *= 2.0                             # == 2.0 * einsum(...)
            vals = _take(H.reshape(N, nz * nz), self._triu_flat, 1)   # == H[:, triu[0], triu[1]]
            # == not np.array_equal(self.slotvalP[self._slots["Pz"]], vals), against a copy of those slots
            D_changed = not bool((self._pz_now == vals).all())
        np.subtract(self.x_max - beta, es, out=self._hi)
        np.subtract(self._neg_x_max + beta, es, out=self._lo)
        if D_changed:
            self.slotvalP[self._slots["Pz"]] = vals
            self._Px[pos["Pz"]] = vals
            self._pz_now = vals
        w = es - r
        qd = self._qd_diag if constant_decoder else None
        if qd is not None:
            # == the einsum below: the other product of each sum is 0 * w (exactly 0 for finite w)
            qz = qd * w
            if math.isfinite(qz.sum()):   # every entry finite (a non-finite one makes the sum inf or nan)
                np.multiply(2.0, qz, out=self._q_z)
            else:
                self._q_z[:] = 2.0 * np.einsum("kiz,ki->kz", QD, w)
        else:
            np.multiply(2.0, _einsum("kiz,ki->kz", QD, w), out=self._q_z)   # == [:] = 2.0 * einsum(...)
        sv_ = self._solver
        # A is sent only when it changed (or P did): OSQP unscales and rescales its data on a matrix update,
        # so an unchanged A resent moves later solutions by rounding (through the solver's termination
        # checks by up to 2e-4 in u on abrupt-tight, measured when A was sent every step); not sending it
        # saves the update (~20 us: the rescaling and the KKT refactorisation) on every step whose model
        # did not move (a fixed model's every step, 35-55 % of a cf run's)
        axb = Ax.tobytes()
        mat = D_changed or axb != self._ax_sent
        self._ax_sent = axb
        if sv_ is None:   # a wrapper without the solver object: the public API (same data)
            if D_changed:
                self.prob.update(Px=self._Px, Ax=Ax, q=self.q, l=self.l, u=self.u)
            elif mat:
                self.prob.update(Ax=Ax, q=self.q, l=self.l, u=self.u)
            else:
                self.prob.update(q=self.q, l=self.l, u=self.u)
        else:
            inf = self._osqp_inf
            sv_.update_data_vec(q=self.q, l=np.maximum(self.l, -inf, out=self._lbuf),
                                u=np.minimum(self.u, inf, out=self._ubuf))
            if mat:
                sv_.update_data_mat(P_x=self._Px if D_changed else None, P_i=None, A_x=Ax, A_i=None)
        t1 = time.perf_counter()
        if sv_ is None:
            res = self.prob.solve(raise_error=False)
            t2 = time.perf_counter()
            info, x = res.info, res.x
        else:
            sv_.solve()
            t2 = time.perf_counter()
            info, x = sv_.info, sv_.solution.x
        status = info.status
        sv = info.status_val
        iters = info.iter
        ok = sv in _OK
        if ok and x is not None and (math.isfinite(x.sum()) or bool(np.isfinite(x).all())):
            z_plan = x[:N * nz].reshape(N, nz)
            u_plan = _clip(x[self.iu:self.iu + N], -self.u_max, self.u_max)
            self.prev_z, self.prev_u = z_plan, u_plan
            fallback = False
        else:
            ok = False
            fallback = True
            if self.prev_u is not None and self.prev_z is not None:
                # shifted previous plan (the recursive-feasibility candidate)
                u_plan = np.concatenate([self.prev_u[1:], self.prev_u[-1:]])
                z_plan = np.vstack([self.prev_z[1:], self.prev_z[-1:]])
            else:
                u_plan = np.zeros(N)
                z_plan = np.tile(z0, (N, 1))
            self.prev_z, self.prev_u = z_plan, u_plan
            self.prob.warm_start(x=np.zeros(self.nv))
        return QPResult(u=float(u_plan[0]), z_plan=z_plan, u_plan=u_plan, status=str(status), ok=ok,
                        iters=int(iters), solve_us=(t2 - t1) * 1e6,
                        fallback=fallback)

    def dense_problem(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(P, q, A, l, u) of the QP last sent to OSQP, dense and with P symmetric (for tests)."""
        nrow = self.rows[-1]
        Ad = np.zeros((nrow, self.nv))
        np.add.at(Ad, self._pa, self._Ax[self._posA])
        Pu = np.zeros((self.nv, self.nv))
        np.add.at(Pu, self._pp, self._Px[self._posP])
        P = Pu + Pu.T - np.diag(np.diag(Pu))
        return P, self.q.copy(), Ad, self.l.copy(), self.u.copy()
