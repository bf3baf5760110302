"""numpy's own kernels without their Python-level wrappers, for the hot path of the control loop.

Each name is the very function the public call ends in (so the same numbers), looked up once; where a numpy
layout lacks it, the public function stands in.

- `clip`: the ufunc `np.clip` calls, without its argument handling.
- `einsum`: what `np.einsum` without `optimize` calls.
- `ul`: LAPACK's gesv gufuncs (`ul.solve1`, `ul.solve`) without `np.linalg.solve`'s wrapper (8 us -> 1.6 us on
  the 2..10-square systems here), or None.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

try:
    clip = np._core.umath.clip  # type: ignore[attr-defined]
except AttributeError:  # pragma: no cover - another numpy layout
    clip = np.clip
try:
    from numpy._core._multiarray_umath import c_einsum as einsum
except ImportError:  # pragma: no cover - another numpy layout
    einsum = np.einsum
ul: ModuleType | None
try:
    from numpy.linalg import _umath_linalg as ul
except ImportError:  # pragma: no cover - another numpy layout
    ul = None
