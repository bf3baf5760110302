"""Controllers, built from one registry that the CLI, the server and the sweeps all use.

Every controller runs the same pipeline each step: belief filter (EKF on its model) -> surprise ->
optional adaptation -> tightening -> BMPC. They differ only in their settings:

    oracle            true current matrices and noise (reads the plant), covariance tightening
    nominal           fixed pre-trained model, no tightening
    robust            fixed model, fixed margin (10 % of each state bound)
    fixed             fixed model, uncertainty-aware tightening ("Fixed DeepSSSM" with --model deep)
    cf                adaptation + rate limit + uncertainty/surprise tightening (the full method)
    cf-no-ratelimit   cf without the projection ||dtheta|| <= epsilon
    cf-no-tightening  cf without any tightening
    cf-theorem1       cf with the paper's Theorem-1 step size alpha_t = eta_t / (1 + S_t)

No controller is told the scenario's name, its shifts or their times: it sees y, r and the bounds.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from .adaptation import AdaptConfig, Adapter, HypothesisBank, HypothesisConfig, SurpriseMonitor, SurpriseStats
from .bmpc import BMPC, MPCConfig
from .models.base import Belief, LatentModel, Predictive, gauss_logpdf, predict, update
from .plant import Plant
from .scenario import Scenario
from .tightening import TighteningConfig, propagate_cov, tightening

MODEL_FAMILIES = ("linear", "deep")


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    description: str
    oracle: bool = False
    adapt: AdaptConfig | None = None
    tighten: TighteningConfig | None = None
    hypotheses: HypothesisConfig | None = None


CF_ADAPT = AdaptConfig()
CF_TIGHT = TighteningConfig()
CF_HYP = HypothesisConfig()

CONTROLLERS: dict[str, ControllerSpec] = {
    "oracle": ControllerSpec("oracle", "True current matrices and noise, same filter and BMPC, no adaptation.",
                             oracle=True, tighten=TighteningConfig(surprise_gain=0.0)),
    "nominal": ControllerSpec("nominal", "Fixed pre-trained model, no tightening."),
    "robust": ControllerSpec("robust", "Fixed pre-trained model, fixed margin of 10% of each state bound.",
                             tighten=TighteningConfig(use_covariance=False, surprise_gain=0.0, fixed_margin=0.10)),
    "fixed": ControllerSpec("fixed", "Fixed pre-trained model with uncertainty- and surprise-aware tightening.",
                            tighten=CF_TIGHT),
    "cf": ControllerSpec("cf", "CF: surprise-driven rate-limited adaptation + uncertainty/surprise tightening.",
                         adapt=CF_ADAPT, tighten=CF_TIGHT, hypotheses=CF_HYP),
    "cf-no-ratelimit": ControllerSpec("cf-no-ratelimit", "Ablation: cf without the CFI rate limit.",
                                      adapt=replace(CF_ADAPT, rate_limit=False), tighten=CF_TIGHT,
                                      hypotheses=CF_HYP),
    "cf-theorem1": ControllerSpec("cf-theorem1", "cf with the paper's Theorem-1 step alpha_t = eta_t / (1 + S_t).",
                                  adapt=replace(CF_ADAPT, policy="theorem1"), tighten=CF_TIGHT, hypotheses=CF_HYP),
    "cf-no-tightening": ControllerSpec("cf-no-tightening", "Ablation: cf without any constraint tightening.",
                                       adapt=CF_ADAPT, hypotheses=CF_HYP),
}


def controller_names() -> list[str]:
    return list(CONTROLLERS)


@dataclass
class ControlOutput:
    """What one controller step produced (the controller part of a step record)."""

    u: float
    belief: Belief
    x_hat: np.ndarray
    surprise: SurpriseStats
    alpha: float
    eta: float
    cfi: float
    drift: float
    delta_norm: float
    hypothesis: str | None
    beta: np.ndarray          # (N, nx)
    x_plan: np.ndarray        # (N, nx) physical plan x_1..x_N
    u_plan: np.ndarray        # (N,)
    qp_status: str
    qp_ok: bool
    qp_iters: int
    fallback: bool
    timing: dict[str, float]


ModelFactory = Callable[[Scenario, str], LatentModel]


def default_model_factory(scenario: Scenario, family: str) -> LatentModel:
    if family == "linear":
        from .models.linear import pretrained_linear

        return pretrained_linear(scenario)
    if family == "deep":
        from .models import deep  # noqa: F401  (optional: the deep family)

        return deep.pretrained_deep(scenario)  # type: ignore[attr-defined]
    raise ValueError(f"model must be one of {MODEL_FAMILIES}, got {family!r}")


class Controller:
    """Filter -> surprise -> adaptation -> tightening -> BMPC, one `step` per sample."""

    def __init__(self, spec: ControllerSpec, model: LatentModel, scenario: Scenario,
                 mpc: MPCConfig | None = None):
        self.spec = spec
        self.model = model
        self.mpc_cfg = mpc or MPCConfig()
        self.x_max = np.asarray(scenario.x_max, float)
        self.u_max = float(scenario.u_max)
        self.mpc = BMPC(self.mpc_cfg, model.nz, model.nx, self.x_max, self.u_max)
        self.monitor = SurpriseMonitor(spec.adapt.surprise_smoothing if spec.adapt else 0.1)
        acfg = spec.adapt
        if acfg is not None and hasattr(model, "adapt_config"):
            acfg = model.adapt_config(acfg)  # a model family may rescale epsilon / the prior for its theta
        self.adapter = Adapter(model, acfg) if (acfg and model.adaptive) else None
        # The structural bank needs (A, B, C) in output space: the linear family has them.
        self.bank = HypothesisBank(spec.hypotheses) if (self.adapter and spec.hypotheses and
                                                         hasattr(model, "structural_matrices")) else None
        self.y_prev: np.ndarray | None = None
        self.hypothesis = "none" if self.bank else None
        self.belief: Belief | None = None
        self.u_prev = 0.0
        self.N = self.mpc_cfg.horizon

    @property
    def name(self) -> str:
        return self.spec.name

    def _prior(self, t: int) -> Predictive:
        m = self.model
        if self.belief is None:
            b0 = m.initial_belief()
            C, d = m.observation(b0.mean, t)
            S = C @ b0.cov @ C.T + m.obs_cov()
            return Predictive(b0.mean, b0.cov, C @ b0.mean + d, 0.5 * (S + S.T), C)
        return predict(m, self.belief, self.u_prev, t - 1)

    def step(self, t: int, y: np.ndarray, ref: np.ndarray) -> ControlOutput:
        """y: observation y[t]; ref: (N, nx) physical references for x[t+1..t+N]."""
        t0 = time.perf_counter()
        m = self.model
        pred = self._prior(t)
        logp, _, maha = gauss_logpdf(y - pred.o_mean, pred.o_cov)
        s = self.monitor.observe(logp, maha, len(y))
        t1 = time.perf_counter()
        alpha = eta = cfi = drift = dnorm = 0.0
        if self.adapter is not None and self.belief is not None:
            active, anchor = None, None
            if self.bank is not None:
                if s.smoothed > self.adapter.cfg.event_threshold:
                    self.adapter.t_event = t - 1
                    # open on an event; start afresh on an abrupt one (a spike far above the level
                    # that opened the bank), so samples from before it do not mix into the fits
                    if not self.bank.open or (s.centred > self.bank.cfg.restart_surprise
                                              and t - self.bank.opened_at[-1] > self.bank.cfg.early_steps):
                        self.bank.start(m, self.y_prev, t)
                before = self.hypothesis
                self.hypothesis = self.bank.observe(y, self.u_prev, t, self.adapter.t_event)
                if self.hypothesis != before:
                    self.adapter.t_event = t - 1   # a structural decision restarts the step schedule
                active = self.bank.active()
                anchor = self.bank.target()
            a = self.adapter.step(m, self.belief, self.u_prev, y, t - 1, s, active, anchor)
            alpha, eta, cfi, drift, dnorm = a.alpha, a.eta, a.cfi, a.drift, a.delta_norm
            pred = a.pred   # the adapter's predictive under theta[t+1]
        t2 = time.perf_counter()
        self.belief = update(m, pred, y)
        self.y_prev = y
        b = self.belief
        D0, e0, _ = m.decoder(b.mean)
        x_hat = D0 @ b.mean + e0
        t3 = time.perf_counter()
        # linearise along the previous plan, propagate the covariance, tighten, solve
        zs, us = self.mpc.linearisation_points(b.mean)
        trans = m.transitions_along(zs, us, t)
        constant = all(tr is trans[0] for tr in trans)   # time-invariant over the horizon
        if getattr(m, "constant_decoder", False):
            decs = [m.decoder(b.mean)] * self.N
        else:
            z_nom = np.empty((self.N, m.nz))
            z = b.mean
            for k in range(self.N):
                A, B, c = trans[k]
                z = A @ z + B[:, 0] * us[k] + c
                z_nom[k] = z
            decs = m.decoders_along(z_nom)
        if self.spec.tighten is not None:
            if constant:
                Q = m.process_cov(zs[0], float(us[0]))
                covs = propagate_cov(b.cov, [trans[0][0]] * self.N, [Q] * self.N)
            else:
                Qs = [m.process_cov(zs[k], float(us[k])) for k in range(self.N)]
                covs = propagate_cov(b.cov, [tr[0] for tr in trans], Qs)
            P = np.array(covs)
            if decs[0] is decs[-1]:
                D, _, Rx = decs[0]
                pv = np.einsum("ij,kjl,il->ki", D, P, D) + np.diag(Rx)
            else:
                Ds = np.array([d[0] for d in decs])
                pv = np.einsum("kij,kjl,kil->ki", Ds, P, Ds) + np.array([np.diag(d[2]) for d in decs])
            beta = tightening(self.spec.tighten, self.x_max, pv, self.monitor.s_bar)
        else:
            beta = np.zeros((self.N, m.nx))
        res = self.mpc.solve(b.mean, trans, decs, ref, beta)
        if decs[0] is decs[-1]:
            D, e, _ = decs[0]
            x_plan = res.z_plan @ D.T + e
        else:
            x_plan = np.array([D @ zk + e for (D, e, _), zk in zip(decs, res.z_plan)])
        t4 = time.perf_counter()
        self.u_prev = res.u
        timing = {"filter_us": (t1 - t0 + t3 - t2) * 1e6, "adapt_us": (t2 - t1) * 1e6,
                  "qp_build_us": (t4 - t3) * 1e6 - res.solve_us, "qp_solve_us": res.solve_us,
                  "total_us": (t4 - t0) * 1e6}
        return ControlOutput(u=res.u, belief=b, x_hat=x_hat, surprise=s, alpha=alpha, eta=eta, cfi=cfi,
                             drift=drift, delta_norm=dnorm, hypothesis=self.hypothesis, beta=beta, x_plan=x_plan, u_plan=res.u_plan,
                             qp_status=res.status, qp_ok=res.ok, qp_iters=res.iters, fallback=res.fallback,
                             timing=timing)


def make_controller(name: str, scenario: Scenario, model: str, plant: Plant,
                    model_factory: ModelFactory = default_model_factory) -> Controller:
    """Build a registered controller for a scenario. Only `oracle` is handed the plant."""
    if name not in CONTROLLERS:
        raise ValueError(f"controller must be one of {list(CONTROLLERS)}, got {name!r}")
    if model not in MODEL_FAMILIES:
        raise ValueError(f"model must be one of {list(MODEL_FAMILIES)}, got {model!r}")
    spec = CONTROLLERS[name]
    if spec.oracle:
        from .models.true import TrueModel

        return Controller(spec, TrueModel(plant), scenario)
    return Controller(spec, model_factory(scenario, model), scenario)
