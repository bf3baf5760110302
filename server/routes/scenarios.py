from __future__ import annotations

from fastapi import APIRouter

from cfdash.core import registry

from ..schemas import ScenarioInfo

router = APIRouter(tags=["scenarios"])


@router.get("/scenarios", response_model=list[ScenarioInfo])
def scenarios() -> list[dict]:
    """The registered scenarios, each with its full SPEC section-2 object."""
    out = []
    for name in registry.scenario_names():
        sc = registry.get_scenario(name)
        out.append({"name": name, "description": sc.description, "steps": sc.steps, "spec": sc.to_dict()})
    return out
