"""The LQR / LQI compiled step (the fast twin of :class:`flightsvc.control.lqr.ReferenceLq`).

One fixed-signature call per step on a packed float64 vector ``mem`` that :class:`CompiledLq` owns; the
vector's layout (the ``_LQ_*`` offsets) is known only to this module.  Tested equal to the readable law in
``control/lqr.py`` (``tests/test_control_step_identity.py``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numba import njit

from firmware_profiles.frames import GRAVITY_M_S2, flu_to_frd

from .._util import F64, clip_keep_nan, jsonable
from .packed import PackedThrustTorqueLaw
from .paper_frames import paper_inputs_kernel


@njit(cache=True)
def _lq_step_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                    ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, K, xi, params):
    """One LQR/LQI step, compiled.  ``xi`` (world-ENU integral) is updated in place.  ``params``:
    [m, max thrust, max torque x/y/z (3), integral limit, integral on, acc_ff on].  Returns
    [u1..u4 (paper, FLU), sat flags (4), error state (12), torque FRD (3)]."""
    st = paper_inputs_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m,
                             ref_vel_ned_m_s, ref_acc_ned_m_s2)
    m, tmax = params[0], params[1]
    lim = params[5]
    integral = params[6] > 0.5
    psi = st[8]
    c, s = math.cos(psi), math.sin(psi)
    ex_w, ey_w, ez = st[0] - st[12], st[1] - st[13], st[2] - st[14]
    evx_w, evy_w, evz = st[3] - st[15], st[4] - st[16], st[5] - st[17]
    u1_des = m * GRAVITY_M_S2
    phi_des = 0.0
    theta_des = 0.0
    if params[7] > 0.5:
        rax, ray, raz = st[18], st[19], st[20]
        u1_des = m * (GRAVITY_M_S2 + raz)
        theta_des = (c * rax + s * ray) / GRAVITY_M_S2
        phi_des = -(-s * rax + c * ray) / GRAVITY_M_S2
    ryaw = 0.5 * math.pi - ref_yaw_ned_rad  # ENU yaw of the reference
    dpsi = psi - ryaw
    dpsi = dpsi - 2.0 * math.pi * math.floor((dpsi + math.pi) / (2.0 * math.pi))
    n = K.shape[1]
    e = np.zeros(n)
    e[0] = c * ex_w + s * ey_w
    e[1] = c * evx_w + s * evy_w
    e[2] = -s * ex_w + c * ey_w
    e[3] = -s * evx_w + c * evy_w
    e[4] = ez
    e[5] = evz
    e[6] = st[6] - phi_des
    e[7] = st[9]
    e[8] = st[7] - theta_des
    e[9] = st[10]
    e[10] = dpsi
    e[11] = st[11] + ref_yaw_rate_ned_rad_s  # ENU yaw rate of the reference is minus the NED one
    if integral:
        e[12] = c * xi[0] + s * xi[1]
        e[13] = -s * xi[0] + c * xi[1]
        e[14] = xi[2]
    out = np.empty(23)
    sat_any = False
    for i in range(4):
        du = 0.0
        for j in range(n):
            du += K[i, j] * e[j]
        raw = (u1_des - du) if i == 0 else -du
        lo = 0.0 if i == 0 else -params[1 + i]
        hi = tmax if i == 0 else params[1 + i]
        u = clip_keep_nan(raw, lo, hi)
        out[i] = u
        sat = u != raw
        out[4 + i] = 1.0 if sat else 0.0
        sat_any = sat_any or sat
    for j in range(12):
        out[8 + j] = e[j]
    out[20:23] = flu_to_frd(out[1:4].copy())
    if (integral and dt_s > 0.0 and not sat_any and math.isfinite(ex_w) and math.isfinite(ey_w)
            and math.isfinite(ez) and math.isfinite(dt_s)):
        xi[0] = clip_keep_nan(xi[0] - ex_w * dt_s, -lim, lim)
        xi[1] = clip_keep_nan(xi[1] - ey_w * dt_s, -lim, lim)
        xi[2] = clip_keep_nan(xi[2] - ez * dt_s, -lim, lim)
    return out


# The entry point: one fixed-signature call per step (compiled or loaded from numba's cache at import, nothing
# compiles during a flight).  Everything that persists lives in one float64 vector ``mem`` (fewer arguments to
# dispatch): [params (8), xi (3), n = K's columns, K (4 x n, C order), last step: _lq_step_kernel's 23
# outputs, all-finite flag (internals), xi after the step (3)].  The numbers are _lq_step_kernel's own.
_LQ_XI = 8
_LQ_N = 11
_LQ_K = 12
_LQ_OUT_LEN = 27


@njit(f"float64({F64}, {F64}, {F64}, {F64}, {F64}, {F64}, {F64}, float64, float64, float64, {F64}, {F64})",
      cache=True)
def _lq_step_entry(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                   ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, mem, torque_frd_out):
    """:func:`_lq_step_kernel` on ``mem``'s K, xi and params; its outputs stored in ``mem``, the FRD torque
    in ``torque_frd_out``; returns the thrust (N)."""
    n = int(mem[_LQ_N])
    params = mem[0:_LQ_XI]
    xi = mem[_LQ_XI:_LQ_XI + 3]
    K = mem[_LQ_K:_LQ_K + 4 * n].reshape((4, n))
    out = _lq_step_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                          ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, K, xi, params)
    o = _LQ_K + 4 * n
    finite = True
    for i in range(23):
        mem[o + i] = out[i]
        if i < 20 and not math.isfinite(out[i]):
            finite = False
    for i in range(3):
        mem[o + 24 + i] = xi[i]
        if params[6] > 0.5 and not math.isfinite(xi[i]):
            finite = False
    mem[o + 23] = 1.0 if finite else 0.0
    torque_frd_out[0] = out[20]
    torque_frd_out[1] = out[21]
    torque_frd_out[2] = out[22]
    return out[0]


class CompiledLq(PackedThrustTorqueLaw):
    """The compiled LQR (``integral=False``, K 4 x 12) or LQI (``integral=True``, K 4 x 15): owns ``mem``
    (limits, the integral, K, the last step's outputs).  The same interface as
    :class:`flightsvc.control.lqr.ReferenceLq`."""

    def __init__(self, K: np.ndarray, *, integral: bool, mass_kg: float, max_total_thrust_n: float,
                 max_torque_nm: Sequence[float], integral_limit: float, acc_ff: bool) -> None:
        K = np.ascontiguousarray(K, dtype=np.float64)
        n = 15 if integral else 12
        if K.shape != (4, n):
            raise ValueError(f"CompiledLq: K must be 4 x {n}, got {K.shape}")
        self._integral = bool(integral)
        o = _LQ_K + 4 * n
        self._mem = np.zeros(o + _LQ_OUT_LEN)
        self._mem[_LQ_N] = n
        self._mem[_LQ_K:o] = K.ravel()
        self._mem[0:_LQ_XI] = [mass_kg, max_total_thrust_n, *max_torque_nm, integral_limit,
                               1.0 if integral else 0.0, 1.0 if acc_ff else 0.0]
        self._entry = _lq_step_entry
        self._xi = self._memory = self._mem[_LQ_XI:_LQ_XI + 3]  # a view: the kernel updates it in place
        self._out = self._mem[o:]  # the last step's outputs (valid while _stepped)
        self._stepped = False

    @property
    def integral_enu_m_s(self) -> np.ndarray:
        """The world-ENU integral X_I of (reference - position), m s (a copy; zeros for LQR)."""
        return self._xi.copy()

    def internals(self) -> Mapping[str, Any]:
        if not self._stepped:
            return {}
        v = self._out.tolist()
        d: dict[str, Any] = {"err_state_paper": v[8:20], "u_paper": v[0:4], "sat_thrust": v[4] != 0.0,
                             "sat_torque": [v[5] != 0.0, v[6] != 0.0, v[7] != 0.0]}
        if self._integral:
            d["integral_enu_m_s"] = v[24:27]
        if v[23] != 0.0:
            return d  # all finite (the usual case, flagged by the kernel): nothing to map to None
        return jsonable(d)
