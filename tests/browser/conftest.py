"""Browser tests: the real service (`cfdash serve --no-demo` in a subprocess, free ports, a temporary
data dir) driven by Debian's /usr/bin/chromium through the Python playwright package.

Never `playwright install`: the tests skip, saying why, when /usr/bin/chromium is absent.
Screenshots go to test-artifacts/ (gitignored) at the repository root.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Iterator

import httpx
import pytest
from browser_helpers import ARTIFACTS, CHROMIUM, FLAGS, ROOT, Service, cfdash_cmd, free_port  # noqa: F401


@pytest.fixture(scope="session")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    try:
        import server.app  # noqa: F401
    except ImportError as e:
        pytest.skip(f"the service (server.app) is not importable: {e}")
    data = tmp_path_factory.mktemp("cfdash-data")
    port, panel_port = free_port(), free_port()
    log_path = data / "serve.log"
    cmd = cfdash_cmd() + ["serve", "--no-demo", "--host", "127.0.0.1", "--port", str(port),
                           "--panel-port", str(panel_port), "--data-dir", str(data)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("CFDASH_TOKEN", None)
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env, cwd=str(ROOT))
    base = f"http://127.0.0.1:{port}"
    health: dict = {}
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"cfdash serve exited with {proc.returncode}:\n{log_path.read_text(errors='replace')[-3000:]}")
        try:
            r = httpx.get(base + "/health", timeout=2.0)
            if r.status_code == 200:
                health = r.json()
                break
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    else:
        proc.kill()
        pytest.fail(f"cfdash serve did not answer /health in 90 s:\n{log_path.read_text(errors='replace')[-3000:]}")
    pp = int(health.get("panel_port") or panel_port)
    svc = Service(base, f"http://127.0.0.1:{pp}/", proc, log_path)
    try:
        yield svc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


@pytest.fixture(scope="session")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is absent (apt-get install -y chromium); browser tests need it")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as e:
        pytest.skip(f"the playwright Python package is not installed: {e}")
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(str(profile), executable_path=CHROMIUM, headless=True,
                                                    args=FLAGS, viewport={"width": 1600, "height": 1000})
        try:
            yield ctx
        finally:
            ctx.close()
    shutil.rmtree(profile, ignore_errors=True)


@pytest.fixture
def page(browser: object) -> Iterator[object]:
    pg = browser.new_page()  # type: ignore[attr-defined]
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.js_errors = errors  # type: ignore[attr-defined]
    try:
        yield pg
    finally:
        pg.close()
