from __future__ import annotations

from fastapi import APIRouter

from cfdash.core.controllers import CONTROLLERS, MODEL_FAMILIES

from ..schemas import ControllerInfo

router = APIRouter(tags=["controllers"])


@router.get("/controllers", response_model=list[ControllerInfo])
def controllers() -> list[dict]:
    """The registered controllers (`oracle` ignores the model family)."""
    return [{"name": n, "description": c.description, "models": list(MODEL_FAMILIES)} for n, c in CONTROLLERS.items()]
