"""One-step calibration of a latent model's predictive on held-out data (numpy; any LatentModel).

Written into every trained checkpoint's metadata by `svi.train_deep` (deep and the linear fit side by
side) and used by benchmarks/deep_calibration.py.
"""

from __future__ import annotations

import numpy as np

from ..core.models.base import LatentModel, Predictive, gauss_logpdf, predict, update


def one_step_calibration(model: LatentModel, x: np.ndarray, y: np.ndarray, u: np.ndarray) -> dict:
    """Run the EKF open loop along (y, u) and score the one-step predictive N(o_mean, o_cov) of y[t].

    coverage_95: fraction of components with |e_i| <= 1.96 sqrt(S_ii); coverage_95_joint: fraction
    with e^T S^-1 e <= chi2_2(0.95) = 5.991; rmse: of y[t] - o_mean; nll: mean -log p; x_rmse: of the
    filtered physical estimate against the true x.
    """
    b = model.initial_belief()
    C, dd = model.observation(b.mean, 0)
    b = update(model, _pred0(model, b, C, dd), y[0])
    hits = joint = 0
    se, nll, xe = [], [], []
    T = len(u)
    for t in range(1, T + 1):
        pr = predict(model, b, float(u[t - 1]), t - 1)
        e = y[t] - pr.o_mean
        sd = np.sqrt(np.diag(pr.o_cov))
        hits += int(np.sum(np.abs(e) <= 1.959964 * sd))
        lp, _, maha = gauss_logpdf(e, pr.o_cov)
        joint += int(maha <= 5.991465)
        se.append(e * e)
        nll.append(-lp)
        b = update(model, pr, y[t])
        D, e0, _ = model.decoder(b.mean)
        xe.append((D @ b.mean + e0 - x[t]) ** 2)
    return {"coverage_95": hits / (2.0 * T), "coverage_95_joint": joint / T,
            "rmse": float(np.sqrt(np.mean(se))), "rmse_per_output": np.sqrt(np.mean(se, axis=0)).tolist(),
            "nll": float(np.mean(nll)), "x_rmse": float(np.sqrt(np.mean(xe))), "steps": T}


def _pred0(model, b, C, d):
    S = C @ b.cov @ C.T + model.obs_cov()
    return Predictive(b.mean, b.cov, C @ b.mean + d, 0.5 * (S + S.T), C)
