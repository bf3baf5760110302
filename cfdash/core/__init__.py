"""cfdash.core: plant, scenarios, latent models, surprise and adaptation, BMPC, controllers, metrics.

Nothing here imports the server, rerun, viser, torch or matplotlib. Names (scenarios, controllers,
model families) are looked up in `registry`.
"""

from .controllers import Controller, ControllerSpec
from .loop import ClosedLoop, RunResult
from .metrics import METRIC_KEYS
from .records import RunSpec, StepRecord
from .registry import (
    build_controller,
    controller_names,
    get_controller,
    get_model_family,
    get_scenario,
    make_loop,
    model_names,
    register_controller,
    register_model_family,
    register_scenario,
    run_closed_loop,
    scenario_names,
    unregister_controller,
)
from .scenario import PAPER_SCENARIOS, Scenario, ScenarioError, Shift, load_scenario_file, parse_scenario, parse_shift

__all__ = ["METRIC_KEYS", "PAPER_SCENARIOS", "ClosedLoop", "Controller", "ControllerSpec", "RunResult", "RunSpec",
           "Scenario", "ScenarioError", "Shift", "StepRecord", "build_controller", "controller_names",
           "get_controller", "get_model_family", "get_scenario", "load_scenario_file", "make_loop", "model_names",
           "parse_scenario", "parse_shift", "register_controller", "register_model_family", "register_scenario",
           "run_closed_loop", "scenario_names", "unregister_controller"]
