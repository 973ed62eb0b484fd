"""Real-coded genetic algorithm, the SSA-MPC-SMC seed's GA baseline (crossover probability 0.9, mutation
probability 0.1; the seed gives nothing else, so the rest is the textbook real-coded GA):

* encoding: real-valued genes, the decision vector itself (no binary strings);
* selection: binary tournament (the fitter of two individuals drawn with replacement) per parent;
* crossover (probability ``pc`` = 0.9 per pair): whole arithmetic crossover, children
  ``w a + (1 - w) b`` and ``(1 - w) a + w b`` with ``w ~ U[0, 1)`` per pair; else the parents are copied;
* mutation (probability ``pm`` = 0.1 per gene): Gaussian, sigma = ``mutation_scale`` (0.1) of the box
  width, clipped to the bounds;
* elitism: the best individual is carried over unchanged (so the best cost never rises).

An iteration (generation) evaluates the ``n - 1`` children as one batch.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .base import OptimizeResult, evaluate, initial_population, reject_unknown

DEFAULTS = {"pc": 0.9, "pm": 0.1, "mutation_scale": 0.1}


def draws(rng: np.random.Generator, n: int, d: int, iterations: int) -> dict[str, np.ndarray]:
    g, pairs = iterations, n // 2
    return {
        "u0": rng.random((n, d)),
        "tour": rng.integers(0, n, size=(g, 2 * pairs, 2)).astype(np.int64),
        "cx": rng.random((g, pairs)),
        "w": rng.random((g, pairs)),
        "mut": rng.random((g, n - 1, d)),
        "noise": rng.standard_normal((g, n - 1, d)),
    }


def ga_loop(f_batch: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, dr: dict[str, np.ndarray],
            x0: Any, pc: float, pm: float, mutation_scale: float) -> tuple[np.ndarray, float, np.ndarray, int]:
    n, d = dr["u0"].shape
    X = initial_population(dr["u0"], lo, hi, x0)
    F = evaluate(f_batch, X)
    evals = n
    history = np.empty(dr["cx"].shape[0])
    sigma = mutation_scale * (hi - lo)
    for g in range(history.shape[0]):
        t = dr["tour"][g]
        parents = np.where(F[t[:, 0]] <= F[t[:, 1]], t[:, 0], t[:, 1])   # binary tournaments
        a, b = X[parents[0::2]], X[parents[1::2]]
        w = np.where(dr["cx"][g] < pc, dr["w"][g], 1.0)[:, None]        # no crossover: w = 1, copies
        kids = np.empty((2 * a.shape[0], d))
        kids[0::2] = w * a + (1.0 - w) * b
        kids[1::2] = (1.0 - w) * a + w * b
        kids = kids[: n - 1]
        kids = np.where(dr["mut"][g] < pm, kids + sigma * dr["noise"][g], kids)
        kids = np.clip(kids, lo, hi)
        i_best = int(np.argmin(F))
        fk = evaluate(f_batch, kids)
        evals += n - 1
        X = np.vstack((X[i_best][None, :], kids))
        F = np.concatenate(([F[i_best]], fk))
        history[g] = float(np.min(F))
    i_best = int(np.argmin(F))
    return X[i_best].copy(), float(F[i_best]), history, evals


def minimize_ga(f_batch: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, *, population: int,
                iterations: int, seed: int, x0: Any = None, **options: Any) -> OptimizeResult:
    reject_unknown("ga", options, tuple(DEFAULTS))
    o = {**DEFAULTS, **options}
    if population < 3:
        raise ValueError(f"optimize ga: population >= 3 needed (an elite and a pair), got {population}")
    dr = draws(np.random.default_rng(seed), population, lo.shape[0], iterations)
    x, f, hist, evals = ga_loop(f_batch, lo, hi, dr, x0, float(o["pc"]), float(o["pm"]), float(o["mutation_scale"]))
    return OptimizeResult(x, f, hist, evals, "ga", {**o, "selection": "binary tournament",
                                                    "crossover": "whole arithmetic", "elitism": 1})
