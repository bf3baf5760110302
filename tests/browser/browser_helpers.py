"""Helpers for the browser tests (a module of its own so test files can import them)."""

from __future__ import annotations

import base64
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import httpx

CHROMIUM = "/usr/bin/chromium"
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
