"""The cascaded PID's compiled step (the fast twin of :class:`flightsvc.control.pid.ReferencePid`).

One fixed-signature call per step on a packed float64 vector ``mem`` that :class:`CompiledPid` owns; the
vector's layout (the ``_PID_*`` offsets) is known only to this module.  Tested equal, bit for bit, to the
readable law in ``control/pid.py`` (``tests/test_control_step_identity.py``).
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

N_GAINS = 18
"""Gains in :class:`flightsvc.control.pid.PidGains` field order."""


@njit(cache=True)
def _pid_step_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                     ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, gains, integ, params):
    """One cascaded-PID step, compiled.  ``gains`` in :class:`PidGains` field order; ``integ`` [x, y, z
    (world ENU), roll, pitch, yaw] updated in place; ``params`` [m, max thrust, max torque (3), max tilt,
    min cos tilt, integral limit, z_acc_ff].  Returns [u1..u4 (paper, FLU), sat thrust, sat tilt,
    sat torque (3), pos error heading frame (3), attitude error (3), desired attitude (3), torque FRD (3)]."""
    st = paper_inputs_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m,
                             ref_vel_ned_m_s, ref_acc_ned_m_s2)
    (kp_x, ki_x, kd_x, kp_y, ki_y, kd_y, kp_z, ki_z, kd_z, kp_r, ki_r, kd_r, kp_p, ki_p, kd_p, kp_w, ki_w,
     kd_w) = (gains[0], gains[1], gains[2], gains[3], gains[4], gains[5], gains[6], gains[7], gains[8],
              gains[9], gains[10], gains[11], gains[12], gains[13], gains[14], gains[15], gains[16], gains[17])
    m, tmax = params[0], params[1]
    tilt, min_cos, lim = params[5], params[6], params[7]
    roll, pitch, psi = st[6], st[7], st[8]
    p, q, r = st[9], st[10], st[11]
    c, s = math.cos(psi), math.sin(psi)
    ex_w, ey_w, ez = st[12] - st[0], st[13] - st[1], st[14] - st[2]  # e = r - X (paper)
    evx_w, evy_w, evz = st[15] - st[3], st[16] - st[4], st[17] - st[5]
    ax_w, ay_w, az = st[18], st[19], st[20]
    ex, ey = c * ex_w + s * ey_w, -s * ex_w + c * ey_w  # heading frame
    evx, evy = c * evx_w + s * evy_w, -s * evx_w + c * evy_w
    ax, ay = c * ax_w + s * ay_w, -s * ax_w + c * ay_w
    ix, iy = c * integ[0] + s * integ[1], -s * integ[0] + c * integ[1]
    # altitude -> U1 (paper: m / (cos phi cos theta) (g + PID_z))
    cc = math.cos(roll) * math.cos(pitch)
    if cc < min_cos:
        cc = min_cos
    acc_z = kp_z * ez + ki_z * integ[2] + kd_z * evz
    if params[8] > 0.5:
        acc_z += az
    u1_raw = m / cc * (GRAVITY_M_S2 + acc_z)
    u1 = clip_keep_nan(u1_raw, 0.0, tmax)
    floor = 0.1 * m * GRAVITY_M_S2
    u1_div = u1 if (u1 != u1 or u1 > floor) else floor
    # x, y -> desired pitch / roll (paper; physical sign on roll: ydd = -U1/m sin(phi))
    fx = m * ax + kp_x * ex + ki_x * ix + kd_x * evx
    fy = m * ay + kp_y * ey + ki_y * iy + kd_y * evy
    theta_des_raw = fx / u1_div
    phi_des_raw = -fy / u1_div
    theta_des = clip_keep_nan(theta_des_raw, -tilt, tilt)
    phi_des = clip_keep_nan(phi_des_raw, -tilt, tilt)
    psi_des = 0.5 * math.pi - ref_yaw_ned_rad  # ENU yaw of the reference
    psi_rate_des = -ref_yaw_rate_ned_rad_s
    # attitude -> torques (FLU); derivative on measurement for roll/pitch
    ephi = phi_des - roll
    etheta = theta_des - pitch
    epsi = psi_des - psi
    epsi = epsi - 2.0 * math.pi * math.floor((epsi + math.pi) / (2.0 * math.pi))
    u2_raw = kp_r * ephi + ki_r * integ[3] - kd_r * p
    u3_raw = kp_p * etheta + ki_p * integ[4] - kd_p * q
    u4_raw = kp_w * epsi + ki_w * integ[5] + kd_w * (psi_rate_des - r)
    u2 = clip_keep_nan(u2_raw, -params[2], params[2])
    u3 = clip_keep_nan(u3_raw, -params[3], params[3])
    u4 = clip_keep_nan(u4_raw, -params[4], params[4])
    sat_thrust = u1 != u1_raw
    sat_tilt = theta_des != theta_des_raw or phi_des != phi_des_raw
    sat2, sat3, sat4 = u2 != u2_raw, u3 != u3_raw, u4 != u4_raw
    # integrators: frozen while the output they drive saturates, or on non-finite input
    if (dt_s > 0.0 and math.isfinite(dt_s) and math.isfinite(ex_w) and math.isfinite(ey_w)
            and math.isfinite(ez) and math.isfinite(ephi) and math.isfinite(etheta) and math.isfinite(epsi)):
        if not (sat_thrust or sat_tilt):
            integ[0] = clip_keep_nan(integ[0] + ex_w * dt_s, -lim, lim)
            integ[1] = clip_keep_nan(integ[1] + ey_w * dt_s, -lim, lim)
        if not sat_thrust:
            integ[2] = clip_keep_nan(integ[2] + ez * dt_s, -lim, lim)
        if not sat2:
            integ[3] = clip_keep_nan(integ[3] + ephi * dt_s, -lim, lim)
        if not sat3:
            integ[4] = clip_keep_nan(integ[4] + etheta * dt_s, -lim, lim)
        if not sat4:
            integ[5] = clip_keep_nan(integ[5] + epsi * dt_s, -lim, lim)
    out = np.empty(21)
    out[0], out[1], out[2], out[3] = u1, u2, u3, u4
    out[4] = 1.0 if sat_thrust else 0.0
    out[5] = 1.0 if sat_tilt else 0.0
    out[6] = 1.0 if sat2 else 0.0
    out[7] = 1.0 if sat3 else 0.0
    out[8] = 1.0 if sat4 else 0.0
    out[9], out[10], out[11] = ex, ey, ez
    out[12], out[13], out[14] = ephi, etheta, epsi
    out[15], out[16], out[17] = phi_des, theta_des, psi_des
    out[18:21] = flu_to_frd(out[1:4].copy())
    return out


# The entry point: one fixed-signature call per step (compiled or loaded from numba's cache at import, nothing
# compiles during a flight).  What persists lives in one float64 vector ``mem`` (fewer arguments to dispatch):
# [gains (18), integrators (6), params (9), last step: _pid_step_kernel's 21 outputs, all-finite flag
# (internals), integrators after the step (6)].  The numbers are _pid_step_kernel's own.
_PID_I = 18
_PID_P = 24
_PID_OUT = 33
_PID_MEM_LEN = _PID_OUT + 28


@njit(f"float64({F64}, {F64}, {F64}, {F64}, {F64}, {F64}, {F64}, float64, float64, float64, {F64}, {F64})",
      cache=True)
def _pid_step_entry(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                    ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, mem, torque_frd_out):
    """:func:`_pid_step_kernel` on ``mem``'s gains, integrators and params; its outputs stored in ``mem``, the
    FRD torque in ``torque_frd_out``; returns the thrust (N)."""
    gains = mem[0:_PID_I]
    integ = mem[_PID_I:_PID_P]
    params = mem[_PID_P:_PID_OUT]
    out = _pid_step_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                           ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, gains, integ,
                           params)
    o = _PID_OUT
    finite = True
    for i in range(21):
        mem[o + i] = out[i]
        if (i < 4 or 9 <= i < 18) and not math.isfinite(out[i]):
            finite = False
    for i in range(6):
        mem[o + 22 + i] = integ[i]
        if not math.isfinite(integ[i]):
            finite = False
    mem[o + 21] = 1.0 if finite else 0.0
    torque_frd_out[0] = out[18]
    torque_frd_out[1] = out[19]
    torque_frd_out[2] = out[20]
    return out[0]


class CompiledPid(PackedThrustTorqueLaw):
    """The compiled cascaded PID: owns ``mem`` (gains, integrators, limits, the last step's outputs) and
    steps it with one call.  The same interface as :class:`flightsvc.control.pid.ReferencePid`."""

    def __init__(self, gains: Sequence[float], *, mass_kg: float, max_total_thrust_n: float,
                 max_torque_nm: Sequence[float], max_tilt_rad: float, min_cos_tilt: float,
                 integral_limit: float, z_acc_ff: bool) -> None:
        if len(gains) != N_GAINS:
            raise ValueError(f"CompiledPid: need {N_GAINS} gains (PidGains order), got {len(gains)}")
        self._mem = np.zeros(_PID_MEM_LEN)
        self._mem[0:_PID_I] = gains
        self._mem[_PID_P:_PID_OUT] = [mass_kg, max_total_thrust_n, *max_torque_nm, max_tilt_rad, min_cos_tilt,
                                      integral_limit, 1.0 if z_acc_ff else 0.0]
        self._entry = _pid_step_entry
        self._integ = self._memory = self._mem[_PID_I:_PID_P]  # a view: the kernel updates it in place
        self._out = self._mem[_PID_OUT:]  # the last step's outputs (valid while _stepped)
        self._stepped = False

    @property
    def integrators(self) -> np.ndarray:
        """[x, y, z (world ENU, m s), roll, pitch, yaw (rad s)] (a copy)."""
        return self._integ.copy()

    def internals(self) -> Mapping[str, Any]:
        if not self._stepped:
            return {}
        v = self._out.tolist()
        d = {
            "err_pos_heading_m": v[9:12],
            "err_att_rad": v[12:15],
            "att_des_paper_rad": v[15:18],
            "integrators": v[22:28],
            "u_paper": v[0:4],
            "sat_thrust": v[4] != 0.0, "sat_tilt": v[5] != 0.0,
            "sat_torque": [v[6] != 0.0, v[7] != 0.0, v[8] != 0.0],
        }
        if v[21] != 0.0:
            return d  # all finite (the usual case, flagged by the kernel): nothing to map to None
        return jsonable(d)
