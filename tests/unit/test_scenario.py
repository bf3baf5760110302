"""Scenario files (SPEC section 2): parsing, the shift schedule and refusals naming the field."""

import json
import math

import numpy as np
import pytest

from cfdash.core.plant import Plant, ShiftSchedule
from cfdash.core.registry import get_scenario, scenario_names
from cfdash.core.scenario import ScenarioError, parse_scenario, parse_shift

GOOD = {"name": "t", "steps": 400,
        "plant": {"A": [[0.97, 0.08], [-0.12, 0.96]], "B": [[0.05], [0.10]], "C": [[1, 0], [0, 1]]},
        "reference": {"kind": "square", "amplitude": 0.8, "period": 200},
        "constraints": {"x_max": [3, 2.5], "u_max": 2},
        "shifts": [{"at": 150, "target": "B", "to": [[0.03], [0.06]], "profile": "exp", "tau": 40},
                   {"at": 250, "target": "C", "add": [[0.2, 0.0], [0.0, 0.1]], "profile": "step"}]}


def _bad(path, value):
    d = json.loads(json.dumps(GOOD))
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    return d


def test_good_file_parses_with_defaults():
    sc = parse_scenario(GOOD)
    assert sc.steps == 400 and sc.rho == 0.05 and sc.sigma_w == 0.01 and sc.sigma_v == 0.02
    assert sc.shift_time == 150
    np.testing.assert_array_equal(sc.x_max, [3, 2.5])
    assert sc.reference(0) == 0.8 and sc.reference(150) == -0.8


@pytest.mark.parametrize("path,value,field", [
    (("plant", "A"), [[1, 0]], "plant.A"),
    (("plant", "B"), [[0.1, 0.2]], "plant.B"),
    (("plant", "C"), [[float("nan"), 0], [0, 1]], "plant.C"),
    (("plant", "A"), [[float("inf"), 0], [0, 1]], "plant.A"),
    (("shifts",), [{"at": 10, "target": "A", "add": [[0, 0], [0, 0]], "profile": "exp", "tau": 0}], "shifts[0].tau"),
    (("shifts",), [{"at": 10, "target": "A", "add": [[0, 0], [0, 0]], "profile": "exp", "tau": -3}], "shifts[0].tau"),
    (("shifts",), [{"at": 10, "target": "Q", "add": [[0, 0], [0, 0]], "profile": "step"}], "shifts[0].target"),
    (("shifts",), [{"at": 10, "target": "A", "profile": "step"}], "shifts[0].to"),
    (("shifts",), [{"at": 10, "target": "A", "to": [[1, 0], [0, 1]], "add": [[0, 0], [0, 0]]}], "shifts[0].to"),
    (("shifts",), [{"at": 10, "target": "A", "to": [[1, 0], [0, 1]], "profile": "ramp"}], "shifts[0].profile"),
    (("shifts",), [{"at": 10, "target": "A", "to": [[1, 0], [0, 1]], "bogus": 1}], "shifts[0].bogus"),
    (("bogus",), 1, "bogus"),
    (("plant", "bogus"), 1, "plant.bogus"),
    (("steps",), 0, "steps"),
    (("steps",), 2.5, "steps"),
    (("constraints", "u_max"), -1, "constraints.u_max"),
    (("constraints", "x_max"), [3], "constraints.x_max"),
    (("reference",), {"kind": "triangle"}, "reference.kind"),
    (("reference",), {"kind": "sine", "amplitude": "big"}, "reference.amplitude"),
])
def test_bad_input_is_refused_naming_the_field(path, value, field):
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(_bad(path, value))
    assert ei.value.field == field
    assert str(ei.value).startswith(field)


def test_missing_plant_matrix_is_named():
    d = json.loads(json.dumps(GOOD))
    del d["plant"]["C"]
    with pytest.raises(ScenarioError, match=r"^plant\.C"):
        parse_scenario(d)


def test_live_shift_defaults_at_to_the_next_step():
    s = parse_shift({"target": "A", "to": [[0.9, 0.24], [-0.18, 0.91]]}, "shift", default_at=17)
    assert s.at == 17 and s.profile == "step"
    with pytest.raises(ScenarioError, match="at"):
        parse_shift({"target": "A", "to": [[0.9, 0.24], [-0.18, 0.91]]}, "shift")


def test_schedule_composes_shifts_in_order():
    base = {"A": np.eye(2), "B": np.ones((2, 1)), "C": np.eye(2)}
    sch = ShiftSchedule(base)
    sch.add(parse_shift({"at": 10, "target": "C", "add": [[1, 0], [0, 0]], "profile": "exp", "tau": 5}))
    sch.add(parse_shift({"at": 20, "target": "C", "to": [[0, 0], [0, 3]], "profile": "step"}))
    assert sch.at("C", 9)[0, 0] == 1.0
    assert math.isclose(sch.at("C", 15)[0, 0], 1 + (1 - math.exp(-1)))
    # the second shift starts from C(20), which includes the first one, and ends at its `to`
    np.testing.assert_allclose(sch.at("C", 20), [[0, 0], [0, 3]])


def test_paper_scenarios_follow_the_spec():
    ab = get_scenario("abrupt")
    p = Plant(ab, 0)
    np.testing.assert_allclose(p.matrices(299)[0], [[0.97, 0.08], [-0.12, 0.96]])
    np.testing.assert_allclose(p.matrices(300)[0], [[0.90, 0.24], [-0.18, 0.91]])
    od = Plant(get_scenario("obs-drift"), 0)
    k = 1 - math.exp(-100 / 80)
    np.testing.assert_allclose(od.matrices(400)[2], np.eye(2) + k * np.array([[0.35, 0.10], [-0.10, 0.25]]))
    gr = Plant(get_scenario("gradual"), 0)
    k = 1 - math.exp(-60 / 120)
    A1, A2 = np.array([[0.97, 0.08], [-0.12, 0.96]]), np.array([[0.90, 0.24], [-0.18, 0.91]])
    np.testing.assert_allclose(gr.matrices(360)[0], A1 + k * (A2 - A1))
    assert get_scenario("nominal").shift_time == 300  # steps // 3
    assert {"abrupt", "obs-drift", "gradual", "nominal", "abrupt-tight"} <= set(scenario_names())
    # the safety-active scenario: the reference asks for more than the box allows
    t = get_scenario("abrupt-tight")
    assert t.reference.amplitude > t.x_max[0]


def test_same_seed_same_noise_for_every_controller():
    sc = get_scenario("abrupt")
    a, b = Plant(sc, 5), Plant(sc, 5)
    for _ in range(20):
        xa, xb = a.x.copy(), b.x.copy()
        ya, yb = a.observe(), b.observe()
        np.testing.assert_allclose(ya - xa, yb - xb, atol=1e-15)  # same measurement noise (C = I)
        a.step(0.3); b.step(-0.7)  # different inputs do not change the noise stream
    assert not np.allclose(a.x, b.x)


def test_a_scenario_error_crosses_a_process_boundary():
    # a pool worker's error is pickled back to the parent: it must rebuild with its field and message
    import pickle
    from concurrent.futures import ProcessPoolExecutor

    e = pickle.loads(pickle.dumps(ScenarioError("shifts[0].tau", "must be > 0, got -1")))
    assert isinstance(e, ScenarioError) and e.field == "shifts[0].tau" and str(e) == "shifts[0].tau: must be > 0, got -1"
    with ProcessPoolExecutor(1) as ex:
        fut = ex.submit(parse_scenario, {"name": "x", "plant": {"A": [[1, 0]], "B": [[0], [1]], "C": [[1, 0], [0, 1]]}})
        with pytest.raises(ScenarioError) as ei:
            fut.result()
    assert ei.value.field.startswith("plant.A")
