"""Sparrow search algorithm (SSA; Xue & Shen, "A novel swarm intelligence optimization approach: sparrow
search algorithm", Systems Science & Control Engineering 8(1), 2020), as the SSA-MPC-SMC seed writes it.

The population ``X`` (n, d) is kept sorted by each sparrow's best-so-far fitness ``f`` (rank ``p = 1`` the
best).  Per iteration ``g`` (``r_max`` = the iteration count):

* discoverers (the best ``PD n``), with one alarm value ``R2 ~ U[0, 1)`` per iteration::

      X_p <- X_p * exp(-p / (alpha r_max))    if R2 <  ST   (alpha ~ U(0, 1] per sparrow)
      X_p <- X_p + D * L                      if R2 >= ST   (D ~ N(0, 1) per sparrow, L = ones(d))

* followers (the others)::

      X_p <- D * exp((X_worst - X_p) / p^2)                  if p > n / 2   (D ~ N(0, 1) per sparrow)
      X_p <- X_P + |X_p - X_P| A^+ L                          otherwise

  ``X_P`` the best discoverer after its update, ``A`` a 1 x d row of random +-1, ``A^+ = A^T (A A^T)^-1``
  (so ``|X_p - X_P| A^+`` is the scalar ``mean_q(|X_pq - X_Pq| A_q)``, spread over every dimension by L);
* danger-aware sparrows (``SD n`` drawn at random among all)::

      X_p <- X_best + beta * |X_p - X_best|                         if f_p > f_g   (beta ~ N(0, 1) per dim)
      X_p <- X_p + K |X_p - X_worst| / ((f_p - f_w) + epsilon)      if f_p = f_g   (K ~ U[-1, 1))

Every new position is clipped to the bounds; a sparrow's best-so-far position is replaced when its new
fitness is lower (the authors' published MATLAB code: the updates start from the best-so-far positions).

Constants: ST = 0.8 (the seed's and the paper's), PD = 20 % (the paper's experiments and code), SD = 20 %
(the paper gives 10-20 %; its code takes 20 of 100), epsilon = 1e-50 (the code's).  With n = 20: 4
discoverers, 4 danger-aware sparrows.  The discoverers, the followers and the danger-aware sparrows are
evaluated as three batches per iteration (the followers need the updated discoverers' best, the danger step
the followers' worst), so an iteration costs ``n + SD n`` evaluations: 24 for n = 20, 1220 over 50 iterations
with the initial population.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .base import OptimizeResult, evaluate, initial_population, reject_unknown

DEFAULTS = {"st": 0.8, "pd": 0.2, "sd": 0.2, "epsilon": 1e-50}


def counts(n: int, pd: float, sd: float) -> tuple[int, int]:
    """(discoverers, danger-aware) for a population of n: rounded, at least 1, discoverers < n."""
    n_pd = min(max(1, round(pd * n)), n - 1)
    n_sd = min(max(1, round(sd * n)), n)
    return n_pd, n_sd


def raw_draws(rng: np.random.Generator, n: int, d: int, iterations: int, n_pd: int, n_sd: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three generator calls of a run: (uniforms, A's sign bits (uint8, 0 / 1), normals)."""
    g, nf = iterations, n - n_pd
    u = rng.random(n * d + g + g * n_pd + g * n + g * n_sd)
    bits = np.frombuffer(rng.bytes(g * nf * d), dtype=np.uint8) & 1     # A's signs: one random bit each
    z = rng.standard_normal(g * n_pd + g * nf + g * n_sd * d)
    return u, bits, z


def draws(rng: np.random.Generator, n: int, d: int, iterations: int, n_pd: int, n_sd: int) -> dict[str, np.ndarray]:
    """Every random number the run uses, drawn up front (the compiled twin takes them): one block of uniforms
    of normals and one of random bytes (A's signs): three generator calls (:func:`raw_draws`), as the draws
    are a large share of a 50-iteration run's time; split here into the named arrays."""
    g, nf = iterations, n - n_pd
    u, bits, z = raw_draws(rng, n, d, iterations, n_pd, n_sd)
    cut = np.cumsum([n * d, g, g * n_pd, g * n])
    uu = np.split(u, cut)
    zz = np.split(z, np.cumsum([g * n_pd, g * nf]))
    return {
        "u0": uu[0].reshape(n, d),
        "r2": uu[1],
        "alpha": 1.0 - uu[2].reshape(g, n_pd),                            # (0, 1]: never a division by 0
        "a_sign": (2.0 * bits - 1.0).reshape(g, nf, d),                   # A: random +-1
        "danger": np.argsort(uu[3].reshape(g, n), axis=1)[:, :n_sd].astype(np.int64),  # ranks, no repeats
        "k": 2.0 * uu[4].reshape(g, n_sd) - 1.0,
        "d_disc": zz[0].reshape(g, n_pd),
        "d_foll": zz[1].reshape(g, nf),
        "beta": zz[2].reshape(g, n_sd, d),
    }


def ssa_loop(f_batch: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, dr: dict[str, np.ndarray],
             x0: Any, n_pd: int, st: float, epsilon: float) -> tuple[np.ndarray, float, np.ndarray, int]:
    """The SSA iterations on pre-drawn random numbers ``dr``: (x_best, f_best, history, evaluations)."""
    n = dr["u0"].shape[0]
    r_max = dr["r2"].shape[0]
    pX = initial_population(dr["u0"], lo, hi, x0)      # best-so-far positions
    pF = evaluate(f_batch, pX)                          # their fitness
    x, fit = pX.copy(), pF.copy()                       # current positions and fitness
    evals = n
    i_best = int(np.argmin(pF))
    x_best, f_best = pX[i_best].copy(), float(pF[i_best])
    history = np.empty(r_max)
    rank = np.arange(1, n + 1, dtype=float)             # p = 1 .. n
    for g in range(r_max):
        order = np.argsort(pF, kind="stable")           # rank p -> sparrow index
        x_worst = x[int(np.argmax(fit))].copy()
        # discoverers (ranks 1 .. PD)
        idx = order[:n_pd]
        if dr["r2"][g] < st:
            x[idx] = pX[idx] * np.exp(-rank[:n_pd] / (dr["alpha"][g] * r_max))[:, None]
        else:
            x[idx] = pX[idx] + dr["d_disc"][g][:, None]
        x[idx] = np.clip(x[idx], lo, hi)
        fit[idx] = evaluate(f_batch, x[idx])
        x_P = x[idx[int(np.argmin(fit[idx]))]].copy()   # the best discoverer, X_P^{g+1}
        # followers (ranks PD+1 .. n)
        idx = order[n_pd:]
        p = rank[n_pd:]
        worse = p > n / 2.0
        base = pX[idx]
        new = np.empty_like(base)
        new[worse] = dr["d_foll"][g][worse][:, None] * np.exp((x_worst - base[worse]) / (p[worse] ** 2)[:, None])
        A = dr["a_sign"][g][~worse]
        step = np.mean(np.abs(base[~worse] - x_P) * A, axis=1)   # |X - X_P| A^T (A A^T)^-1, A A^T = d
        new[~worse] = x_P + step[:, None]
        x[idx] = np.clip(new, lo, hi)
        fit[idx] = evaluate(f_batch, x[idx])
        evals += n
        # danger-aware sparrows
        i_w = int(np.argmax(fit))
        x_worst, f_worst = x[i_w].copy(), float(fit[i_w])
        idx = order[dr["danger"][g]]
        base = pX[idx]
        aware = pF[idx] > f_best
        new = np.empty_like(base)
        new[aware] = x_best + dr["beta"][g][aware] * np.abs(base[aware] - x_best)
        denom = (pF[idx][~aware] - f_worst) + epsilon
        new[~aware] = base[~aware] + (dr["k"][g][~aware] * (1.0 / denom))[:, None] * np.abs(base[~aware] - x_worst)
        x[idx] = np.clip(new, lo, hi)
        fit[idx] = evaluate(f_batch, x[idx])
        evals += idx.shape[0]
        # memories and the global best
        better = fit < pF
        pX[better], pF[better] = x[better], fit[better]
        i_best = int(np.argmin(pF))
        if pF[i_best] < f_best:
            x_best, f_best = pX[i_best].copy(), float(pF[i_best])
        history[g] = f_best
    return x_best, f_best, history, evals


def minimize_ssa(f_batch: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, *, population: int,
                 iterations: int, seed: int, x0: Any = None, **options: Any) -> OptimizeResult:
    reject_unknown("ssa", options, tuple(DEFAULTS))
    o = {**DEFAULTS, **options}
    n_pd, n_sd = counts(population, float(o["pd"]), float(o["sd"]))
    dr = draws(np.random.default_rng(seed), population, lo.shape[0], iterations, n_pd, n_sd)
    x, f, hist, evals = ssa_loop(f_batch, lo, hi, dr, x0, n_pd, float(o["st"]), float(o["epsilon"]))
    return OptimizeResult(x, f, hist, evals, "ssa", {**o, "n_discoverers": n_pd, "n_danger_aware": n_sd})
