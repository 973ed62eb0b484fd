"""flightsvc.optimize: SSA, GA and PSO on functions with known minima (success rates over seeds), and the
interface every method shares (bounds, determinism, history, evaluation counts, warm start, bad input).

The test functions are shifted away from the origin where their minimum is at 0 (sphere, Rastrigin): SSA's
discoverer rule X exp(-p / (alpha r_max)) contracts towards the origin, so an unshifted minimum at 0 would
flatter it.  Rosenbrock's minimum is at (1, ..., 1).  5 dimensions, population 20, 100 iterations, 10 seeds.
The thresholds are set under the rates measured here (SSA 10/10 on all three; PSO 10/10 on the sphere, its
Rastrigin runs end in local minima 1-7; GA is the slowest to refine: sphere 1e-4..1e-3 after 100
generations) so they test that each method works, and SSA's edge the seed claims, without being brittle.
"""

from __future__ import annotations

import numpy as np
import pytest

from flightsvc.optimize import OPTIMIZERS, OptimizeResult, minimize

D = 5
SHIFT = 1.3
SEEDS = range(10)


def sphere(X):
    return np.sum((X - SHIFT) ** 2, axis=1)


def rosenbrock(X):
    return np.sum(100.0 * (X[:, 1:] - X[:, :-1] ** 2) ** 2 + (1.0 - X[:, :-1]) ** 2, axis=1)


def rastrigin(X):
    Z = X - SHIFT
    return 10.0 * X.shape[1] + np.sum(Z ** 2 - 10.0 * np.cos(2.0 * np.pi * Z), axis=1)


BOX = {sphere: 5.12, rosenbrock: 2.048, rastrigin: 5.12}


def finals(method, f):
    b = BOX[f]
    return np.array([minimize(method, f, -b * np.ones(D), b * np.ones(D), population=20, iterations=100,
                              seed=s).f for s in SEEDS])


@pytest.mark.parametrize("method, f, tol, min_successes", [
    ("ssa", sphere, 1e-6, 10), ("ssa", rosenbrock, 1e-2, 9), ("ssa", rastrigin, 1e-2, 9),
    ("pso", sphere, 1e-6, 10), ("pso", rosenbrock, 5.0, 9), ("pso", rastrigin, 10.0, 10),
    ("ga", sphere, 1e-2, 10), ("ga", rosenbrock, 5.0, 10), ("ga", rastrigin, 6.0, 9),
])
def test_success_rate_on_known_minima(method, f, tol, min_successes):
    fs = finals(method, f)
    assert np.all(fs >= -1e-12)  # every global minimum is 0
    assert int(np.sum(fs < tol)) >= min_successes, (method, f.__name__, np.sort(fs))


def test_interface_determinism_history_and_counts():
    lo, hi = -5.0 * np.ones(3), 5.0 * np.ones(3)
    for method in OPTIMIZERS:
        a = minimize(method, sphere, lo, hi, population=12, iterations=30, seed=7)
        b = minimize(method, sphere, lo, hi, population=12, iterations=30, seed=7)
        c = minimize(method, sphere, lo, hi, population=12, iterations=30, seed=8)
        assert isinstance(a, OptimizeResult) and a.method == method
        assert np.array_equal(a.x, b.x) and a.f == b.f and np.array_equal(a.history_best_f, b.history_best_f)
        assert not np.array_equal(a.x, c.x)
        h = a.history_best_f
        assert h.shape == (30,) and np.all(np.diff(h) <= 0.0) and h[-1] == a.f == pytest.approx(sphere(a.x[None])[0])
        assert np.all(a.x >= lo) and np.all(a.x <= hi)
    # evaluations: SSA n + r_max (n + SD n) (three batches per iteration), GA n + r_max (n - 1), PSO n (r_max + 1)
    assert minimize("ssa", sphere, lo, hi, population=20, iterations=50).evaluations == 20 + 50 * 24
    assert minimize("ga", sphere, lo, hi, population=20, iterations=50).evaluations == 20 + 50 * 19
    assert minimize("pso", sphere, lo, hi, population=20, iterations=50).evaluations == 20 * 51


def test_batches_are_whole_populations_and_bounds_bind():
    sizes = []

    def f(X):
        sizes.append(X.shape[0])
        return np.sum((X - 10.0) ** 2, axis=1)  # minimum outside the box: the answer is the corner

    for method in OPTIMIZERS:
        sizes.clear()
        r = minimize(method, f, -np.ones(4), np.ones(4), population=20, iterations=60, seed=1)
        assert np.allclose(r.x, 1.0, atol=1e-3), (method, r.x)
        assert sizes[0] == 20 and max(sizes) <= 20 and len(sizes) <= 1 + 3 * 60


def test_warm_start_keeps_the_optimum():
    x0 = SHIFT * np.ones(D)
    for method in OPTIMIZERS:
        r = minimize(method, sphere, -5 * np.ones(D), 5 * np.ones(D), population=10, iterations=5, seed=3, x0=x0)
        assert r.f == 0.0 and np.array_equal(r.x, x0), method


def test_bad_input_is_a_one_line_error():
    lo, hi = -np.ones(2), np.ones(2)
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        minimize("nope", sphere, lo, hi)
    with pytest.raises(ValueError, match="unknown option"):
        minimize("ssa", sphere, lo, hi, bogus=1)
    with pytest.raises(ValueError, match="lower <= upper"):
        minimize("pso", sphere, hi, lo)
    with pytest.raises(ValueError, match="returned 1 costs"):
        minimize("ga", lambda X: np.zeros(1), lo, hi, population=4, iterations=2)
