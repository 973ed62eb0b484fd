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


def call_thrust_torque_entry(entry: Any, state: Any, reference: Any, dt_s: float, mem: np.ndarray,
                             torque: np.ndarray) -> float:
    """``entry(state..., reference..., dt_s, mem, torque)`` -> thrust (the pid/lqr/lqi fixed-signature step
    kernels): the usual arguments (C-contiguous float64 vectors, float-like scalars) as they are, anything
    else converted -- a TypeError is raised before the kernel runs, so nothing was updated."""
    try:
        return entry(state.pos_ned_m, state.vel_ned_m_s, state.q_frd2ned, state.rates_frd_rad_s,
                     reference.pos_ned_m, reference.vel_ned_m_s, reference.acc_ned_m_s2,
                     reference.yaw_rad, reference.yaw_rate_rad_s, dt_s, mem, torque)
    except TypeError:
        return entry(f64c(state.pos_ned_m), f64c(state.vel_ned_m_s), f64c(state.q_frd2ned),
                     f64c(state.rates_frd_rad_s), f64c(reference.pos_ned_m), f64c(reference.vel_ned_m_s),
                     f64c(reference.acc_ned_m_s2), float(reference.yaw_rad), float(reference.yaw_rate_rad_s),
                     float(dt_s), mem, torque)


F64 = "float64[::1]"
"""numba signature type of a C-contiguous float64 vector (the fixed-signature entry kernels' arrays)."""


@njit(cache=True)
def clip_keep_nan(x: float, lo: float, hi: float) -> float:
    """``x`` clipped to [lo, hi]; NaN passes through (so the runner's non-finite check still sees it)."""
    if x != x:
        return x
    return lo if x < lo else hi if x > hi else x


IMPLS = ("compiled", "reference")
"""A control law's implementations: ``compiled`` (the ``_kernels`` twin, the default) or ``reference`` (the
readable NumPy law it is tested equal to)."""


def check_impl(name: str, impl: str) -> str:
    """``impl`` if it is one of :data:`IMPLS`, else a one-line ValueError naming the controller."""
    if impl not in IMPLS:
        raise ValueError(f"{name}: impl must be one of {', '.join(IMPLS)}, not {impl!r}")
    return impl
