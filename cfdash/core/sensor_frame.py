"""The sensor frame's fit (`Controller._sensor_frame`): the 2 x 2 sensor that maximises a linear model's
likelihood of a window of outputs and inputs, the model's A, B, Q, R held. A batch of plain Kalman filters, one
per candidate sensor, run side by side (the filter of models/base.py runs one belief of one model a step)."""

from __future__ import annotations

import numpy as np

#: the pre-event samples the sensor frame is fitted on (`Controller._sensor_frame`)
FRAME_SAMPLES = 200
FRAME_GAP = 3            # samples left out before the bank opened (the change may precede the event)
FRAME_BURN = 10          # the first samples' innovations are not scored (the filter's start)


def kf_nll(C: np.ndarray, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, ys: np.ndarray,
           us: np.ndarray) -> np.ndarray:
    """Negative log-likelihood of ys under z' = A z + B u, y = C z for a stack of sensors C (m, 2, 2): one
    Kalman filter per sensor, run side by side; us[k] is the input that led to ys[k]."""
    m = len(C)
    z = np.linalg.solve(C, np.broadcast_to(ys[0], (m, 2))[:, :, None])[:, :, 0]
    P = np.broadcast_to(np.eye(2) * 1e-3, (m, 2, 2)).copy()
    b = B[:, 0]
    tot = np.zeros(m)
    CT = np.swapaxes(C, 1, 2)
    for k in range(1, len(ys)):
        z = z @ A.T + b * us[k]
        P = A @ P @ A.T + Q
        PCt = P @ CT
        S = C @ PCt + R
        e = ys[k] - np.einsum("mij,mj->mi", C, z)
        Si = np.linalg.inv(S)
        if k >= FRAME_BURN:
            tot += 0.5 * (np.einsum("mi,mij,mj->m", e, Si, e) + np.log(np.linalg.det(S)))
        K = PCt @ Si
        z = z + np.einsum("mij,mj->mi", K, e)
        P = P - K @ C @ P
    return tot


def ml_sensor(C0: np.ndarray, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, ys: np.ndarray,
              us: np.ndarray, iters: int = 8) -> np.ndarray:
    """The 2 x 2 sensor C that maximises the model's likelihood of (ys, us) with A, B, Q, R held, from C0,
    by Newton steps on a central-difference gradient and Hessian of its 4 entries (the 15 probe filters
    of a step run in one batch; a step moves no entry by more than 0.2)."""
    n, h = 4, 1e-3
    E = np.eye(n) * h
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    th = np.zeros(n)

    def sensors(ths: np.ndarray) -> np.ndarray:        # (m, 4) changes of the entries -> (m, 2, 2) sensors
        return C0 + ths.reshape(-1, 2, 2)

    for _ in range(iters):
        # th; th + h e_i; th - h e_i; th + h (e_i + e_j) for i < j
        probes = np.vstack([th, th + E, th - E] + [th + E[i] + E[j] for i, j in pairs])
        f = kf_nll(sensors(probes), A, B, Q, R, ys, us)
        f0, fp, fm, fx = f[0], f[1:n + 1], f[n + 1:2 * n + 1], f[2 * n + 1:]
        g = (fp - fm) / (2 * h)
        H = np.diag((fp - 2 * f0 + fm) / (h * h))
        for k, (i, j) in enumerate(pairs):
            H[i, j] = H[j, i] = (fx[k] - fp[i] - fp[j] + f0) / (h * h)
        try:
            step = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(step)) or np.linalg.eigvalsh(H).min() <= 0:
            break                                                   # not at a bowl: keep what there is
        step *= min(1.0, 0.2 / max(np.abs(step).max(), 1e-12))   # at most 0.2 a step in any entry
        th = th + step
        if np.abs(step).max() < 1e-4:
            break
    return sensors(th[None])[0]
