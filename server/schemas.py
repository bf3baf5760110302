"""HTTP request and response schemas (pydantic only at the edge; converted once to core types).

The deep checks (matrix shapes, NaN, tau > 0, unknown scenario or controller) are the core's
`parse_scenario` / `parse_shift` and the run manager's, so the messages are the same everywhere.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

RunState = Literal["running", "paused", "finished", "stopped", "failed"]


class RunCreate(BaseModel):
    """POST /runs. `steps` omitted: the scenario's length; null: until stopped. `rate_hz` null: as fast as it can."""

    model_config = ConfigDict(extra="forbid")
    scenario: str | None = Field(None, description="a registered scenario name (GET /scenarios)", max_length=200)
    scenario_spec: dict[str, Any] | None = Field(None, description="a scenario object (SPEC section 2)")
    controller: str = Field("cf", description="a registered controller (GET /controllers)", max_length=200)
    model: str = Field("linear", description="model family: linear | deep", max_length=50)
    seed: int = Field(0, ge=0, le=2**32 - 1)
    steps: int | None = Field(None, ge=1, le=100_000_000)
    rate_hz: float | None = Field(None, gt=0, le=10_000, allow_inf_nan=False)


class ShiftCreate(BaseModel):
    """POST /runs/{id}/shifts: a shift of SPEC section 2; `at` omitted or null: the next step."""

    model_config = ConfigDict(extra="forbid")
    at: int | None = Field(None, ge=0, le=2**62)
    target: str = Field(..., description="A, B or C", max_length=10)
    to: list[list[float]] | None = Field(None, description="the final matrix")
    add: list[list[float]] | None = Field(None, description="added to the matrix's value at `at`")
    profile: str = Field("step", description="step | exp", max_length=10)
    tau: float | None = Field(None, description="time constant of profile exp (> 0)")


class RunPublic(BaseModel):
    id: str
    state: RunState
    t: int
    metrics: dict[str, Any] | None = None
    error: str | None = None
    scenario: str
    controller: str
    model: str
    seed: int
    steps: int | None
    rate_hz: float | None
    paired_with: str | None = None
    shifts: list[dict[str, Any]] = []
    created: float
    ended: float | None = None
    rerun_live_url: str | None = None


class ShiftAccepted(BaseModel):
    applies_at: int


class CommandDone(BaseModel):
    id: str
    state: RunState


class Health(BaseModel):
    status: Literal["ok"]
    runs: int
    active: int
    workers_alive: int
    panel_port: int | None
    rerun_web_url: str | None = None
    auth: bool


class ScenarioInfo(BaseModel):
    name: str
    description: str
    steps: int
    spec: dict[str, Any]


class ControllerInfo(BaseModel):
    name: str
    description: str
    models: list[str]


class ErrorOut(BaseModel):
    detail: str
    field: str | None = None
