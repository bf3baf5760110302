"""Fixtures: an in-process app (TestClient, lifespan on) and a real `cfdash serve` on free ports."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from srv_helpers import LiveServer, start_server, stop_server

from server.app import create_app
from server.settings import Settings


@pytest.fixture
def make_client(tmp_path: Path):
    """make_client(**settings) -> a TestClient with its lifespan running (closed at teardown)."""
    opened: list[TestClient] = []

    def make(**over) -> TestClient:
        kw = {"data_dir": str(tmp_path / f"data{len(opened)}"), "demo": False, "panel_port": None}
        kw.update(over)
        c = TestClient(create_app(Settings(**kw)), base_url="http://127.0.0.1")   # a Host the service answers
        c.__enter__()
        opened.append(c)
        return c

    yield make
    for c in opened:
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client) -> TestClient:
    return make_client()


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    s = start_server(tmp_path / "data", "--no-demo")
    yield s
    stop_server(s)
