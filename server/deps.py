"""Dependencies as named `Annotated` aliases: the manager, the settings, the bearer-token check."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request

from .errors import UnknownRun
from .manager import RunManager
from .settings import Settings


def get_manager(request: Request) -> RunManager:
    m = getattr(request.app.state, "manager", None)
    if m is None:
        raise HTTPException(503, "the run manager is not running")
    return m


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def require_token(request: Request) -> None:
    """With a token configured, a mutating request needs `Authorization: Bearer <token>`."""
    token = request.app.state.settings.token
    if not token:
        return
    got = request.headers.get("authorization", "")
    scheme, _, value = got.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), token.encode()):
        raise HTTPException(401, "authorization: a mutating request needs 'Authorization: Bearer <token>'",
                            headers={"WWW-Authenticate": "Bearer"})


def existing_run(run_id: str, manager: Annotated[RunManager, Depends(get_manager)]) -> str:
    try:
        manager.get(run_id)
    except UnknownRun:
        raise HTTPException(404, f"run_id: unknown run {run_id!r}") from None
    return run_id


ManagerDep = Annotated[RunManager, Depends(get_manager)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
AuthDep = Annotated[None, Depends(require_token)]
RunIdDep = Annotated[str, Depends(existing_run)]
