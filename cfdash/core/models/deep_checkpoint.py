"""The deep SSSM's checkpoint format (numpy only): an .npz of float64 weights plus a JSON `__meta__`.

Arrays: `{trans,obs,dec,enc}.{W1,b1,W2,b2,W3,b3,K}` (see deep.py for the heads) and `enc0.{K,lv}`.
`__meta__` holds FORMAT, nz, hidden, the plant_key the weights were trained for, the training config,
history and calibration (written by `cfdash.training`). ASSET is the shipped checkpoint for the
default base plant; `cfdash.training.cache.pretrained_deep` picks the right checkpoint for a scenario.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..scenario import Scenario
from .deep import DeepModel

ASSET = Path(__file__).resolve().parents[2] / "assets" / "deep_default.npz"
FORMAT = "cfdash-deep-sssm/1"


def plant_key(scenario: Scenario) -> list[float]:
    """What the nominal-regime model depends on: A, B, C, rho, sigma_w, sigma_v and u_max."""
    k = scenario.plant_key()
    return [float(v) for v in (*k[0], *k[1], *k[2], *k[3:])] + [float(scenario.u_max)]


def save_checkpoint(path: str | os.PathLike, params: dict[str, np.ndarray], meta: dict) -> None:
    """Atomic write of an .npz holding the float64 weights and a JSON `__meta__` string."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    arrays: dict[str, Any] = {"__meta__": np.array(json.dumps({"format": FORMAT, **meta}))}
    arrays.update((k, np.asarray(v, dtype=np.float64)) for k, v in params.items())
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
        params = {k: z[k].copy() for k in z.files if k != "__meta__"}
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint (format {meta.get('format')!r})")
    for h in ("trans", "obs", "dec"):
        for k in ("W1", "b1", "W2", "b2", "W3", "b3", "K"):
            if f"{h}.{k}" not in params:
                raise ValueError(f"{path}: missing array {h}.{k}")
    return params, meta


def model_from_checkpoint(path: str | os.PathLike, adapt: str = "skip") -> DeepModel:
    params, meta = load_checkpoint(path)
    return DeepModel(params, meta, adapt=adapt)
