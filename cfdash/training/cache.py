"""The deep SSSM for any base plant, on demand: shipped checkpoint, else cache, else train once.

`pretrained_deep(scenario)` returns a fresh DeepModel (own parameters, because adaptation mutates it)
for the scenario's base plant (its shifts removed: the model never sees data from after a shift):

1. the shipped checkpoint `cfdash/assets/deep_default.npz` when its plant_key matches;
2. else `deep-<hash>.npz` under $CFDASH_CACHE (default ~/.cache/cfdash), the hash over the plant key,
   DEFAULT_TRAIN and the checkpoint format;
3. else trains one with DEFAULT_TRAIN (a note and tqdm progress on stderr) and writes it there.

Loads are memoised per process. torch is imported only in case 3.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..core.models.deep import DeepModel
from ..core.models.deep_checkpoint import ASSET, FORMAT, load_checkpoint, plant_key, save_checkpoint
from ..core.scenario import Scenario, parse_scenario
from .svi import TrainConfig, train_deep

DEFAULT_TRAIN = TrainConfig()   # what `pretrained_deep` trains with for a plant it has no checkpoint for


def cache_dir() -> Path:
    env = os.environ.get("CFDASH_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "cfdash"


def _cache_path(key: list[float], cfg: TrainConfig) -> Path:
    h = hashlib.sha1(json.dumps([key, asdict(cfg), FORMAT]).encode()).hexdigest()[:16]
    return cache_dir() / f"deep-{h}.npz"


@lru_cache(maxsize=16)
def _load_for(key: tuple[float, ...], scenario_json: str) -> tuple[dict[str, np.ndarray], dict]:
    if ASSET.exists():
        params, meta = load_checkpoint(ASSET)
        if np.allclose(meta.get("plant_key", []), key, rtol=0, atol=1e-12) \
                and len(meta["plant_key"]) == len(key):
            return params, meta
    cfg = DEFAULT_TRAIN
    path = _cache_path(list(key), cfg)
    if path.exists():
        return load_checkpoint(path)
    print(f"cfdash: no deep checkpoint for this base plant; training one (cached at {path})",
          file=sys.stderr)
    params, meta = train_deep(parse_scenario(json.loads(scenario_json)), cfg, progress=True)
    save_checkpoint(path, params, meta)
    return params, meta


def pretrained_deep(scenario: Scenario, adapt: str = "skip") -> DeepModel:
    """The deep SSSM for a scenario's base plant (see the module doc), a fresh copy on each call."""
    d = scenario.to_dict()
    d["shifts"] = []  # the model never sees data from after a shift
    params, meta = _load_for(tuple(plant_key(scenario)), json.dumps(d))
    return DeepModel(params, meta, adapt=adapt)
