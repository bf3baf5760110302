"""cfdash.core: plant, scenarios, latent models, surprise and adaptation, BMPC, controllers, metrics.

Nothing here imports the server, rerun or viser.
"""

from .controllers import CONTROLLERS, controller_names, make_controller
from .loop import ClosedLoop, RunResult, run_closed_loop
from .metrics import METRIC_KEYS
from .scenario import (
                       PAPER_SCENARIOS,
                       SCENARIOS,
                       Scenario,
                       ScenarioError,
                       Shift,
                       get_scenario,
                       load_scenario_file,
                       parse_scenario,
                       parse_shift,
)

__all__ = ["CONTROLLERS", "METRIC_KEYS", "PAPER_SCENARIOS", "SCENARIOS", "ClosedLoop", "RunResult", "Scenario",
           "ScenarioError", "Shift", "controller_names", "get_scenario", "load_scenario_file", "make_controller",
           "parse_scenario", "parse_shift", "run_closed_loop"]
