"""The sensor frame's likelihood fit (`sensor_frame.ml_sensor`) on data with a known answer."""

from __future__ import annotations

import numpy as np
import pytest

from cfdash.core.sensor_frame import kf_nll, ml_sensor

A = np.array([[0.97, 0.08], [-0.12, 0.96]])
B = np.array([[0.05], [0.10]])
Q = np.eye(2) * 1e-4
R = np.eye(2) * 4e-4


def _data(C: np.ndarray, seed: int, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """A linear-Gaussian plant that is exactly the model, driven by a sine and white input."""
    rng = np.random.default_rng(seed)
    us = 0.8 * np.sin(0.063 * np.arange(n)) + 0.3 * rng.standard_normal(n)
    x = np.zeros(2)
    ys = np.empty((n, 2))
    for k in range(n):
        if k:
            x = A @ x + B[:, 0] * us[k] + 0.01 * rng.standard_normal(2)
        ys[k] = C @ x + 0.02 * rng.standard_normal(2)
    return ys, us


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("C", [np.eye(2), np.array([[0.966, -0.259], [0.259, 0.966]]), np.diag([0.8, 0.8])],
                         ids=["identity", "rotation", "uniform"])
def test_the_fit_finds_the_sensor_of_a_model_exact_plant(C: np.ndarray, seed: int) -> None:
    ys, us = _data(C, seed)
    C_ml = ml_sensor(np.eye(2), A, B, Q, R, ys, us)
    assert np.abs(C_ml - C).max() < 0.05, C_ml
    # it is a maximum: the likelihood there beats the start and small moves away from it
    f = kf_nll(np.array([C_ml, np.eye(2), C_ml + 0.02 * np.eye(2), C_ml - 0.02 * np.eye(2)]), A, B, Q, R, ys, us)
    assert f[0] <= f[1:].min()


def test_the_fit_is_a_batch_of_independent_filters() -> None:
    ys, us = _data(np.eye(2), 3, 120)
    Cs = np.array([np.eye(2), np.diag([0.9, 1.1]), np.array([[1.0, 0.1], [0.0, 1.0]])])
    batch = kf_nll(Cs, A, B, Q, R, ys, us)
    one = [float(kf_nll(C[None], A, B, Q, R, ys, us)[0]) for C in Cs]
    np.testing.assert_allclose(batch, one, rtol=1e-12)
