from __future__ import annotations

from fastapi import APIRouter

from cfdash.core.scenario import SCENARIOS

from ..schemas import ScenarioInfo

router = APIRouter(tags=["scenarios"])


@router.get("/scenarios", response_model=list[ScenarioInfo])
def scenarios() -> list[dict]:
    """The registered scenarios, each with its full SPEC section-2 object."""
    out = []
    for name, make in SCENARIOS.items():
        sc = make()
        out.append({"name": name, "description": sc.description, "steps": sc.steps, "spec": sc.to_dict()})
    return out
