"""Surprise (SPEC section 3): raw, normalised and smoothed, from the one-step predictive density.

    S_t     = -log p_theta(o[t+1] | z_t, u_t) = 1/2 (e^T S^-1 e + log det S + p log 2 pi)   (raw)
    s_t     = S_t - E[S_t] = (e^T S^-1 e - p) / 2                 (E[e^T S^-1 e] = p under the model)
    S_norm  = max(s_t, 0)                                         (non-negative, reported)
    s_bar_t = (1 - beta) s_bar_{t-1} + beta s_t                   (EWMA: the signal for steps and tightening)

Under a correct model e ~ N(0, S), so e^T S^-1 e ~ chi^2_p and s_t has mean 0 and variance p/2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .models.base import fast_init, gauss_logpdf


@fast_init
@dataclass(frozen=True)
class SurpriseStats:
    raw: float        # S_t
    norm: float       # max(s_t, 0)
    centred: float    # s_t
    smoothed: float   # s_bar_t


def expected_raw_surprise(o_cov: np.ndarray) -> float:
    """E[S_t] under the model: (p + log det S + p log 2 pi) / 2."""
    p = o_cov.shape[0]
    return 0.5 * (p + float(np.linalg.slogdet(o_cov)[1]) + p * float(np.log(2.0 * np.pi)))


def surprise_step(s_bar: float, innovation: np.ndarray, o_cov: np.ndarray,
                  smoothing: float) -> SurpriseStats:
    """The surprise of one innovation e = o - E[o] under N(0, o_cov), and the new EWMA."""
    logp, _, maha = gauss_logpdf(innovation, o_cov)
    centred = 0.5 * (maha - len(innovation))
    smoothed = (1.0 - smoothing) * s_bar + smoothing * centred
    return SurpriseStats(-logp, max(centred, 0.0), centred, smoothed)


class SurpriseMonitor:
    """Holds the EWMA s_bar between steps (a thin shell over `surprise_step`)."""

    def __init__(self, smoothing: float = 0.1):
        if not 0.0 < smoothing <= 1.0:
            raise ValueError(f"surprise smoothing must be in (0, 1], got {smoothing}")
        self.smoothing = smoothing
        self.s_bar = 0.0

    def observe(self, innovation: np.ndarray, o_cov: np.ndarray) -> SurpriseStats:
        s = surprise_step(self.s_bar, innovation, o_cov, self.smoothing)
        self.s_bar = s.smoothed
        return s
