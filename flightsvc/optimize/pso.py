"""Particle swarm optimization (global-best topology) with Clerc & Kennedy's constriction constants
(IEEE TEC 2002; the "standard" values of Bratton & Kennedy 2007): inertia ``w = 0.7298``, acceleration
``c1 = c2 = 1.49618``::

    v <- w v + c1 r1 (p_best - x) + c2 r2 (g_best - x),   x <- clip(x + v, lower, upper)

``r1, r2 ~ U[0, 1)`` per particle and dimension; velocities start at 0 and are clamped to
``vmax_fraction`` (0.2) of the box width (Eberhart & Shi's usual clamp).  An iteration evaluates the
whole swarm as one batch.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .base import OptimizeResult, evaluate, initial_population, reject_unknown

DEFAULTS = {"w": 0.7298, "c1": 1.49618, "c2": 1.49618, "vmax_fraction": 0.2}


def draws(rng: np.random.Generator, n: int, d: int, iterations: int) -> dict[str, np.ndarray]:
    return {"u0": rng.random((n, d)), "r1": rng.random((iterations, n, d)), "r2": rng.random((iterations, n, d))}


def pso_loop(f_batch: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, dr: dict[str, np.ndarray],
             x0: Any, w: float, c1: float, c2: float, vmax_fraction: float
             ) -> tuple[np.ndarray, float, np.ndarray, int]:
    n = dr["u0"].shape[0]
    X = initial_population(dr["u0"], lo, hi, x0)
    V = np.zeros_like(X)
    F = evaluate(f_batch, X)
    evals = n
    P, PF = X.copy(), F.copy()
    i = int(np.argmin(PF))
    gx, gf = P[i].copy(), float(PF[i])
    vmax = vmax_fraction * (hi - lo)
    history = np.empty(dr["r1"].shape[0])
    for g in range(history.shape[0]):
        V = w * V + c1 * dr["r1"][g] * (P - X) + c2 * dr["r2"][g] * (gx - X)
        V = np.clip(V, -vmax, vmax)
        X = np.clip(X + V, lo, hi)
        F = evaluate(f_batch, X)
        evals += n
        better = F < PF
        P[better], PF[better] = X[better], F[better]
        i = int(np.argmin(PF))
        if PF[i] < gf:
            gx, gf = P[i].copy(), float(PF[i])
        history[g] = gf
    return gx, gf, history, evals


def minimize_pso(f_batch: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, *, population: int,
                 iterations: int, seed: int, x0: Any = None, **options: Any) -> OptimizeResult:
    reject_unknown("pso", options, tuple(DEFAULTS))
    o = {**DEFAULTS, **options}
    dr = draws(np.random.default_rng(seed), population, lo.shape[0], iterations)
    x, f, hist, evals = pso_loop(f_batch, lo, hi, dr, x0, float(o["w"]), float(o["c1"]), float(o["c2"]),
                                 float(o["vmax_fraction"]))
    return OptimizeResult(x, f, hist, evals, "pso", {**o, "topology": "global best"})
