"""What every optimizer shares: the result record, bound checks, the initial population, batch calls."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class OptimizeResult:
    """The best point found, its cost, the best cost after each iteration, how many points were evaluated."""

    x: np.ndarray
    f: float
    history_best_f: np.ndarray
    evaluations: int
    method: str
    options: dict[str, Any] = field(default_factory=dict)


def check_bounds(lower: Any, upper: Any) -> tuple[np.ndarray, np.ndarray]:
    lo = np.atleast_1d(np.asarray(lower, dtype=float))
    hi = np.atleast_1d(np.asarray(upper, dtype=float))
    if lo.shape != hi.shape or lo.ndim != 1 or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) \
            or np.any(hi < lo):
        raise ValueError(f"optimize: bounds must be finite 1-D arrays of one shape with lower <= upper, got "
                         f"{lo!r}, {hi!r}")
    return lo, hi


def initial_population(u0: np.ndarray, lo: np.ndarray, hi: np.ndarray, x0: Any) -> np.ndarray:
    """Uniform in the box from the draws ``u0`` (P, D) in [0, 1); ``x0`` (clipped) replaces row 0."""
    X = lo + u0 * (hi - lo)
    if x0 is not None:
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != lo.shape:
            raise ValueError(f"optimize: x0 has shape {x0.shape}, the bounds {lo.shape}")
        X[0] = np.clip(x0, lo, hi)
    return X


def evaluate(f_batch: Callable[[np.ndarray], np.ndarray], X: np.ndarray) -> np.ndarray:
    """``f_batch(X)`` checked to be (P,); NaN costs count as +inf (never the best)."""
    f = np.asarray(f_batch(X), dtype=float).reshape(-1)
    if f.shape[0] != X.shape[0]:
        raise ValueError(f"optimize: f_batch returned {f.shape[0]} costs for {X.shape[0]} points")
    return np.where(np.isnan(f), np.inf, f)


def reject_unknown(method: str, options: dict[str, Any], known: tuple[str, ...]) -> None:
    bad = sorted(set(options) - set(known))
    if bad:
        raise ValueError(f"optimize {method}: unknown option(s) {', '.join(bad)}; valid: {', '.join(known)}")
