"""Offline work on the deep SSSM, kept out of the core: SVI training (torch), the on-demand
checkpoint cache, one-step calibration and the `cfdash train` command.

The core (`cfdash.core.models.deep`, `deep_checkpoint`) only runs and loads the model; torch is
imported inside `train_deep` alone, so importing this package does not load it.
"""

from .cache import DEFAULT_TRAIN, cache_dir, pretrained_deep
from .calibration import one_step_calibration
from .svi import TrainConfig, simulate_exciting, train_deep

__all__ = ["DEFAULT_TRAIN", "TrainConfig", "cache_dir", "one_step_calibration", "pretrained_deep",
           "simulate_exciting", "train_deep"]
