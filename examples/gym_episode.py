"""A Gymnasium episode over the cfdash plant: random actions, then the cf controller as the policy.

    pip install -e ".[gym]" && python examples/gym_episode.py
"""

import numpy as np

from cfdash.gym import CFDashEnv

env = CFDashEnv("abrupt")

# A random policy: every step is a uniform u in [-u_max, u_max].
obs, info = env.reset(seed=0)
env.action_space.seed(0)
total, steps, truncated = 0.0, 0, False
while not truncated:
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    total += reward
    steps += 1
print(f"random: {steps} steps, return {total:.1f}")

# The registered cf controller as a policy: it sees only the observations y.
obs, info = env.reset(seed=0)
policy = env.policy("cf")
rewards, violations, truncated = [], 0, False
while not truncated:
    obs, reward, terminated, truncated, info = env.step(policy(obs, info))
    rewards.append(reward)
    violations += info["violation"]
print(f"cf: {len(rewards)} steps, return {sum(rewards):.1f}, post-shift cost {-np.mean(rewards[400:]):.4f}, "
      f"violations {violations}, final hypothesis {policy.last.hypothesis!r}")
