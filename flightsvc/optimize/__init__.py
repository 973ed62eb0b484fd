"""Population optimizers behind one interface (pure NumPy, seeded, batch evaluation).

```python
from flightsvc.optimize import minimize, OptimizeResult, OPTIMIZERS
res = minimize("ssa", f_batch, lower, upper, population=20, iterations=50, seed=0, x0=None, **options)
res.x (D,), res.f, res.history_best_f (iterations,), res.evaluations, res.method, res.options
```

``f_batch(X)`` takes the whole population ``X`` (P, D) at once and returns its (P,) costs, so a cost written
as one vectorized or compiled call evaluates a generation in one go.  Every method draws ALL its random
numbers up front from ``numpy.random.default_rng(seed)`` (``draws(...)`` in each module): the same seed gives
the same result, and a compiled twin of a method (``flightsvc/control/_kernels/ssa_mpc.py``) can be fed the
same draws and checked equal to the readable loop here.

Methods (each module's docstring gives the constants and what the literature leaves open):

* ``ssa`` -- sparrow search algorithm (Xue & Shen 2020), :mod:`flightsvc.optimize.ssa`;
* ``ga`` -- real-coded genetic algorithm, crossover 0.9, mutation 0.1, :mod:`flightsvc.optimize.ga`;
* ``pso`` -- particle swarm with Clerc's constriction constants, :mod:`flightsvc.optimize.pso`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .base import OptimizeResult, check_bounds
from .ga import minimize_ga
from .pso import minimize_pso
from .ssa import minimize_ssa

OPTIMIZERS: dict[str, Callable[..., OptimizeResult]] = {"ssa": minimize_ssa, "ga": minimize_ga,
                                                        "pso": minimize_pso}
"""Method name -> its ``minimize_*`` function (same signature as :func:`minimize` minus ``method``)."""

__all__ = ["OPTIMIZERS", "OptimizeResult", "minimize"]


def minimize(method: str, f_batch: Callable[[np.ndarray], np.ndarray], lower: Any, upper: Any, *,
             population: int = 20, iterations: int = 50, seed: int = 0, x0: Any = None,
             **options: Any) -> OptimizeResult:
    """Minimize ``f_batch`` over the box ``lower <= x <= upper`` with ``method`` (one of
    :data:`OPTIMIZERS`).  ``x0`` (D,), if given, replaces the first individual of the initial population (a
    warm start).  ``options`` are the method's constants (see its module); an unknown one is a ValueError."""
    try:
        fn = OPTIMIZERS[method]
    except KeyError:
        raise ValueError(f"optimize: unknown method {method!r}; valid: {', '.join(sorted(OPTIMIZERS))}") from None
    lo, hi = check_bounds(lower, upper)
    if int(population) < 2 or int(iterations) < 1:
        raise ValueError(f"optimize: population >= 2 and iterations >= 1 needed, got {population}, {iterations}")
    return fn(f_batch, lo, hi, population=int(population), iterations=int(iterations), seed=int(seed), x0=x0,
              **options)
