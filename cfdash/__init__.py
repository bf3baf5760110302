"""cfdash: a live lab bench for safe, learning-enabled control (CF-DeepSSSM)."""

__version__ = "0.1.0"
