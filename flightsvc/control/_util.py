"""Small float helpers shared by the controllers (NaN-preserving, plain Python floats for speed)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


def clip(x: float, lo: float, hi: float) -> float:
    """Clip that keeps NaN as NaN (the builtins ``min``/``max`` may silently drop it)."""
    if x != x:
        return x
    return lo if x < lo else hi if x > hi else x


def wrap_pi(a: float) -> float:
    """Wrap to [-pi, pi) (NaN stays NaN)."""
    if not math.isfinite(a):
        return a
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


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
