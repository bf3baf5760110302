"""The closed loop: plant -> controller -> plant, one typed step record per step, handed to sinks.

The runner does no I/O. A sink is any callable taking a `StepRecord` (SPEC section 7) and,
optionally, an `on_shift(event)` method (`event` = {"t": now, **shift.to_dict()}). `ClosedLoop` is
handed a built controller and its plant (`registry.make_loop` builds both from names); it is
steppable so the server can pace it, inject shifts between steps and stop it.

One step:  y = plant.observe();  out = controller.step(t, y, ref);  record;  plant.step(out.u).
"""

from __future__ import annotations

import gc
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .controllers import Controller
from .metrics import MetricsAccumulator
from .plant import Plant
from .records import Bounds, Plan, StepRecord
from .scenario import Scenario, Shift

Sink = Callable[[StepRecord], Any]
GC_EVERY = 16384   # steps between the young-generation passes of a run (see `ClosedLoop.run`)


class ClosedLoop:
    """One run: a plant, a built controller, the shift schedule and a metrics accumulator."""

    def __init__(self, scenario: Scenario, controller: Controller, plant: Plant, sinks: Iterable[Sink] = (),
                 plan_in_record: bool = True, labels: tuple[str, str, int] | None = None):
        self.scenario = scenario
        self.ctrl = controller
        self.plant = plant
        # (controller, model family, seed) as the caller named them (the oracle's model is the plant's)
        name, family, seed = labels or (controller.name, controller.model.family, plant.seed)
        self.controller_name, self.model_family, self.seed = name, family, seed
        self.sinks = list(sinks)
        self.metrics = MetricsAccumulator(scenario)
        self.plan_in_record = plan_in_record
        self.t = 0
        self.N = controller.N
        self._x_max = scenario.x_max.tolist()
        self._u_max = float(scenario.u_max)
        self._r0 = 0                      # the reference r[t] for t in [_r0, _r0 + len(_r)) (computed in blocks)
        self._r = np.empty(0)

    def _reference(self, t: int) -> tuple[float, np.ndarray]:
        """r[t] and the (N, 2) reference for x[t+1..t+N] (r, 0). The reference is elementwise in t, so a
        block of it computed at once gives the same numbers as each step's own evaluation."""
        N = self.N
        i = t - self._r0
        if i < 0 or i + N + 1 > len(self._r):
            self._r0, i = t, 0
            self._r = np.asarray(self.scenario.reference(np.arange(t, t + 1024 + N + 1)), dtype=float)
        ref = np.zeros((N, 2))
        ref[:, 0] = self._r[i + 1:i + N + 1]
        return float(self._r[i]), ref

    def inject(self, shift: Shift) -> int:
        """Schedule a shift (applies from shift.at, at the earliest the next step). Returns its time."""
        if shift.at < self.t:
            shift = replace(shift, at=self.t)
        self.plant.add_shift(shift)
        self.metrics.note_shift(shift.at)
        ev = {"t": self.t, **shift.to_dict()}
        for s in self.sinks:
            h = getattr(s, "on_shift", None)
            if h is not None:
                h(ev)
        return shift.at

    def step(self) -> StepRecord:
        """Advance one step; returns the step record."""
        rec = self._advance(True)
        assert rec is not None
        return rec

    def _advance(self, record: bool) -> StepRecord | None:
        """One step; the record is built only when `record` or a sink takes it (`run` without sinks
        keeps the metrics alone: the same plant, controller and metrics, no record)."""
        t = self.t
        plant = self.plant
        y = plant.observe()
        xl = plant.x.tolist()
        r_now, ref = self._reference(t)
        out = self.ctrl.step(t, y, ref)
        u = out.u
        # a diverged (non-finite) state is outside every bound (Python floats: the same comparisons)
        viol = bool(not all(abs(v) <= m for v, m in zip(xl, self._x_max)) or abs(u) > self._u_max + 1e-9)
        timing = out.timing
        surprise = out.surprise
        self.metrics.add(t=t, x=xl, u=u, r=r_now, cfi=out.cfi, drift=out.drift, surprise=surprise.raw,
                         violation=viol, qp_ok=out.qp_ok, step_us=timing.total_us)
        sinks = self.sinks
        rec = None
        if record or sinks:
            b = out.belief
            beta = out.beta
            beta1 = beta[0].tolist()
            xm = self._x_max
            plan = Plan(out.x_plan.tolist(), out.u_plan.tolist(), beta.tolist()) if self.plan_in_record else None
            rec = StepRecord(
                t=t, x=xl, y=y.tolist(), r=r_now, u=float(u),
                z_mean=b.mean.tolist(), z_cov=b.cov.tolist(), x_hat=out.x_hat.tolist(),
                surprise=float(surprise.raw), surprise_norm=float(surprise.norm),
                surprise_smoothed=float(surprise.smoothed),
                alpha=float(out.alpha), eta=float(out.eta), cfi=float(out.cfi), drift=float(out.drift),
                delta_norm=float(out.delta_norm), hypothesis=out.hypothesis, hypothesis_scores=out.hypothesis_scores,
                beta=beta1,
                bounds=Bounds(xm, self._u_max, [m - b for m, b in zip(xm, beta1)]),
                violation=viol, qp_status=out.qp_status, qp_iters=out.qp_iters, fallback=out.fallback,
                timing=timing, plan=plan)
        plant.step(u)
        self.t += 1
        if rec is not None:
            for s in sinks:
                s(rec)
        return rec

    def run(self, steps: int | None = None) -> RunResult:
        """Step to the end of the scenario (or `steps` more steps) and return the metrics."""
        adv = self._advance
        n = self.scenario.steps - self.t if steps is None else steps
        # The loop itself makes no reference cycles (checked in tests/unit/test_speed_loop.py), so the
        # cyclic collector has nothing to find in it; left on, it walks each step's new records again
        # and again (3-10 % of a run's wall time). Paused for the run, with a young-generation pass every
        # GC_EVERY steps in case a sink makes cycles; restored (and nothing else changed) at the end.
        paused = gc.isenabled()
        if paused:
            gc.disable()
        try:
            for i in range(1, n + 1):
                adv(False)
                if paused and i % GC_EVERY == 0:
                    gc.collect(0)
        finally:
            if paused:
                gc.enable()
        return RunResult(self.scenario.name, self.controller_name, self.model_family, self.seed, self.t,
                         self.metrics.compute())


@dataclass(frozen=True)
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
