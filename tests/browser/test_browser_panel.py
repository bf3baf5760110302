"""The Viser panel in headless chromium against the real service: start a compare run from the
panel's own form, see the six uPlot charts and the WebGL phase plane update, inject a preset shift,
pause / resume / stop with the panel's buttons and check each effect through the HTTP API."""

from __future__ import annotations

import time

import pytest
from browser_helpers import Service, png_stats, shot

pytestmark = pytest.mark.browser

UPLOTS = "Object.values(window.__viserTestpoints?.uplots || {})"


def _poll(fn, timeout: float = 15.0, every: float = 0.1):
    deadline = time.monotonic() + timeout
    while True:
        out = fn()
        if out or time.monotonic() > deadline:
            return out
        time.sleep(every)


def _charts(page) -> list[dict]:
    """Per uPlot chart: its title, series labels and shown flags, last t, number of points,
    and whether the shift-marker series (the last one) has a spike."""
    return page.evaluate(f"""() => {UPLOTS}.map(({{chart}}) => {{
        const d = chart.data, t = d[0], m = d[d.length - 1];
        const k = chart.series.findIndex((s, i) => i > 0 && !String(s.label).includes('baseline'));
        return {{title: chart.root.querySelector('.u-title')?.textContent || '',
                 labels: chart.series.map(s => s.label), shown: chart.series.map(s => s.show),
                 n: t.length, t_last: t.length ? t[t.length - 1] : -1,
                 marker: Array.from(m).some(v => v === 1),
                 finite: Array.from(d[k]).every(Number.isFinite)
                         && d.slice(1, -1).some(a => Array.from(a).some(v => Number.isFinite(v) && v !== 0))}};
    }})""")


def _scene_clip(page) -> dict:
    """The bounding box of the WebGL canvas (the biggest canvas that is not a uPlot one)."""
    box = page.evaluate("""() => {
        let best = null;
        for (const c of document.querySelectorAll('canvas')) {
            if (c.closest('.uplot')) continue;
            const r = c.getBoundingClientRect();
            if (!best || r.width * r.height > best.width * best.height) best = {x: r.x, y: r.y, width: r.width, height: r.height};
        }
        return best;
    }""")
    assert box and box["width"] > 300 and box["height"] > 300, box
    # Leave out the edges where viser's toasts and axes widget sit.
    return {"x": box["x"] + 20, "y": box["y"] + 140, "width": box["width"] - 40, "height": box["height"] - 220}


def _input_with_value(page, value: str):
    """Viser's text and number inputs carry no label element: find one by its current value."""
    idx = page.evaluate("(v) => [...document.querySelectorAll('input')].findIndex(e => e.type !== 'hidden' && e.value === v)",
                        value)
    assert idx >= 0, f"no input holds {value!r}"
    return page.locator("input").nth(idx)


def _runs(svc: Service) -> list[dict]:
    with svc.api() as c:
        return c.get("/runs").json()


def test_panel_compare_run_charts_scene_shift_and_controls(service: Service, page) -> None:
    before = {r["id"] for r in _runs(service)}
    page.goto(service.panel_url)
    page.wait_for_function(f"{UPLOTS}.length >= 6", timeout=30000)
    page.get_by_text("Connected").wait_for(timeout=30000)

    # Start a run from the panel: defaults abrupt / cf, compare with nominal in lockstep, 25 Hz; steps -1
    # (until stopped): at 25 Hz the scenario's 900 steps end in 36 s, and after a few earlier tests the
    # commands below can come later than that (a finished run refuses shifts)
    page.get_by_text("Start a run", exact=True).click()
    # the Steps field is the number input just before "Rate Hz" (25); viser's inputs have no labels
    k = page.evaluate("() => [...document.querySelectorAll('input')].findIndex(e => e.type !== 'hidden' && e.value === '25')")
    assert k > 0, "no Rate Hz input"
    steps = page.locator("input").nth(k - 1)
    assert steps.input_value() == "0", steps.input_value()
    steps.fill("-1")
    steps.press("Tab")
    page.get_by_role("button", name="Start", exact=True).click()
    new = _poll(lambda: [r for r in _runs(service) if r["id"] not in before and r["state"] == "running"])
    assert len(new) == 2, new
    cf = next(r for r in new if r["controller"] == "cf")
    base = next(r for r in new if r["controller"] == "nominal")
    assert cf["paired_with"] == base["id"] and base["paired_with"] == cf["id"]
    assert cf["scenario"] == "abrupt" and cf["rate_hz"] == 25.0

    # The panel watches the new cf run: its id in the status, charts fill and advance.
    page.get_by_text(cf["id"]).first.wait_for(timeout=10000)
    page.wait_for_function(f"{UPLOTS}.every(u => u.chart.data[0].length > 20)", timeout=20000)
    c1 = _charts(page)
    assert len(c1) == 6
    titles = " | ".join(c["title"] for c in c1)
    for want in ("x1 vs reference", "x2", "input u", "surprise", "CFI", "tightening"):
        assert want in titles, titles
    x1 = next(c for c in c1 if c["title"].startswith("x1"))
    assert x1["labels"][-1] == "shift" and "x1 baseline" in x1["labels"]
    assert x1["shown"][x1["labels"].index("x1 baseline")] is True, "compare mode shows the baseline"
    assert all(c["finite"] for c in c1), c1
    scene1 = page.screenshot(clip=_scene_clip(page))
    time.sleep(1.0)
    c2 = _charts(page)
    assert all(b["t_last"] > a["t_last"] for a, b in zip(c1, c2, strict=True)), (c1, c2)
    scene2 = page.screenshot(clip=_scene_clip(page))
    st = png_stats(page, scene2)
    assert st["std"] > 8 and st["colors"] > 10, f"the WebGL phase plane looks blank: {st}"
    assert scene1 != scene2, "the phase plane did not change while the run advanced"

    # A preset shift from the panel reaches both runs of the pair and is marked on the charts.
    page.get_by_text("Inject a shift", exact=True).click()
    page.get_by_role("button", name="Obs drift: C += dC (exp, tau 80)").click()
    with service.api() as c:
        shifts = _poll(lambda: c.get(f"/runs/{cf['id']}").json()["shifts"])
        bshifts = c.get(f"/runs/{base['id']}").json()["shifts"]
    assert [s["target"] for s in shifts] == ["C"] and shifts[0]["profile"] == "exp" and shifts[0]["tau"] == 80
    assert [s["at"] for s in bshifts] == [shifts[0]["at"]], "the lockstep baseline got the same shift"
    page.wait_for_function(f"{UPLOTS}.every(u => Array.from(u.chart.data[u.chart.data.length - 1]).some(v => v === 1))",
                           timeout=10000)
    page.get_by_text("shift applies at t=").first.wait_for(timeout=5000)
    time.sleep(1.0)
    png = shot(page, "panel")
    assert png_stats(page, png)["colors"] > 30
    page.locator(".uplot").last.scroll_into_view_if_needed()
    shot(page, "panel_charts_lower")

    # A custom shift: bad JSON is refused naming the field; then B -> [[0.05], [0.08]] is applied.
    mat = _input_with_value(page, "[[0.9, 0.24], [-0.18, 0.91]]")
    mat.fill("[[0.05], [0.08]")
    mat.press("Tab")
    page.get_by_role("button", name="Apply custom shift").click()
    page.get_by_text("matrix: not valid JSON").first.wait_for(timeout=5000)
    page.get_by_label("Target", exact=True).click()
    page.get_by_role("option", name="B", exact=True).click()
    assert _poll(lambda: mat.input_value() == "[[0.03], [0.06]]", timeout=5.0), "B example not filled in"
    mat.fill("[[0.05], [0.08]]")
    mat.press("Tab")
    # under load the click can land before the field's new value reached the panel (it then reports the
    # old value's JSON error and injects nothing) or during a re-render: click again, at most three times
    with service.api() as c:
        def second_shift():
            sh = c.get(f"/runs/{cf['id']}").json()["shifts"]
            return sh if len(sh) >= 2 else None
        for _ in range(3):
            page.keyboard.press("Escape")     # a select that took the focus may have opened over the button
            page.get_by_role("button", name="Apply custom shift").click()
            shifts = _poll(second_shift, timeout=10.0)
            if shifts:
                break
    assert shifts and shifts[1]["target"] == "B" and shifts[1]["to"] == [[0.05], [0.08]], shifts

    # The window slider: N = 100 steps.
    win = _input_with_value(page, "300")
    win.fill("100")
    win.press("Enter")
    page.wait_for_function(f"{UPLOTS}.every(u => u.chart.data[0].length === 100)", timeout=10000)

    # Pause with the panel's button: both runs pause, the charts stop advancing.
    # (as for Stop below: a click that lands during a re-render under load is repeated, at most three)
    with service.api() as c:
        def both_paused():
            return {c.get(f"/runs/{i}").json()["state"] for i in (cf["id"], base["id"])} == {"paused"}
        for _ in range(3):
            page.get_by_role("button", name="Pause", exact=True).click()
            states = _poll(both_paused, timeout=10.0)
            if states:
                break
    assert states, "Pause in the panel did not pause the pair"
    with service.api() as c:
        t_paused = c.get(f"/runs/{cf['id']}").json()["t"]     # the next step to run
    page.wait_for_function(f"{UPLOTS}[0].chart.data[0].at(-1) === {t_paused - 1}", timeout=5000)
    tp = _charts(page)[0]["t_last"]
    time.sleep(0.8)
    assert _charts(page)[0]["t_last"] == tp == t_paused - 1
    shot(page, "panel_paused")
    page.get_by_role("button", name="Resume", exact=True).click()
    with service.api() as c:
        assert _poll(lambda: c.get(f"/runs/{cf['id']}").json()["state"] == "running")
    page.wait_for_function(f"{UPLOTS}[0].chart.data[0].at(-1) > {tp + 5}", timeout=10000)
    with service.api() as c:
        def both_stopped() -> bool:
            return {c.get(f"/runs/{i}").json()["state"] for i in (cf["id"], base["id"])} == {"stopped"}

        # a click can land while the panel re-renders its controls under load: click again, at most
        # three times in all; a Stop that never stops the pair still fails
        for _ in range(3):
            page.get_by_role("button", name="Stop", exact=True).click()
            if _poll(both_stopped, timeout=10.0):
                break
        assert both_stopped(), {c.get(f"/runs/{i}").json()["state"] for i in (cf["id"], base["id"])}
    page.get_by_text("stopped").first.wait_for(timeout=10000)
    assert page.js_errors == []
