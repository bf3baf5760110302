"""The diagnosis bar (issue 10 item 4) in headless chromium against the real service: a cf run on
`abrupt` shows one bar per scored hypothesis on the control page and on the Viser panel, with the
probabilities and the current hypothesis of the SSE stream's own records; greyed for `nominal`."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from browser_helpers import Service, shot

from cfdash.core.bank import HypothesisConfig

pytestmark = pytest.mark.browser


def _start(svc: Service, controller: str) -> str:
    body = {"scenario": "abrupt", "controller": controller, "model": "linear", "seed": 0, "steps": None,
            "rate_hz": 100.0}
    with svc.api() as c:
        r = c.post("/runs", json=body)
        assert r.status_code == 201, r.text
        return r.json()["id"]


def _command(svc: Service, run_id: str, cmd: str, state: str) -> dict:
    with svc.api() as c:
        assert c.post(f"/runs/{run_id}/{cmd}").status_code == 200
        deadline = time.monotonic() + 10
        while True:
            info = c.get(f"/runs/{run_id}").json()
            if info["state"] == state or time.monotonic() > deadline:
                assert info["state"] == state, info
                return info
            time.sleep(0.05)


def _stream_until(svc: Service, run_id: str, t_last: int) -> list[dict]:
    """The step records of the run's SSE stream from t = 0 through t_last."""
    recs: list[dict] = []
    with httpx.stream("GET", f"{svc.base}/runs/{run_id}/stream", params={"since": 0}, timeout=20.0) as r:
        event = ""
        for line in r.iter_lines():
            if line.startswith("event:"):
                event = line[6:].strip()
            elif line.startswith("data:") and event == "step":
                recs.append(json.loads(line[5:]))
                if recs[-1]["t"] >= t_last:
                    break
    assert [d["t"] for d in recs] == list(range(t_last + 1))
    return recs


def _expected(recs: list[dict]) -> tuple[list[str], dict, str, int]:
    """(row names in order, the last record's scores, its hypothesis, the step of the first change)."""
    order = ["none", "gain", "A", "B", "C", "A+B", "A+C", "B+C"]
    names = set().union(*(d["hypothesis_scores"] for d in recs)) | {recs[-1]["hypothesis"]}
    change = next(b["t"] for a, b in zip(recs, recs[1:], strict=False) if a["hypothesis"] != b["hypothesis"])
    return (sorted(names, key=lambda n: (order.index(n) if n in order else 99, n)), recs[-1]["hypothesis_scores"],
            recs[-1]["hypothesis"], change)


ROWS_JS = """(sel) => [...document.querySelectorAll(sel)].map(e => ({
    hyp: e.dataset.hyp, p: e.dataset.p, text: e.innerText,
    current: e.classList.contains('current') || getComputedStyle(e).fontWeight === '600',
    width: e.querySelector('.bar i, [data-fill]')?.style.width || ''}))"""


def _check_rows(rows: list[dict], recs: list[dict]) -> None:
    names, scores, hyp, _ = _expected(recs)
    assert [r["hyp"] for r in rows] == names, (rows, names)
    assert len(rows) == len(HypothesisConfig().hypotheses), "one row per hypothesis cf's bank scores"
    for r in rows:
        p = scores.get(r["hyp"], 0.0)
        assert float(r["p"]) == p, (r, p)             # the stream's number, exactly
        assert r["current"] == (r["hyp"] == hyp), r
        assert float(r["width"].rstrip("%")) == pytest.approx(100 * p, abs=0.01), r
    assert hyp == "A", "abrupt changes the dynamics: the bank picks A"


def test_page_diagnosis_bar_matches_the_stream(service: Service, page) -> None:
    run_id = _start(service, "cf")
    page.goto(service.base + "/")
    page.wait_for_selector(f"#runs tr[data-id='{run_id}'] button[data-action='watch']", timeout=10000)
    page.locator(f"#runs tr[data-id='{run_id}'] button[data-action='watch']").click()
    page.wait_for_function("document.querySelectorAll('#hyp-bars .hyp').length === 1", timeout=15000)
    assert page.locator("#hyp-bars .hyp.current").get_attribute("data-hyp") == "none"
    assert page.locator("#diag").get_attribute("class") == ""
    page.wait_for_function("document.querySelector('#hyp-bars .hyp.current')?.dataset.hyp === 'A'", timeout=30000)
    time.sleep(1.0)
    info = _command(service, run_id, "pause", "paused")
    t_last = info["t"] - 1
    page.wait_for_function(f"document.getElementById('hyp-bars').dataset.t === '{t_last}'", timeout=10000)
    rows = page.evaluate(ROWS_JS, "#hyp-bars .hyp")
    recs = _stream_until(service, run_id, t_last)
    _check_rows(rows, recs)
    change = _expected(recs)[3]
    assert page.evaluate("diag.changes.map(c => [c.t, c.to])")[0] == [change, "A"], "the change is marked on the chart"
    head = page.locator("#diag-head").inner_text()
    assert f"adapting A since t={change}" in head and f"t {t_last}" in head, head
    shot(page, "diagnosis_page")
    page.locator("#diag").screenshot(path="/tmp/diagnosis_bar_page.png")
    page.screenshot(path="/tmp/diagnosis_page.png")
    _command(service, run_id, "stop", "stopped")

    # nominal has no bank: the section is greyed, with no rows.
    nom = _start(service, "nominal")
    page.wait_for_selector(f"#runs tr[data-id='{nom}'] button[data-action='watch']", timeout=10000)
    page.locator(f"#runs tr[data-id='{nom}'] button[data-action='watch']").click()
    page.wait_for_function("document.getElementById('diag-head').textContent.includes('no hypothesis bank')",
                           timeout=15000)
    assert page.locator("#diag").get_attribute("class") == "off"
    assert page.locator("#hyp-bars .hyp").count() == 0
    assert "nominal" in page.locator("#diag-head").inner_text()
    page.locator("#diag").screenshot(path="/tmp/diagnosis_bar_page_nominal.png")
    _command(service, nom, "stop", "stopped")
    assert page.js_errors == []


def test_panel_diagnosis_bar_matches_the_stream(service: Service, page) -> None:
    run_id = _start(service, "cf")
    page.goto(service.panel_url)
    page.get_by_text("Connected").wait_for(timeout=30000)
    page.get_by_text("Diagnosis: what changed?").wait_for(timeout=30000)
    page.get_by_label("Run", exact=True).click()
    page.get_by_role("option", name=run_id, exact=True).click()
    page.wait_for_function("document.querySelector('[data-hyp=\"A\"]') && "
                           "getComputedStyle(document.querySelector('[data-hyp=\"A\"]')).fontWeight === '600'",
                           timeout=30000)
    time.sleep(1.0)
    info = _command(service, run_id, "pause", "paused")
    t_last = info["t"] - 1
    page.get_by_text(f"t = {t_last}", exact=False).first.wait_for(timeout=10000)
    page.wait_for_function(f"[...document.querySelectorAll('div')].some(e => e.textContent.startsWith('Adapting') "
                           f"&& e.textContent.endsWith('t = {t_last}'))", timeout=10000)
    rows = page.evaluate(ROWS_JS, "[data-hyp]")
    recs = _stream_until(service, run_id, t_last)
    _check_rows(rows, recs)
    shot(page, "diagnosis_panel")
    page.screenshot(path="/tmp/diagnosis_panel.png")
    box = page.locator("[data-hyp]").first.locator("xpath=..").bounding_box()
    if box:
        page.screenshot(path="/tmp/diagnosis_bar_panel.png",
                        clip={"x": box["x"] - 10, "y": box["y"] - 40, "width": box["width"] + 20, "height": box["height"] + 60})
    _command(service, run_id, "stop", "stopped")
    assert page.js_errors == []
