from __future__ import annotations

from fastapi import APIRouter

from cfdash.core import registry

from ..schemas import ControllerInfo

router = APIRouter(tags=["controllers"])


@router.get("/controllers", response_model=list[ControllerInfo])
def controllers() -> list[dict]:
    """The registered controllers (`oracle` ignores the model family)."""
    models = registry.model_names()
    return [{"name": n, "description": registry.get_controller(n).description, "models": models}
            for n in registry.controller_names()]
