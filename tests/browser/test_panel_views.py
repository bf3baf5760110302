"""The panel's pure parts (no browser): chart data from real step records, phase-plane geometry."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from cfdash.core.records import StepRecord
from cfdash.core.registry import get_scenario, make_loop
from cfdash.core.scenario import parse_shift
from server import panel_views as pv
from server.panel import PRESET_LABELS, PRESETS, _newest_primary, custom_shift


@pytest.fixture(scope="module")
def records() -> list[StepRecord]:
    loop = make_loop(get_scenario("abrupt").with_steps(60), "cf", "linear", 0, sinks=[lambda r: None])
    return [loop.step() for _ in range(60)]


def test_chart_data_matches_records_and_marks_shift(records: list[StepRecord]) -> None:
    base = {r.t: msgspec.structs.replace(r, x=[r.x[0] + 1.0, r.x[1]]) for r in records[10:]}
    for ch in pv.CHARTS:
        cfg = pv.uplot_config(ch, compare=True)
        data = pv.chart_data(ch, records, base, shift_times=[25, 500])
        assert len(data) == len(cfg["series"]) == len(ch.lines) + 2
        assert all(d.shape == (60,) for d in data)
        np.testing.assert_array_equal(data[0], np.arange(60))
        mark = data[-1]
        assert mark[25] == 1.0 and np.sum(mark == 1.0) == 1 and np.all(mark[mark != 1.0] == -1.0)
    x1 = pv.chart_data(pv.CHARTS[0], records, base, [])
    labels = [ln.label for ln in pv.CHARTS[0].lines]
    np.testing.assert_allclose(x1[1 + labels.index("x1")], [r.x[0] for r in records])
    np.testing.assert_allclose(x1[1 + labels.index("r")], [r.r for r in records])
    b = x1[1 + labels.index("x1 baseline")]
    assert np.all(np.isnan(b[:10])), "baseline steps that do not exist are gaps"
    np.testing.assert_allclose(b[10:], [r.x[0] + 1.0 for r in records[10:]])
    ch = pv.CHARTS[4]
    cfi = pv.chart_data(ch, records, None, [])
    col = {ln.label: cfi[1 + i] for i, ln in enumerate(ch.lines)}
    assert np.all(col["1.0"] == 1.0) and np.all(col["CFI"] <= 1.0 + 1e-9)
    assert np.all(col["CFI baseline"] == 0.0), "without a baseline its hidden series is zeros, not NaN"


def test_baseline_series_hidden_without_compare() -> None:
    for ch in pv.CHARTS:
        cfg = pv.uplot_config(ch, compare=False)
        hidden = [s["label"] for s in cfg["series"] if s.get("show") is False]
        assert hidden == [ln.label for ln in ch.lines if ln.baseline]
        assert all(s.get("show", True) for s in pv.uplot_config(ch, compare=True)["series"])


def test_ellipse_is_the_k_sigma_level_set() -> None:
    cov = np.array([[0.04, 0.015], [0.015, 0.01]])
    c = np.array([0.5, -0.2])
    seg = pv.ellipse_segments(c, cov, k=2.0, n=64)
    assert seg.shape == (64, 2, 3)
    d = seg[:, 0, :2] - c
    q = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(q, 4.0, rtol=1e-9)
    np.testing.assert_allclose(seg[1:, 0], seg[:-1, 1])          # a closed chain of segments
    np.testing.assert_allclose(seg[0, 0], seg[-1, 1], atol=1e-12)


def test_box_and_polyline() -> None:
    box = pv.box_segments([3.0, 0.6])
    assert box.shape == (4, 2, 3)
    assert np.allclose(np.abs(box[:, :, 0]).max(), 3.0) and np.allclose(np.abs(box[:, :, 1]).max(), 0.6)
    assert pv.polyline_segments([[0, 0], [1, 1], [2, 0]]).shape == (2, 2, 3)
    assert pv.polyline_segments([[1, 2]]).shape == (1, 2, 3)


def test_presets_and_custom_shift_parse_as_spec_shifts() -> None:
    for body in PRESETS.values():
        parse_shift(body, "shift", default_at=0)
    s = custom_shift("C", "add", "[[0.1, 0], [0, 0.1]]", "exp", 50.0, " 420 ")
    assert s == {"target": "C", "add": [[0.1, 0], [0, 0.1]], "profile": "exp", "tau": 50.0, "at": 420}
    assert parse_shift(s, "shift").at == 420
    with pytest.raises(ValueError, match="^matrix:"):
        custom_shift("A", "to", "[[1, 2]", "step", 1.0, "")
    with pytest.raises(ValueError, match="^at:"):
        custom_shift("A", "to", "[[1, 0], [0, 1]]", "step", 1.0, "soon")


def test_newest_primary_skips_the_baseline_half() -> None:
    runs = [{"id": "a", "state": "finished", "paired_with": None},
            {"id": "b", "state": "running", "paired_with": "c"},
            {"id": "c", "state": "running", "paired_with": "b"}]
    assert _newest_primary(runs) == "b"
    assert _newest_primary(runs[:1]) == "a"


def test_presets_are_the_paper_scenarios_own_shifts() -> None:
    assert set(PRESETS) == {"abrupt", "obs-drift", "gradual"}
    for name, body in PRESETS.items():
        sh = get_scenario(name).shifts[0]
        assert "at" not in body and parse_shift(body, "", default_at=sh.at).to_dict() == sh.to_dict()
    assert PRESET_LABELS["obs-drift"] == "Obs drift: C += dC (exp, tau 80)"
    assert PRESET_LABELS["abrupt"] == "Abrupt: A -> A2 (step)"
