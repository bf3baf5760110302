"""The control page against a service started with CFDASH_TOKEN: without the token the browser gets
a page asking for it; opening /?token=... (the form does) sets an HttpOnly cookie, after which the
page, its stream and its .rrd links work, while the API without the token keeps refusing."""

from __future__ import annotations

import pytest
from browser_helpers import launch_service, shot

pytestmark = pytest.mark.browser

TOKEN = "s3cret-test-token"


def test_control_page_behind_the_token(tmp_path, page) -> None:
    with launch_service(tmp_path, token=TOKEN) as svc:
        page.goto(svc.base + "/")
        assert "needs" not in page.title()
        assert page.locator("input[name=token]").count() == 1, page.content()[:500]    # the login form
        page.fill("input[name=token]", "not-the-token")
        page.locator("button[type=submit]").click()
        page.wait_for_load_state()
        assert page.locator("input[name=token]").count() == 1                      # refused: asked again
        page.fill("input[name=token]", TOKEN)
        page.locator("button[type=submit]").click()
        page.wait_for_function("document.querySelectorAll('#f-scenario option').length > 3")
        assert "token=" not in page.url                                              # out of the address bar
        page.fill("#f-rate", "40")
        page.click("#start-btn")
        page.wait_for_function("document.getElementById('start-msg').textContent.startsWith('started ')")
        run_id = page.locator("#start-msg").inner_text().split()[1]
        page.wait_for_function("Number(document.getElementById('live-t').textContent) > 5", timeout=15000)
        with svc.api() as c:
            assert c.post(f"/runs/{run_id}/stop").status_code == 401, "without the token the API refuses"
            assert c.get(f"/runs/{run_id}").status_code == 401
            assert c.get("/health").status_code == 200
        href = page.locator(f"#runs tr[data-id='{run_id}'] a[href$='.rrd']").first.get_attribute("href")
        rrd = page.request.get(svc.base + href if href.startswith("/") else href)
        assert rrd.status == 200 and len(rrd.body()) > 1000                        # the cookie goes along
        page.locator(f"#runs tr[data-id='{run_id}'] button[data-action='stop']").click()
        page.wait_for_function("document.getElementById('events').textContent.includes('state: stopped')")
        with svc.api() as c:
            r = c.get(f"/runs/{run_id}", headers={"Authorization": f"Bearer {TOKEN}"})
            assert r.json()["state"] == "stopped"
        shot(page, "control_page_token")
        assert page.js_errors == []
