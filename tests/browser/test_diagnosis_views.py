"""The panel's diagnosis bar (issue 10 item 4) as pure functions of step records: one row per
hypothesis the bank scored in the window, the probabilities of the latest step, the current one
highlighted; greyed for a controller without a bank."""

from __future__ import annotations

import math

import pytest

from cfdash.core.bank import HypothesisConfig
from cfdash.core.records import StepRecord
from cfdash.core.registry import get_scenario, make_loop
from server import panel_views as pv


def _run(controller: str, steps: int) -> list[StepRecord]:
    loop = make_loop(get_scenario("abrupt").with_steps(steps), controller, "linear", 0, sinks=[lambda r: None])
    return [loop.step() for _ in range(steps)]


@pytest.fixture(scope="module")
def cf_records() -> list[StepRecord]:
    return _run("cf", 360)       # the abrupt A -> A2 shift is at t = 300


def test_diagnosis_bar_follows_the_records(cf_records: list[StepRecord]) -> None:
    recs = cf_records
    changes = pv.hypothesis_changes(recs)
    assert changes and changes[0][1] == "A" and 300 <= changes[0][0] <= 360, changes
    t_change = changes[0][0]

    # Before the shift the bank is closed: only its winner, "none", at 1.0.
    pre = pv.diagnosis(recs[:250])
    assert pre is not None and pre.hypothesis == "none" and pre.since is None and pre.t == 249
    assert [(b.name, b.p, b.current) for b in pre.bars] == [("none", 1.0, True)]

    # After the decision: every scored hypothesis has a row, in a fixed order, with the latest step's
    # posterior; the rows sum to 1 and the adapted block set is the highlighted one.
    d = pv.diagnosis(recs)
    assert d is not None and d.t == recs[-1].t and d.hypothesis == recs[-1].hypothesis == "A"
    assert d.since == t_change
    names = [b.name for b in d.bars]
    assert set(names) == set(HypothesisConfig().hypotheses) == set().union(*(r.hypothesis_scores for r in recs))
    assert names == sorted(names, key=pv.hypothesis_key) and names[0] == "none"
    scores = recs[-1].hypothesis_scores
    assert scores is not None
    for b in d.bars:
        assert b.p == pytest.approx(scores.get(b.name, 0.0), abs=0.0)
        assert b.current == (b.name == "A")
    assert math.isclose(sum(b.p for b in d.bars), 1.0, rel_tol=1e-9)

    # A window that starts after the change: the rows stay, `since` is unknown.
    late = pv.diagnosis(recs[t_change + 1:])
    assert late is not None and late.since is None and [b.name for b in late.bars] == names

    html = pv.diagnosis_html(d, "cf")
    assert html.count("data-hyp=") == len(names)
    assert f'data-p="{scores["A"]!r}"' in html and "since t = " + str(t_change) in html
    assert "#1f77b4" in html.split('data-hyp="A"')[1].split("data-hyp=")[0], "the current bar is blue"


def test_diagnosis_without_a_bank_is_greyed() -> None:
    recs = _run("nominal", 20)
    assert all(r.hypothesis is None and r.hypothesis_scores is None for r in recs)
    assert pv.diagnosis(recs) is None and pv.diagnosis([]) is None
    assert pv.hypothesis_changes(recs) == []
    html = pv.diagnosis_html(None, "nominal")
    assert 'data-diag="off"' in html and "nominal has no hypothesis bank" in html and "data-hyp" not in html
    assert "Waiting" in pv.diagnosis_html(None, note="Waiting for steps…")
    assert "&lt;b&gt;" in pv.diagnosis_html(None, "<b>")   # names are escaped
