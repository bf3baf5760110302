"""The control page against a service started with CFDASH_TOKEN: refused without the token field,
works with it (mutating requests carry `Authorization: Bearer`; the live chart reads the stream)."""

from __future__ import annotations

import pytest
from browser_helpers import launch_service, shot

pytestmark = pytest.mark.browser

TOKEN = "s3cret-test-token"


def test_control_page_uses_the_token_field(tmp_path, page) -> None:
    with launch_service(tmp_path, token=TOKEN) as svc:
        page.goto(svc.base + "/")
        page.evaluate("localStorage.removeItem('cfdash_token')")
        page.reload()
        page.wait_for_function("document.querySelectorAll('#f-scenario option').length > 3")
        page.fill("#f-rate", "40")
        page.click("#start-btn")
        page.wait_for_function("document.getElementById('start-msg').className.includes('err')")
        assert page.locator("#start-msg").inner_text().startswith("401")

        page.fill("#token", TOKEN)
        page.dispatch_event("#token", "change")
        page.click("#start-btn")
        page.wait_for_function("document.getElementById('start-msg').textContent.startsWith('started ')")
        run_id = page.locator("#start-msg").inner_text().split()[1]
        page.wait_for_function("Number(document.getElementById('live-t').textContent) > 5", timeout=15000)
        with svc.api() as c:
            r = c.post(f"/runs/{run_id}/stop")
            assert r.status_code == 401, "without the header the API refuses"
        page.locator(f"#runs tr[data-id='{run_id}'] button[data-action='stop']").click()
        page.wait_for_function("document.getElementById('events').textContent.includes('state: stopped')")
        with svc.api() as c:
            assert c.get(f"/runs/{run_id}").json()["state"] == "stopped"
        shot(page, "control_page_token")
        assert page.js_errors == []
