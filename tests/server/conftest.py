"""Fixtures: an in-process app (TestClient, lifespan on) and a real `cfdash serve` on free ports."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from server.settings import Settings

A2 = [[0.90, 0.24], [-0.18, 0.91]]


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def wait_for(pred, timeout: float = 20.0, every: float = 0.02):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"condition not met within {timeout} s")


@pytest.fixture
def make_client(tmp_path: Path):
    """make_client(**settings) -> a TestClient with its lifespan running (closed at teardown)."""
    opened: list[TestClient] = []

    def make(**over) -> TestClient:
        kw = {"data_dir": str(tmp_path / f"data{len(opened)}"), "demo": False, "panel_port": None}
        kw.update(over)
        c = TestClient(create_app(Settings(**kw)))
        c.__enter__()
        opened.append(c)
        return c

    yield make
    for c in opened:
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client) -> TestClient:
    return make_client()


class LiveServer:
    def __init__(self, proc: subprocess.Popen, base: str, data_dir: Path, log: Path):
        self.proc, self.base, self.data_dir, self.log = proc, base, data_dir, log

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.base, timeout=kw.pop("timeout", 30), **kw)


def start_server(data_dir: Path, *extra: str, env: dict | None = None) -> LiveServer:
    port = free_port()
    log = data_dir.parent / f"serve-{port}.log"
    cmd = [sys.executable, "-m", "cfdash.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--no-panel", "--data-dir", str(data_dir), *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(log, "w"),
                            env={**os.environ, **(env or {})}, start_new_session=True)
    base = f"http://127.0.0.1:{port}"

    def up():
        if proc.poll() is not None:
            raise AssertionError(f"server exited {proc.returncode}: {log.read_text()[-2000:]}")
        try:
            return httpx.get(base + "/health", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(up, timeout=60, every=0.2)
    return LiveServer(proc, base, data_dir, log)


def stop_server(s: LiveServer, sig: int = signal.SIGTERM) -> int:
    if s.proc.poll() is None:
        os.killpg(s.proc.pid, sig)
        try:
            s.proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(s.proc.pid, signal.SIGKILL)
            s.proc.wait(5)
    return s.proc.returncode


@pytest.fixture
def live_server(tmp_path: Path) -> Iterator[LiveServer]:
    s = start_server(tmp_path / "data", "--no-demo")
    yield s
    stop_server(s)
