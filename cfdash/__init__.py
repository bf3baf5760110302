"""cfdash: a live lab bench for safe, learning-enabled control (CF-DeepSSSM).

    import cfdash
    run = cfdash.simulate("abrupt", controller="cf", model="linear", seed=0)
    run.metrics, run.records, run.arrays(), run.to_pandas(), run.to_parquet("run.parquet")

`simulate` and `Run` live in `cfdash.api` (imported on first use, so `import cfdash` stays light);
the per-step table columns in `cfdash.tables`; the Gymnasium environment in `cfdash.gym`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"
__all__ = ["Run", "__version__", "simulate"]

if TYPE_CHECKING:
    from .api import Run, simulate


def __getattr__(name: str) -> Any:
    if name in ("simulate", "Run"):
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'cfdash' has no attribute {name!r}")
