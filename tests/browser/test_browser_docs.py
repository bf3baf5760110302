"""`/docs` works without the internet (issue 11 item 13): Swagger UI's assets are served by the
service itself. Chromium is allowed to reach nothing but the service; the page must still render
every operation of the schema."""

from __future__ import annotations

import pytest
from browser_helpers import shot

pytestmark = pytest.mark.browser


def test_docs_render_offline(service, page) -> None:
    outside: list[str] = []

    def only_the_service(route) -> None:
        if route.request.url.startswith(service.base):
            route.continue_()
        else:
            outside.append(route.request.url)
            route.abort()

    page.route("**/*", only_the_service)
    page.goto(service.base + "/docs")
    page.wait_for_selector(".opblock", timeout=20000)
    with service.api() as c:
        n_ops = sum(len(ops) for ops in c.get("/openapi.json").json()["paths"].values())
    page.wait_for_function(f"document.querySelectorAll('.opblock').length >= {n_ops}", timeout=20000)
    assert outside == [], outside
    shot(page, "docs_offline")
    assert page.js_errors == []
