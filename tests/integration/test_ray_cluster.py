"""The Ray backend against a running cluster, as users run one: a head this module starts on the loopback
address, joined through RAY_ADDRESS alone (as `ray job submit` sets it) or --ray-address; a Ray worker
killed mid-sweep; runtime_env working_dir; the deep checkpoint shared from the driver.

The head runs as `ray start --head ... --block`, a child of this process; the teardown stops it by
its pid (SIGTERM: it takes down the processes it started), never with a broad `ray stop`.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

ray = pytest.importorskip("ray", reason="ray is not installed (optional extra cfdash[ray])")
psutil = pytest.importorskip("psutil")

from cfdash.core.registry import get_scenario  # noqa: E402
from cfdash.experiments.jobs import Job, Stats, run_jobs  # noqa: E402

pytestmark = pytest.mark.slow  # a Ray head takes ~10 s to start; each command ~3 s to join
HERE = Path(__file__).parent
TIMING = ("step_us_median", "step_us_p99", "wall_s")


def _ray_version() -> tuple[int, ...]:
    return tuple(int(p) for p in ray.__version__.split(".")[:2] if p.isdigit())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def cluster():
    temp = tempfile.mkdtemp(prefix="rt", dir="/tmp")  # short: Ray's socket paths live under it
    port = _free_port()
    log = open(os.path.join(temp, "head.log"), "w")
    # token authentication, as Ray >= 2.61 requires of every cluster (and 2.52-2.60 accept; older Rays ignore
    # the variable): the head, this process and the commands it runs read Ray's default token file, the one
    # a local `ray.init()` uses too (a Ray process keeps the token it first read, so a second token for the
    # cluster would fail the local Ray of a later test in this process); made here if there is none yet
    mp = pytest.MonkeyPatch()
    mp.setenv("RAY_AUTH_MODE", "token")
    mp.delenv("RAY_AUTH_TOKEN", raising=False)
    mp.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
    if _ray_version() >= (2, 52) and not (Path.home() / ".ray" / "auth_token").exists():
        subprocess.run([str(Path(sys.executable).parent / "ray"), "get-auth-token", "--generate"], check=True,
                       capture_output=True, timeout=60)
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    head = subprocess.Popen([str(Path(sys.executable).parent / "ray"), "start", "--head", "--node-ip-address",
                             "127.0.0.1", "--port", str(port), "--num-cpus", "2", "--include-dashboard", "false",
                             "--disable-usage-stats", "--temp-dir", temp, "--block"],
                            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        t0 = time.monotonic()
        while "--block" not in Path(temp, "head.log").read_text():
            assert head.poll() is None, Path(temp, "head.log").read_text()[-3000:]
            assert time.monotonic() - t0 < 120, "the Ray head did not start in 120 s"
            time.sleep(0.5)
        yield {"address": f"127.0.0.1:{port}", "temp": temp}
    finally:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(60)
        except subprocess.TimeoutExpired:
            head.kill()
            head.wait(10)
        for p in psutil.process_iter(["pid", "cmdline"]):  # anything of ours left behind, by its pid
            if any(temp in a for a in (p.info["cmdline"] or [])):
                p.kill()
        log.close()
        shutil.rmtree(temp, ignore_errors=True)
        mp.undo()


def _env(address: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    if address:
        env["RAY_ADDRESS"] = address
    return env


def _sweep(out: Path, *extra: str, seeds: str = "0-1") -> list[str]:
    return [sys.executable, "-m", "cfdash.cli", "sweep", "--scenarios", "abrupt,gradual", "--controllers",
            "cf,nominal", "--seeds", seeds, "--steps", "150", "--out", str(out), *extra]


def _rows(path: Path) -> list[dict]:
    rows = pq.read_table(path).to_pylist()
    return sorted(({k: v for k, v in r.items() if k not in TIMING} for r in rows),
                  key=lambda r: (r["scenario"], r["controller"], r["seed"]))


def test_ray_address_alone_joins_the_cluster(cluster, tmp_path):
    # no --ray-address, and --workers left at its default (all cores): once exit 2, "num_cpus must not be
    # provided"; now it joins the cluster and gives the local pool's metrics
    p = subprocess.run(_sweep(tmp_path / "ray.parquet", "--backend", "ray"), capture_output=True, text=True,
                       env=_env(cluster["address"]), timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "Connecting to existing Ray cluster" in p.stderr
    assert "backend ray, workers 2), 0 failed, 0 retries" in p.stderr  # the cluster's 2 CPUs
    assert p.stdout == ""
    q = subprocess.run(_sweep(tmp_path / "local.parquet", "--workers", "2", "--quiet"), capture_output=True,
                       text=True, env=_env(None), timeout=600)
    assert q.returncode == 0, q.stderr[-3000:]
    assert _rows(tmp_path / "ray.parquet") == _rows(tmp_path / "local.parquet")
    # --ray-address, without RAY_ADDRESS, does the same
    r = subprocess.run(_sweep(tmp_path / "addr.parquet", "--backend", "ray", "--ray-address", cluster["address"],
                              "--quiet", seeds="1"), capture_output=True, text=True, env=_env(None), timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert _rows(tmp_path / "addr.parquet") == [x for x in _rows(tmp_path / "local.parquet") if x["seed"] == 1]


def _ray_task_workers(temp: str) -> list:
    """The Ray worker processes of this cluster now running a cfdash job."""
    raylets = [p for p in psutil.process_iter(["cmdline"])
               if (p.info["cmdline"] or [""])[0].endswith("raylet") and any(temp in a for a in p.info["cmdline"])]
    out = []
    for r in raylets:
        for c in r.children():
            with __import__("contextlib").suppress(psutil.Error):
                if " ".join(c.cmdline()).startswith("ray::ray_execute"):
                    out.append(c)
    return out


def test_a_ray_worker_killed_mid_sweep_is_retried(cluster, tmp_path):
    out, journal = tmp_path / "k.parquet", tmp_path / "k.journal.jsonl"
    p = subprocess.Popen(_sweep(out, "--backend", "ray", seeds="0-9"), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=_env(cluster["address"]))
    t0 = time.monotonic()
    victims: list = []
    while not victims and time.monotonic() - t0 < 120 and p.poll() is None:
        if journal.exists() and journal.read_text().count("\n") >= 2:
            victims = _ray_task_workers(cluster["temp"])
        time.sleep(0.05)
    assert victims, "no Ray worker running a job was found"
    os.kill(victims[0].pid, signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=600)
    assert p.returncode == 0, stderr[-3000:]
    assert "WorkerCrashedError" in stderr and "retrying" in stderr
    assert "0 failed, 1 retries" in stderr
    rows = pq.read_table(out).to_pylist()
    assert len(rows) == 40 and all(r["error"] is None for r in rows)
    assert sorted(r["attempts"] for r in rows)[-1] == 2


def test_crash_retry_error_rows_and_runtime_env_working_dir(cluster, tmp_path):
    # the helper tasks are not installed on the cluster: working_dir carries them there
    wd = tmp_path / "wd"
    wd.mkdir()
    shutil.copy(HERE / "jobs_helpers.py", wd / "jobs_helpers.py")
    sc = get_scenario("abrupt")
    jobs = [Job("jobs_helpers:crash_once", sc, "cf", "linear", i, 10, (str(tmp_path / f"m{i}"),)) for i in range(2)]
    jobs.append(Job("jobs_helpers:always_raise", sc, "cf", "linear", 7, 10))
    st = Stats()
    done = {r.job.key: r for r in run_jobs(jobs, backend="ray", ray_address=cluster["address"], retries=1,
                                           runtime_env={"working_dir": str(wd)}, progress=False, stats=st)}
    assert not ray.is_initialized()  # joined for the call, then disconnected (the cluster runs on)
    a, b, c = (done[j.key] for j in jobs)
    assert a.ok and b.ok and a.attempts == b.attempts == 2
    assert not c.ok and c.attempts == 2 and c.error == "RuntimeError: boom on seed 7"
    assert "Traceback" in c.traceback  # the worker's traceback reaches the driver
    assert (st.retries, st.failures) == (3, 1)


def test_deep_checkpoint_is_prepared_once_and_shared(cluster, tmp_path, monkeypatch):
    """A base plant without a shipped checkpoint: the driver has one (its cache); the workers, which
    have none, build the model from the driver's copy in the object store instead of training."""
    import numpy as np

    from cfdash.core.models.deep_checkpoint import ASSET, load_checkpoint, plant_key, save_checkpoint
    from cfdash.core.scenario import parse_scenario
    from cfdash.training import cache

    d = get_scenario("abrupt").to_dict()
    d["plant"]["sigma_w"] = 0.0123  # a new base plant
    d["name"] = "new-plant"
    sc = parse_scenario(d)
    params, meta = load_checkpoint(ASSET)
    params = {k: v + 1e-3 for k, v in params.items()}  # recognisably not the shipped weights
    meta = {**meta, "plant_key": plant_key(sc)}
    monkeypatch.setenv("CFDASH_CACHE", str(tmp_path / "cache"))
    save_checkpoint(cache._cache_path(plant_key(sc), cache.DEFAULT_TRAIN), params, meta)
    wd = tmp_path / "wd"
    wd.mkdir()
    (wd / "deep_probe.py").write_text(
        "def probe(job):\n"
        "    from cfdash.core.registry import get_model_family\n"
        "    fam = get_model_family('deep')\n"
        "    if type(fam.factory).__name__ != 'SharedDeep':\n"
        "        return None  # would train here\n"
        "    m = fam.build(job.scenario)\n"
        "    return float(sum(v.sum() for v in m.params.values()))\n")
    jobs = [Job("deep_probe:probe", sc, "cf", "deep", s, 10) for s in range(3)]
    done = [r for r in run_jobs(jobs, backend="ray", ray_address=cluster["address"],
                                runtime_env={"working_dir": str(wd)}, progress=False)]
    want = float(sum(v.sum() for v in params.values()))
    assert [r.ok for r in done] == [True] * 3, [r.error for r in done]
    assert all(r.value is not None and np.isclose(r.value, want) for r in done), [r.value for r in done]
