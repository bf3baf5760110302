"""Typed step records and run specs: what a closed-loop step produced, and what a run is.

`StepRecord` is the SPEC section-7 record as a frozen, typed struct (msgspec): every consumer (the
sinks, the server, the panel, reproduce, the exports) reads fields, never string keys. Its JSON form
is the contract of the HTTP API, the SSE stream and the telemetry files:

    {"t", "x": [2], "y": [2], "r", "u", "z_mean": [nz], "z_cov": [nz][nz], "x_hat": [2],
     "surprise", "surprise_norm", "surprise_smoothed", "alpha", "eta", "cfi", "drift", "delta_norm",
     "hypothesis", "hypothesis_scores": {name: posterior probability},
     "beta": [2], "bounds": {"x_max": [2], "u_max", "x_tight": [2]},
     "violation", "qp_status", "qp_iters", "fallback",
     "timing": {"filter_us", "adapt_us", "qp_build_us", "qp_solve_us", "total_us"},
     "plan": {"x": [N][2], "u": [N], "beta": [N][2]}      (absent when not recorded)
     "shifts": [{...}]                                    (only on the step a shift applied, server runs)}

Non-finite floats encode as null (a diverged state stays readable JSON).
`RunSpec` is a run as the core understands it: scenario, controller, model family, seed, length, pace.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgspec

from .scenario import Scenario


class _Fields:
    """Read access by field name too (`rec["timing"]["total_us"]`), for programs that read records as
    the mappings of their JSON form; the project itself reads attributes."""

    __slots__ = ()
    __struct_fields__: tuple[str, ...]

    def __getitem__(self, key: str) -> Any:
        if key not in self.__struct_fields__:
            raise KeyError(key)
        return getattr(self, key)

    def __contains__(self, key: object) -> bool:
        return key in self.__struct_fields__ and getattr(self, str(key)) is not None

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key) if key in self.__struct_fields__ else default

    def keys(self) -> list[str]:
        return [k for k in self.__struct_fields__ if getattr(self, k) is not None]


class Bounds(_Fields, msgspec.Struct, frozen=True):
    x_max: list[float]
    u_max: float
    x_tight: list[float]


class Timing(_Fields, msgspec.Struct, frozen=True):
    """Controller time per step in microseconds (plant excluded)."""

    filter_us: float
    adapt_us: float
    qp_build_us: float
    qp_solve_us: float
    total_us: float


TIMING_FIELDS: tuple[str, ...] = Timing.__struct_fields__


class Plan(_Fields, msgspec.Struct, frozen=True):
    """The predicted plan over the horizon: physical states x_1..x_N, inputs u_0..u_{N-1}, tightening."""

    x: list[list[float]]
    u: list[float]
    beta: list[list[float]]


class StepRecord(_Fields, msgspec.Struct, frozen=True, omit_defaults=True):
    t: int
    x: list[float]
    y: list[float]
    r: float
    u: float
    z_mean: list[float]
    z_cov: list[list[float]]
    x_hat: list[float]
    surprise: float
    surprise_norm: float
    surprise_smoothed: float
    alpha: float
    eta: float
    cfi: float
    drift: float
    delta_norm: float
    hypothesis: str | None
    hypothesis_scores: dict[str, float] | None
    beta: list[float]
    bounds: Bounds
    violation: bool
    qp_status: str
    qp_iters: int
    fallback: bool
    timing: Timing
    plan: Plan | None = None
    shifts: list[dict[str, Any]] | None = None

    def to_dict(self) -> dict[str, Any]:
        """The JSON form as Python objects (non-finite floats become None)."""
        return _DEC_ANY.decode(_ENC.encode(self))

    def to_json(self) -> bytes:
        return _ENC.encode(self)

    def with_shifts(self, shifts: list[dict[str, Any]]) -> StepRecord:
        return msgspec.structs.replace(self, shifts=shifts)

    @staticmethod
    def from_json(data: bytes | str) -> StepRecord:
        return _DEC.decode(data)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> StepRecord:
        """From the JSON form (e.g. a line of a telemetry file, already parsed)."""
        return msgspec.convert(d, StepRecord)


def _enc_hook(obj: Any) -> Any:
    # numpy scalars that slipped in: encode as Python numbers
    if hasattr(obj, "item"):
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_ENC = msgspec.json.Encoder(enc_hook=_enc_hook)
_DEC = msgspec.json.Decoder(StepRecord)
_DEC_ANY = msgspec.json.Decoder()


def encode_record(rec: StepRecord) -> bytes:
    """The record's JSON line (no newline)."""
    return _ENC.encode(rec)


def decode_records(lines: bytes | str) -> list[StepRecord]:
    """Records from JSON lines (one per line, blank lines skipped). Nulls in float fields read as NaN."""
    if isinstance(lines, str):
        lines = lines.encode()
    return [_decode_lenient(ln) for ln in lines.splitlines() if ln.strip()]


def _nan_if_none(v: Any) -> Any:
    if v is None:
        return math.nan
    if isinstance(v, list):
        return [_nan_if_none(a) for a in v]
    return v


_FLOAT_FIELDS = {"r", "u", "surprise", "surprise_norm", "surprise_smoothed", "alpha", "eta", "cfi", "drift",
                 "delta_norm", "x", "y", "z_mean", "z_cov", "x_hat", "beta"}


def _decode_lenient(line: bytes) -> StepRecord:
    try:
        return _DEC.decode(line)
    except msgspec.ValidationError:
        # a diverged run wrote nulls where floats stood: read them back as NaN
        d = _DEC_ANY.decode(line)
        for k in _FLOAT_FIELDS & set(d):
            d[k] = _nan_if_none(d[k])
        return msgspec.convert(d, StepRecord, strict=False)


@dataclass(frozen=True)
class RunSpec:
    """One run: which scenario, controller and model family, the seed, the length and the pace.

    steps None: until stopped (service runs); rate_hz None: as fast as it can.
    """

    scenario: Scenario
    controller: str = "cf"
    model: str = "linear"
    seed: int = 0
    steps: int | None = None
    rate_hz: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed!r}")
        if self.steps is not None and (isinstance(self.steps, bool) or not isinstance(self.steps, int)
                                       or self.steps < 1):
            raise ValueError(f"steps: must be an integer >= 1 or None, got {self.steps!r}")
        if self.rate_hz is not None and not (isinstance(self.rate_hz, (int, float)) and math.isfinite(self.rate_hz)
                                             and self.rate_hz > 0):
            raise ValueError(f"rate_hz: must be a finite number > 0 or None, got {self.rate_hz!r}")

    def public(self) -> dict[str, Any]:
        """The spec as the HTTP API shows it."""
        return {"scenario": self.scenario.name, "controller": self.controller, "model": self.model,
                "seed": self.seed, "steps": self.steps, "rate_hz": self.rate_hz}
