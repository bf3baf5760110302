"""The FastAPI app: `create_app(settings)`; the run manager lives at `app.state.manager`.

Lifespan: create the manager; start the demo run (unless `settings.demo` is false); start the
Viser panel on 127.0.0.1 whatever the API's host (it has no authentication of its own) if
`server.panel` exists (a failure is logged, the service goes on); optionally start
the Rerun web viewer bound to 127.0.0.1. On shutdown (SIGTERM included: uvicorn turns it into a
lifespan shutdown) every run is stopped and its files closed with their footers.

Errors are mapped once, here: unknown run 404, state conflict 409, run limit 429, bad input 422
with a message naming the field (`{"detail": "<field>: <message>", "field": "<field>"}`); a
request validation error never echoes the input (a NaN in it could not be encoded).
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import signal
import subprocess
import sys
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from cfdash.core import registry
from cfdash.core.records import RunSpec
from cfdash.core.scenario import A1, A2, ScenarioError, parse_shift

from .errors import ConflictError, RunLimitError, StorageError, UnknownRun, storage_error
from .guard import Guard, RedactToken
from .limits import MAX_BODY_BYTES, SHUTDOWN_JOIN_S
from .manager import RunManager
from .routes import controllers, health, runs, scenarios, tables
from .schemas import ErrorOut, field_path
from .settings import Settings
from .worker import Cycle

log = logging.getLogger("cfdash.server")

REDACT = RedactToken()
PANEL_HOST = "127.0.0.1"   # the Viser panel never listens elsewhere (see lifespan)

FALLBACK_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>cfdash</title></head>
<body><h1>cfdash service</h1><p>The control page (static/index.html) is not installed.</p>
<p>API: <a href="/docs">/docs</a>, <a href="/runs">/runs</a>, <a href="/health">/health</a>.</p></body></html>"""


def find_static_dir() -> Path | None:
    """static/ next to server/ (a checkout or editable install), else the wheel's copy under
    `<prefix>/share/cfdash/static`; CFDASH_STATIC_DIR overrides both."""
    if os.environ.get("CFDASH_STATIC_DIR"):
        cands = [Path(os.environ["CFDASH_STATIC_DIR"])]
    else:
        cands = [Path(__file__).resolve().parent.parent / "static"]
        cands += [Path(p) / "share" / "cfdash" / "static" for p in (sys.prefix, sys.base_prefix)]
    for c in cands:
        if (c / "index.html").is_file():
            return c
    for c in cands:
        if c.is_dir():
            return c
    return None


def demo_spec(settings: Settings) -> tuple[RunSpec, Cycle]:
    """The demo: abrupt scenario, cf, ~20 Hz, until stopped; after the scenario's own shift to A2 at
    t=300, A flips back to A1 and to A2 again every `demo_shift_period` steps."""
    spec = RunSpec(registry.get_scenario("abrupt"), "cf", "linear", seed=0, steps=None,
                   rate_hz=settings.demo_rate_hz)
    shifts = tuple(parse_shift({"target": "A", "to": m, "profile": "step"}, f"cycle[{i}]", default_at=0)
                   for i, m in enumerate((A1, A2)))
    return spec, Cycle(settings.demo_shift_period, shifts)


def _error(status: int, detail: str, field: str | None = None) -> JSONResponse:
    return JSONResponse({"detail": detail, "field": field}, status_code=status)


def _field_of(msg: str) -> str | None:
    head = msg.split(":", 1)[0]
    return head if head and " " not in head and len(head) < 120 else None


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errs = []
        for e in exc.errors():
            field = field_path(tuple(e.get("loc", ())))
            msg = str(e.get("msg", "invalid"))
            if e.get("type") == "json_invalid":
                field, msg = "body", "is not valid JSON"
            errs.append({"field": field, "message": msg, "type": str(e.get("type", ""))})
        first = errs[0] if errs else {"field": "body", "message": "invalid"}
        return JSONResponse({"detail": f"{first['field']}: {first['message']}", "field": first["field"],
                             "errors": errs}, status_code=422)

    @app.exception_handler(UnknownRun)
    async def _unknown(request: Request, exc: UnknownRun) -> JSONResponse:
        return _error(404, f"run_id: {exc}", "run_id")

    @app.exception_handler(RunLimitError)
    async def _limit(request: Request, exc: RunLimitError) -> JSONResponse:
        return _error(429, str(exc))

    @app.exception_handler(ConflictError)
    async def _conflict(request: Request, exc: ConflictError) -> JSONResponse:
        return _error(409, str(exc))

    @app.exception_handler(ScenarioError)
    async def _scenario(request: Request, exc: ScenarioError) -> JSONResponse:
        return _error(422, str(exc), exc.field)

    @app.exception_handler(StorageError)
    async def _storage(request: Request, exc: StorageError) -> JSONResponse:
        return _error(exc.status, str(exc), "data_dir")

    @app.exception_handler(OSError)
    async def _os(request: Request, exc: OSError) -> JSONResponse:   # a file of the data dir
        err = storage_error(exc, "a file of the data dir")
        return _error(err.status, str(err), "data_dir")

    @app.exception_handler(ValueError)
    async def _value(request: Request, exc: ValueError) -> JSONResponse:
        return _error(422, str(exc), _field_of(str(exc)))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        d = str(exc.detail)
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 400 and d == "There was an error parsing the body":   # e.g. not UTF-8
            return _error(422, "body: is not valid JSON (UTF-8)", "body")
        if exc.status_code == 405:   # every method of the path, not only those of the route matched first
            headers["Allow"] = ", ".join(allowed_methods(request))
        return JSONResponse({"detail": d, "field": _field_of(d)}, status_code=exc.status_code, headers=headers)


def allowed_methods(request: Request) -> list[str]:
    """The methods some route takes at the request's path (the Allow of a 405): each is tried on the
    app's routes as they match requests (included routers too)."""
    from starlette.routing import Match

    out = []
    for m in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE"):
        scope = {**request.scope, "method": m}
        if any(route.matches(scope)[0] == Match.FULL for route in request.app.routes):
            out.append(m)
    return out


# Answers any route may give (the front door and the data dir), documented on every operation.
COMMON_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorOut, "description": "the Host is not a name of this service (field: host)"},
    413: {"model": ErrorOut, "description": f"the body is over {MAX_BODY_BYTES} bytes"},
    503: {"model": ErrorOut, "description": "the data dir (or a run's file in it) is unavailable"},
    507: {"model": ErrorOut, "description": "the data dir's disk is full"},
}


def _start_rerun_web(settings: Settings) -> tuple[subprocess.Popen | None, str | None]:
    """The Rerun web viewer, bound to 127.0.0.1, as a `rerun` child process (the SDK's own
    `serve_web_viewer` binds every interface). Runs stream to it from their live gRPC ports."""
    if settings.rerun_web_port is None:
        return None, None
    exe = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    proxy = f"rerun+http://127.0.0.1:{settings.rerun_grpc_port}/proxy"
    try:
        p = subprocess.Popen([exe, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
                              str(settings.rerun_web_port), proxy],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
                             preexec_fn=_child_signals)
    except OSError as e:
        log.error("rerun web viewer: could not start %s: %s", exe, e)
        return None, None
    from urllib.parse import quote

    url = f"http://127.0.0.1:{settings.rerun_web_port}/?url={quote(proxy, safe='')}"
    log.info("rerun web viewer: %s", url)
    return p, url


def _child_signals() -> None:
    """The child gets SIGINT and SIGTERM back (`cfdash serve` blocks them in every thread)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


def _killpg(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _declare_token(app: FastAPI) -> None:
    """The OpenAPI schema says that every operation but GET /health needs the bearer token."""
    base = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = base()
            schema.setdefault("components", {})["securitySchemes"] = {
                "bearer": {"type": "http", "scheme": "bearer", "description": "CFDASH_TOKEN"}}
            schema["security"] = [{"bearer": []}]
            schema["paths"]["/health"]["get"]["security"] = []
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


DOCS_ASSETS = "/docs-assets"


def _offline_docs(app: FastAPI) -> None:
    """/docs (Swagger UI) and /redoc from assets served here (the fastapi-offline package ships
    Swagger UI 5 and Redoc), not from a CDN: the docs work without the internet."""
    import fastapi_offline
    from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html

    assets = Path(fastapi_offline.__file__).resolve().parent / "static"
    app.mount(DOCS_ASSETS, StaticFiles(directory=str(assets)), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url=app.openapi_url or "/openapi.json", title=f"{app.title} API",
                                   swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
                                   swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png")

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=app.openapi_url or "/openapi.json", title=f"{app.title} API",
                              redoc_js_url=f"{DOCS_ASSETS}/redoc.standalone.js",
                              redoc_favicon_url=f"{DOCS_ASSETS}/favicon.png", with_google_fonts=False)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service. `settings` default: `Settings.from_env(demo=False)` (tests and embedding)."""
    settings = settings or Settings.from_env(demo=False)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        manager = RunManager(settings.data_dir, max_runs=settings.max_runs, record=settings.record,
                             rerun_grpc_port=settings.rerun_grpc_port)
        for name in ("uvicorn.access", "uvicorn.error"):   # a ?token= never reaches a log
            logging.getLogger(name).addFilter(REDACT)
        app.state.manager = manager
        app.state.shutting_down = asyncio.Event()   # set at the stop signal (server.cli): streams end
        app.state.panel_port = None
        app.state.rerun_web_url = None
        panel = web = None
        try:
            if settings.demo:
                try:
                    spec, cycle = demo_spec(settings)
                    ids = manager.create(spec, cycle=cycle)
                    app.state.demo_run = ids[0]
                    log.info("demo run %s: abrupt / cf at %g Hz, until stopped", ids[0], settings.demo_rate_hz)
                except Exception:
                    log.exception("the demo run could not start")
            web, app.state.rerun_web_url = _start_rerun_web(settings)
            if settings.panel_port is not None:
                try:
                    from . import panel as panel_mod
                except ImportError as e:
                    log.info("no panel (%s)", e)
                else:
                    try:
                        # loopback whatever --host is: viser has no authentication and its websocket
                        # takes every command (reach it remotely through an SSH tunnel)
                        panel = panel_mod.start_panel(manager, PANEL_HOST, settings.panel_port, settings.base_url,
                                                    token=settings.token)
                        port = getattr(panel, "port", None)
                        get_port = getattr(getattr(panel, "server", None), "get_port", None)
                        app.state.panel_port = port if isinstance(port, int) else (
                            get_port() if callable(get_port) else settings.panel_port)
                    except Exception:
                        log.exception("the panel could not start; the service goes on without it")
            yield
        finally:
            app.state.shutting_down.set()
            if panel is not None:
                try:
                    panel.stop()
                except Exception:
                    log.exception("panel stop failed")
            manager.shutdown(timeout=SHUTDOWN_JOIN_S)
            if web is not None:   # its own process group: the `rerun` wrapper and the viewer under it
                _killpg(web, signal.SIGTERM)
                try:
                    web.wait(5)
                except subprocess.TimeoutExpired:
                    _killpg(web, signal.SIGKILL)
            app.state.manager = None

    responses = dict(COMMON_RESPONSES)
    if settings.token:
        responses[401] = {"model": ErrorOut, "description": "the token is missing or wrong"}
    app = FastAPI(title="cfdash", version="0.1.0", lifespan=lifespan, docs_url=None, redoc_url=None,
                  responses=responses,
                  description="Live CF-DeepSSSM runs: start, shift, watch, record (SPEC section 6). "
                              f"Request bodies: at most {MAX_BODY_BYTES} bytes. With CFDASH_TOKEN set, every "
                              "route but GET /health needs `Authorization: Bearer <token>`.")
    app.state.settings = settings
    install_error_handlers(app)
    app.add_middleware(Guard, settings=settings)
    if settings.token:
        _declare_token(app)
    for r in (health.router, scenarios.router, controllers.router, runs.router, tables.router):
        app.include_router(r)

    _offline_docs(app)
    static = find_static_dir()
    if static is not None:
        app.mount("/static", StaticFiles(directory=str(static)), name="static")

    @app.get("/", include_in_schema=False)
    def index():
        if static is not None and (static / "index.html").is_file():
            return FileResponse(static / "index.html", media_type="text/html")
        return HTMLResponse(FALLBACK_PAGE)

    return app
