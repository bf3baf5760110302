from __future__ import annotations

from fastapi import APIRouter, Request

from ..deps import ManagerDep, SettingsDep
from ..schemas import Health

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health)
def health(request: Request, manager: ManagerDep, settings: SettingsDep) -> dict:
    """Liveness: how many runs, how many worker threads alive, where the panel listens, whether the
    data dir takes new runs (`storage`: ok, full or unavailable)."""
    counts = manager.counts()
    return {"status": "ok", "runs": len(manager), "active": counts.get("running", 0) + counts.get("paused", 0),
            "workers_alive": manager.workers_alive(),
            "panel_port": getattr(request.app.state, "panel_port", None),
            "rerun_web_url": getattr(request.app.state, "rerun_web_url", None),
            "auth": bool(settings.token), "storage": manager.storage_status()}
