"""Compiled twin of the ``cbf`` filter's QP path (:meth:`flightsvc.control.cbf.CbfFilter.safe_force` with
OSQP): the same rows (:func:`~flightsvc.control.cbf.barrier_rows`, :func:`~flightsvc.control.cbf.ecbf_rows`),
the same input box and the same fallback, solved by :func:`.qp.dual_qp_identity` in one call.  Tested equal
(1e-6) to the readable form with OSQP (tests/test_cbf.py).

One simplification, exact: every h1 row has the same direction ``g = 2 v / m`` (the paper's barrier involves
F only through v), so ``g^T F <= b_i`` for all i is the single row ``g^T F <= min_i b_i``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_profiles.frames import GRAVITY_M_S2

from .._util import F64
from .qp import dual_qp_identity

M2 = "float64[:, ::1]"
PAR_MASS, PAR_GAMMA, PAR_C3, PAR_DELTA0, PAR_DBAR, PAR_ECBF, PAR_EKP, PAR_EKD, PAR_N = range(9)
"""``par`` layout: mass_kg, gamma, c3, delta_0, d_bar, ecbf (0/1), ecbf_kp_s2, ecbf_kd_s."""
INFO_H1_MIN, INFO_PSI_MIN, INFO_TIGHTEST, INFO_H0_MIN, INFO_ITERS, INFO_N = range(6)
ST_UNTOUCHED, ST_SOLVED, ST_INFEASIBLE = 0, 1, 2
V_MIN_M_S = 1e-6


@njit(f"int64({F64}, {F64}, {F64}, {M2}, {F64}, {F64}, {F64}, {F64}, {F64}, {F64})", cache=True)
def cbf_force_qp(p: np.ndarray, v: np.ndarray, Fn: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                 par: np.ndarray, lo: np.ndarray, hi: np.ndarray, out: np.ndarray, info: np.ndarray) -> int:
    """F* = argmin 1/2 |F - Fn|^2 s.t. the h1 rows, the ECBF rows (``par[PAR_ECBF]``) and, when a barrier row
    is violated at Fn, the box ``lo <= F <= hi``.  ``out`` gets F*, ``info`` the internals
    (:data:`INFO_N` layout).  Returns ST_UNTOUCHED (no barrier row violated: F* = Fn), ST_SOLVED, or
    ST_INFEASIBLE (the paper's correction for the tightest h1 row alone, clipped to the box)."""
    g0 = GRAVITY_M_S2
    m = par[PAR_MASS]
    gamma, c3, delta0, dbar = par[PAR_GAMMA], par[PAR_C3], par[PAR_DELTA0], par[PAR_DBAR]
    ecbf = par[PAR_ECBF] != 0.0
    n = radii.shape[0]
    vv = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    gF = (2.0 / m) * (v[0] * Fn[0] + v[1] * Fn[1] + v[2] * Fn[2])
    nrow = 1 + (n if ecbf else 0) + 6
    A = np.zeros((nrow, 3))
    b = np.zeros(nrow)
    h1_min, psi_min, h0_min, k = math.inf, math.inf, math.inf, 0
    b_min = math.inf
    violated = False
    for i in range(n):
        dx, dy, dz = p[0] - centres[i, 0], p[1] - centres[i, 1], p[2] - centres[i, 2]
        dd = dx * dx + dy * dy + dz * dz
        r = radii[i]
        h1 = dd - r * r - delta0 * delta0 - vv
        bi = 2.0 * (dx * v[0] + dy * v[1] + dz * v[2]) - 2.0 * g0 * v[2] - c3 * vv - dbar * dbar / c3 + gamma * h1
        psi = bi - gF
        h1_min = min(h1_min, h1)
        if psi < psi_min:
            psi_min, k = psi, i
        b_min = min(b_min, bi)
    moving = vv >= V_MIN_M_S * V_MIN_M_S
    nr = 0
    if moving and n > 0:
        for j in range(3):
            A[0, j] = (2.0 / m) * v[j]
        b[0] = b_min
        nr = 1
        violated = psi_min < 0.0
    if ecbf:
        ekp, ekd = par[PAR_EKP], par[PAR_EKD]
        for i in range(n):
            dx, dy, dz = p[0] - centres[i, 0], p[1] - centres[i, 1], p[2] - centres[i, 2]
            dd = dx * dx + dy * dy + dz * dz
            r = radii[i]
            h0 = dd - r * r
            h0_min = min(h0_min, h0)
            A[nr, 0], A[nr, 1], A[nr, 2] = (-2.0 / m) * dx, (-2.0 / m) * dy, (-2.0 / m) * dz
            b[nr] = (2.0 * vv + 2.0 * g0 * dz + 2.0 * ekd * (dx * v[0] + dy * v[1] + dz * v[2]) + ekp * h0
                     - 2.0 * dbar * math.sqrt(dd))
            if b[nr] - (A[nr, 0] * Fn[0] + A[nr, 1] * Fn[1] + A[nr, 2] * Fn[2]) < 0.0:
                violated = True
            nr += 1
    info[INFO_H1_MIN], info[INFO_PSI_MIN], info[INFO_TIGHTEST] = h1_min, psi_min, k
    info[INFO_H0_MIN], info[INFO_ITERS] = h0_min, 0.0
    for j in range(3):
        out[j] = Fn[j]
    if not violated:
        return ST_UNTOUCHED
    for j in range(3):  # the box as rows: F_j <= hi_j, -F_j <= -lo_j
        A[nr, j] = 1.0
        b[nr] = hi[j]
        A[nr + 1, j] = -1.0
        b[nr + 1] = -lo[j]
        nr += 2
    lam = np.zeros(nr)
    W = np.zeros(3, dtype=np.int64)
    it = dual_qp_identity(Fn, A, b, nr, out, lam, W, 100)
    info[INFO_ITERS] = it
    if it >= 0:
        return ST_SOLVED
    c = m * psi_min / (2.0 * vv) if moving and psi_min < 0.0 else 0.0
    for j in range(3):
        x = Fn[j] + c * v[j]
        out[j] = lo[j] if x < lo[j] else hi[j] if x > hi[j] else x
    return ST_INFEASIBLE
