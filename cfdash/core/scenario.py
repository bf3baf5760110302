"""Scenarios as data (SPEC section 2): plant, reference, constraints and a shift schedule.

A scenario is parsed once from JSON-like dicts into frozen dataclasses; every refusal is a
`ScenarioError` whose message starts with the dotted path of the offending field
(for example ``shifts[0].tau: must be > 0, got 0``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

A1 = ((0.97, 0.08), (-0.12, 0.96))
A2 = ((0.90, 0.24), (-0.18, 0.91))
B0 = ((0.05,), (0.10,))
C0 = ((1.0, 0.0), (0.0, 1.0))
DC_OBS = ((0.35, 0.10), (-0.10, 0.25))
OMEGA = 0.02 * math.pi
T_SHIFT = 300


class ScenarioError(ValueError):
    """Invalid scenario or shift. `field` is the dotted path of the offending key."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message

    def __reduce__(self) -> tuple[type[ScenarioError], tuple[str, str]]:
        # pickled with its two arguments, so an error raised in a process-pool worker reaches the parent
        # as itself (the default pickles args = (full text,) and cannot rebuild it: BrokenProcessPool)
        return (ScenarioError, (self.field, self.message))


def _mat(value: Any, shape: tuple[int, int], field: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ScenarioError(field, f"must be a {shape[0]}x{shape[1]} matrix of numbers") from None
    if arr.shape != shape:
        raise ScenarioError(field, f"must have shape {list(shape)}, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(field, "must contain only finite numbers (no NaN or inf)")
    return arr


def _num(value: Any, field: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(field, f"must be a number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ScenarioError(field, "must be finite (no NaN or inf)")
    if positive and v <= 0:
        raise ScenarioError(field, f"must be > 0, got {value}")
    if nonneg and v < 0:
        raise ScenarioError(field, f"must be >= 0, got {value}")
    return v


def _int(value: Any, field: str, *, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or float(value) != int(value):
        raise ScenarioError(field, f"must be an integer, got {value!r}")
    if int(value) < minimum:
        raise ScenarioError(field, f"must be >= {minimum}, got {value}")
    return int(value)


def _keys(d: Any, allowed: set[str], field: str) -> dict:
    if not isinstance(d, dict):
        raise ScenarioError(field or "scenario", f"must be an object, got {type(d).__name__}")
    unknown = sorted(set(d) - allowed)
    if unknown:
        where = f"{field}.{unknown[0]}" if field else unknown[0]
        raise ScenarioError(where, f"unknown key {unknown[0]!r}; allowed: {sorted(allowed)}")
    return d


@dataclass(frozen=True)
class Shift:
    """M(t) = M(at) + kappa(t) (M_final - M(at)), kappa = 1 (step) or 1 - exp(-(t-at)/tau) (exp)."""

    at: int
    target: str
    to: np.ndarray | None = None
    add: np.ndarray | None = None
    profile: str = "step"
    tau: float | None = None

    def kappa(self, t: int) -> float:
        if t < self.at:
            return 0.0
        if self.profile == "step":
            return 1.0
        assert self.tau is not None
        return 1.0 - math.exp(-(t - self.at) / self.tau)

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"at": self.at, "target": self.target, "profile": self.profile}
        if self.to is not None:
            d["to"] = self.to.tolist()
        if self.add is not None:
            d["add"] = self.add.tolist()
        if self.tau is not None:
            d["tau"] = self.tau
        return d


SHIFT_KEYS = {"at", "target", "to", "add", "profile", "tau"}
SHAPES = {"A": (2, 2), "B": (2, 1), "C": (2, 2)}


def parse_shift(d: Any, field: str = "shift", default_at: int | None = None) -> Shift:
    """Parse one shift; `default_at` makes `at` optional (live injection: the next step)."""
    _keys(d, SHIFT_KEYS, field)
    p = f"{field}." if field else ""
    if "at" in d and d["at"] is not None:
        at = _int(d["at"], f"{p}at")
    elif default_at is not None:
        at = default_at
    else:
        raise ScenarioError(f"{p}at", "is required")
    target = d.get("target")
    if target not in SHAPES:
        raise ScenarioError(f"{p}target", f"must be one of 'A', 'B', 'C', got {target!r}")
    has_to, has_add = d.get("to") is not None, d.get("add") is not None
    if has_to == has_add:
        raise ScenarioError(f"{p}to", "exactly one of 'to' (final matrix) or 'add' (increment) is required")
    shape = SHAPES[target]
    to = _mat(d["to"], shape, f"{p}to") if has_to else None
    add = _mat(d["add"], shape, f"{p}add") if has_add else None
    profile = d.get("profile", "step")
    if profile not in ("step", "exp"):
        raise ScenarioError(f"{p}profile", f"must be 'step' or 'exp', got {profile!r}")
    tau = None
    if profile == "exp":
        if d.get("tau") is None:
            raise ScenarioError(f"{p}tau", "is required for profile 'exp'")
        tau = _num(d["tau"], f"{p}tau", positive=True)
    elif d.get("tau") is not None:
        tau = _num(d["tau"], f"{p}tau", positive=True)
    return Shift(at=at, target=target, to=to, add=add, profile=profile, tau=tau)


@dataclass(frozen=True)
class Reference:
    """r[t] for x1: sine (amplitude, omega), square (amplitude, period) or constant (value)."""

    kind: str = "sine"
    amplitude: float = 1.0
    omega: float = OMEGA
    period: float = 200.0
    value: float = 0.0

    def __call__(self, t: int | np.ndarray) -> np.ndarray:
        tt = np.asarray(t, dtype=float)
        if self.kind == "sine":
            return self.amplitude * np.sin(self.omega * tt)
        if self.kind == "square":
            return np.where((tt % self.period) < self.period / 2, self.amplitude, -self.amplitude)
        return np.full_like(tt, self.value)

    def to_dict(self) -> dict:
        if self.kind == "sine":
            return {"kind": "sine", "amplitude": self.amplitude, "omega": self.omega}
        if self.kind == "square":
            return {"kind": "square", "amplitude": self.amplitude, "period": self.period}
        return {"kind": "constant", "value": self.value}


def parse_reference(d: Any, field: str = "reference") -> Reference:
    if not isinstance(d, dict):
        raise ScenarioError(field, "must be an object")
    kind = d.get("kind", "sine")
    if kind == "sine":
        _keys(d, {"kind", "amplitude", "omega"}, field)
        return Reference("sine", amplitude=_num(d.get("amplitude", 1.0), f"{field}.amplitude"),
                         omega=_num(d.get("omega", OMEGA), f"{field}.omega"))
    if kind == "square":
        _keys(d, {"kind", "amplitude", "period"}, field)
        return Reference("square", amplitude=_num(d.get("amplitude", 1.0), f"{field}.amplitude"),
                         period=_num(d.get("period", 200), f"{field}.period", positive=True))
    if kind == "constant":
        _keys(d, {"kind", "value"}, field)
        return Reference("constant", value=_num(d.get("value", 0.0), f"{field}.value"))
    raise ScenarioError(f"{field}.kind", f"must be 'sine', 'square' or 'constant', got {kind!r}")


@dataclass(frozen=True)
class Scenario:
    """A closed-loop experiment: base plant (before any shift), reference, constraints, shifts."""

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    steps: int = 900
    rho: float = 0.05
    sigma_w: float = 0.01
    sigma_v: float = 0.02
    x0: np.ndarray = field(default_factory=lambda: np.zeros(2))
    reference: Reference = field(default_factory=Reference)
    x_max: np.ndarray = field(default_factory=lambda: np.array([3.0, 3.0]))
    u_max: float = 2.0
    shifts: tuple[Shift, ...] = ()
    description: str = ""

    @property
    def shift_time(self) -> int:
        """t_s of SPEC section 4: the first shift's time, or steps // 3 without shifts."""
        return min(s.at for s in self.shifts) if self.shifts else self.steps // 3

    def with_steps(self, steps: int) -> Scenario:
        from dataclasses import replace

        return replace(self, steps=steps)

    def plant_key(self) -> tuple:
        """What the nominal-regime model depends on (for training caches)."""
        return (tuple(self.A.ravel()), tuple(self.B.ravel()), tuple(self.C.ravel()),
                self.rho, self.sigma_w, self.sigma_v)

    def to_dict(self) -> dict:
        return {"name": self.name, "steps": self.steps,
                "plant": {"A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(),
                          "rho": self.rho, "sigma_w": self.sigma_w, "sigma_v": self.sigma_v,
                          "x0": self.x0.tolist()},
                "reference": self.reference.to_dict(),
                "constraints": {"x_max": self.x_max.tolist(), "u_max": self.u_max},
                "shifts": [s.to_dict() for s in self.shifts]}


TOP_KEYS = {"name", "steps", "plant", "reference", "constraints", "shifts", "description"}
PLANT_KEYS = {"A", "B", "C", "rho", "sigma_w", "sigma_v", "x0"}


def parse_scenario(d: Any) -> Scenario:
    """Parse and validate a scenario dict (SPEC section 2). Raises ScenarioError naming the field."""
    _keys(d, TOP_KEYS, "")
    name = d.get("name", "custom")
    if not isinstance(name, str) or not name:
        raise ScenarioError("name", "must be a non-empty string")
    steps = _int(d.get("steps", 900), "steps", minimum=1)
    if "plant" not in d:
        raise ScenarioError("plant", "is required (with A, B and C)")
    pl = _keys(d["plant"], PLANT_KEYS, "plant")
    for k in ("A", "B", "C"):
        if k not in pl:
            raise ScenarioError(f"plant.{k}", "is required")
    A = _mat(pl["A"], (2, 2), "plant.A")
    B = _mat(pl["B"], (2, 1), "plant.B")
    C = _mat(pl["C"], (2, 2), "plant.C")
    rho = _num(pl.get("rho", 0.05), "plant.rho")
    sw = _num(pl.get("sigma_w", 0.01), "plant.sigma_w", nonneg=True)
    sv = _num(pl.get("sigma_v", 0.02), "plant.sigma_v", positive=True)
    x0 = np.array([0.0, 0.0])
    if "x0" in pl:
        try:
            x0 = np.array(pl["x0"], dtype=float)
        except (TypeError, ValueError):
            raise ScenarioError("plant.x0", "must be a list of 2 numbers") from None
        if x0.shape != (2,):
            raise ScenarioError("plant.x0", f"must have 2 entries, got shape {list(x0.shape)}")
        if not np.all(np.isfinite(x0)):
            raise ScenarioError("plant.x0", "must be finite (no NaN or inf)")
    ref = parse_reference(d.get("reference", {"kind": "sine"}))
    cons = _keys(d.get("constraints", {}), {"x_max", "u_max"}, "constraints")
    x_max = np.array([3.0, 3.0])
    if "x_max" in cons:
        try:
            x_max = np.array(cons["x_max"], dtype=float)
        except (TypeError, ValueError):
            raise ScenarioError("constraints.x_max", "must be a list of 2 numbers") from None
        if x_max.shape != (2,) or not np.all(np.isfinite(x_max)) or np.any(x_max <= 0):
            raise ScenarioError("constraints.x_max", "must be 2 finite numbers > 0")
    u_max = _num(cons.get("u_max", 2.0), "constraints.u_max", positive=True)
    raw_shifts = d.get("shifts", [])
    if not isinstance(raw_shifts, list):
        raise ScenarioError("shifts", "must be a list")
    shifts = tuple(parse_shift(s, f"shifts[{i}]") for i, s in enumerate(raw_shifts))
    desc = d.get("description", "")
    if not isinstance(desc, str):
        raise ScenarioError("description", "must be a string")
    return Scenario(name=name, A=A, B=B, C=C, steps=steps, rho=rho, sigma_w=sw, sigma_v=sv, x0=x0,
                    reference=ref, x_max=x_max, u_max=u_max, shifts=shifts, description=desc)


# ----------------------------------------------------------------------------- built-in scenarios (registered in registry.py)

def _paper(name: str, shifts: list[dict], description: str, **over: Any) -> Callable[[], Scenario]:
    def make() -> Scenario:
        d: dict[str, Any] = {"name": name, "steps": 900, "description": description,
                             "plant": {"A": A1, "B": B0, "C": C0}, "shifts": shifts}
        d.update(over)
        return parse_scenario(d)

    return make


BUILTIN_SCENARIOS: dict[str, Callable[[], Scenario]] = {
    "abrupt": _paper("abrupt", [{"at": T_SHIFT, "target": "A", "to": A2, "profile": "step"}],
                     "Paper scenario 1: A switches A1 -> A2 at t=300."),
    "obs-drift": _paper("obs-drift",
                        [{"at": T_SHIFT, "target": "C", "add": DC_OBS, "profile": "exp", "tau": 80}],
                        "Paper scenario 2: C drifts to C0 + dC (tau 80) from t=300."),
    "gradual": _paper("gradual", [{"at": T_SHIFT, "target": "A", "to": A2, "profile": "exp", "tau": 120}],
                      "Paper scenario 3: A drifts from A1 to A2 (tau 120) from t=300."),
    "nominal": _paper("nominal", [], "No shift (sanity)."),
    # Safety-active: the reference asks for more than the box allows around its peaks, so x1 rides
    # the bound, and the abrupt A1 -> A2 shift at t=300 makes a mismatched model overshoot it.
    "abrupt-tight": _paper(
        "abrupt-tight",
        [{"at": T_SHIFT, "target": "A", "to": A2, "profile": "step"}],
        "Safety-active: abrupt A1 -> A2 at t=300 with |x1| <= 0.95, below the reference peaks (1): x1 rides the bound.",
        constraints={"x_max": [0.95, 3.0], "u_max": 2.0}),
}
PAPER_SCENARIOS = ("abrupt", "obs-drift", "gradual")


def load_scenario_file(path: str) -> Scenario:
    import json

    try:
        with open(path) as f:
            d = json.load(f)
    except OSError as e:
        raise ScenarioError("scenario-file", f"cannot read {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise ScenarioError("scenario-file", f"{path} is not valid JSON ({e})") from None
    return parse_scenario(d)
