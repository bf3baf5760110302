"""The oracle's model: the plant's true, current matrices and noise, tanh linearised (EKF).

Only the `oracle` controller uses this; it reads A(t), B(t), C(t) from the plant each step and holds
them over the horizon (it knows the present, not the future schedule).
"""

from __future__ import annotations

import numpy as np

from ..plant import Plant
from .base import LatentModel


class TrueModel(LatentModel):
    family = "true"
    adaptive = False
    constant_decoder = True

    def __init__(self, plant: Plant):
        self.plant = plant
        sc = plant.scenario
        self.rho = sc.rho
        self.Q = sc.sigma_w ** 2 * np.eye(2) + 1e-12 * np.eye(2)
        self.R = sc.sigma_v ** 2 * np.eye(2)
        self._eye = np.eye(2)
        self._zero = np.zeros(2)
        self._Rx = np.zeros((2, 2))

    def transition(self, z, u, t):
        A, B, _ = self.plant.matrices(min(t, self.plant.t))
        th = np.tanh(z[0])
        s2 = 1.0 - th * th
        Al = A.copy()
        Al[0, 0] += self.rho * s2
        c = np.array([self.rho * (th - s2 * z[0]), 0.0])
        return Al, B, c

    def process_cov(self, z, u):
        return self.Q

    def observation(self, z, t):
        _, _, C = self.plant.matrices(min(t, self.plant.t))
        return C, self._zero

    def obs_cov(self):
        return self.R

    def decoder(self, z):
        return self._eye, self._zero, self._Rx

    def initial_belief(self):
        from .base import Belief

        return Belief(self.plant.scenario.x0.astype(float).copy(), 1e-4 * np.eye(2))
