"""RerunSink: a real closed loop recorded, read back with rerun's reader and verified by `rerun rrd verify`."""

from __future__ import annotations

import os
import subprocess
import sys

import msgspec
from srv_rrd_read import entity_steps, scalars_by_step, text_logs

from cfdash.core.registry import get_scenario, make_loop
from cfdash.core.scenario import parse_shift
from cfdash.telemetry.rerun_sink import RerunSink

A1 = [[0.97, 0.08], [-0.12, 0.96]]


def _rerun_bin() -> str:
    return os.path.join(os.path.dirname(sys.executable), "rerun")


def test_recording_round_trips_every_step_and_the_shift(tmp_path):
    sc = get_scenario("abrupt").with_steps(150)
    path = str(tmp_path / "run.rrd")
    sink = RerunSink(path, "test-run", sc, "cf")
    sink.flush_every = 17     # several column batches, one partial at the end
    recs: list[dict] = []
    loop = make_loop(sc, "cf", "linear", 0, sinks=[recs.append, sink])
    for _ in range(80):
        loop.step()
    at = loop.inject(parse_shift({"target": "A", "to": A1}, "", default_at=0))
    for _ in range(70):
        loop.step()
    sink.close()
    sink.close()   # idempotent
    assert at == 80

    xs = scalars_by_step(path, "/timeseries/state/x")
    assert sorted(xs) == list(range(150))
    for r in recs:
        assert xs[r.t] == r.x            # exact float64 round trip
    us = scalars_by_step(path, "/timeseries/input/u")
    assert [us[r.t][0] for r in recs] == [r.u for r in recs]
    cfi = scalars_by_step(path, "/timeseries/cfi/values")
    assert [cfi[r.t][0] for r in recs] == [r.cfi for r in recs]
    tight = scalars_by_step(path, "/timeseries/tightening/values")
    assert all(tight[r.t] == r.beta + r.bounds.x_tight for r in recs)
    sur = scalars_by_step(path, "/timeseries/surprise/values")
    assert all(sur[r.t] == [r.surprise, r.surprise_norm, r.surprise_smoothed] for r in recs)
    step = scalars_by_step(path, "/timeseries/step_size/values")    # alpha on its own scale
    assert all(step[r.t] == [r.alpha, r.eta] for r in recs)
    drift = scalars_by_step(path, "/timeseries/drift/values")
    assert [drift[r.t][0] for r in recs] == [r.drift for r in recs]
    iters = scalars_by_step(path, "/timeseries/qp/values")          # iterations apart from microseconds
    assert all(iters[r.t] == [float(r.qp_iters)] for r in recs)
    us = scalars_by_step(path, "/timeseries/timing/us")
    assert all(us[r.t][-1] == r.timing.total_us for r in recs)
    names = {n for r in recs for n in (r.hypothesis_scores or {})}
    assert names, "cf lists its hypotheses"
    for n in names:
        p_n = scalars_by_step(path, f"/timeseries/hypothesis/{n}")
        assert sorted(p_n) == list(range(150)), n
        assert all(p_n[r.t] == [(r.hypothesis_scores or {}).get(n, 0.0)] for r in recs)
    changes = [(a.hypothesis, b.hypothesis) for a, b in zip(recs, recs[1:]) if a.hypothesis != b.hypothesis]
    assert len(text_logs(path, "/events/hypothesis")) == len(changes)
    from cfdash.tables import read_records
    assert read_records(path) == [msgspec.structs.replace(r, plan=None) for r in recs]   # /records round trip
    steps = entity_steps(path)
    for ent in ("/phase/state", "/phase/plan", "/phase/tight_box", "/timeseries/tightening/values"):
        assert steps[ent] == set(range(150)), ent
    assert steps["/events/shifts"] == {80}
    assert any("shift at step 80" in t for t in text_logs(path, "/events/shifts"))

    from rerun.chunk import RrdReader
    rd = RrdReader(path)
    assert [(r.application_id, r.recording_id) for r in rd.recordings()] == [("cfdash", "test-run")]
    assert [b.application_id for b in rd.blueprints()] == ["cfdash"]          # the default blueprint
    v = subprocess.run([_rerun_bin(), "rrd", "verify", path], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stderr[-500:]


def test_cli_run_writes_a_verified_recording(tmp_path):
    path = str(tmp_path / "cli.rrd")
    p = subprocess.run([sys.executable, "-m", "cfdash.cli", "run", "--scenario", "abrupt", "--controller", "nominal",
                        "--steps", "60", "--rrd", path, "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-500:]
    assert sorted(scalars_by_step(path, "/timeseries/state/x")) == list(range(60))
    v = subprocess.run([_rerun_bin(), "rrd", "verify", path], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stderr[-500:]
