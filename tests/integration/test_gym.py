"""`cfdash.gym.CFDashEnv` (SPEC section 9): Gymnasium's own checker, a full episode, and a cf-driven
episode that reproduces `cfdash.simulate` on the same seed."""

from __future__ import annotations

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

import cfdash  # noqa: E402
from cfdash.gym import ENV_ID, CFDashEnv  # noqa: E402


def test_check_env_passes():
    from gymnasium.utils.env_checker import check_env

    check_env(CFDashEnv("abrupt"), skip_render_check=True)
    check_env(gymnasium.make(ENV_ID, scenario="obs-drift").unwrapped, skip_render_check=True)


def test_a_random_episode_is_900_steps_and_truncates_at_the_end():
    env = CFDashEnv("abrupt", seed=3)
    obs, info = env.reset()
    assert env.observation_space.contains(obs) and info["t"] == 0 and env.plant_seed == 3
    assert env.action_space.low[0] == -2.0 and env.action_space.high[0] == 2.0
    env.action_space.seed(0)
    n, truncated = 0, False
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        n += 1
        assert not terminated and reward <= 0 and reward == -info["cost"]
        assert set(info) >= {"t", "x", "r", "violation"} and info["t"] == n
    assert n == 900
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))
    # an out-of-range action is clipped, and flagged as a violation of |u| <= u_max
    env.reset(seed=1)
    _, _, _, _, info = env.step(np.array([5.0]))
    assert info["u"] == 2.0 and info["violation"]


@pytest.mark.slow   # two 900-step closed loops (about 6 s)
def test_a_cf_driven_episode_reproduces_simulate():
    env = CFDashEnv("abrupt")
    obs, info = env.reset(seed=0)
    policy = env.policy("cf")
    xs, rewards, viol = [info["x"]], [], 0
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs, info))
        rewards.append(reward)
        viol += info["violation"]
        if truncated:
            break
        xs.append(info["x"])
    run = cfdash.simulate("abrupt", controller="cf", seed=0)
    assert np.array_equal(np.array(xs), run.arrays()["x"])
    assert -np.mean(rewards[400:]) == pytest.approx(run.metrics["cost_post"], rel=1e-12)
    assert viol == run.metrics["violations"]
    assert policy.last.hypothesis == run.records[-1].hypothesis


def test_same_seed_same_episode_and_options_add_shifts():
    env = CFDashEnv("nominal")
    a = [env.reset(seed=5)[0]] + [env.step(np.array([0.3]))[0] for _ in range(5)]
    b = [env.reset(seed=5)[0]] + [env.step(np.array([0.3]))[0] for _ in range(5)]
    assert np.array_equal(np.array(a), np.array(b))
    env.reset(seed=5, options={"shifts": [{"at": 0, "target": "B", "to": [[0.0], [0.0]]}]})
    x0 = env.plant.x.copy()
    env.step(np.array([2.0]))
    assert np.abs(env.plant.x - 0.97 * x0).max() < 0.1     # B = 0: the input has no effect
    with pytest.raises(ValueError, match="seed"):
        CFDashEnv("abrupt", seed=-1)
    with pytest.raises(ValueError, match="model"):
        CFDashEnv("abrupt", model="bogus")
