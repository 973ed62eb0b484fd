"""Small helpers shared by the controllers."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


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
