"""Latent model families: linear-Gaussian (`linear`) and the deep SSSM (`deep`)."""

from .base import Belief, GradInfo, LatentModel, Predictive
from .linear import LinearModel, pretrained_linear

__all__ = ["Belief", "GradInfo", "LatentModel", "LinearModel", "Predictive", "pretrained_linear"]
