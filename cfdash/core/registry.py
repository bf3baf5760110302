"""The one registry: scenarios, controllers and model families by name.

The CLI, the HTTP API, the panel and the sweeps all look names up here. A user adds their own:

    from cfdash.core import registry
    registry.register_controller(ControllerSpec("my-cf", "cf with a longer memory", adapt=..., ...))
    registry.register_model_family("my-family", lambda scenario: MyLatentModel(...))
    registry.register_scenario("my-case", lambda: parse_scenario({...}))

A model family is a factory `scenario -> LatentModel` (pre-trained on the scenario's base plant).
It may also be given as "module:function", imported on first use: that is how the deep family's
factory (`cfdash.training.cache:pretrained_deep`, which may train a model on first use) is named
without the core importing the training package.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from .controllers import BUILTIN_CONTROLLERS, Controller, ControllerSpec
from .loop import ClosedLoop, RunResult, Sink
from .models.base import LatentModel
from .models.linear import pretrained_linear
from .models.true import TrueModel
from .plant import Plant
from .scenario import BUILTIN_SCENARIOS, Scenario, ScenarioError

ModelFactory = Callable[[Scenario], LatentModel]


@dataclass(frozen=True)
class ModelFamily:
    name: str
    description: str
    factory: ModelFactory | str

    def build(self, scenario: Scenario) -> LatentModel:
        f = self.factory
        if isinstance(f, str):
            mod, _, fn = f.partition(":")
            f = getattr(importlib.import_module(mod), fn)
        return f(scenario)


_SCENARIOS: dict[str, Callable[[], Scenario]] = dict(BUILTIN_SCENARIOS)
_CONTROLLERS: dict[str, ControllerSpec] = {s.name: s for s in BUILTIN_CONTROLLERS}
_MODELS: dict[str, ModelFamily] = {
    "linear": ModelFamily("linear", "linear-Gaussian latent SSM, fitted in closed form", pretrained_linear),
    "deep": ModelFamily("deep", "deep SSSM (MLP heads), pre-trained by SVI", "cfdash.training.cache:pretrained_deep"),
}


def _check_name(name: object, what: str) -> str:
    if not isinstance(name, str) or not name or len(name) > 100:
        raise ValueError(f"{what} name must be a non-empty string of at most 100 characters, got {name!r}")
    return name


def register_scenario(name: str, factory: Callable[[], Scenario], replace: bool = False) -> None:
    if _check_name(name, "scenario") in _SCENARIOS and not replace:
        raise ValueError(f"scenario {name!r} is already registered (pass replace=True)")
    _SCENARIOS[name] = factory


def register_controller(spec: ControllerSpec, replace: bool = False) -> None:
    if _check_name(spec.name, "controller") in _CONTROLLERS and not replace:
        raise ValueError(f"controller {spec.name!r} is already registered (pass replace=True)")
    _CONTROLLERS[spec.name] = spec


def unregister_controller(name: str) -> None:
    """Remove a registered controller (a user's own, or an experiment's variant)."""
    if name not in _CONTROLLERS:
        raise ValueError(f"controller {name!r} is not registered")
    del _CONTROLLERS[name]


def register_model_family(name: str, factory: ModelFactory | str, description: str = "",
                          replace: bool = False) -> None:
    if _check_name(name, "model family") in _MODELS and not replace:
        raise ValueError(f"model family {name!r} is already registered (pass replace=True)")
    _MODELS[name] = ModelFamily(name, description, factory)


def scenario_names() -> list[str]:
    return list(_SCENARIOS)


def controller_names() -> list[str]:
    return list(_CONTROLLERS)


def model_names() -> list[str]:
    return list(_MODELS)


def get_scenario(name: str) -> Scenario:
    if name not in _SCENARIOS:
        raise ScenarioError("scenario", f"unknown scenario {name!r}; known: {sorted(_SCENARIOS)}")
    return _SCENARIOS[name]()


def get_controller(name: str) -> ControllerSpec:
    if name not in _CONTROLLERS:
        raise ValueError(f"controller must be one of {list(_CONTROLLERS)}, got {name!r}")
    return _CONTROLLERS[name]


def get_model_family(name: str) -> ModelFamily:
    if name not in _MODELS:
        raise ValueError(f"model must be one of {list(_MODELS)}, got {name!r}")
    return _MODELS[name]


def build_controller(name: str, scenario: Scenario, model: str, plant: Plant,
                     model_factory: ModelFactory | None = None) -> Controller:
    """A registered controller for a scenario. Only an oracle spec is handed the plant (its true model);
    `model_factory` overrides the family's factory (benchmarks of model variants)."""
    spec = get_controller(name)
    family = get_model_family(model)
    if spec.oracle:
        return Controller(spec, TrueModel(plant), scenario)
    m = model_factory(scenario) if model_factory is not None else family.build(scenario)
    return Controller(spec, m, scenario)


def make_loop(scenario: Scenario, controller: str = "cf", model: str = "linear", seed: int = 0,
              sinks: Iterable[Sink] = (), plan_in_record: bool = True,
              model_factory: ModelFactory | None = None) -> ClosedLoop:
    """A closed loop of a registered controller on a scenario (the plant seeded by `seed`)."""
    plant = Plant(scenario, seed)
    ctrl = build_controller(controller, scenario, model, plant, model_factory)
    return ClosedLoop(scenario, ctrl, plant, sinks, plan_in_record=plan_in_record,
                      labels=(controller, model, seed))


def run_closed_loop(scenario: Scenario, controller: str = "cf", model: str = "linear", seed: int = 0,
                    steps: int | None = None, sinks: Iterable[Sink] = (),
                    model_factory: ModelFactory | None = None) -> RunResult:
    """Run `steps` (default: the scenario's) steps and return the SPEC section-4 metrics."""
    if steps is not None and steps != scenario.steps:
        scenario = scenario.with_steps(steps)
    sinks = list(sinks)
    loop = make_loop(scenario, controller, model, seed, sinks, plan_in_record=bool(sinks),
                     model_factory=model_factory)
    return loop.run()
