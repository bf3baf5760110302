"""Browser tests: the real service (`cfdash serve --no-demo` in a subprocess, free ports, a temporary
data dir) driven by Debian's /usr/bin/chromium through the Python playwright package.

Never `playwright install`: the tests skip, saying why, when /usr/bin/chromium is absent.
Screenshots go to test-artifacts/ (gitignored) at the repository root.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator

import pytest
from browser_helpers import CHROMIUM, FLAGS, Service, launch_service


@pytest.fixture(scope="session")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    with launch_service(tmp_path_factory.mktemp("cfdash-data")) as svc:
        yield svc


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
