"""`cfdash sweep`: the real command on a local process pool and on a local Ray instance, parquet read back."""

from __future__ import annotations

import json
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from cfdash.core.registry import run_closed_loop
from cfdash.core.scenario import A1, B0, C0, load_scenario_file
from cfdash.experiments.jobs import Job, run_jobs
from cfdash.experiments.sweep import TASK, metric_columns, result_row, run_one

STEPS = 150
TIMING_KEYS = ("step_us_median", "step_us_p99", "wall_s")  # wall-clock columns: differ between runs


def _rows(jobs: list, **kw) -> list[dict]:
    """The runner's rows in job order."""
    done = {r.job.key: result_row(r) for r in run_jobs(jobs, progress=False, **kw)}
    return [done[j.key] for j in jobs]
CASE = {"name": "file-case", "steps": 900, "plant": {"A": A1, "B": B0, "C": C0},
        "reference": {"kind": "square", "amplitude": 0.8, "period": 100},
        "shifts": [{"at": 50, "target": "B", "add": [[0.0], [-0.04]], "profile": "step"}]}


def _cli(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cfdash.cli", "sweep", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def case_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("sweep") / "case.json"
    f.write_text(json.dumps(CASE))
    return f


@pytest.fixture(scope="module")
def local(tmp_path_factory, case_file):
    out = tmp_path_factory.mktemp("sweep") / "local.parquet"
    p = _cli("--scenarios", "abrupt", "--scenario-file", str(case_file), "--controllers", "cf,nominal",
             "--models", "linear", "--seeds", "0-1", "--steps", str(STEPS), "--workers", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    assert p.stdout == ""
    assert "runs/s" in p.stderr
    return pq.read_table(out)


def _key(r: dict) -> tuple:
    return (r["scenario"], r["controller"], r["model"], r["seed"])


def _same_metrics(a: list[dict], b: list[dict]) -> None:
    assert [_key(r) for r in a] == [_key(r) for r in b]
    for x, y in zip(a, b, strict=True):
        diff = {k: (x[k], y[k]) for k in x if k not in TIMING_KEYS and x[k] != y[k]}
        assert not diff, (_key(x), diff)


def test_one_row_per_run_one_column_per_metric(local):
    cols = local.column_names
    assert cols[:5] == ["scenario", "controller", "model", "seed", "steps"]
    assert set(metric_columns()) <= set(cols) and "max_abs_x" not in cols
    assert {"max_abs_x1", "max_abs_x2", "wall_s", "error"} <= set(cols)
    rows = local.to_pylist()
    assert len(rows) == 2 * 2 * 2
    assert len({_key(r) for r in rows}) == 8
    assert {r["scenario"] for r in rows} == {"abrupt", "file-case"}
    assert all(r["error"] is None and r["steps"] == STEPS for r in rows)
    assert str(local.schema.field("violations").type) == "int64"


def test_rows_equal_direct_runs(local, case_file):
    rows = {_key(r): r for r in local.to_pylist()}
    sc = load_scenario_file(str(case_file))
    direct = run_closed_loop(sc, "cf", "linear", 1, STEPS).metrics
    r = rows[("file-case", "cf", "linear", 1)]
    for k in ("rmse_x1_pre", "rmse_x1_post", "cfi_mean", "violations", "recovery_steps", "qp_failures"):
        assert r[k] == direct[k], k
    assert (r["max_abs_x1"], r["max_abs_x2"]) == tuple(direct["max_abs_x"])
    # the shift at 50 in the file is honoured: pre window is [0, 50)
    assert rows[("file-case", "nominal", "linear", 0)]["surprise_pre_mean"] is not None


def test_in_process_and_pool_agree(local):
    from cfdash.core.registry import get_scenario

    jobs = [Job(TASK, get_scenario("abrupt"), c, "linear", s, STEPS) for c in ("cf", "nominal") for s in (0, 1)]
    serial = _rows(jobs, workers=1)
    pooled = [r for r in local.to_pylist() if r["scenario"] == "abrupt"]
    _same_metrics(serial, pooled)


@pytest.mark.slow  # starts a local Ray instance (about 25 s)
def test_ray_backend_gives_identical_metrics(local, tmp_path, case_file):
    ray = pytest.importorskip("ray", reason="ray is not installed (optional extra cfdash[ray])")
    from cfdash.core.registry import get_scenario

    # a local Ray instance started by the test; the backend uses it since Ray is initialised
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        sc = [get_scenario("abrupt"), load_scenario_file(str(case_file))]
        jobs = [Job(TASK, s, c, "linear", seed, STEPS) for s in sc for c in ("cf", "nominal") for seed in (0, 1)]
        rows = _rows(jobs, workers=2, backend="ray")
        assert ray.is_initialized()  # a Ray the caller started is left running
        # the command line joins that instance by address (what --ray-address does on a cluster)
        joined = tmp_path / "joined.parquet"
        addr = ray.get_runtime_context().gcs_address
        p = _cli("--scenarios", "abrupt", "--controllers", "cf", "--seeds", "1", "--steps", str(STEPS),
                 "--backend", "ray", "--ray-address", addr, "--out", str(joined), "--quiet")
        assert p.returncode == 0, p.stderr[-3000:]
    finally:
        ray.shutdown()
    local_rows = sorted(local.to_pylist(), key=lambda r: (r["scenario"] != "abrupt", r["controller"] != "cf",
                                                          r["seed"]))
    _same_metrics(rows, local_rows)
    # and the command line, which starts (and stops) its own local Ray instance
    out = tmp_path / "ray.parquet"
    p = _cli("--scenarios", "abrupt", "--controllers", "nominal", "--seeds", "0-1", "--steps", str(STEPS),
             "--backend", "ray", "--workers", "2", "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr[-3000:]
    _same_metrics(pq.read_table(joined).to_pylist(),
                  [r for r in local_rows if r["scenario"] == "abrupt" and r["controller"] == "cf" and r["seed"] == 1])
    cli_rows = pq.read_table(out).to_pylist()
    _same_metrics(cli_rows, [r for r in local_rows if r["scenario"] == "abrupt" and r["controller"] == "nominal"])


def test_bad_input_exits_2_naming_the_field(tmp_path):
    p = _cli("--scenarios", "abrupt", "--controllers", "cf,bogus", "--out", str(tmp_path / "x.parquet"))
    assert p.returncode == 2 and "--controllers" in p.stderr and "bogus" in p.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**CASE, "shifts": [{"at": 10, "target": "A", "add": A1, "profile": "exp",
                                                   "tau": 0}]}))
    p = _cli("--scenario-file", str(bad), "--out", str(tmp_path / "x.parquet"))
    assert p.returncode == 2 and "shifts[0].tau" in p.stderr
    p = _cli("--scenarios", "abrupt", "--models", "quantum", "--out", str(tmp_path / "x.parquet"))
    assert p.returncode == 2 and "--models" in p.stderr
    assert not (tmp_path / "x.parquet").exists()


def test_a_failing_run_is_a_row_with_its_error():
    from cfdash.core.registry import get_scenario

    row = run_one((get_scenario("abrupt"), "no-such-controller", "linear", 0, 20))
    assert row["error"].startswith("ValueError") and row["rmse_x1_pre"] is None
