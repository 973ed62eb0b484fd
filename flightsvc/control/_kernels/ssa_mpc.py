"""The compiled twin of the SSA-MPC-SMC outer loop (``control/ssa_mpc_smc.py``): the horizon cost of a whole
population in one call, and the SSA / GA / PSO loops of :mod:`flightsvc.optimize` around it, as numba
kernels fed the same pre-drawn random numbers (the draws of ``optimize.<method>.draws``).  Tested equal to
the readable NumPy versions in ``tests/test_ssa_mpc_smc.py``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from flightsvc.optimize import ga as ga_mod
from flightsvc.optimize import pso as pso_mod
from flightsvc.optimize import ssa as ssa_mod

NX = 6


@njit(cache=True)
def horizon_cost_batch(X, A, B, theta_prev, ref, q, r, u_lo, u_hi, y_lo, y_hi, n_c, w_pen, out):
    """``out[k]`` = J of row k of X (P, Nc * 6): the rollout of ``ssa_mpc_smc.horizon_cost``; NaN -> inf.
    Uses the model's structure (``ssa_mpc_smc.linearize``; checked by :func:`cost_args`): the position rows
    are ``x += B_pp v`` (A_pp = I, no angle terms), the angle rows ``delta = A_aa delta + B_aa omega``."""
    P = X.shape[0]
    n_p = ref.shape[0]
    th = np.empty(NX)
    eta = np.empty(NX)
    na = np.empty(3)
    for k in range(P):
        c = 0.0
        for i in range(n_c):
            for j in range(NX):
                d = X[k, i * NX + j]
                c += r[j] * d * d
        for j in range(NX):
            th[j] = theta_prev[j]
            eta[j] = 0.0
        for i in range(n_p):
            if i < n_c:
                for j in range(NX):
                    th[j] += X[k, i * NX + j]
                    hi = th[j] - u_hi[j]
                    lo = u_lo[j] - th[j]
                    if hi > 0.0:
                        c += w_pen * hi * hi
                    if lo > 0.0:
                        c += w_pen * lo * lo
            for j in range(3):
                s = eta[j]
                for m in range(3):
                    s += B[j, m] * th[m]
                eta[j] = s
                s = 0.0
                for m in range(3, NX):
                    s += A[j + 3, m] * eta[m] + B[j + 3, m] * th[m]
                na[j] = s
            for j in range(3):
                eta[j + 3] = na[j]
            for j in range(NX):
                e = eta[j] - ref[i, j]
                c += q[j] * e * e
                hi = eta[j] - y_hi[j]
                lo = y_lo[j] - eta[j]
                if hi > 0.0:
                    c += w_pen * hi * hi
                if lo > 0.0:
                    c += w_pen * lo * lo
        out[k] = math.inf if math.isnan(c) else c


@njit(cache=True)
def _clip_row(x, lo, hi):
    for j in range(x.shape[0]):
        if x[j] < lo[j]:
            x[j] = lo[j]
        elif x[j] > hi[j]:
            x[j] = hi[j]


@njit(cache=True)
def _init(u0, lo, hi, x0, has_x0):
    X = np.empty(u0.shape)
    for i in range(u0.shape[0]):
        for j in range(u0.shape[1]):
            X[i, j] = lo[j] + u0[i, j] * (hi[j] - lo[j])
    if has_x0:
        X[0] = x0
        _clip_row(X[0], lo, hi)
    return X


@njit(cache=True)
def _eval_rows(X, idx, cost_args, fit):
    A, B, theta_prev, ref, q, r, u_lo, u_hi, y_lo, y_hi, n_c, w_pen = cost_args
    sub = np.empty((idx.shape[0], X.shape[1]))
    for a in range(idx.shape[0]):
        sub[a] = X[idx[a]]
    out = np.empty(idx.shape[0])
    horizon_cost_batch(sub, A, B, theta_prev, ref, q, r, u_lo, u_hi, y_lo, y_hi, n_c, w_pen, out)
    for a in range(idx.shape[0]):
        fit[idx[a]] = out[a]


@njit(cache=True)
def ssa_kernel(lo, hi, x0, has_x0, u0, r2, alpha, d_disc, d_foll, a_sign, danger, beta, kk, n_pd, st, eps,
               cost_args):
    """``optimize.ssa.ssa_loop`` compiled: (x_best, f_best, history)."""
    n, d = u0.shape
    r_max = r2.shape[0]
    everyone = np.arange(n)
    pX = _init(u0, lo, hi, x0, has_x0)
    pF = np.empty(n)
    _eval_rows(pX, everyone, cost_args, pF)
    x = pX.copy()
    fit = pF.copy()
    i_best = np.argmin(pF)
    x_best = pX[i_best].copy()
    f_best = pF[i_best]
    hist = np.empty(r_max)
    for g in range(r_max):
        order = np.argsort(pF, kind="mergesort")
        x_worst = x[np.argmax(fit)].copy()
        for a in range(n_pd):
            i = order[a]
            if r2[g] < st:
                fac = math.exp(-(a + 1.0) / (alpha[g, a] * r_max))
                for j in range(d):
                    x[i, j] = pX[i, j] * fac
            else:
                for j in range(d):
                    x[i, j] = pX[i, j] + d_disc[g, a]
            _clip_row(x[i], lo, hi)
        _eval_rows(x, order[:n_pd], cost_args, fit)
        a_P = 0
        for a in range(1, n_pd):
            if fit[order[a]] < fit[order[a_P]]:
                a_P = a
        x_P = x[order[a_P]].copy()
        for a in range(n_pd, n):
            i = order[a]
            p = a + 1.0
            if p > n / 2.0:
                for j in range(d):
                    x[i, j] = d_foll[g, a - n_pd] * math.exp((x_worst[j] - pX[i, j]) / (p * p))
            else:
                s = 0.0
                for j in range(d):
                    s += abs(pX[i, j] - x_P[j]) * a_sign[g, a - n_pd, j]
                s /= d
                for j in range(d):
                    x[i, j] = x_P[j] + s
            _clip_row(x[i], lo, hi)
        _eval_rows(x, order[n_pd:], cost_args, fit)
        i_w = np.argmax(fit)
        x_worst = x[i_w].copy()
        f_worst = fit[i_w]
        idx = np.empty(danger.shape[1], dtype=np.int64)
        for m in range(danger.shape[1]):
            i = order[danger[g, m]]
            idx[m] = i
            if pF[i] > f_best:
                for j in range(d):
                    x[i, j] = x_best[j] + beta[g, m, j] * abs(pX[i, j] - x_best[j])
            else:
                f = kk[g, m] * (1.0 / ((pF[i] - f_worst) + eps))
                for j in range(d):
                    x[i, j] = pX[i, j] + f * abs(pX[i, j] - x_worst[j])
            _clip_row(x[i], lo, hi)
        _eval_rows(x, idx, cost_args, fit)
        for i in range(n):
            if fit[i] < pF[i]:
                pF[i] = fit[i]
                pX[i] = x[i]
        i_best = np.argmin(pF)
        if pF[i_best] < f_best:
            x_best = pX[i_best].copy()
            f_best = pF[i_best]
        hist[g] = f_best
    return x_best, f_best, hist


@njit(cache=True)
def pso_kernel(lo, hi, x0, has_x0, u0, r1, r2, w, c1, c2, vmax_fraction, cost_args):
    """``optimize.pso.pso_loop`` compiled."""
    n, d = u0.shape
    everyone = np.arange(n)
    X = _init(u0, lo, hi, x0, has_x0)
    V = np.zeros((n, d))
    F = np.empty(n)
    _eval_rows(X, everyone, cost_args, F)
    P = X.copy()
    PF = F.copy()
    i = np.argmin(PF)
    gx = P[i].copy()
    gf = PF[i]
    hist = np.empty(r1.shape[0])
    for g in range(r1.shape[0]):
        for k in range(n):
            for j in range(d):
                vmax = vmax_fraction * (hi[j] - lo[j])
                v = w * V[k, j] + c1 * r1[g, k, j] * (P[k, j] - X[k, j]) + c2 * r2[g, k, j] * (gx[j] - X[k, j])
                v = min(max(v, -vmax), vmax)
                V[k, j] = v
                X[k, j] = min(max(X[k, j] + v, lo[j]), hi[j])
        _eval_rows(X, everyone, cost_args, F)
        for k in range(n):
            if F[k] < PF[k]:
                PF[k] = F[k]
                P[k] = X[k]
        i = np.argmin(PF)
        if PF[i] < gf:
            gx = P[i].copy()
            gf = PF[i]
        hist[g] = gf
    return gx, gf, hist


@njit(cache=True)
def ga_kernel(lo, hi, x0, has_x0, u0, tour, cx, wd, mut, noise, pc, pm, mutation_scale, cost_args):
    """``optimize.ga.ga_loop`` compiled."""
    n, d = u0.shape
    X = _init(u0, lo, hi, x0, has_x0)
    F = np.empty(n)
    _eval_rows(X, np.arange(n), cost_args, F)
    kids_idx = np.arange(n - 1)
    hist = np.empty(cx.shape[0])
    pairs = cx.shape[1]
    par = np.empty(2 * pairs, dtype=np.int64)
    kids = np.empty((2 * pairs, d))
    for g in range(cx.shape[0]):
        for t in range(2 * pairs):
            a, b = tour[g, t, 0], tour[g, t, 1]
            par[t] = a if F[a] <= F[b] else b
        for m in range(pairs):
            w = wd[g, m] if cx[g, m] < pc else 1.0
            for j in range(d):
                xa, xb = X[par[2 * m], j], X[par[2 * m + 1], j]
                kids[2 * m, j] = w * xa + (1.0 - w) * xb
                kids[2 * m + 1, j] = (1.0 - w) * xa + w * xb
        K = np.empty((n - 1, d))
        for k in range(n - 1):
            for j in range(d):
                v = kids[k, j]
                if mut[g, k, j] < pm:
                    v = v + mutation_scale * (hi[j] - lo[j]) * noise[g, k, j]
                K[k, j] = min(max(v, lo[j]), hi[j])
        i_best = np.argmin(F)
        fk = np.empty(n - 1)
        _eval_rows(K, kids_idx, cost_args, fk)
        Xn = np.empty((n, d))
        Fn = np.empty(n)
        Xn[0] = X[i_best]
        Fn[0] = F[i_best]
        for k in range(n - 1):
            Xn[k + 1] = K[k]
            Fn[k + 1] = fk[k]
        X, F = Xn, Fn
        hist[g] = np.min(F)
    i_best = np.argmin(F)
    return X[i_best].copy(), F[i_best], hist


def cost_args(p: Any) -> tuple:
    """The kernels' cost arguments; checks the structure :func:`horizon_cost_batch` relies on."""
    A, B = np.asarray(p.A), np.asarray(p.B)
    if not (np.array_equal(A[:3, :3], np.eye(3)) and not A[:3, 3:].any() and not A[3:, :3].any()
            and not B[:3, 3:].any() and not B[3:, :3].any()):
        raise ValueError("horizon_cost_batch: the model has not the kinematic block structure it assumes")
    f = np.ascontiguousarray
    return (f(p.A, dtype=np.float64), f(p.B, dtype=np.float64), f(p.theta_prev, dtype=np.float64),
            f(p.ref, dtype=np.float64), f(p.q, dtype=np.float64), f(p.r, dtype=np.float64),
            f(p.u_lo, dtype=np.float64), f(p.u_hi, dtype=np.float64), f(p.y_lo, dtype=np.float64),
            f(p.y_hi, dtype=np.float64), int(p.n_c), float(p.w_pen))


def horizon_cost_compiled(X: np.ndarray, p: Any) -> np.ndarray:
    out = np.empty(X.shape[0])
    args = cost_args(p)
    horizon_cost_batch(np.ascontiguousarray(X, dtype=np.float64), *args, out)
    return out


def solve_compiled(method: str, p: Any, lo: np.ndarray, hi: np.ndarray, x0: np.ndarray | None, population: int,
                   iterations: int, seed: int) -> tuple[np.ndarray, float, np.ndarray]:
    """``optimize.minimize(method, horizon_cost, lo, hi, population=, iterations=, seed=, x0=)`` compiled,
    default options: (x, f, history)."""
    rng = np.random.default_rng(seed)
    n, d = population, lo.shape[0]
    args = cost_args(p)
    has_x0 = x0 is not None
    x0a = np.ascontiguousarray(x0 if has_x0 else np.zeros(d), dtype=np.float64)
    if method == "ssa":
        o = ssa_mod.DEFAULTS
        n_pd, n_sd = ssa_mod.counts(n, o["pd"], o["sd"])
        dr = ssa_mod.draws(rng, n, d, iterations, n_pd, n_sd)
        return ssa_kernel(lo, hi, x0a, has_x0, dr["u0"], dr["r2"], dr["alpha"], dr["d_disc"], dr["d_foll"],
                          dr["a_sign"], dr["danger"], dr["beta"], dr["k"], n_pd, o["st"], o["epsilon"], args)
    if method == "pso":
        o = pso_mod.DEFAULTS
        dr = pso_mod.draws(rng, n, d, iterations)
        return pso_kernel(lo, hi, x0a, has_x0, dr["u0"], dr["r1"], dr["r2"], o["w"], o["c1"], o["c2"],
                          o["vmax_fraction"], args)
    if method == "ga":
        o = ga_mod.DEFAULTS
        dr = ga_mod.draws(rng, n, d, iterations)
        return ga_kernel(lo, hi, x0a, has_x0, dr["u0"], dr["tour"], dr["cx"], dr["w"], dr["mut"], dr["noise"],
                         o["pc"], o["pm"], o["mutation_scale"], args)
    raise ValueError(f"solve_compiled: unknown method {method!r}")
