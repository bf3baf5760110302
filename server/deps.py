"""Dependencies as named `Annotated` aliases: the manager, the settings, an existing run's id.
(The token is checked before any route, by `server.guard.Guard`.)"""

from __future__ import annotations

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


def existing_run(run_id: str, manager: Annotated[RunManager, Depends(get_manager)]) -> str:
    try:
        manager.get(run_id)
    except UnknownRun:
        raise HTTPException(404, f"run_id: unknown run {run_id!r}") from None
    return run_id


ManagerDep = Annotated[RunManager, Depends(get_manager)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
RunIdDep = Annotated[str, Depends(existing_run)]
