"""The service's front door, an ASGI middleware that runs before any route, body or parameter:

1. the Host header (DNS rebinding): bound to loopback, a request must name this service
   (127.0.0.1, localhost, ::1, the host of `public_url`, or `CFDASH_ALLOWED_HOSTS`): 400 otherwise;
2. the bearer token (`Settings.token`): with one set, every route but `/health` needs it, checked
   before anything else is read (so an unknown run or bad JSON is a 401, never a 404 or 422). It
   comes as `Authorization: Bearer <token>`, as the `cfdash_token` cookie (HttpOnly, SameSite
   Strict) that opening `/?token=<token>` sets, or as `?token=` on a GET (the panel's links). A
   browser without it gets a small page that asks for it;
3. the size of a request body: `limits.MAX_BODY_BYTES`, refused with 413 from its declared
   `Content-Length` or, for a chunked body, as soon as it grows past the limit; the accepted body
   is handed on to the app (at most that many bytes are ever held).
"""

from __future__ import annotations

import hmac
import html
import json
import logging
import re
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qsl, urlencode

from . import limits
from .settings import Settings

BODY_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
OPEN_PATHS = frozenset({"/health"})          # answered without the token (liveness probes)
BROWSER_PATHS = frozenset({"/", "/docs", "/redoc"})
COOKIE = "cfdash_token"

LOGIN_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>cfdash: token needed</title></head>
<body style="font: 15px system-ui, sans-serif; margin: 3em"><h1>cfdash</h1>
<p>This service was started with <code>CFDASH_TOKEN</code>. Enter the token to open {what}.</p>
<form method="get" action="{path}"><input name="token" type="password" autofocus size="40">
<button type="submit">Open</button></form></body></html>"""


async def _reply(send: Any, status: int, detail: str, field: str | None,
                 headers: tuple[tuple[bytes, bytes], ...] = ()) -> None:
    body = json.dumps({"detail": detail, "field": field}).encode()
    await _send(send, status, body, b"application/json", headers)


async def _send(send: Any, status: int, body: bytes, ctype: bytes, headers: tuple[tuple[bytes, bytes], ...] = ()) -> None:
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", ctype), (b"content-length", str(len(body)).encode()), *headers]})
    await send({"type": "http.response.body", "body": body})


def bearer(headers: dict[bytes, bytes]) -> str:
    scheme, _, value = headers.get(b"authorization", b"").decode("latin-1").partition(" ")
    return value.strip() if scheme.lower() == "bearer" else ""


def _cookie(headers: dict[bytes, bytes]) -> str:
    raw = headers.get(b"cookie", b"").decode("latin-1")
    if not raw:
        return ""
    try:
        c = SimpleCookie()
        c.load(raw)
    except Exception:   # a malformed Cookie header carries no token
        return ""
    m = c.get(COOKIE)
    return m.value if m is not None else ""


def host_name(value: str) -> str:
    """The name in a Host header, lower case, without its port ("[::1]:8000" -> "::1")."""
    v = value.strip().lower()
    if v.startswith("["):
        return v[1:v.index("]")] if "]" in v else v
    return v.rsplit(":", 1)[0] if v.count(":") == 1 else v


class Guard:
    def __init__(self, app: Any, settings: Settings):
        self.app = app
        self.settings = settings
        self.token = (settings.token or "").encode()
        self.hosts = settings.allowed_host_names()     # None: any

    def _authorized(self, scope: dict, headers: dict[bytes, bytes]) -> tuple[bool, str | None]:
        """(authorized, the token if it came in the query string)."""
        got = [bearer(headers), _cookie(headers)]
        query = None
        if scope["method"] in ("GET", "HEAD") and b"token=" in scope.get("query_string", b""):
            query = dict(parse_qsl(scope["query_string"].decode("latin-1"))).get("token")
            got.append(query or "")
        ok = any(g and hmac.compare_digest(g.encode(), self.token) for g in got)
        return ok, query if ok else None

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or ())
        if self.hosts is not None and b"host" in headers:
            name = host_name(headers[b"host"].decode("latin-1"))
            if name not in self.hosts:
                await _reply(send, 400, f"host: {name!r} is not a name of this service (DNS rebinding?); "
                                        "set CFDASH_ALLOWED_HOSTS to add one", "host")
                return
        path = scope.get("path", "")
        if self.token and path not in OPEN_PATHS:
            ok, query_token = self._authorized(scope, headers)
            if not ok:
                if path in BROWSER_PATHS and b"text/html" in headers.get(b"accept", b""):
                    page = LOGIN_PAGE.format(what="the page" if path == "/" else html.escape(path),
                                             path=html.escape(path)).encode()
                    await _send(send, 401, page, b"text/html; charset=utf-8", ((b"www-authenticate", b"Bearer"),))
                    return
                await _reply(send, 401, "authorization: this service needs its token: 'Authorization: Bearer "
                                        "<token>' (or open /?token=<token> in a browser)", "authorization",
                             ((b"www-authenticate", b"Bearer"),))
                return
            if query_token is not None and path in BROWSER_PATHS:   # from the link: to a cookie, out of the URL
                rest = urlencode([(k, v) for k, v in parse_qsl(scope["query_string"].decode("latin-1"))
                                  if k != "token"])
                cookie = f"{COOKIE}={query_token}; HttpOnly; SameSite=Strict; Path=/"
                await _send(send, 303, b"", b"text/plain", ((b"location", (path + ("?" + rest if rest else "")).encode()),
                                                             (b"set-cookie", cookie.encode())))
                return
        if scope["method"] in BODY_METHODS:
            limit = limits.MAX_BODY_BYTES
            too_big = f"body: larger than the limit of {limit} bytes (server.limits.MAX_BODY_BYTES)"
            declared = headers.get(b"content-length")
            if declared is not None and declared.isdigit() and int(declared) > limit:
                await _reply(send, 413, too_big, "body", ((b"connection", b"close"),))
                return
            chunks: list[bytes] = []
            size = 0
            while True:
                msg = await receive()
                if msg["type"] != "http.request":   # the client went away
                    return
                chunk = msg.get("body", b"")
                size += len(chunk)
                if size > limit:
                    await _reply(send, 413, too_big, "body", ((b"connection", b"close"),))
                    return
                chunks.append(chunk)
                if not msg.get("more_body", False):
                    break
            body = b"".join(chunks)
            sent = False

            async def replay() -> dict:
                nonlocal sent
                if not sent:
                    sent = True
                    return {"type": "http.request", "body": body, "more_body": False}
                return await receive()

            await self.app(scope, replay, send)
            return
        await self.app(scope, receive, send)


_TOKEN_IN_URL = re.compile(r"([?&]token=)[^&\s\"]*")


class RedactToken(logging.Filter):
    """Access-log lines never show a `?token=` (the panel's links carry it)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple) and any(isinstance(a, str) and "token=" in a for a in record.args):
            record.args = tuple(_TOKEN_IN_URL.sub(r"\1***", a) if isinstance(a, str) else a for a in record.args)
        return True
