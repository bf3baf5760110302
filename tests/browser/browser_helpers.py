"""Helpers for the browser tests (a module of its own so test files can import them)."""

from __future__ import annotations

import base64
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

CHROMIUM = os.environ.get("CFDASH_CHROMIUM", "/usr/bin/chromium")   # Debian's; never `playwright install`
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--enable-unsafe-swiftshader"]
ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Service:
    base: str
    panel_url: str
    proc: subprocess.Popen
    log_path: Path

    def api(self) -> httpx.Client:
        return httpx.Client(base_url=self.base, timeout=10.0)

    def log_tail(self, n: int = 4000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""


def cfdash_cmd() -> list[str]:
    exe = Path(sys.executable).with_name("cfdash")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "cfdash.cli"]


def shot(page: object, name: str, **kw: object) -> bytes:
    """Save a screenshot to test-artifacts/<name>.png and return its PNG bytes."""
    ARTIFACTS.mkdir(exist_ok=True)
    return page.screenshot(path=str(ARTIFACTS / f"{name}.png"), **kw)  # type: ignore[attr-defined]


def png_stats(page: object, png: bytes) -> dict:
    """Decode a PNG inside the browser: {"std": grey-level standard deviation, "colors": distinct
    colours among a sample of pixels}. No imaging library needed on the Python side."""
    url = "data:image/png;base64," + base64.b64encode(png).decode()
    return page.evaluate(  # type: ignore[attr-defined]
        """async (url) => {
            const img = new Image(); img.src = url; await img.decode();
            const c = new OffscreenCanvas(img.width, img.height), g = c.getContext('2d');
            g.drawImage(img, 0, 0);
            const d = g.getImageData(0, 0, img.width, img.height).data;
            let n = 0, s = 0, s2 = 0; const seen = new Set();
            for (let i = 0; i < d.length; i += 4 * 7) {
                const v = 0.299 * d[i] + 0.587 * d[i + 1] + 0.114 * d[i + 2];
                n++; s += v; s2 += v * v; seen.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
            }
            const m = s / n;
            return {std: Math.sqrt(Math.max(0, s2 / n - m * m)), colors: seen.size};
        }""", url)


@contextmanager
def launch_service(data: Path, token: str | None = None) -> Iterator[Service]:
    """`cfdash serve --no-demo` on free ports with `data` as its data dir (and CFDASH_TOKEN=token)."""
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is absent (apt-get install -y chromium); browser tests need it")
    try:
        import server.app  # noqa: F401
    except ImportError as e:
        pytest.skip(f"the service (server.app) is not importable: {e}")
    port, panel_port = free_port(), free_port()
    log_path = data / "serve.log"
    cmd = cfdash_cmd() + ["serve", "--no-demo", "--host", "127.0.0.1", "--port", str(port),
                           "--panel-port", str(panel_port), "--data-dir", str(data)]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("CFDASH_TOKEN", None)
    if token:
        env["CFDASH_TOKEN"] = token
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env, cwd=str(ROOT))
    base = f"http://127.0.0.1:{port}"
    try:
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
            pytest.fail(f"cfdash serve did not answer /health in 90 s:\n{log_path.read_text(errors='replace')[-3000:]}")
        pp = int(health.get("panel_port") or panel_port)
        yield Service(base, f"http://127.0.0.1:{pp}/", proc, log_path)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
