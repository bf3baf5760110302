"""`cfdash serve`: the HTTP service (FastAPI on uvicorn) with the demo run and the live panel.

    cfdash serve [--host 127.0.0.1] [--port 8000] [--panel-port 8080] [--data-dir DIR] [--no-demo]
                 [--max-runs 8] [--no-record] [--rerun-grpc-port P [--rerun-web-port W]]

Binding a non-loopback host needs CFDASH_TOKEN (then every mutating request needs
`Authorization: Bearer <token>`). SIGTERM or Ctrl-C stops the runs and closes their files.
Top-level imports stay light: the CLI imports this module to build its parser.
"""

from __future__ import annotations

import argparse
import sys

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


def main(args: argparse.Namespace) -> int:
    import logging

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

    app = create_app(settings)
    print(f"cfdash serve: http://{settings.host}:{settings.port}  (data in {settings.data_dir}; "
          f"demo {'on' if settings.demo else 'off'})", file=sys.stderr)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=args.log_level,
                            timeout_graceful_shutdown=5, lifespan="on")
    server = uvicorn.Server(config)
    server.run()
    return 0 if server.started else 1
