"""HTTP request and response schemas (pydantic only at the edge; converted once to core types).

pydantic checks the types and ranges (limits from `server.limits`); `RunCreate.to_run_spec()` and
`ShiftCreate.to_shift()` then convert the body, once, into the core's `RunSpec` / `Shift`, with the
checks pydantic cannot make: registered scenario, controller and model names, and the scenario and
shift contents (matrix shapes, NaN, tau > 0), which are the core's `parse_scenario` / `parse_shift`
so that the messages name the field the same way everywhere.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

from cfdash.core import registry
from cfdash.core.records import RunSpec
from cfdash.core.scenario import Scenario, ScenarioError, Shift, parse_scenario, parse_shift

from . import limits

RunState = Literal["running", "paused", "finished", "stopped", "failed"]


def _unencodable(value: Any, loc: tuple = ()) -> tuple | None:
    """The location of the first string (key or value) that is not valid Unicode text (a lone
    UTF-16 surrogate such as "\\ud800", which JSON can carry and no file or response can encode)."""
    if isinstance(value, str):
        if not value.isascii():
            try:
                value.encode("utf-8")
            except UnicodeEncodeError:
                return loc
        return None
    if isinstance(value, Mapping):
        for k, v in value.items():
            bad = _unencodable(k, loc + (k,)) if isinstance(k, str) else None
            if bad is not None:
                return loc + ("<key>",)
            bad = _unencodable(v, loc + (k,))
            if bad is not None:
                return bad
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            bad = _unencodable(v, loc + (i,))
            if bad is not None:
                return bad
    return None


class Body(BaseModel):
    """A request body: unknown keys refused, and every string (in nested objects too) valid text."""

    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _text_only(cls, data: Any) -> Any:
        loc = _unencodable(data)
        if loc is not None:
            raise ValidationError.from_exception_data(cls.__name__, [InitErrorDetails(
                type=PydanticCustomError("string_unicode", "must be valid Unicode text (no lone surrogates)"),
                loc=loc, input="")])
        return data


class RunCreate(Body):
    """POST /runs. `steps` omitted: the scenario's length; null: until stopped. `rate_hz` null: as fast as it can."""

    scenario: str | None = Field(None, description="a registered scenario name (GET /scenarios)",
                                 max_length=limits.MAX_SCENARIO_NAME)
    scenario_spec: dict[str, Any] | None = Field(None, description="a scenario object (SPEC section 2)")
    controller: str = Field("cf", description="a registered controller (GET /controllers)",
                            max_length=limits.MAX_CONTROLLER_NAME)
    model: str = Field("linear", description="model family: linear | deep", max_length=limits.MAX_MODEL_NAME)
    seed: int = Field(0, ge=0, le=limits.MAX_SEED)
    steps: int | None = Field(None, ge=1, le=limits.MAX_STEPS)
    rate_hz: float | None = Field(None, ge=limits.MIN_RATE_HZ, le=limits.MAX_RATE_HZ, allow_inf_nan=False)

    def to_run_spec(self) -> RunSpec:
        """The core's run spec; ValueError / ScenarioError naming the field for what pydantic cannot check."""
        sc = self._scenario()
        controller = controller_name(self.controller)
        model = model_name(self.model)
        # `steps` omitted: the scenario's length; given (null: until stopped): as given
        steps = self.steps if "steps" in self.model_fields_set else sc.steps
        if steps is not None and steps != sc.steps:
            sc = sc.with_steps(steps)
        return RunSpec(scenario=sc, controller=controller, model=model, seed=self.seed, steps=steps,
                       rate_hz=self.rate_hz)

    def _scenario(self) -> Scenario:
        if self.scenario is not None and self.scenario_spec is not None:
            raise ValueError("scenario: give either 'scenario' (a name) or 'scenario_spec' (an object), not both")
        if self.scenario_spec is None:
            return registry.get_scenario(self.scenario if self.scenario is not None else "abrupt")
        for key, most in (("name", limits.MAX_SCENARIO_NAME), ("description", limits.MAX_DESCRIPTION)):
            v = self.scenario_spec.get(key)
            if isinstance(v, str) and len(v) > most:
                raise ScenarioError(f"scenario_spec.{key}", f"at most {most} characters, got {len(v)}")
        shifts = self.scenario_spec.get("shifts")
        if isinstance(shifts, list) and len(shifts) > limits.MAX_SCENARIO_SHIFTS:
            raise ScenarioError("scenario_spec.shifts",
                                f"at most {limits.MAX_SCENARIO_SHIFTS} shifts, got {len(shifts)}")
        try:
            sc = parse_scenario(self.scenario_spec)
        except ScenarioError as e:
            raise ScenarioError(f"scenario_spec.{e.field}" if e.field else "scenario_spec", e.message) from None
        if sc.steps > limits.MAX_STEPS:
            raise ScenarioError("scenario_spec.steps", f"must be <= {limits.MAX_STEPS}, got {sc.steps:.3g}")
        for i, sh in enumerate(sc.shifts):
            if sh.at > limits.MAX_STEP_INDEX:
                raise ScenarioError(f"scenario_spec.shifts[{i}].at", f"must be <= {limits.MAX_STEP_INDEX}")
        return sc


def run_spec(body: RunCreate | Mapping[str, Any]) -> RunSpec:
    """A POST /runs body (the model, or a dict validated by the same model) as the core's run spec.

    For callers inside the process (the panel, scripts); pydantic's refusal becomes a ValueError
    naming the field, like the HTTP answer's `detail`."""
    if not isinstance(body, RunCreate):
        try:
            body = RunCreate.model_validate(body)
        except ValidationError as e:
            err = e.errors()[0]
            raise ValueError(f"{field_path(tuple(err.get('loc', ())))}: {err.get('msg', 'invalid')}") from None
    return body.to_run_spec()


def controller_name(name: str, field: str = "controller") -> str:
    """A registered controller's name, else ValueError naming `field`."""
    return _known(name, registry.controller_names(), field)


def model_name(name: str, field: str = "model") -> str:
    """A registered model family's name, else ValueError naming `field`."""
    return _known(name, registry.model_names(), field)


def _known(name: str, known: Collection[str], field: str) -> str:
    if not isinstance(name, str) or name not in known:
        raise ValueError(f"{field}: must be one of {list(known)}, got {name!r}")
    return name


def field_path(loc: tuple) -> str:
    """A pydantic error location as the dotted path the messages use: ("body", "to", 0, 1) -> "to[0][1]"."""
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    out = ""
    for p in parts:
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out or ".".join(str(p) for p in loc)


class ShiftCreate(Body):
    """POST /runs/{id}/shifts: a shift of SPEC section 2; `at` omitted or null: the next step."""

    at: int | None = Field(None, ge=0, le=limits.MAX_STEP_INDEX)
    target: str = Field(..., description="A, B or C", max_length=limits.MAX_SHIFT_WORD)
    to: list[list[float]] | None = Field(None, description="the final matrix")
    add: list[list[float]] | None = Field(None, description="added to the matrix's value at `at`")
    profile: str = Field("step", description="step | exp", max_length=limits.MAX_SHIFT_WORD)
    tau: float | None = Field(None, description="time constant of profile exp (> 0)")

    def to_shift(self) -> Shift:
        """The core's shift (ScenarioError naming the field: shapes, NaN, tau > 0, ...)."""
        return live_shift(self.model_dump(exclude_unset=True))


def live_shift(body: Any) -> Shift:
    """A shift injected live (SPEC section 2): `at` optional, default the next step."""
    return parse_shift(body, "", default_at=0)


class RunPublic(BaseModel):
    id: str
    state: RunState
    t: int
    metrics: dict[str, Any] | None = None
    metrics_t: int | None = Field(None, description="the step count the metrics describe (t when current)")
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
    storage: Literal["ok", "full", "unavailable"] = "ok"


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
