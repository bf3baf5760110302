"""HTTP request and response schemas (pydantic only at the edge; converted once to core types).

pydantic checks the types and ranges (limits from `server.limits`); `RunCreate.to_run_spec()` and
`ShiftCreate.to_shift()` then convert the body, once, into the core's `RunSpec` / `Shift`, with the
checks pydantic cannot make: registered scenario, controller and model names, and the scenario and
shift contents (matrix shapes, NaN, tau > 0), which are the core's `parse_scenario` / `parse_shift`
so that the messages name the field the same way everywhere.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    StrictFloat,
    Tag,
    ValidationError,
    WithJsonSchema,
    model_validator,
)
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


def _enum(names: Any) -> Any:
    """`json_schema_extra` publishing the registered names (read when the schema is generated)."""
    return lambda schema: schema.update(enum=list(names()))


controller_enum = _enum(registry.controller_names)
Num = StrictFloat                       # a JSON number (an int is one); not a string, not a boolean
def _whole(v: Any) -> Any:
    """A JSON integer: an int, or a number with no fraction (82056.0, as JSON Schema's "integer"
    has it); never a boolean or a string."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PydanticCustomError("int_type", "Input should be a valid integer")
    if isinstance(v, float):
        if not v.is_integer():
            raise PydanticCustomError("int_from_float", "Input should be a valid integer, got a number with a "
                                                        "fractional part")
        return int(v)
    return v


Int = Annotated[int, BeforeValidator(_whole)]


def IntIn(lo: int, hi: int) -> Any:   # noqa: N802 - a type
    """An Int in [lo, hi], said so in the schema also inside a union (`IntIn(1, 9) | None`)."""
    return Annotated[Int, Field(ge=lo, le=hi), WithJsonSchema({"type": "integer", "minimum": lo, "maximum": hi})]
Row2 = Annotated[list[Num], Field(min_length=2, max_length=2)]
Row1 = Annotated[list[Num], Field(min_length=1, max_length=1)]
Mat22 = Annotated[list[Row2], Field(min_length=2, max_length=2, description="a 2x2 matrix")]
Mat21 = Annotated[list[Row1], Field(min_length=2, max_length=2, description="a 2x1 matrix")]
MatAny = Annotated[list[Annotated[list[Num], Field(min_length=1, max_length=2)]],
                   Field(min_length=2, max_length=2, description="2x2 (target A, C) or 2x1 (target B)")]
Vec2 = Annotated[list[Num], Field(min_length=2, max_length=2)]
Positive2 = Annotated[list[Annotated[StrictFloat, Field(gt=0)]], Field(min_length=2, max_length=2)]


def _json_matrix(rows: int, cols: int) -> dict:
    return {"type": "array", "minItems": rows, "maxItems": rows,
            "items": {"type": "array", "minItems": cols, "maxItems": cols, "items": {"type": "number"}}}


# What JSON Schema can say of a shift beyond its properties: exactly one of `to`/`add`, their shape
# by target, `tau` with profile exp (the core checks the same and names the field).
SHIFT_RULES: dict[str, Any] = {
    "oneOf": [{"required": ["to"]}, {"required": ["add"]}],
    "allOf": [
        {"if": {"properties": {"target": {"const": "B"}}, "required": ["target"]},
         "then": {"properties": {"to": _json_matrix(2, 1), "add": _json_matrix(2, 1)}},
         "else": {"properties": {"to": _json_matrix(2, 2), "add": _json_matrix(2, 2)}}},
        {"if": {"properties": {"profile": {"const": "exp"}}, "required": ["profile"]},
         "then": {"required": ["tau"]}},
    ],
}


class ShiftFields(Body):
    target: Literal["A", "B", "C"] = Field(..., description="the matrix that shifts")
    to: MatAny = Field(None, description="the final matrix (exactly one of to, add)")        # type: ignore[assignment, arg-type]
    add: MatAny = Field(None, description="added to the matrix's value at `at`")             # type: ignore[assignment, arg-type]
    profile: Literal["step", "exp"] = Field("step", description="step: at once; exp: 1 - exp(-(t - at)/tau)")
    tau: Annotated[StrictFloat, Field(gt=0)] = Field(None, description="time constant of profile exp")  # type: ignore[assignment]


class ShiftSpec(ShiftFields):
    """A shift of a scenario object (SPEC section 2)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra=SHIFT_RULES)
    at: IntIn(0, limits.MAX_STEP_INDEX) = Field(..., description="the step it applies from")  # type: ignore[valid-type]


class PlantSpec(Body):
    A: Mat22
    B: Mat21
    C: Mat22
    rho: Num = 0.05
    sigma_w: Annotated[StrictFloat, Field(ge=0)] = 0.01
    sigma_v: Annotated[StrictFloat, Field(gt=0)] = 0.02
    x0: Vec2 = Field(default_factory=lambda: [0.0, 0.0])


class SineRef(Body):
    kind: Literal["sine"] = "sine"
    amplitude: Num = 1.0
    omega: Num = 0.0628318530718


class SquareRef(Body):
    kind: Literal["square"]
    amplitude: Num = 1.0
    period: Annotated[StrictFloat, Field(gt=0)] = 200.0


class ConstantRef(Body):
    kind: Literal["constant"]
    value: Num = 0.0


def _ref_kind(v: Any) -> str:
    kind = v.get("kind", "sine") if isinstance(v, dict) else getattr(v, "kind", "sine")
    return kind if kind in ("sine", "square", "constant") else "sine"


Reference = Annotated[Annotated[SineRef, Tag("sine")] | Annotated[SquareRef, Tag("square")]
                      | Annotated[ConstantRef, Tag("constant")], Discriminator(_ref_kind)]
UNION_TAGS = frozenset({"sine", "square", "constant"})   # left out of the field paths in messages


class ConstraintsSpec(Body):
    x_max: Positive2 = Field(default_factory=lambda: [3.0, 3.0])
    u_max: Annotated[StrictFloat, Field(gt=0)] = 2.0


class ScenarioSpec(Body):
    """A scenario object (SPEC section 2); every key but plant.A, plant.B, plant.C has a default."""

    name: str = Field("custom", min_length=1, max_length=limits.MAX_SCENARIO_NAME)
    description: str = Field("", max_length=limits.MAX_DESCRIPTION)
    steps: IntIn(1, limits.MAX_STEPS) = 900   # type: ignore[valid-type]
    plant: PlantSpec
    reference: Reference = None          # type: ignore[assignment]
    constraints: ConstraintsSpec = None  # type: ignore[assignment]
    shifts: list[ShiftSpec] = Field(default_factory=list, max_length=limits.MAX_SCENARIO_SHIFTS)


class RunCreate(Body):
    """POST /runs. `scenario` (a name, default abrupt) or `scenario_spec` (an object), not both.
    `steps` omitted: the scenario's length; null: until stopped. `rate_hz` null: as fast as it can."""

    model_config = ConfigDict(extra="forbid",
                              json_schema_extra={"not": {"required": ["scenario", "scenario_spec"]}})
    scenario: str = Field("abrupt", description="a registered scenario name (GET /scenarios)",
                          max_length=limits.MAX_SCENARIO_NAME, json_schema_extra=_enum(registry.scenario_names))
    scenario_spec: ScenarioSpec = Field(None, description="a scenario object (SPEC section 2)")  # type: ignore[assignment]
    controller: str = Field("cf", description="a registered controller (GET /controllers)",
                            max_length=limits.MAX_CONTROLLER_NAME, json_schema_extra=_enum(registry.controller_names))
    model: str = Field("linear", description="a model family", max_length=limits.MAX_MODEL_NAME,
                       json_schema_extra=_enum(registry.model_names))
    seed: IntIn(0, limits.MAX_SEED) = 0   # type: ignore[valid-type]
    steps: IntIn(1, limits.MAX_STEPS) | None = None   # type: ignore[valid-type]
    rate_hz: Annotated[StrictFloat, Field(ge=limits.MIN_RATE_HZ, le=limits.MAX_RATE_HZ)] | None = None

    @model_validator(mode="before")
    @classmethod
    def _one_scenario(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and "scenario" in data and "scenario_spec" in data:
            raise ValidationError.from_exception_data(cls.__name__, [InitErrorDetails(
                type=PydanticCustomError("scenario_both", "give either 'scenario' (a name) or 'scenario_spec' "
                                                          "(an object), not both"), loc=("scenario",), input="")])
        return data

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
        if self.scenario_spec is None:
            return registry.get_scenario(_known(self.scenario, registry.scenario_names(), "scenario"))
        try:
            return parse_scenario(self.scenario_spec.model_dump(exclude_unset=True))
        except ScenarioError as e:
            raise ScenarioError(f"scenario_spec.{e.field}" if e.field else "scenario_spec", e.message) from None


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
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header") and p not in UNION_TAGS]
    out = ""
    for p in parts:
        out += f"[{p}]" if p.isdigit() else (f".{p}" if out else p)
    return out or ".".join(str(p) for p in loc)


class ShiftCreate(ShiftFields):
    """POST /runs/{id}/shifts: a shift of SPEC section 2; `at` omitted or null: the next step."""

    model_config = ConfigDict(extra="forbid", json_schema_extra=SHIFT_RULES)
    at: IntIn(0, limits.MAX_STEP_INDEX) | None = Field(   # type: ignore[valid-type]
        None, description="omitted or null: the next step")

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
