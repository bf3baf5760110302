"""The benchmark plant of SPEC section 1 with its shift schedule.

    x[t+1] = A(t) x[t] + B(t) u[t] + [rho tanh(x1[t]), 0]^T + w[t],  w ~ N(0, sigma_w^2 I)
    y[t]   = C(t) x[t] + v[t],                                     v ~ N(0, sigma_v^2 I)

Shifts compose in order: each one moves its matrix from the value it had at `at` towards its
final value with kappa(t). Live shifts are appended with `add_shift` and apply from their `at`.
Noise comes from one generator per plant, seeded, drawn in a fixed order, so the same seed gives
the same noise sequence for every controller.
"""

from __future__ import annotations

import math

import numpy as np

from .scenario import Scenario, Shift


class ShiftSchedule:
    """Piecewise matrix schedule M(t) for targets A, B, C."""

    SETTLED = 50.0  # an exp shift counts as complete after 50 tau (kappa = 1 - e^-50)

    def __init__(self, base: dict[str, np.ndarray], shifts: tuple[Shift, ...] = ()):
        self.base = {k: v.copy() for k, v in base.items()}
        self.shifts: list[Shift] = []
        self._start: list[np.ndarray] = []  # M(at) for each shift, fixed when it is added
        self._final: list[np.ndarray] = []
        # per target: (number of leading shifts folded in, their sum, the time from which it holds),
        # so a run with a shift every few hundred steps, forever, stays O(1) per step
        self._fold: dict[str, tuple[int, np.ndarray, float]] = {}
        # per target: the last value with the times over which it holds (no shift of that target
        # starts in between and every started one is a step), so a settled plant costs a copy a step
        self._held: dict[str, tuple[int, float, int, object, np.ndarray]] = {}
        for s in shifts:
            self.add(s)

    def _settle_time(self, s: Shift) -> float:
        return float(s.at) if s.profile == "step" else s.at + self.SETTLED * float(s.tau or 0.0)

    def _value(self, target: str, t: int, upto: int) -> np.ndarray:
        k0, m, t_ok = self._fold.get(target, (0, self.base[target], -np.inf))
        if t < t_ok or k0 > upto:
            k0, m = 0, self.base[target]
        m = m.copy()
        for i in range(k0, upto):
            s = self.shifts[i]
            if s.target == target and t >= s.at:
                m = m + s.kappa(t) * (self._final[i] - self._start[i])
        return m

    def _refold(self, target: str, t: int) -> None:
        """Fold the leading shifts that are complete at t into one matrix (used for times >= t)."""
        k0, m, t_ok = self._fold.get(target, (0, self.base[target], -np.inf))
        k = k0
        while k < len(self.shifts):
            s = self.shifts[k]
            if s.target == target:
                ts = self._settle_time(s)
                if ts > t:
                    break
                m = m + (self._final[k] - self._start[k])
                t_ok = max(t_ok, ts)
            k += 1
        if k > k0:
            self._fold[target] = (k, m, t_ok)

    def add(self, s: Shift) -> None:
        # M(at) includes every earlier shift evaluated at `at`.
        start = self._value(s.target, s.at, len(self.shifts))
        final = s.to.copy() if s.to is not None else start + s.add  # type: ignore[operator]
        self.shifts.append(s)
        self._start.append(start)
        self._final.append(final)

    def at(self, target: str, t: int) -> np.ndarray:
        return self._at(target, t, True)

    def at_view(self, target: str, t: int) -> np.ndarray:
        """`at` without the defensive copy of a held value (read-only: the plant's own products)."""
        return self._at(target, t, False)

    def _at(self, target: str, t: int, copy: bool) -> np.ndarray:
        n = len(self.shifts)
        if n > 8 and t % 64 == 0:
            self._refold(target, t)
        fold = self._fold.get(target)
        h = self._held.get(target)
        if h is not None and h[0] <= t < h[1] and h[2] == n and h[3] is fold:
            return h[4].copy() if copy else h[4]
        m = self._value(target, t, n)
        # the same arithmetic gives the same value until a shift of this target starts, while every
        # started one is a step (kappa = 1), and while the fold in use stays the one used here
        until = np.inf if fold is None or t >= fold[2] else fold[2]
        for s in self.shifts:
            if s.target == target:
                if t < s.at:
                    until = min(until, s.at)
                elif s.profile != "step":
                    until = t + 1
                    break
        if until > t + 1:
            held = m.copy()
            held.setflags(write=False)
            self._held[target] = (t, until, n, fold, held)
        return m


class Plant:
    """Simulates the true system; only `oracle` may read `matrices(t)`."""

    def __init__(self, scenario: Scenario, seed: int):
        self.seed = seed
        self.scenario = scenario
        self.schedule = ShiftSchedule({"A": scenario.A, "B": scenario.B, "C": scenario.C},
                                      scenario.shifts)
        self.rng = np.random.default_rng(seed)
        self.x = scenario.x0.astype(float).copy()
        self.t = 0

    def add_shift(self, s: Shift) -> None:
        self.schedule.add(s)

    def matrices(self, t: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = self.t if t is None else t
        return self.schedule.at("A", t), self.schedule.at("B", t), self.schedule.at("C", t)

    def observe(self) -> np.ndarray:
        """y[t] = C(t) x[t] + v[t]."""
        C = self.schedule.at_view("C", self.t)
        return np.dot(C, self.x) + self.scenario.sigma_v * self.rng.standard_normal(2)

    def step(self, u: float) -> None:
        """Advance x[t] -> x[t+1] with input u[t]."""
        sc = self.scenario
        sch, t, x = self.schedule, self.t, self.x
        A = sch.at_view("A", t)
        B = sch.at_view("B", t)
        w = sc.sigma_w * self.rng.standard_normal(2)
        if A.shape == (2, 2) and B.shape == (2, 1) and x.shape == (2,):
            # x' = A x + B u + [rho tanh(x_0), 0] + w in Python floats (the same sums in the same order)
            (a0, a1), (a2, a3) = A.tolist()
            (b0,), (b1,) = B.tolist()
            x0, x1 = x.tolist()
            w0, w1 = w.tolist()
            self.x = np.array([a0 * x0 + a1 * x1 + b0 * u + sc.rho * math.tanh(x0) + w0,
                               a2 * x0 + a3 * x1 + b1 * u + 0.0 + w1])
        else:
            nl = np.array([sc.rho * np.tanh(x[0]), 0.0])
            self.x = np.dot(A, x) + B[:, 0] * u + nl + w
        self.t += 1
