"""Compiled twin of :meth:`flightsvc.control.eso_so3.EsoSo3.step` (``impl="compiled"``), tested equal to the
readable law in tests/test_eso_so3.py.  One call does the whole step: the two ESO updates (eq. 15, 33,
the discrete matrices passed in), the position law (18-24), the force limits, eq. (34)-(35) with the
filtered derivative, the attitude law (36)-(45) and the applied inputs for the next ESO step (13, 30).

Layouts (the readable controller's attributes packed; the owner keeps them, see ``EsoSo3._pack``):

* ``P`` (parameters, :data:`P_N`): gains, m, M, M^-1, limits, flags, p_C^B, M_M^B;
* ``X`` (state, :data:`X_N`): eso_p.x (3x3 row-major), eso_w.x (3x2), int p~, u_v, u_w, R_d,k-1 (9), its
  valid flag, f_act, tau_act, w_d, w_d';
* ``out`` (:data:`O_N`): thrust, torque (3), then the internals (see ``O_*``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_profiles.frames import quat_to_dcm_into
from flightsvc.estimation._kernels.eso import eso_update

# P: parameters
P_LP, P_KV, P_LQ, P_KW, P_KQ, P_M = 0, 1, 2, 3, 4, 5
P_J = 6            # M (9)
P_JINV = 15        # M^-1 (9)
P_FMAX = 24
P_TMAX = 25        # (3)
P_TILT, P_DFILT, P_LAG, P_WDD, P_KNOWN, P_TSFORM, P_G = 28, 29, 30, 31, 32, 33, 34
P_PC = 35          # p_C^B (3)
P_MM = 38          # M_M^B (9)
P_FFA = 47         # the arm's measured coupling acceleration, NED (3; zero unless arm_feedforward)
P_FFT = 50         # its coupling torque, FRD (3)
P_N = 53
# X: state
X_XP = 0           # eso_p.x (3, 3)
X_XW = 9           # eso_w.x (3, 2)
X_INT = 15
X_UV = 18
X_UW = 21
X_RDP = 24         # R_d,k-1 (9)
X_HAVE_RDP = 33
X_FACT = 34
X_TACT = 35
X_WD = 38
X_WDD = 41
X_N = 44
# out
O_F = 0
O_TAU = 1
O_PT = 4           # p~
O_RV = 7
O_DV = 10          # D^_v
O_DW = 13          # D^_w
O_BV = 16          # beta_v
O_RW = 19
O_WD = 22
O_AF = 25
O_TS = 28
O_SAT = 31         # (3) 1.0 where saturated
O_N = 34


@njit(cache=True, inline="always")
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True, inline="always")
def _mv(A, x, out):
    """out = A x (3x3, no BLAS: these are too small for it)."""
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]


@njit(cache=True, inline="always")
def _mtv(A, x, out):
    """out = A^T x."""
    for i in range(3):
        out[i] = A[0, i] * x[0] + A[1, i] * x[1] + A[2, i] * x[2]


@njit(cache=True, inline="always")
def _mtm(A, B, out):
    """out = A^T B."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]


@njit(cache=True)
def _so3_log(R, out):
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    c = max(-1.0, min(1.0, c))
    th = math.acos(c)
    v0, v1, v2 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    k = 0.5 if th < 1e-6 else th / (2.0 * math.sin(th))
    out[0], out[1], out[2] = k * v0, k * v1, k * v2


@njit(cache=True)
def pack_eso_matrices(Phi_p, Gam_p, L_p, Phi_w, Gam_w, L_w):
    """The two ESOs' discrete (Phi, Gamma, L) for one dt in one flat array (the step's ``E``)."""
    return np.concatenate((Phi_p.ravel(), Gam_p.ravel(), L_p.ravel(), Phi_w.ravel(), Gam_w.ravel(), L_w.ravel()))


E_N = 9 + 3 + 9 + 4 + 2 + 6


@njit(cache=True)
def eso_so3_step(p, v, q, w, p_d, p_d_dot, p_d_ddot, psi, dt, P, X, E, out):
    """One step (see the module); returns False on a non-finite input (nothing changed, out untouched).
    ``E``: :func:`pack_eso_matrices` for this dt."""
    Phi_p = E[0:9].reshape((3, 3))
    Gam_p = E[9:12]
    L_p = E[12:21].reshape((3, 3))
    Phi_w = E[21:25].reshape((2, 2))
    Gam_w = E[25:27]
    L_w = E[27:33].reshape((3, 2))
    ok = math.isfinite(psi) and math.isfinite(dt)
    for i in range(3):
        ok = ok and math.isfinite(p[i]) and math.isfinite(v[i]) and math.isfinite(w[i])
        ok = ok and math.isfinite(p_d[i]) and math.isfinite(p_d_dot[i]) and math.isfinite(p_d_ddot[i])
    for i in range(4):
        ok = ok and math.isfinite(q[i])
    if not ok:
        return False
    m = P[P_M]
    g = P[P_G]
    R = np.empty((3, 3))
    quat_to_dcm_into(q[0], q[1], q[2], q[3], R)
    xp = X[X_XP : X_XP + 9].reshape((3, 3))
    xw = X[X_XW : X_XW + 6].reshape((3, 2))
    if dt > 0.0:
        eso_update(xp, Phi_p, Gam_p, L_p, p, X[X_UV : X_UV + 3])  # the ESOs' own compiled update
        eso_update(xw, Phi_w, Gam_w, L_w, w, X[X_UW : X_UW + 3])
    Dv = np.empty(3)
    Dw = np.empty(3)
    for i in range(3):
        Dv[i] = xp[i, 2]
        Dw[i] = xw[i, 1]
    # position law (18)-(24); the gains are scalars times I
    lp = P[P_LP]
    known = P[P_KNOWN] != 0.0
    pt = np.empty(3)
    rv = np.empty(3)
    F = np.empty(3)
    w0, w1, w2 = w[0], w[1], w[2]
    pc0, pc1, pc2 = P[P_PC], P[P_PC + 1], P[P_PC + 2]
    a0, a1, a2 = _cross(w0, w1, w2, pc0, pc1, pc2)
    b0, b1, b2 = _cross(w0, w1, w2, a0, a1, a2)
    af = np.zeros(3)
    if known:
        for i in range(3):
            af[i] = -(R[i, 0] * b0 + R[i, 1] * b1 + R[i, 2] * b2) + P[P_FFA + i]
    for i in range(3):
        pt[i] = p[i] - p_d[i]
        X[X_INT + i] += pt[i] * dt
        vr = p_d_dot[i] - 2.0 * lp * pt[i] - lp * lp * X[X_INT + i]
        vr_dot = p_d_ddot[i] - 2.0 * lp * (v[i] - p_d_dot[i]) - lp * lp * pt[i]
        rv[i] = v[i] - vr
        F[i] = m * ((g if i == 2 else 0.0) + af[i] + P[P_KV] * rv[i] - vr_dot + Dv[i])
    # the force's limits (EsoSo3._limit_force)
    F[2] = max(F[2], 0.1 * m * g)
    h = math.hypot(F[0], F[1])
    h_max = F[2] * math.tan(P[P_TILT])
    if h > h_max:
        F[0] *= h_max / h
        F[1] *= h_max / h
    n = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2])
    if n > P[P_FMAX]:
        for i in range(3):
            F[i] *= P[P_FMAX] / n
    f = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2])
    # desired attitude (34)
    Rd = np.empty((3, 3))
    c0, c1, c2 = F[0] / f, F[1] / f, F[2] / f
    e0, e1, e2 = _cross(c0, c1, c2, math.cos(psi), math.sin(psi), 0.0)
    en = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    e0, e1, e2 = e0 / en, e1 / en, e2 / en
    d0, d1, d2 = _cross(e0, e1, e2, c0, c1, c2)
    Rd[0, 0], Rd[1, 0], Rd[2, 0] = d0, d1, d2
    Rd[0, 1], Rd[1, 1], Rd[2, 1] = e0, e1, e2
    Rd[0, 2], Rd[1, 2], Rd[2, 2] = c0, c1, c2
    # (35): w_d = [R_d^T R_d']^v, filtered
    a = 1.0 - math.exp(-P[P_DFILT] * dt) if dt > 0.0 else 0.0
    if X[X_HAVE_RDP] != 0.0 and dt > 0.0:
        Rp = X[X_RDP : X_RDP + 9].reshape((3, 3))
        D = np.empty((3, 3))
        _mtm(Rp, Rd, D)
        raw = np.empty(3)
        _so3_log(D, raw)
        for i in range(3):
            wd_new = X[X_WD + i] + a * (raw[i] / dt - X[X_WD + i])
            X[X_WDD + i] += a * ((wd_new - X[X_WD + i]) / dt - X[X_WDD + i])
            X[X_WD + i] = wd_new
    for i in range(3):
        for j in range(3):
            X[X_RDP + 3 * i + j] = Rd[i, j]
    X[X_HAVE_RDP] = 1.0
    wd = X[X_WD : X_WD + 3].copy()
    wdd = X[X_WDD : X_WDD + 3].copy() if P[P_WDD] != 0.0 else np.zeros(3)
    # attitude law (36)-(45)
    Rt = np.empty((3, 3))
    _mtm(Rd, R, Rt)
    beta0 = 0.5 * math.sqrt(max(1.0 + Rt[0, 0] + Rt[1, 1] + Rt[2, 2], 1e-12))
    bv = np.empty(3)
    bv[0] = (Rt[2, 1] - Rt[1, 2]) / (4.0 * beta0)
    bv[1] = (Rt[0, 2] - Rt[2, 0]) / (4.0 * beta0)
    bv[2] = (Rt[1, 0] - Rt[0, 1]) / (4.0 * beta0)
    RtTwd = np.empty(3)
    _mtv(Rt, wd, RtTwd)
    ew = np.empty(3)
    for i in range(3):
        ew[i] = w[i] - RtTwd[i]
    # R~' = R~ [e_w]x (37): its row i is (row i of R~) x e_w
    Rt_dot = np.empty((3, 3))
    for i in range(3):
        r0, r1, r2 = _cross(Rt[i, 0], Rt[i, 1], Rt[i, 2], ew[0], ew[1], ew[2])
        Rt_dot[i, 0], Rt_dot[i, 1], Rt_dot[i, 2] = r0, r1, r2
    lq = P[P_LQ]
    bvd = np.empty(3)
    bd0, bd1, bd2 = _cross(bv[0], bv[1], bv[2], ew[0], ew[1], ew[2])
    bvd[0] = 0.5 * (beta0 * ew[0] + bd0)
    bvd[1] = 0.5 * (beta0 * ew[1] + bd1)
    bvd[2] = 0.5 * (beta0 * ew[2] + bd2)
    wr_dot = np.empty(3)
    tmp = np.empty(3)
    _mtv(Rt_dot, wd, wr_dot)
    _mtv(Rt, wdd, tmp)
    for i in range(3):
        wr_dot[i] += tmp[i]
    rw = np.empty(3)
    for i in range(3):
        rw[i] = w[i] - (RtTwd[i] - 2.0 * lq * bv[i])
        wr_dot[i] -= 2.0 * lq * bvd[i]
    J = P[P_J : P_J + 9].reshape((3, 3))
    MM = P[P_MM : P_MM + 9].reshape((3, 3))
    mmw = np.empty(3)
    _mv(MM, w, mmw)
    x0, x1, x2 = _cross(w0, w1, w2, mmw[0], mmw[1], mmw[2])
    ts = np.zeros(3)
    if known:
        if P[P_TSFORM] == 0.0:  # (31) as printed: m p_C x R^T g
            s0, s1, s2 = _cross(pc0, pc1, pc2, m * g * R[2, 0], m * g * R[2, 1], m * g * R[2, 2])
        else:  # p_C x (f_act e3 - m R^T a_f)
            u0 = -m * (R[0, 0] * af[0] + R[1, 0] * af[1] + R[2, 0] * af[2])
            u1 = -m * (R[0, 1] * af[0] + R[1, 1] * af[1] + R[2, 1] * af[2])
            u2 = X[X_FACT] - m * (R[0, 2] * af[0] + R[1, 2] * af[1] + R[2, 2] * af[2])
            s0, s1, s2 = _cross(pc0, pc1, pc2, u0, u1, u2)
        ts[0], ts[1], ts[2] = s0 - x0 + P[P_FFT], s1 - x1 + P[P_FFT + 1], s2 - x2 + P[P_FFT + 2]
    Jw = np.empty(3)
    _mv(J, w, Jw)
    y0, y1, y2 = _cross(w0, w1, w2, Jw[0], Jw[1], Jw[2])
    gyro = np.array([y0, y1, y2])
    md = np.empty(3)
    for i in range(3):
        tmp[i] = wr_dot[i] - Dw[i]
    _mv(J, tmp, md)
    tau = np.empty(3)
    for i in range(3):
        tau[i] = md[i] + gyro[i] - P[P_KW] * rw[i] - P[P_KQ] * bv[i] - ts[i]
        lim = P[P_TMAX + i]
        tc = min(max(tau[i], -lim), lim)
        out[O_SAT + i] = 1.0 if tc != tau[i] else 0.0
        out[O_TAU + i] = tc
    # the applied inputs (13), (30) through the rotors' lag
    if P[P_LAG] > 0.0 and dt > 0.0:
        b = 1.0 - math.exp(-dt / P[P_LAG])
        X[X_FACT] += b * (f - X[X_FACT])
        for i in range(3):
            X[X_TACT + i] += b * (out[O_TAU + i] - X[X_TACT + i])
    else:
        X[X_FACT] = f
        for i in range(3):
            X[X_TACT + i] = out[O_TAU + i]
    fa = X[X_FACT]
    r = np.empty(3)
    for i in range(3):
        X[X_UV + i] = (g if i == 2 else 0.0) + af[i] - fa * R[i, 2] / m
        r[i] = X[X_TACT + i] - gyro[i] + ts[i]
    uw = np.empty(3)
    _mv(P[P_JINV : P_JINV + 9].reshape((3, 3)), r, uw)
    out[O_F] = f
    for i in range(3):
        X[X_UW + i] = uw[i]
        out[O_PT + i] = pt[i]
        out[O_RV + i] = rv[i]
        out[O_DV + i] = Dv[i]
        out[O_DW + i] = Dw[i]
        out[O_BV + i] = bv[i]
        out[O_RW + i] = rw[i]
        out[O_WD + i] = wd[i]
        out[O_AF + i] = af[i]
        out[O_TS + i] = ts[i]
    return True
