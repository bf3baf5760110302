"""The job runner (cfdash.experiments.jobs) on the local backend: keys, retries of crashed and failing runs,
the journal and --resume, and the real `cfdash sweep` killed mid-run (the driver, and one worker)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from cfdash.core.registry import get_scenario
from cfdash.core.scenario import parse_scenario
from cfdash.experiments.jobs import Job, JobsFailed, Stats, read_journal, run_jobs

HERE = Path(__file__).parent
SC = get_scenario("abrupt")


def _job(task: str, seed: int, *extra) -> Job:
    return Job(f"jobs_helpers:{task}", SC, "cf", "linear", seed, 10, tuple(str(e) for e in extra))


def _run(jobs, **kw) -> tuple[dict, Stats]:
    st = Stats()
    out = {r.job.key: r for r in run_jobs(jobs, progress=False, stats=st, **kw)}
    return out, st


def test_key_is_the_run_content_not_the_object():
    a = Job("m:f", get_scenario("abrupt"), "cf", "linear", 3, None)
    b = Job("m:f", get_scenario("abrupt"), "cf", "linear", 3, SC.steps)
    assert a.key == b.key  # steps None means the scenario's own length
    other = parse_scenario({**SC.to_dict(), "steps": SC.steps, "shifts": []})  # same name, other content
    assert Job("m:f", other, "cf", "linear", 3, None).key != a.key
    assert Job("m:f", SC, "cf", "linear", 4, None).key != a.key
    assert Job("m:f", SC, "cf", "linear", 3, None, (True,)).key != a.key
    # the same in another process (the journal of a resumed sweep is read by a new process)
    code = ("from cfdash.core.registry import get_scenario; from cfdash.experiments.jobs import Job; "
            "print(Job('m:f', get_scenario('abrupt'), 'cf', 'linear', 3, None).key)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == a.key


def test_a_worker_killed_mid_run_is_retried_and_the_rest_complete(tmp_path):
    jobs = [_job("crash_once", i, tmp_path / f"marker{i}") for i in range(3)]
    jobs += [_job("counted", i, tmp_path / "count") for i in range(3, 9)]
    done, st = _run(jobs, workers=2)
    assert len(done) == 9 and all(r.ok for r in done.values())
    crashed = [done[j.key] for j in jobs[:3]]
    assert [r.attempts for r in crashed] == [2, 2, 2] and st.retries == 3 and st.failures == 0
    # the marker holds the pid of the worker that died; the retry ran in a replacement process
    assert all(int((tmp_path / f"marker{i}").read_text()) != r.value["pid"] for i, r in enumerate(crashed))
    # the other runs were neither charged nor run twice
    assert all(done[j.key].attempts == 1 for j in jobs[3:])
    assert sorted(Counter(line.split()[0] for line in (tmp_path / "count").read_text().splitlines()).values()) \
        == [1] * 6


def test_a_run_that_keeps_failing_becomes_a_failed_result(tmp_path):
    jobs = [_job("always_crash", 0), _job("always_raise", 1), _job("counted", 2, tmp_path / "count")]
    done, st = _run(jobs, workers=2, retries=2)
    crash, exc, good = (done[j.key] for j in jobs)
    assert not crash.ok and crash.attempts == 3 and "WorkerDied" in crash.error and "code 3" in crash.error
    assert not exc.ok and exc.attempts == 3 and exc.error == "RuntimeError: boom on seed 1"
    assert "Traceback" in exc.traceback and "always_raise" in exc.traceback
    assert good.ok and good.value == 4
    assert (st.failures, st.retries, st.ran) == (2, 4, 3)
    # in this process (workers=1) a raising run is retried the same way
    done, st = _run([_job("always_raise", 5)], workers=1, retries=1)
    assert [(r.ok, r.attempts) for r in done.values()] == [(False, 2)] and st.retries == 1


def test_journal_and_resume_run_each_job_once(tmp_path):
    count, journal = tmp_path / "count", tmp_path / "j.jsonl"
    jobs = [_job("counted", i, count) for i in range(6)]
    _run(jobs[:4], workers=2, journal=str(journal))
    assert len(read_journal(str(journal))) == 4
    with open(journal, "a") as f:
        f.write('{"key": "half a line')          # a kill in the middle of a write
    done, st = _run(jobs + jobs[:2], workers=2, journal=str(journal), resume=True)  # duplicates run once
    assert len(done) == 6 and st.resumed == 4 and st.ran == 2
    assert {done[j.key].value for j in jobs} == {0, 2, 4, 6, 8, 10}
    assert [done[j.key].resumed for j in jobs] == [True] * 4 + [False] * 2
    runs = Counter(line.split()[0] for line in count.read_text().splitlines())
    assert set(runs.values()) == {1} and len(runs) == 6
    lines = journal.read_text().splitlines()
    assert len(lines) == 6 and all(json.loads(x)["ok"] for x in lines)  # the partial line is gone
    # without resume the journal starts over
    _run(jobs[:1], journal=str(journal))
    assert len(journal.read_text().splitlines()) == 1


def test_failed_runs_are_journaled_and_rerun_on_resume(tmp_path):
    journal = tmp_path / "j.jsonl"
    marker = tmp_path / "m"
    done, _ = _run([_job("crash_once", 0, marker)], workers=2, retries=0, journal=str(journal))
    assert [r.ok for r in done.values()] == [False]
    done, st = _run([_job("crash_once", 0, marker)], workers=2, retries=0, journal=str(journal), resume=True)
    assert [r.ok for r in done.values()] == [True] and st.resumed == 0


def test_compare_raises_jobs_failed_after_every_run(monkeypatch):
    from cfdash.experiments import compare as cmp

    monkeypatch.setattr(cmp, "TASK", "jobs_helpers:always_raise")
    with pytest.raises(JobsFailed) as e:
        cmp.compare(SC, ["cf", "nominal"], [0, 1], steps=10, progress=False, retries=0)
    assert e.value.total == 4 and len(e.value.failed) == 4


# ----------------------------------------------------------------------------- the real command, killed


def _sweep(out: Path, *extra: str, seeds: str = "0-29", steps: str = "150") -> list[str]:
    return [sys.executable, "-m", "cfdash.cli", "sweep", "--scenarios", "abrupt,gradual,obs-drift",
            "--controllers", "cf,nominal", "--seeds", seeds, "--steps", steps, "--workers", "2",
            "--out", str(out), *extra]


def _journal_lines(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(x) for x in path.read_text().splitlines(keepends=True) if x.endswith("\n")]


@pytest.mark.slow  # 180 runs, killed mid-sweep, then resumed (about 30 s on 2 busy cores)
def test_sweep_killed_after_10s_and_resumed_loses_and_redoes_nothing(tmp_path):
    out, journal = tmp_path / "s.parquet", tmp_path / "s.journal.jsonl"
    p = subprocess.Popen(_sweep(out, "--quiet"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    # killed once some runs are journaled (at most 10 s): a fixed 10 s let a fast machine finish all 180
    while time.monotonic() - t0 < 10 and p.poll() is None and len(_journal_lines(journal)) < 20:
        time.sleep(0.05)
    if p.poll() is None:
        p.send_signal(signal.SIGKILL)  # no chance to clean up: the hardest case
    p.wait(30)
    before = _journal_lines(journal)
    assert 0 < len(before) < 180, f"{len(before)} runs journaled before the kill: change the timing"
    assert not out.exists()
    killed_at = time.time()
    time.sleep(1.5)  # orphaned workers notice the dead driver and stop
    r = subprocess.run(_sweep(out, "--resume"), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"{len(before)} more from the journal (180 in all)" in r.stderr
    rows = pq.read_table(out).to_pylist()
    keys = [(x["scenario"], x["controller"], x["seed"]) for x in rows]
    assert len(rows) == 180 and len(set(keys)) == 180 and all(x["error"] is None for x in rows)
    after = _journal_lines(journal)
    assert after[:len(before)] == before  # what was finished before the kill is untouched ...
    new = after[len(before):]
    assert len(new) == 180 - len(before)  # ... and not run again: every key exactly once
    assert not {x["key"] for x in new} & {x["key"] for x in before}
    assert all(x["started"] > killed_at for x in new) and all(x["finished"] < killed_at for x in before)


@pytest.mark.slow  # about 15 s
def test_sweep_survives_a_worker_killed_mid_run(tmp_path):
    psutil = pytest.importorskip("psutil")
    out, journal = tmp_path / "w.parquet", tmp_path / "w.journal.jsonl"
    p = subprocess.Popen(_sweep(out, seeds="0-7", steps="150"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    t0 = time.monotonic()
    while len(_journal_lines(journal)) < 2 and time.monotonic() - t0 < 120 and p.poll() is None:
        time.sleep(0.05)
    workers = psutil.Process(p.pid).children()
    assert len(workers) == 2 and p.poll() is None
    os.kill(workers[0].pid, signal.SIGKILL)  # one of our sweep's own two workers, by its pid
    stdout, stderr = p.communicate(timeout=600)
    assert p.returncode == 0, stderr[-3000:]
    assert stdout == ""
    assert "killed by SIGKILL" in stderr and "retrying" in stderr
    assert "0 failed, 1 retries" in stderr
    rows = pq.read_table(out).to_pylist()
    assert len(rows) == 48 and all(r["error"] is None for r in rows)
    assert sorted(r["attempts"] for r in rows) == [1] * 47 + [2]
