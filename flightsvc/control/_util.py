"""Small helpers shared by the controllers."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numba import njit


def jsonable(d: Mapping[str, Any]) -> dict[str, Any]:
    """NaN/inf are not JSON: map them to None so a logged internals record always serializes."""

    def fix(v: Any) -> Any:
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, list | tuple):
            return [fix(x) for x in v]
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        return v

    return {k: fix(v) for k, v in d.items()}


def f64(a: Any) -> np.ndarray:
    """``a`` as a float64 array (no copy when it already is one): the compiled kernels' input form."""
    return np.asarray(a, dtype=np.float64)


def f64c(a: Any) -> np.ndarray:
    """``a`` as a C-contiguous float64 array (no copy when it already is one): what the fixed-signature
    entry kernels take (``F64``); the controllers convert with it only when a call with the raw argument
    raised TypeError."""
    return np.ascontiguousarray(a, dtype=np.float64)


F64 = "float64[::1]"
"""numba signature type of a C-contiguous float64 vector (the fixed-signature entry kernels' arrays)."""


@njit(cache=True)
def clip_keep_nan(x: float, lo: float, hi: float) -> float:
    """``x`` clipped to [lo, hi]; NaN passes through (so the runner's non-finite check still sees it)."""
    if x != x:
        return x
    return lo if x < lo else hi if x > hi else x
