"""The loop's speed paths (issue 14): the same numbers as the plain step-by-step loop."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from cfdash.core import get_scenario
from cfdash.core.plant import ShiftSchedule
from cfdash.core.registry import make_loop, run_closed_loop
from cfdash.core.scenario import Shift


@pytest.mark.parametrize("ctrl", ["cf", "nominal"])
def test_run_without_sinks_keeps_the_metrics_of_the_recorded_loop(ctrl):
    sc = get_scenario("abrupt").with_steps(260)
    fast = run_closed_loop(sc, ctrl, "linear", 3).metrics
    loop = make_loop(sc, ctrl, "linear", 3)
    recs = [loop.step() for _ in range(sc.steps)]
    slow = loop.metrics.compute()
    assert len(recs) == sc.steps
    for k, v in slow.items():
        if not k.startswith("step_us"):
            assert fast[k] == v or (isinstance(v, float) and np.isnan(v) and np.isnan(fast[k])), k


def test_run_restores_the_collector_state():
    sc = get_scenario("abrupt").with_steps(30)
    assert gc.isenabled()
    run_closed_loop(sc, "nominal", "linear", 0)
    assert gc.isenabled()
    gc.disable()
    try:
        run_closed_loop(sc, "nominal", "linear", 0)
        assert not gc.isenabled()
    finally:
        gc.enable()


@pytest.mark.parametrize("ctrl,model", [("cf", "linear"), ("cf", "deep"), ("oracle", "linear")])
def test_the_loop_makes_no_reference_cycles(ctrl, model):
    """What lets `ClosedLoop.run` pause the cyclic collector: a step leaves no cyclic garbage."""
    loop = make_loop(get_scenario("abrupt"), ctrl, model, 0, [lambda r: None])
    for _ in range(120):   # past the shift: the bank opens and decides
        loop.step()
    gc.collect()
    gc.disable()
    try:
        for _ in range(200):
            loop.step()
        assert gc.collect() == 0
    finally:
        gc.enable()


def test_schedule_views_equal_the_copies():
    sch = ShiftSchedule({"A": np.eye(2), "B": np.ones((2, 1)), "C": np.eye(2)},
                        (Shift(at=5, target="A", add=np.full((2, 2), 0.1), profile="step"),
                         Shift(at=9, target="C", add=np.eye(2), profile="exp", tau=3.0)))
    for t in range(40):
        for k in "ABC":
            v, c = sch.at_view(k, t), sch.at(k, t)
            assert np.array_equal(v, c) and c.flags.writeable
