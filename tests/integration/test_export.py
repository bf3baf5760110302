"""`cfdash run --out`, `cfdash export` (SPEC section 9) and the CLI's help, errors and pipes."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from cfdash.tables import read_table

CFDASH = shutil.which("cfdash") or str(Path(sys.executable).with_name("cfdash"))


def _cli(*args, ok=True, **kw):
    p = subprocess.run([CFDASH, *map(str, args)], capture_output=True, text=True, timeout=600, **kw)
    if ok:
        assert p.returncode == 0, p.stderr[-800:]
    return p


@pytest.mark.slow   # three full 900-step runs through the CLI (about 8 s)
def test_run_out_parquet_csv_and_export_of_the_rrd_give_the_same_900_rows(tmp_path):
    pqf, csv, rrd, tab = tmp_path / "x.parquet", tmp_path / "x.csv", tmp_path / "run.rrd", tmp_path / "t.parquet"
    common = ("run", "--scenario", "abrupt", "--controller", "cf", "--seed", "0")
    o = json.loads(_cli(*common, "--out", pqf, "--rrd", rrd, "--json").stdout)   # stdout stays one JSON object
    _cli(*common, "--out", csv)
    _cli("export", rrd, "--out", tab)
    a, b, c = pq.read_table(pqf), read_table(str(csv)), pq.read_table(tab)
    assert a.num_rows == b.num_rows == c.num_rows == 900
    assert a.column_names == b.column_names == c.column_names
    assert {"x1", "x2", "u", "r", "surprise_norm", "cfi", "hypothesis"} <= set(a.column_names)
    assert a.equals(c)    # the recording carries the step records: its table is the run's own
    # the CSV run is a second run: the same numbers (printed exactly), but for the controller's timing
    timing = {"filter_us", "adapt_us", "qp_build_us", "qp_solve_us", "total_us"}
    for name in set(a.column_names) - timing - {"shifts", "hypothesis", "qp_status"}:
        assert np.array_equal(a.column(name).to_numpy(), b.column(name).to_numpy()), name
    for name in ("shifts", "hypothesis", "qp_status"):
        assert a.column(name).to_pylist() == b.column(name).to_pylist(), name
    x1, r = a.column("x1").to_numpy(), a.column("r").to_numpy()
    post = a.column("t").to_numpy() >= 400
    assert np.sqrt(np.mean((x1[post] - r[post]) ** 2)) == pytest.approx(o["metrics"]["rmse_x1_post"], rel=1e-12)


def test_jsonl_out_and_its_export_agree(tmp_path):
    j, t = tmp_path / "r.jsonl", tmp_path / "r.parquet"
    _cli("run", "--scenario", "gradual", "--controller", "cf", "--steps", "80", "--out", j)
    lines = j.read_text().splitlines()
    assert len(lines) == 80 and json.loads(lines[0])["t"] == 0 and "plan" in json.loads(lines[0])
    _cli("export", j, "--out", t, "--plan")
    tab = pq.read_table(t)
    assert tab.num_rows == 80 and "plan_x1_1" in tab.column_names
    assert tab.column("u").to_pylist() == [json.loads(s)["u"] for s in lines]
    # a table is not records: it does not convert back to .jsonl
    p = _cli("export", t, "--out", tmp_path / "back.jsonl", ok=False)
    assert p.returncode == 2 and "--out" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.parametrize("args, needle", [
    (("run", "--steps", "5", "--out", "x.xlsx"), "--out"),
    (("export", "missing.jsonl", "--out", "x.parquet"), "no such file"),
    (("export", "x.txt", "--out", "x.parquet"), "IN"),
    (("compare", "--seeds", "0-x", "--controllers", "nominal", "--steps", "5"), "'0-x' is not a seed"),
    (("run", "--seed", "-1", "--steps", "5"), "--seed"),
])
def test_bad_paths_and_seeds_exit_2_naming_the_flag(tmp_path, args, needle):
    p = _cli(*args, ok=False, cwd=tmp_path)
    assert p.returncode == 2 and needle in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_an_rrd_from_elsewhere_is_refused_clearly(tmp_path):
    import rerun as rr

    f = tmp_path / "other.rrd"
    rec = rr.RecordingStream("other", make_default=False)
    rec.save(str(f))
    rec.log("/a", rr.Scalars([1.0]))
    rec.disconnect()
    p = _cli("export", f, "--out", tmp_path / "t.parquet", ok=False)
    assert p.returncode == 2 and "no step records" in p.stderr


def test_steps_before_the_post_window_warn_and_name_the_null_metrics():
    p = _cli("run", "--scenario", "abrupt", "--controller", "nominal", "--steps", "300", "--json")
    m = json.loads(p.stdout)["metrics"]
    assert m["rmse_x1_post"] is None and m["cost_post"] is None
    assert "warning" in p.stderr and "rmse_x1_post" in p.stderr and "t=300" in p.stderr
    p = _cli("run", "--scenario", "abrupt", "--controller", "nominal", "--steps", "420", "--json")
    assert "warning" not in p.stderr and json.loads(p.stdout)["metrics"]["rmse_x1_post"] is not None


def test_a_closed_pipe_ends_quietly():
    r, w = os.pipe()
    os.close(r)        # the reader is gone before the first write (as `| head` after its lines)
    try:
        p = subprocess.run([CFDASH, "run", "--scenario", "nominal", "--controller", "nominal", "--steps", "20"],
                           stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(w)
    assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr
    assert p.returncode == 141


def test_every_flag_of_every_command_has_help_and_closed_sets_have_choices():
    from cfdash.cli import build_parser

    ap = build_parser()
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    missing = [f"{name} {a.option_strings or a.dest}" for name, p in sub.choices.items() for a in p._actions
               if not isinstance(a, argparse._HelpAction) and (not a.help or a.help == argparse.SUPPRESS)]
    assert not missing, missing
    run = sub.choices["run"]
    by = {a.dest: a for a in run._actions}
    assert "cf" in by["controller"].choices and "abrupt" in by["scenario"].choices
    assert by["model"].choices == ["linear", "deep"]
    h = _cli("reproduce", "--help").stdout
    assert "--replot" in h


def test_replot_on_an_empty_folder_says_what_is_missing(tmp_path):
    p = _cli("reproduce", "--out", tmp_path, "--replot", ok=False)
    assert p.returncode == 2 and "results.json" in p.stderr and "without --replot" in p.stderr
    assert "Traceback" not in p.stderr
