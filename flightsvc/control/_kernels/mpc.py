"""Compiled twin of :meth:`flightsvc.control.mpc.ReferenceMpc.linear_inputs`: the QP's parameter vector
``w`` (the vehicle state and the reference preview in the paper's frames, heading frame) in one call.
Tested equal to the readable NumPy form (tests/test_mpc.py).  The layout of ``w`` and ``aux`` is
``mpc.py``'s (documented there); the conversions are frames.py's."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_profiles.frames import (
    GRAVITY_M_S2,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    ned_to_enu_tuple,
    q_frd2ned_to_q_flu2enu,
    quat_to_euler,
)

from .._util import F64
from .qp import box_qp

M2 = "float64[:, ::1]"
MEM_X_I, MEM_U_PREV, MEM_HAVE_U_PREV, MEM_N = 0, 3, 7, 8
"""``mem`` layout: the world-ENU integral X_I (3), the last applied input minus U_eq (4), a flag (1)."""


@njit(cache=True)
def _wrap(a: float) -> float:
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


@njit(cache=True)
def mpc_linear_inputs(pos_ned: np.ndarray, vel_ned: np.ndarray, q_frd2ned: np.ndarray, rates_frd: np.ndarray,
                      p_ned: np.ndarray, v_ned: np.ndarray, a_ned: np.ndarray, yaw_ned: np.ndarray,
                      yaw_rate_ned: np.ndarray, X_I_enu: np.ndarray, u_prev: np.ndarray, have_u_prev: bool,
                      integral: bool, acc_ff: bool, mass_kg: float, Np: int, w: np.ndarray,
                      aux: np.ndarray) -> None:
    """Fill ``w = [X0 (n); r (3 Np, integral only); X_ref (n Np); U_ref (4 Np); U_prev (4)]`` and
    ``aux = [dp_enu (3), cos psi, sin psi, p_ref0_enu (3)]``; ``u_prev`` is set to ``U_ref(0)`` when
    ``have_u_prev`` is false.  Rows of the preview: 0..Np."""
    g = GRAVITY_M_S2
    n = 15 if integral else 12
    pe = ned_to_enu(pos_ned)
    ve = ned_to_enu(vel_ned)
    eul = quat_to_euler(q_frd2ned_to_q_flu2enu(q_frd2ned))
    om = frd_to_flu(rates_frd)
    psi = eul[2]
    c, s = math.cos(psi), math.sin(psi)
    p0 = ned_to_enu(p_ned[0])
    psi_r0 = 0.5 * math.pi - yaw_ned[0]
    # X0
    dp0, dp1, dp2 = pe[0] - p0[0], pe[1] - p0[1], pe[2] - p0[2]
    w[0] = c * dp0 + s * dp1
    w[1] = c * ve[0] + s * ve[1]
    w[2] = -s * dp0 + c * dp1
    w[3] = -s * ve[0] + c * ve[1]
    w[4] = dp2
    w[5] = ve[2]
    w[6] = eul[0]
    w[7] = om[0]
    w[8] = eul[1]
    w[9] = om[1]
    w[10] = _wrap(psi - psi_r0)
    w[11] = om[2]
    if integral:
        w[12] = c * X_I_enu[0] + s * X_I_enu[1]
        w[13] = -s * X_I_enu[0] + c * X_I_enu[1]
        w[14] = X_I_enu[2]
    nr = 3 * Np if integral else 0
    o_r = n
    o_x = n + nr
    o_u = o_x + n * Np
    o_p = o_u + 4 * Np
    psi_rel = 0.0
    psi_prev = psi_r0
    for i in range(Np + 1):
        pi_ = ned_to_enu_tuple(p_ned[i])
        vi = ned_to_enu_tuple(v_ned[i])
        ai = ned_to_enu_tuple(a_ned[i])
        dx, dy, dz = pi_[0] - p0[0], pi_[1] - p0[1], pi_[2] - p0[2]
        xh = c * dx + s * dy
        yh = -s * dx + c * dy
        psi_i = 0.5 * math.pi - yaw_ned[i]
        if i > 0:
            psi_rel += _wrap(psi_i - psi_prev)
        psi_prev = psi_i
        if integral and i < Np:
            w[o_r + 3 * i] = xh
            w[o_r + 3 * i + 1] = yh
            w[o_r + 3 * i + 2] = dz
        if i >= 1:
            b = o_x + n * (i - 1)
            for k in range(n):
                w[b + k] = 0.0
            w[b + 0] = xh
            w[b + 1] = c * vi[0] + s * vi[1]
            w[b + 2] = yh
            w[b + 3] = -s * vi[0] + c * vi[1]
            w[b + 4] = dz
            w[b + 5] = vi[2]
            w[b + 10] = psi_rel
            w[b + 11] = -yaw_rate_ned[i]
            if acc_ff:
                w[b + 8] = (c * ai[0] + s * ai[1]) / g
                w[b + 6] = -(-s * ai[0] + c * ai[1]) / g
        if i < Np:
            b = o_u + 4 * i
            w[b] = mass_kg * ai[2] if acc_ff else 0.0
            w[b + 1] = 0.0
            w[b + 2] = 0.0
            w[b + 3] = 0.0
    if not have_u_prev:
        u_prev[0] = w[o_u]
        u_prev[1] = 0.0
        u_prev[2] = 0.0
        u_prev[3] = 0.0
    for k in range(4):
        w[o_p + k] = u_prev[k]
    aux[0], aux[1], aux[2] = dp0, dp1, dp2
    aux[3], aux[4] = c, s
    aux[5], aux[6], aux[7] = p0[0], p0[1], p0[2]


@njit(f"boolean({F64}, {F64}, {F64}, {F64}, {M2}, {M2}, {M2}, {F64}, {F64}, {F64}, boolean, boolean, float64, "
      f"int64, {M2}, {F64}, {F64}, {F64})", cache=True)
def mpc_pre(pos_ned: np.ndarray, vel_ned: np.ndarray, q_frd2ned: np.ndarray, rates_frd: np.ndarray,
            p_ned: np.ndarray, v_ned: np.ndarray, a_ned: np.ndarray, yaw_ned: np.ndarray,
            yaw_rate_ned: np.ndarray, mem: np.ndarray, integral: bool, acc_ff: bool, mass_kg: float, Np: int,
            GT: np.ndarray, w: np.ndarray, aux: np.ndarray, q: np.ndarray) -> bool:
    """:func:`mpc_linear_inputs` on the packed ``mem``, then the QP's linear term ``q = G w`` (``GT`` = G
    transposed, C-contiguous); False (q not computed, ``mem`` unchanged) when ``w`` is not finite."""
    u_prev = mem[MEM_U_PREV:MEM_U_PREV + 4].copy()
    have = mem[MEM_HAVE_U_PREV] != 0.0
    mpc_linear_inputs(pos_ned, vel_ned, q_frd2ned, rates_frd, p_ned, v_ned, a_ned, yaw_ned, yaw_rate_ned,
                      mem[MEM_X_I:MEM_X_I + 3], u_prev, have, integral, acc_ff, mass_kg, Np, w, aux)
    for k in range(w.shape[0]):
        if not math.isfinite(w[k]):
            return False
    if not have:
        mem[MEM_U_PREV:MEM_U_PREV + 4] = u_prev
        mem[MEM_HAVE_U_PREV] = 1.0
    nz = q.shape[0]
    for i in range(nz):
        q[i] = 0.0
    for k in range(GT.shape[0]):  # q = G w as sum_k w_k G[:, k]: contiguous, no serial dependence
        wk = w[k]
        if wk != 0.0:
            for i in range(nz):
                q[i] += GT[k, i] * wk
    return True


@njit(f"boolean({F64}, {F64}, {F64}, {F64}, {F64}, {F64}, {F64}, float64, boolean, float64, {F64}, {F64}, "
      f"boolean[::1])", cache=True)
def mpc_post(z: np.ndarray, mem: np.ndarray, U_eq: np.ndarray, U_min: np.ndarray, U_max: np.ndarray,
             sat_tol: np.ndarray, aux: np.ndarray, dt_s: float, integral: bool, integral_limit: float,
             U: np.ndarray, torque_frd: np.ndarray, sat: np.ndarray) -> bool:
    """The first move applied: ``U = clip(U_eq + z[0:4])``, saturation flags, ``u_prev``, and the integral
    ``X_I -= dp dt`` (clamped; z frozen while the thrust saturates, x and y while the roll or pitch torque
    does, all when dt is not > 0); returns any saturation."""
    any_sat = False
    for k in range(4):
        u = U_eq[k] + z[k]
        u = U_min[k] if u < U_min[k] else U_max[k] if u > U_max[k] else u
        U[k] = u
        sat[k] = u <= U_min[k] + sat_tol[k] or u >= U_max[k] - sat_tol[k]
        any_sat = any_sat or sat[k]
        mem[MEM_U_PREV + k] = u - U_eq[k]
    mem[MEM_HAVE_U_PREV] = 1.0
    if integral and math.isfinite(dt_s) and dt_s > 0.0:
        for k in range(3):
            if (k == 2 and sat[0]) or (k < 2 and (sat[1] or sat[2])):
                continue  # the channel that moves this axis is saturated: hold its integral
            x = mem[MEM_X_I + k] - aux[k] * dt_s
            mem[MEM_X_I + k] = -integral_limit if x < -integral_limit else integral_limit if x > integral_limit \
                else x
    torque_frd[:] = flu_to_frd(U[1:4].copy())
    return any_sat


PACK_FIELDS = ("mem", "w", "aux", "q", "lb", "ub", "z", "rhs", "U_eq", "U_min", "U_max", "sat_tol", "U", "tq",
               "sat", "par")
"""The packed work vector ``ws`` of :func:`mpc_step_box` (one array, so the call has few arguments: numba's
dispatch costs ~0.5 us per argument): these fields in this order; ``lay[k]`` is field k's offset,
``lay[len(PACK_FIELDS)]`` the end.  ``par`` = [mass_kg, Np, max_iter, integral, acc_ff, integral_limit,
dt_s]; ``sat`` holds 0/1."""
PAR_MASS, PAR_NP, PAR_MAX_ITER, PAR_INTEGRAL, PAR_ACC_FF, PAR_ILIM, PAR_DT, PAR_N = 0, 1, 2, 3, 4, 5, 6, 7


@njit(f"int64({F64}, {F64}, {F64}, {F64}, {M2}, {M2}, {M2}, {F64}, {F64}, {F64}, int64[::1], int64[::1], "
      f"{M2}, {M2}, {M2})", cache=True)
def mpc_step_box(pos_ned: np.ndarray, vel_ned: np.ndarray, q_frd2ned: np.ndarray, rates_frd: np.ndarray,
                 p_ned: np.ndarray, v_ned: np.ndarray, a_ned: np.ndarray, yaw_ned: np.ndarray,
                 yaw_rate_ned: np.ndarray, ws: np.ndarray, lay: np.ndarray, iw: np.ndarray, GT: np.ndarray,
                 H: np.ndarray, L: np.ndarray) -> int:
    """One whole MPC step in one call: :func:`mpc_pre`, the box QP by :func:`.qp.box_qp` (``z`` and the
    working set ``iw[:nz]`` are its warm start; ``iw[nz:]`` is work), :func:`mpc_post`, on the packed
    ``ws`` (:data:`PACK_FIELDS`).  Returns the QP's iterations, -2 when ``w`` is not finite (nothing
    updated), -1 when the QP solver failed (``mem`` not updated)."""
    mem, w, aux, q = ws[lay[0]:lay[1]], ws[lay[1]:lay[2]], ws[lay[2]:lay[3]], ws[lay[3]:lay[4]]
    lb, ub, z, rhs = ws[lay[4]:lay[5]], ws[lay[5]:lay[6]], ws[lay[6]:lay[7]], ws[lay[7]:lay[8]]
    U_eq, U_min, U_max, sat_tol = ws[lay[8]:lay[9]], ws[lay[9]:lay[10]], ws[lay[10]:lay[11]], ws[lay[11]:lay[12]]
    U, tq, satf, par = ws[lay[12]:lay[13]], ws[lay[13]:lay[14]], ws[lay[14]:lay[15]], ws[lay[15]:lay[16]]
    integral = par[PAR_INTEGRAL] != 0.0
    if not mpc_pre(pos_ned, vel_ned, q_frd2ned, rates_frd, p_ned, v_ned, a_ned, yaw_ned, yaw_rate_ned, mem,
                   integral, par[PAR_ACC_FF] != 0.0, par[PAR_MASS], int(par[PAR_NP]), GT, w, aux, q):
        return -2
    nz = q.shape[0]
    it = box_qp(H, q, lb, ub, z, iw[:nz], iw[nz:2 * nz], rhs, L, int(par[PAR_MAX_ITER]))
    if it < 0:
        return -1
    sat = np.zeros(4, dtype=np.bool_)
    mpc_post(z, mem, U_eq, U_min, U_max, sat_tol, aux, par[PAR_DT], integral, par[PAR_ILIM], U, tq, sat)
    for k in range(4):
        satf[k] = 1.0 if sat[k] else 0.0
    return it
