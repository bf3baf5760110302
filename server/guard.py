"""The service's front door, an ASGI middleware that runs before any route, body or parameter:

1. the bearer token (`server.settings.Settings.token`), checked before anything else is read,
   so an unauthenticated request is a 401 whatever it carries;
2. the size of a request body: `limits.MAX_BODY_BYTES`, refused with 413 from its declared
   `Content-Length` or, for a chunked body, as soon as it grows past the limit; the accepted body
   is handed on to the app (at most that many bytes are ever held).
"""

from __future__ import annotations

import hmac
import json
from typing import Any

from . import limits
from .settings import Settings

BODY_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


async def _reply(send: Any, status: int, detail: str, field: str | None,
                 headers: tuple[tuple[bytes, bytes], ...] = ()) -> None:
    body = json.dumps({"detail": detail, "field": field}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            *headers]})
    await send({"type": "http.response.body", "body": body})


def bearer(headers: dict[bytes, bytes]) -> str:
    scheme, _, value = headers.get(b"authorization", b"").decode("latin-1").partition(" ")
    return value.strip() if scheme.lower() == "bearer" else ""


class Guard:
    def __init__(self, app: Any, settings: Settings):
        self.app = app
        self.settings = settings

    def _needs_token(self, scope: dict) -> bool:
        return bool(self.settings.token) and scope["method"] in BODY_METHODS

    def _authorized(self, headers: dict[bytes, bytes]) -> bool:
        token = self.settings.token or ""
        return hmac.compare_digest(bearer(headers).encode(), token.encode())

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or ())
        if self._needs_token(scope) and not self._authorized(headers):
            await _reply(send, 401, "authorization: this request needs 'Authorization: Bearer <token>'",
                         "authorization", ((b"www-authenticate", b"Bearer"),))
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
