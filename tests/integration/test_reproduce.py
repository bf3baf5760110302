"""`cfdash reproduce` end to end: the real command on 2 seeds and short runs, outputs read back."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cfdash.core.registry import controller_names, get_scenario, run_closed_loop
from cfdash.experiments.figures import COLORS, FIGURES, OTHER_COLOR, load_traces
from cfdash.experiments.reproduce import TABLE_SCENARIOS, shorten
from cfdash.experiments.sweep import metric_columns

STEPS = 240  # shifts move to step 80 (same fraction as 300 of 900)
VERDICTS = {"holds", "does not hold", "inconclusive", "partly", "does not hold (better than cf)"}


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    d = tmp_path_factory.mktemp("reproduce")
    readme = d / "README.md"
    readme.write_text("intro\n<!-- section:reproduce -->\ntext\n<!-- claims:begin -->\nSTALE-TABLE\n<!-- claims:end -->\n"
                      "<!-- /section:reproduce -->\nrest\n")
    p = subprocess.run([sys.executable, "-m", "cfdash.cli", "reproduce", "--out", str(d), "--seeds", "0-1",
                        "--workers", "2", "--steps", str(STEPS), "--update-readme", str(readme)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout == ""  # progress and logs go to stderr
    return d


def test_every_registered_controller_has_its_own_colour():
    missing = [c for c in controller_names() if c not in COLORS]
    assert not missing, f"figures.COLORS has no colour for {missing}"
    used = [COLORS[c] for c in controller_names()] + [OTHER_COLOR]
    assert len(set(used)) == len(used), "two controllers (or a user's) would share a colour"


@pytest.mark.slow  # shares the module's reproduce run (about 20 s)
def test_every_figure_is_a_png_with_content(out):
    import matplotlib.image as mpimg

    for name in FIGURES:
        f = out / f"{name}.png"
        assert f.exists(), name
        img = mpimg.imread(f)
        assert img.shape[0] > 200 and img.shape[1] > 400
        assert img[..., :3].std() > 0.05, f"{name} looks blank"


@pytest.mark.slow  # shares the module's reproduce run (about 20 s)
def test_results_json_has_every_controller_and_scenario_with_cis(out):
    res = json.loads((out / "results.json").read_text())
    assert set(res["scenarios"]) == set(TABLE_SCENARIOS)
    for scn, e in res["scenarios"].items():
        assert set(e["controllers"]) == set(controller_names())
        for c, v in e["controllers"].items():
            assert set(v["metrics"]) == set(metric_columns())
            m = v["metrics"]["rmse_x1_pre"]
            assert m["n"] == 2 and m["lo"] <= m["mean"] <= m["hi"]
            assert [r["seed"] for r in v["per_seed"]] == [0, 1]
            # per-constraint flags agree with the run's own violation count
            ch, viol = v["chance"], sum(r["violations"] for r in v["per_seed"])
            ks = [ch[k]["k"] for k in ("x1", "x2", "u")]
            assert max(ks) <= viol <= sum(ks), (scn, c)
            for k in ("x1", "x2", "u"):
                assert ch[k]["n"] == 2 * STEPS and ch[k]["lo"] <= ch[k]["freq"] <= ch[k]["hi"]
    assert res["claims"] and {c["verdict"] for c in res["claims"]} <= VERDICTS
    assert {c["id"] for c in res["claims"]} >= {"C1", "C2", "C3", "C4", "C5", "C6", "C7", "C8", "C9", "C10"}
    assert {(r["scenario"], r["controller"]) for r in res["ablation"]} >= {("obs-drift", "cf-no-ratelimit"),
                                                                          ("obs-drift", "cf-no-tightening")}


@pytest.mark.slow  # shares the module's reproduce run (about 20 s)
def test_pool_results_equal_a_direct_run(out):
    """The pool, the trace sink and the aggregation change nothing: seed 1 of cf on obs-drift, rerun here."""
    res = json.loads((out / "results.json").read_text())
    sc = shorten(get_scenario("obs-drift"), STEPS)
    assert sc.shift_time == 80
    direct = run_closed_loop(sc, "cf", "linear", 1).metrics
    row = res["scenarios"]["obs-drift"]["controllers"]["cf"]["per_seed"][1]
    for k in ("rmse_x1_pre", "rmse_x1_post", "cfi_mean", "surprise_peak", "violations", "recovery_steps"):
        assert row[k] == direct[k], k
    tr = load_traces(str(out / "traces.npz"))["obs-drift"]["cf"]
    assert tr["x1"].shape == (2, STEPS)
    assert float(tr["cfi"][1].mean()) == pytest.approx(direct["cfi_mean"], rel=1e-5)


@pytest.mark.slow  # shares the module's reproduce run (about 20 s)
def test_results_md_and_readme_carry_the_claims_table(out):
    md = (out / "results.md").read_text()
    for head in ("## Claims", "## Empirical chance constraints", "## Ablations", "## Metrics"):
        assert head in md
    assert "| C1 | Tracking recovers after the shift (cf) | abrupt |" in md
    readme = (out / "README.md").read_text()
    assert "STALE-TABLE" not in readme and "| C10 |" in readme
    assert readme.startswith("intro\n") and readme.endswith("<!-- /section:reproduce -->\nrest\n")


@pytest.mark.slow  # shares the module's reproduce run (about 20 s)
def test_seed0_recordings_replay_the_cf_run(out):
    res = json.loads((out / "results.json").read_text())
    if res["rrd"]["abrupt"] is None:
        pytest.skip("cfdash.telemetry.rerun_sink not available in this build")
    from rerun.chunk import RrdReader

    tr = load_traces(str(out / "traces.npz"))["abrupt"]["cf"]
    steps, x1 = [], []
    for c in RrdReader(res["rrd"]["abrupt"]).stream().to_chunks():
        if c.entity_path == "/timeseries/state/x" and not c.is_static:
            b = c.to_record_batch()
            steps += b.column("step").to_pylist()
            x1 += [v[0] for v in b.column(b.schema.names[-1]).to_pylist()]
    order = np.argsort(steps)
    assert sorted(steps) == list(range(STEPS))
    np.testing.assert_allclose(np.array(x1)[order], tr["x1"][0], rtol=1e-5, atol=1e-6)


def test_bad_arguments_exit_2_naming_the_option(tmp_path):
    p = subprocess.run([sys.executable, "-m", "cfdash.cli", "reproduce", "--out", str(tmp_path), "--seeds", "5-2"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--seeds" in p.stderr


@pytest.mark.slow  # shares the module's reproduce run (about 20 s)
def test_replot_rebuilds_figures_and_tables_without_running(out):
    before = json.loads((out / "results.json").read_text())
    (out / "S1d-cfi.png").unlink()
    (out / "results.md").unlink()
    p = subprocess.run([sys.executable, "-m", "cfdash.cli", "reproduce", "--out", str(out), "--replot"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (out / "S1d-cfi.png").exists() and (out / "results.md").exists()
    after = json.loads((out / "results.json").read_text())
    assert after["claims"] == before["claims"] and after["meta"] == before["meta"]
