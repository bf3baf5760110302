"""Offline training of the deep SSSM by SVI (torch, float64); the only place torch is imported.

`train_deep` maximises the filtering ELBO on nominal-regime windows

    sum_t E_q[log p(o_t | z_t) + log p(x_t | z_t)] - beta_k KL(q(z_t | .) || p(z_t | z_{t-1}, u_{t-1}))

with reparameterised samples of z, the physical state x supervising the decoder, and KL annealing
(beta_k ramps 0.1 -> 1). The heads are those of `cfdash.core.models.deep`. The linear skips start at
the least-squares fit and the MLP outputs at 0. Stage 2 fits the two noise heads on the physical
states (the filtering ELBO leaves the split between process and observation noise unidentified, see
`_calibrate_noise`); stage 3 refits only the encoder q to the final generative model, so the reported
ELBO is again a tight bound. The result is (params, meta) for `deep_checkpoint.save_checkpoint`.

torch is imported inside `train_deep` only: importing this module (for TrainConfig or
`simulate_exciting`) stays light.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass

import numpy as np

from ..core.models.deep import LV_MAX, LV_MIN, DeepModel
from ..core.models.deep_checkpoint import plant_key
from ..core.models.linear import fit_linear, simulate_nominal
from ..core.scenario import Scenario
from .calibration import one_step_calibration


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

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _train(torch, scenario, cfg, progress, history)
    finally:
        torch.set_num_threads(threads)


def _train(torch, scenario, cfg, progress, history):
    import time

    from torch import nn
    from tqdm import tqdm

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
    out = {}   # name -> float64 array, the checkpoint layout of deep_checkpoint.py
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
