"""A Gymnasium environment over the cfdash plant: `CFDashEnv(scenario, model="linear", seed=None)`.

Needs the `gym` extra (`pip install 'cfdash[gym]'`, i.e. gymnasium). The plant and its shifts are
exactly those of `cfdash.simulate` (the same scenario, the same noise for the same seed):

    observation  y[t] = C(t) x[t] + v[t]       Box(-inf, inf, (2,), float64)
    action       u[t]                          Box(-u_max, u_max, (1,), float64); outside it is clipped
    reward       -[(x1 - r)^2 Q1 + x2^2 Q2 + R u^2] at (x[t], r[t], u[t]) on the TRUE state,
                 Q = (8, 3), R = 0.05: the MPC's stage cost, so -mean(reward) over the post window
                 [t_s + 100, steps) is the `cost_post` metric
    terminated   never
    truncated    True on the step that reaches the scenario's length (`steps` steps per episode)
    info         {"t": step of the new observation, "x": its true state, "r": its reference,
                  "violation": whether the step just taken broke |x_i| <= x_max_i or |u| <= u_max
                  (the requested u, before clipping), "u": the applied u, "cost": the stage cost}

`reset(seed=s)` seeds the plant with `s` (then `simulate(..., seed=s)` meets the same noise); without
a seed the first reset uses the constructor's `seed` and later ones draw from the env's generator.
`env.policy("cf")` is a registered controller as a policy `(obs, info) -> action` built on the env's
scenario and model family: a cf-driven episode reproduces `cfdash.simulate(scenario, "cf", seed=s)`
exactly (float64 spaces, so no rounding comes between the two).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from .api import ScenarioLike, resolve_scenario
from .core.bmpc import MPCConfig
from .core.plant import Plant
from .core.registry import build_controller, get_model_family
from .core.scenario import Scenario, parse_shift


class CFDashEnv(gymnasium.Env):
    """The plant of a cfdash scenario as a Gymnasium environment (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, scenario: ScenarioLike = "abrupt", model: str = "linear", seed: int | None = None):
        self.scenario: Scenario = resolve_scenario(scenario)
        get_model_family(model)      # refuse an unknown family now, not at the first policy
        self.model = model
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise ValueError(f"seed: must be an integer >= 0 or None, got {seed!r}")
        self._first_seed = seed
        sc = self.scenario
        self.u_max = float(sc.u_max)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.action_space = spaces.Box(-self.u_max, self.u_max, shape=(1,), dtype=np.float64)
        self.Q = np.asarray(MPCConfig.Q, dtype=float)
        self.R = float(MPCConfig.R)
        self.plant: Plant | None = None
        self.t = 0
        self.plant_seed: int | None = None

    # ------------------------------------------------------------------ Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode. `options={"shifts": [shift dicts]}` adds shifts (scenario-file format)."""
        super().reset(seed=seed)
        if seed is not None:
            ps = int(seed)
        elif self._first_seed is not None:
            ps = self._first_seed
        else:
            ps = int(self.np_random.integers(0, 2**31 - 1))
        self._first_seed = None
        self.plant_seed = ps
        self.plant = Plant(self.scenario, ps)
        for i, d in enumerate((options or {}).get("shifts", ())):
            self.plant.add_shift(parse_shift(d, f"options.shifts[{i}]"))
        self.t = 0
        y = self.plant.observe()
        return y.astype(np.float64), self._info(violation=False, u=0.0, cost=0.0)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.plant is None:
            raise RuntimeError("call reset() before step()")
        if self.t >= self.scenario.steps:
            raise RuntimeError("the episode is over (truncated); call reset()")
        sc, x = self.scenario, self.plant.x
        u_req = float(np.asarray(action, dtype=float).reshape(-1)[0])
        u = float(np.clip(u_req, -self.u_max, self.u_max)) if np.isfinite(u_req) else 0.0
        r = float(sc.reference(self.t))
        cost = float(self.Q[0] * (x[0] - r) ** 2 + self.Q[1] * x[1] ** 2 + self.R * u * u)
        viol = bool(not np.all(np.abs(x) <= sc.x_max) or not abs(u_req) <= self.u_max + 1e-9)
        self.plant.step(u)
        self.t += 1
        y = self.plant.observe()
        truncated = self.t >= sc.steps
        return y.astype(np.float64), -cost, False, truncated, self._info(violation=viol, u=u, cost=cost)

    def _info(self, violation: bool, u: float, cost: float) -> dict[str, Any]:
        assert self.plant is not None
        return {"t": self.t, "x": self.plant.x.copy(), "r": float(self.scenario.reference(self.t)),
                "violation": violation, "u": u, "cost": cost}

    # ------------------------------------------------------------------ a registered controller as a policy
    def policy(self, controller: str = "cf") -> CFDashPolicy:
        """A registered controller driving this env: `action = policy(obs, info)` each step. Build it
        after `reset()` (the oracle reads the episode's plant); it keeps its own belief, so use one
        per episode."""
        if self.plant is None:
            raise RuntimeError("call reset() before policy()")
        return CFDashPolicy(build_controller(controller, self.scenario, self.model, self.plant), self.scenario)


class CFDashPolicy:
    """A cfdash controller as a policy: `(obs, info) -> action` (shape (1,), float64)."""

    def __init__(self, controller: Any, scenario: Scenario):
        self.ctrl = controller
        self.scenario = scenario
        self.last: Any = None     # the controller's last step output (belief, surprise, hypothesis, ...)

    def __call__(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        t = int(info["t"])
        N = self.ctrl.N
        ref = np.zeros((N, 2))
        ref[:, 0] = self.scenario.reference(np.arange(t + 1, t + N + 1))
        out = self.ctrl.step(t, np.asarray(obs, dtype=float), ref)
        self.last = out
        return np.array([out.u], dtype=np.float64)


ENV_ID = "cfdash/CFDash-v0"
if ENV_ID not in gymnasium.registry:   # gymnasium.make("cfdash.gym:cfdash/CFDash-v0", scenario="abrupt")
    gymnasium.register(id=ENV_ID, entry_point="cfdash.gym:CFDashEnv")
