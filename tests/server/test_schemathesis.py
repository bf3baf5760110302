"""Property-based API test: schemathesis with `--checks all` against /openapi.json of a real server:
0 failures of any kind (server errors, undocumented statuses, headers or content types, responses
or SSE events that do not match their schema, schema-valid input refused, invalid input accepted,
Allow headers, and with a token, ignored authentication).

Bounded for CI: 10 examples per operation, every phase (about 15 s per run on 2 cores). Path
parameters point at a real finished run so the routes behind the 404 are exercised too. The
statuses a schema cannot foresee for valid input (409 for a finished run, 429 at the run limit)
are schemathesis's defaults for that check.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from srv_helpers import start_server, stop_server, wait_for

TOKEN = "s3cret-schemathesis-token"


def _schemathesis() -> str | None:
    local = Path(sys.executable).parent / "schemathesis"
    return str(local) if local.exists() else shutil.which("schemathesis")


def run_schemathesis(tmp_path: Path, token: str | None, max_examples: int = 10) -> tuple[int, str, str]:
    """(exit code, schemathesis's output, the server's log) of one `--checks all` run."""
    env = {"CFDASH_TOKEN": token} if token else {}
    srv = start_server(tmp_path / "data", "--no-demo", "--max-runs", "3", env=env)
    try:
        c = srv.client(headers={"Authorization": f"Bearer {token}"} if token else {})
        rid = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": 30}).json()["id"]
        wait_for(lambda: c.get(f"/runs/{rid}").json()["state"] == "finished")
        cfg = tmp_path / "schemathesis.toml"
        cfg.write_text(f'[parameters]\n"path.run_id" = "{rid}"\n')
        auth = ["-H", f"Authorization: Bearer {token}"] if token else []
        p = subprocess.run([_schemathesis(), "--config-file", str(cfg), "run", f"{srv.base}/openapi.json",
                            "--checks", "all", "--max-examples", str(max_examples), "--request-timeout", "20",
                            "--generation-deterministic", *auth],
                           capture_output=True, text=True, timeout=900, cwd=tmp_path)
        # the server must still answer after the fuzzing; the runs the fuzzer started may still be going
        # at full speed on 2 cores (a fresh-clone CI run once took over 30 s to answer here: the open
        # variant, 459 other tests passing), so it gets 120 s
        assert c.get("/health", timeout=120).json()["status"] == "ok"
    finally:
        stop_server(srv)
    return p.returncode, p.stdout + p.stderr, srv.log.read_text()


@pytest.mark.skipif(_schemathesis() is None, reason="schemathesis is not installed")
@pytest.mark.parametrize("token", [None, TOKEN], ids=["open", "token"])
def test_schemathesis_checks_all_find_nothing(tmp_path, token):
    rc, out, log = run_schemathesis(tmp_path, token)
    assert rc == 0, out[-4000:]
    assert "passed" in out and "failures" not in out.splitlines()[-1], out[-2000:]
    assert '" 500' not in log and "Exception in ASGI application" not in log, log[-3000:]
