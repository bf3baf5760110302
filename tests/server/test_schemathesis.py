"""Property-based API test: schemathesis against /openapi.json of a real server, 0 server errors.

Bounded for CI: 10 examples per operation, coverage and fuzzing phases (about 15 s on 2 cores).
Path parameters point at a real finished run so the routes behind the 404 are exercised too.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from srv_helpers import start_server, stop_server, wait_for


def _schemathesis() -> str | None:
    local = Path(sys.executable).parent / "schemathesis"
    return str(local) if local.exists() else shutil.which("schemathesis")


@pytest.mark.skipif(_schemathesis() is None, reason="schemathesis is not installed")
def test_openapi_fuzzing_finds_no_server_error(tmp_path):
    srv = start_server(tmp_path / "data", "--no-demo", "--max-runs", "3")
    try:
        c = srv.client()
        rid = c.post("/runs", json={"scenario": "nominal", "controller": "nominal", "steps": 30}).json()["id"]
        wait_for(lambda: c.get(f"/runs/{rid}").json()["state"] == "finished")
        cfg = tmp_path / "schemathesis.toml"
        cfg.write_text(f'[parameters]\n"path.run_id" = "{rid}"\n')
        p = subprocess.run([_schemathesis(), "--config-file", str(cfg), "run", f"{srv.base}/openapi.json",
                            "--checks", "not_a_server_error", "--max-examples", "10", "--request-timeout", "10",
                            "--phases", "coverage,fuzzing", "--generation-deterministic"],
                           capture_output=True, text=True, timeout=300, cwd=tmp_path)
        out = p.stdout + p.stderr
        assert p.returncode == 0, out[-3000:]
        assert "passed" in out and "Server error" not in out
        assert c.get("/health").json()["status"] == "ok"
        log = srv.log.read_text()
        assert '" 500' not in log and "Traceback" not in log, log[-3000:]
    finally:
        stop_server(srv)
