"""The static control page at `/`, in headless chromium against the real service."""

from __future__ import annotations

import time

import pytest
from browser_helpers import Service, png_stats, shot

pytestmark = pytest.mark.browser


def _int_text(page, sel: str) -> int:
    txt = page.locator(sel).inner_text().strip()
    return int(txt) if txt.lstrip("-").isdigit() else -1


def _canvas_signature(page) -> dict:
    return page.evaluate("""() => {
        const c = document.getElementById('chart'), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let ink = 0, h = 0;
        for (let i = 0; i < d.length; i += 4) {
            if (d[i + 3] > 0 && (d[i] < 235 || d[i + 1] < 235 || d[i + 2] < 235)) { ink++; h = (h * 31 + i) | 0; }
        }
        return {ink, hash: h};
    }""")


def _wait(page, svc: Service, expr: str, timeout: float = 15000) -> None:
    """page.wait_for_function, failing with what the page and the service showed."""
    from playwright.sync_api import TimeoutError as PwTimeout

    try:
        page.wait_for_function(expr, timeout=timeout)
    except PwTimeout:
        seen = page.evaluate("""() => ['live-id', 'live-state', 'live-t', 'live-conn', 'start-msg', 'shift-msg',
            'runs-msg', 'events'].map(i => i + '=' + (document.getElementById(i)?.textContent || '').trim()).join(' | ')""")
        shot(page, "control_page_failure")
        raise AssertionError(f"timed out waiting for {expr}\npage: {seen}\njs errors: {page.js_errors}\n"
                             f"service log:\n{svc.log_tail(3000)}") from None


def _wait_state(svc: Service, run_id: str, state: str, timeout: float = 10.0) -> dict:
    with svc.api() as c:
        deadline = time.monotonic() + timeout
        while True:
            info = c.get(f"/runs/{run_id}").json()
            if info["state"] == state or time.monotonic() > deadline:
                return info
            time.sleep(0.1)


def test_control_page_start_watch_shift_pause(service: Service, page) -> None:
    page.goto(service.base + "/")
    _wait(page, service, "document.querySelectorAll('#f-scenario option').length > 3")
    _wait(page, service, "document.querySelectorAll('#f-controller option').length > 3")
    assert page.locator("#panel-link").get_attribute("href") == service.panel_url

    page.select_option("#f-scenario", "abrupt")
    page.select_option("#f-controller", "cf")
    page.fill("#f-steps", "")
    page.fill("#f-rate", "40")
    page.select_option("#f-compare", "nominal")
    page.click("#start-btn")
    _wait(page, service, "document.getElementById('start-msg').textContent.startsWith('started ')")
    words = page.locator("#start-msg").inner_text().split()   # started <id> with baseline <id>
    run_id, base_id = words[1], words[-1]
    assert words[2:4] == ["with", "baseline"], words
    page.wait_for_selector(f"#runs tr[data-id='{run_id}']", timeout=5000)
    assert page.locator(f"#runs tr[data-id='{run_id}']").count() == 1

    # t advances in the live header, fed by the SSE stream.
    _wait(page, service, "Number(document.getElementById('live-t').textContent) > 5", 15000)
    t1 = _int_text(page, "#live-t")
    assert page.locator("#live-conn").inner_text() == "open"
    assert base_id in page.locator("#live-base").inner_text() and "nominal" in page.locator("#live-base").inner_text()
    assert "⇄" in page.locator(f"#runs tr[data-id='{run_id}']").inner_text()
    sig1 = _canvas_signature(page)
    time.sleep(0.8)
    t2 = _int_text(page, "#live-t")
    assert t2 > t1 + 5, (t1, t2)
    sig2 = _canvas_signature(page)
    assert sig1["ink"] > 3000 and sig2["ink"] > 3000, "the chart canvas has hardly any ink"
    assert sig1["hash"] != sig2["hash"], "the chart did not change while t advanced"

    # A refused shift names the field; the run goes on.
    page.fill("#s-body", '{"target": "D", "to": [[1, 0], [0, 1]]}')
    page.click("#shift-btn")
    _wait(page, service, "document.getElementById('shift-msg').className.includes('err')")
    assert "target" in page.locator("#shift-msg").inner_text()

    # A preset shift: accepted with its step, then its SSE event is listed.
    page.select_option("#s-preset", "obs-drift")
    page.click("#shift-btn")
    _wait(page, service, "document.getElementById('shift-msg').textContent.includes('applies at t=')")
    applies = int(page.locator("#shift-msg").inner_text().rsplit("=", 1)[1])
    _wait(page, service, "document.getElementById('events').textContent.includes('shift: C exp')")
    assert f"at t={applies}" in page.locator("#events").inner_text()
    with service.api() as c:
        shifts = c.get(f"/runs/{run_id}").json()["shifts"]
    assert [s["target"] for s in shifts] == ["C"] and shifts[0]["at"] == applies
    time.sleep(0.5)
    shot(page, "control_page_running")

    # Pause from the run list; the API says paused and t stops.
    page.locator(f"#runs tr[data-id='{run_id}'] button[data-action='pause']").click()
    assert _wait_state(service, run_id, "paused")["state"] == "paused"
    assert _wait_state(service, base_id, "paused")["state"] == "paused", "the lockstep baseline pauses too"
    _wait(page, service, "document.getElementById('live-state').textContent === 'paused'")
    time.sleep(0.3)
    tp = _int_text(page, "#live-t")
    time.sleep(0.6)
    assert _int_text(page, "#live-t") == tp
    page.wait_for_selector(f"#runs tr[data-id='{run_id}'] button[data-action='resume']")
    page.locator(f"#runs tr[data-id='{run_id}'] button[data-action='resume']").click()
    assert _wait_state(service, run_id, "running")["state"] == "running"
    _wait(page, service, f"Number(document.getElementById('live-t').textContent) > {tp + 3}")

    png = shot(page, "control_page")
    st = png_stats(page, png)
    assert st["std"] > 10 and st["colors"] > 20, st

    page.locator(f"#runs tr[data-id='{run_id}'] button[data-action='stop']").click()
    assert _wait_state(service, run_id, "stopped")["state"] == "stopped"
    assert _wait_state(service, base_id, "stopped")["state"] == "stopped"
    _wait(page, service, "document.getElementById('events').textContent.includes('state: stopped')")
    assert page.js_errors == []
