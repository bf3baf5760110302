"""`cfdash serve`: the HTTP service (FastAPI on uvicorn) with the demo run and the live panel.

    cfdash serve [--host 127.0.0.1] [--port 8000] [--panel-port 8080] [--data-dir DIR] [--no-demo]
                 [--max-runs 8] [--no-record] [--rerun-grpc-port P [--rerun-web-port W]]

Binding a non-loopback host needs CFDASH_TOKEN (then every mutating request needs
`Authorization: Bearer <token>`). SIGTERM or Ctrl-C (SIGINT) stops the service within about a
second: streams end, every run is stopped and its files closed (recording footers written), exit 0.
A second Ctrl-C forces the exit.
Top-level imports stay light: the CLI imports this module to build its parser.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
import threading
from typing import Any

from .limits import DEFAULT_MAX_RUNS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1; others need CFDASH_TOKEN)")
    p.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000)")
    p.add_argument("--panel-port", type=int, default=8080, help="Viser panel port (default 8080)")
    p.add_argument("--no-panel", action="store_true", help="do not start the Viser panel")
    p.add_argument("--data-dir", default=None, help="telemetry and recordings (default ./data or CFDASH_DATA_DIR)")
    p.add_argument("--no-demo", action="store_true", help="do not start the demo run")
    p.add_argument("--demo-rate", type=float, default=20.0, help="demo run pacing in Hz (default 20)")
    p.add_argument("--max-runs", type=int, default=None, help=f"most concurrent runs (default {DEFAULT_MAX_RUNS})")
    p.add_argument("--no-record", action="store_true", help="no Rerun recordings")
    p.add_argument("--rerun-grpc-port", type=int, default=None,
                   help="serve each run live over gRPC on 127.0.0.1, from this port up")
    p.add_argument("--rerun-web-port", type=int, default=None,
                   help="also serve the Rerun web viewer on 127.0.0.1:PORT (needs --rerun-grpc-port)")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"],
                   help="the service's log level (default info)")


def _preflight(settings) -> str | None:
    """Refuse early, with the option's name, what would otherwise fail inside uvicorn's startup."""
    import os
    import socket
    import tempfile

    try:
        os.makedirs(settings.data_dir, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=settings.data_dir):
            pass
    except OSError as e:
        return f"--data-dir: cannot write to {settings.data_dir!r} ({e.strerror})"
    fam = socket.AF_INET6 if ":" in settings.host else socket.AF_INET
    try:
        with socket.socket(fam, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((settings.host, settings.port))
    except OSError as e:
        return f"--port: cannot listen on {settings.host}:{settings.port} ({e.strerror})"
    return None


STOP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})


def take_stop_signals(on_signal) -> threading.Thread:
    """SIGINT and SIGTERM, blocked in this thread and so in every thread started after it, are
    taken by one thread of their own (sigwait) that calls `on_signal(signum)`.

    Python's own handlers run only if the C-level handler is still Python's; OSQP (used by every
    run's controller) installs its own SIGINT handler around each solve and restores the previous
    one, which, with runs solving on several threads at once, leaves its handler installed for good:
    Ctrl-C was then ignored. A signal blocked in every thread is never given to whatever handler is
    installed; sigwait takes it whatever they did. Every thread must block them, so this must run
    before any other thread exists (`main` makes sure of it)."""

    def wait() -> None:
        while True:
            sig = signal.sigwait(STOP_SIGNALS)
            try:
                on_signal(sig)
            except Exception:   # the service is gone already
                return

    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    t = threading.Thread(target=wait, name="cfdash-signals", daemon=True)
    t.start()
    return t


def unblock_stop_signals() -> None:
    """In a child process (`preexec_fn`): the signal mask is inherited; give it SIGINT and SIGTERM back."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return threading.active_count()


def _block_from_the_start() -> None:
    """Make sure SIGINT and SIGTERM are blocked in every thread of this process. Imports before
    this point may have started native threads (OpenBLAS starts its pool when numpy is imported),
    and a thread's signal mask is only inherited: if any exists, the process re-executes itself
    with the signals blocked (a mask survives exec, so every thread of the new image has it)."""
    if os.environ.pop(_BLOCKED_ENV, None) == "1" or _threads() == 1:
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    os.environ[_BLOCKED_ENV] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, sys.orig_argv)


_BLOCKED_ENV = "_CFDASH_SERVE_SIGNALS_BLOCKED"


def main(args: argparse.Namespace) -> int:
    import logging

    _block_from_the_start()
    server: Any = None
    early: list[int] = []

    def on_signal(sig: int) -> None:
        if server is None:            # still starting up: stop as soon as it can
            early.append(sig)
        else:
            server.take_signal(sig)

    take_stop_signals(on_signal)

    from .settings import Settings

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = Settings.from_env(host=args.host, port=args.port,
                                     panel_port=None if args.no_panel else args.panel_port,
                                     data_dir=args.data_dir, demo=not args.no_demo, demo_rate_hz=args.demo_rate,
                                     max_runs=args.max_runs, record=not args.no_record,
                                     rerun_grpc_port=args.rerun_grpc_port, rerun_web_port=args.rerun_web_port)
    except ValueError as e:
        print(f"cfdash serve: error: {e}", file=sys.stderr)
        return 2
    problem = _preflight(settings)
    if problem:
        print(f"cfdash serve: error: {problem}", file=sys.stderr)
        return 2
    import uvicorn

    from .app import create_app
    from .limits import GRACEFUL_SHUTDOWN_S

    app = create_app(settings)
    print(f"cfdash serve: http://{settings.host}:{settings.port}  (data in {settings.data_dir}; "
          f"demo {'on' if settings.demo else 'off'}; Ctrl-C or SIGTERM stops it)", file=sys.stderr)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=args.log_level,
                            timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,  # type: ignore[arg-type]
                            lifespan="on")

    class Server(uvicorn.Server):
        """uvicorn's server, told of SIGINT/SIGTERM by `take_stop_signals` instead of its own handlers;
        on the first one the app's streams end at once (`app.state.shutting_down`)."""

        loop: asyncio.AbstractEventLoop | None = None

        async def serve(self, sockets=None) -> None:
            self.loop = asyncio.get_running_loop()
            for sig in early:
                self.handle_exit(sig, None)
            await super().serve(sockets)

        def take_signal(self, sig: int) -> None:   # the signal thread
            if self.loop is None:
                early.append(sig)
            else:
                self.loop.call_soon_threadsafe(self.handle_exit, sig, None)

        def handle_exit(self, sig: int, frame: Any) -> None:   # the event loop's thread
            super().handle_exit(sig, frame)
            ev = getattr(app.state, "shutting_down", None)
            if ev is not None:
                ev.set()

    server = Server(config)
    server.run()
    rc = 0 if server.started else 1
    # Everything is closed by now (runs stopped, their files closed, panel and viewer stopped): skip
    # the interpreter's teardown, a second of garbage collection (torch & co.) on a 2-core VM, which
    # would otherwise be most of the time a stop signal takes.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)
