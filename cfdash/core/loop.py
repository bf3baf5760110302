"""The closed loop: plant -> controller -> plant, one step record per step, handed to sinks.

The runner does no I/O. A sink is any callable taking a step record (a plain dict, SPEC section 7)
and, optionally, an `on_shift(shift_dict)` method. `ClosedLoop` is steppable so the server can pace
it, inject shifts between steps and stop it; `run_closed_loop` runs a fixed number of steps.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .controllers import ModelFactory, default_model_factory, make_controller
from .metrics import MetricsAccumulator
from .plant import Plant
from .scenario import Scenario, Shift


class Sink(Protocol):
    def __call__(self, record: dict) -> None: ...


def _r(v: float) -> float:
    return float(v)


class ClosedLoop:
    """One run: a plant, a controller, the shift schedule and a metrics accumulator."""

    def __init__(self, scenario: Scenario, controller: str, model: str = "linear", seed: int = 0,
                 sinks: Iterable[Callable[[dict], Any]] = (), model_factory: ModelFactory = default_model_factory,
                 plan_in_record: bool = True):
        self.scenario = scenario
        self.controller_name = controller
        self.model_family = model
        self.seed = seed
        self.plant = Plant(scenario, seed)
        self.ctrl = make_controller(controller, scenario, model, self.plant, model_factory)
        self.sinks = list(sinks)
        self.metrics = MetricsAccumulator(scenario)
        self.plan_in_record = plan_in_record
        self.t = 0
        self.N = self.ctrl.N

    def inject(self, shift: Shift) -> int:
        """Schedule a shift (applies from shift.at, at the earliest the next step). Returns its time."""
        if shift.at < self.t:
            from dataclasses import replace

            shift = replace(shift, at=self.t)
        self.plant.add_shift(shift)
        self.metrics.note_shift(shift.at)
        ev = {"t": self.t, **shift.to_dict()}
        for s in self.sinks:
            h = getattr(s, "on_shift", None)
            if h is not None:
                h(ev)
        return shift.at

    def step(self) -> dict:
        """Advance one step; returns the step record."""
        sc, t = self.scenario, self.t
        y = self.plant.observe()
        x = self.plant.x.copy()
        r_now = float(sc.reference(t))
        ks = np.arange(t + 1, t + self.N + 1)
        ref = np.zeros((self.N, 2))
        ref[:, 0] = sc.reference(ks)
        out = self.ctrl.step(t, y, ref)
        u = out.u
        viol = bool(np.any(np.abs(x) > sc.x_max) or abs(u) > sc.u_max + 1e-9)
        self.metrics.add(t=t, x=x, u=u, r=r_now, cfi=out.cfi, drift=out.drift, surprise=out.surprise.raw,
                         violation=viol, qp_ok=out.qp_ok, step_us=out.timing["total_us"])
        b = out.belief
        beta1 = out.beta[0]
        rec: dict[str, Any] = {
            "t": t, "x": [_r(x[0]), _r(x[1])], "y": [_r(y[0]), _r(y[1])], "r": r_now, "u": _r(u),
            "z_mean": b.mean.tolist(), "z_cov": b.cov.tolist(), "x_hat": out.x_hat.tolist(),
            "surprise": _r(out.surprise.raw), "surprise_norm": _r(out.surprise.norm),
            "surprise_smoothed": _r(out.surprise.smoothed),
            "alpha": _r(out.alpha), "eta": _r(out.eta), "cfi": _r(out.cfi), "drift": _r(out.drift),
            "delta_norm": _r(out.delta_norm), "hypothesis": out.hypothesis,
            "beta": beta1.tolist(),
            "bounds": {"x_max": sc.x_max.tolist(), "u_max": sc.u_max,
                       "x_tight": (sc.x_max - beta1).tolist()},
            "violation": viol, "qp_status": out.qp_status, "qp_iters": out.qp_iters,
            "fallback": out.fallback,
            "timing": {k: round(v, 2) for k, v in out.timing.items()},
        }
        if self.plan_in_record:
            rec["plan"] = {"x": out.x_plan.tolist(), "u": out.u_plan.tolist(),
                           "beta": out.beta.tolist()}
        self.plant.step(u)
        self.t += 1
        for s in self.sinks:
            s(rec)
        return rec


@dataclass
class RunResult:
    scenario: str
    controller: str
    model: str
    seed: int
    steps: int
    metrics: dict

    def to_dict(self) -> dict:
        return {"scenario": self.scenario, "controller": self.controller, "model": self.model,
                "seed": self.seed, "steps": self.steps, "metrics": self.metrics}


def run_closed_loop(scenario: Scenario, controller: str, model: str = "linear", seed: int = 0,
                    steps: int | None = None, sinks: Iterable[Callable[[dict], Any]] = (),
                    model_factory: ModelFactory = default_model_factory) -> RunResult:
    """Run `steps` (default: the scenario's) steps and return the SPEC section-4 metrics."""
    if steps is not None and steps != scenario.steps:
        scenario = scenario.with_steps(steps)
    sinks = list(sinks)
    loop = ClosedLoop(scenario, controller, model, seed, sinks, model_factory, plan_in_record=bool(sinks))
    for _ in range(scenario.steps):
        loop.step()
    return RunResult(scenario.name, controller, model, seed, scenario.steps, loop.metrics.compute())
