"""Helpers for the service tests: free ports, polling, a real `cfdash serve` in a subprocess."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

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


class LiveServer:
    def __init__(self, proc: subprocess.Popen, base: str, data_dir: Path, log: Path):
        self.proc, self.base, self.data_dir, self.log = proc, base, data_dir, log

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.base, timeout=kw.pop("timeout", 30), **kw)


def tmpfs_wrap(mount_point: Path, size: str) -> list[str] | None:
    """A command prefix that runs the server with a fresh tmpfs of `size` mounted on `mount_point`
    (a real small disk, in a user and mount namespace of its own), or None where unshare cannot."""
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {mount_point}"],
                           capture_output=True, timeout=30) if shutil.which("unshare") else None
    if probe is None or probe.returncode != 0:
        return None
    return ["unshare", "-rm", "sh", "-c", f'mount -t tmpfs -o size={size} tmpfs {mount_point} && exec "$0" "$@"']


def start_server(data_dir: Path, *extra: str, env: dict | None = None, wrap: list[str] | None = None,
                 panel: bool = False, log: Path | None = None, host: str = "127.0.0.1") -> LiveServer:
    port = free_port()
    log = log or data_dir.parent / f"serve-{port}.log"
    cmd = [*(wrap or []), sys.executable, "-m", "cfdash.cli", "serve", "--host", host, "--port", str(port),
           *(("--panel-port", str(free_port())) if panel else ("--no-panel",)), "--data-dir", str(data_dir), *extra]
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


def listening(port: int) -> list[str]:
    """The local addresses (IPv4 and IPv6, as in /proc/net/tcp*) listening on `port`."""
    out = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            addr, p = f[1].split(":")
            if f[3] == "0A" and int(p, 16) == port:   # 0A: LISTEN
                out.append(addr)
    return out


LOOPBACK4 = "0100007F"   # 127.0.0.1 as /proc/net/tcp writes it
