"""The PX4 v1.17 multicopter cascade as pure numba kernels (no I/O, no clock, no state hidden in globals).

Written after PX4's own libraries (``mc_pos_control/PositionControl``, ``ControlMath``,
``mc_att_control/AttitudeControl``, ``lib/rate_control``, ``control_allocator`` with
``ControlAllocationSequentialDesaturation``), on float64 arrays so that each piece is unit-testable from
Python and callable from the compiled frame loop of :mod:`simplant.core.kernels`.

Frames and signs as PX4: world NED, body FRD; the thrust setpoint ``thr_sp`` is a normalized vector in NED
(hover is about ``(0, 0, -MPC_THR_HOVER)``: up is negative z); torques are normalized (1.0 = the
allocation's full authority), collective thrust is normalized in [0, 1].

Kernel state that PX4 keeps in member variables (integrators, saturation flags) is passed in as arrays
and updated in place, so the caller owns it.

Parameter packing (float64 arrays, filled from PX4's parameters by :mod:`simplant.core.px4_params`):

* position controller ``pc``: :data:`PC_LAYOUT` (indices ``PC_*``);
* attitude controller ``ac``: :data:`AC_LAYOUT` (``[roll_p, pitch_p, yaw_p, yaw_weight, rollrate_max,
  pitchrate_max, yawrate_max]``, rad/s);
* rate controller ``rc`` (3, 6): per axis :data:`RC_LAYOUT` (``[P, I, D, FF, int_lim, k]`` with PX4's
  ``MC_*RATE_K`` already multiplied into P, I and D).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_profiles.frames import GRAVITY_M_S2, dcm_to_quat, quat_mul, quat_to_dcm
from simplant.layout import Field, Layout

__all__ = [
    "AC_LAYOUT",
    "PC_HOVER",
    "PC_LAYOUT",
    "PC_N",
    "PC_THR_MAX",
    "PC_THR_MIN",
    "PC_TILT",
    "PC_VEL_MAX_DN",
    "PC_VEL_MAX_UP",
    "PC_VEL_MAX_XY",
    "PC_XY_MARGIN",
    "PC_XY_P",
    "PC_XY_VEL_D",
    "PC_XY_VEL_I",
    "PC_XY_VEL_P",
    "PC_Z_P",
    "PC_Z_VEL_D",
    "PC_Z_VEL_I",
    "PC_Z_VEL_P",
    "RC_LAYOUT",
    "allocation_mix",
    "attitude_control",
    "bodyz_to_attitude",
    "constrain_xy",
    "desaturate_px4",
    "limit_tilt",
    "mix_px4",
    "mix_px4_ws",
    "position_control",
    "quat_from_two_vectors",
    "rate_control",
    "thrust_to_attitude",
]

FLT_EPSILON = 1.1920929e-07

PC_LAYOUT = Layout("position_control_params", [
    Field("xy_p_1_s", 1, "MPC_XY_P"),
    Field("z_p_1_s", 1, "MPC_Z_P"),
    Field("xy_vel_p_acc", 1, "MPC_XY_VEL_P_ACC"),
    Field("xy_vel_i_acc", 1, "MPC_XY_VEL_I_ACC"),
    Field("xy_vel_d_acc", 1, "MPC_XY_VEL_D_ACC"),
    Field("z_vel_p_acc", 1, "MPC_Z_VEL_P_ACC"),
    Field("z_vel_i_acc", 1, "MPC_Z_VEL_I_ACC"),
    Field("z_vel_d_acc", 1, "MPC_Z_VEL_D_ACC"),
    Field("vel_max_xy_m_s", 1, "MPC_XY_VEL_MAX"),
    Field("vel_max_up_m_s", 1, "MPC_Z_VEL_MAX_UP"),
    Field("vel_max_dn_m_s", 1, "MPC_Z_VEL_MAX_DN"),
    Field("thr_hover_norm", 1, "MPC_THR_HOVER"),
    Field("thr_min_norm", 1, "MPC_THR_MIN"),
    Field("thr_max_norm", 1, "MPC_THR_MAX"),
    Field("tilt_max_rad", 1, "MPC_TILTMAX_AIR in rad"),
    Field("thr_xy_margin_norm", 1, "MPC_THR_XY_MARG"),
])
"""The position controller's parameter vector ``pc`` (PX4 parameter in each field's doc)."""
PC_XY_P = PC_LAYOUT.offset("xy_p_1_s")
PC_Z_P = PC_LAYOUT.offset("z_p_1_s")
PC_XY_VEL_P = PC_LAYOUT.offset("xy_vel_p_acc")
PC_XY_VEL_I = PC_LAYOUT.offset("xy_vel_i_acc")
PC_XY_VEL_D = PC_LAYOUT.offset("xy_vel_d_acc")
PC_Z_VEL_P = PC_LAYOUT.offset("z_vel_p_acc")
PC_Z_VEL_I = PC_LAYOUT.offset("z_vel_i_acc")
PC_Z_VEL_D = PC_LAYOUT.offset("z_vel_d_acc")
PC_VEL_MAX_XY = PC_LAYOUT.offset("vel_max_xy_m_s")
PC_VEL_MAX_UP = PC_LAYOUT.offset("vel_max_up_m_s")
PC_VEL_MAX_DN = PC_LAYOUT.offset("vel_max_dn_m_s")
PC_HOVER = PC_LAYOUT.offset("thr_hover_norm")
PC_THR_MIN = PC_LAYOUT.offset("thr_min_norm")
PC_THR_MAX = PC_LAYOUT.offset("thr_max_norm")
PC_TILT = PC_LAYOUT.offset("tilt_max_rad")
PC_XY_MARGIN = PC_LAYOUT.offset("thr_xy_margin_norm")
PC_N = PC_LAYOUT.size()

AC_LAYOUT = Layout("attitude_control_params", [
    Field("roll_p_1_s", 1, "MC_ROLL_P"), Field("pitch_p_1_s", 1, "MC_PITCH_P"), Field("yaw_p_1_s", 1, "MC_YAW_P"),
    Field("yaw_weight", 1, "MC_YAW_WEIGHT"), Field("rollrate_max_rad_s", 1, "MC_ROLLRATE_MAX in rad/s"),
    Field("pitchrate_max_rad_s", 1, "MC_PITCHRATE_MAX in rad/s"), Field("yawrate_max_rad_s", 1, "MC_YAWRATE_MAX in rad/s"),
])
"""The attitude controller's parameter vector ``ac``."""
AC_P = AC_LAYOUT.offset("roll_p_1_s")  # 3: roll, pitch, yaw
AC_YAW_WEIGHT = AC_LAYOUT.offset("yaw_weight")
AC_RATE_MAX = AC_LAYOUT.offset("rollrate_max_rad_s")  # 3: roll, pitch, yaw
AC_N = AC_LAYOUT.size()
RC_LAYOUT = Layout("rate_control_axis_params", [
    Field("p", 1, "K * MC_*RATE_P"), Field("i", 1, "K * MC_*RATE_I"), Field("d", 1, "K * MC_*RATE_D"),
    Field("ff", 1, "MC_*RATE_FF"), Field("int_lim", 1, "MC_*_INT_LIM"), Field("k", 1, "MC_*RATE_K"),
])
"""One row (axis) of the rate controller's parameter matrix ``rc`` (3, RC_N)."""
RC_P = RC_LAYOUT.offset("p")
RC_I = RC_LAYOUT.offset("i")
RC_D = RC_LAYOUT.offset("d")
RC_FF = RC_LAYOUT.offset("ff")
RC_INT_LIM = RC_LAYOUT.offset("int_lim")
RC_K = RC_LAYOUT.offset("k")
RC_N = RC_LAYOUT.size()


# --------------------------------------------------------------------------------------------- ControlMath


@njit(cache=True)
def _add_if_not_nan(sp: float, add: float) -> float:
    """ControlMath::addIfNotNan: NaN setpoint takes the addition; a NaN addition changes nothing."""
    if math.isfinite(sp) and math.isfinite(add):
        return sp + add
    if not math.isfinite(sp):
        return add
    return sp


@njit(cache=True)
def constrain_xy(v0x: float, v0y: float, v1x: float, v1y: float, max_norm: float) -> tuple[float, float]:
    """ControlMath::constrainXY: v0 + v1 limited to ``max_norm``, keeping as much of v0 (priority) as
    possible."""
    sx = v0x + v1x
    sy = v0y + v1y
    n0 = math.hypot(v0x, v0y)
    if math.hypot(sx, sy) <= max_norm:
        return sx, sy
    if n0 >= max_norm:
        return v0x / n0 * max_norm, v0y / n0 * max_norm
    if math.hypot(v1x - v0x, v1y - v0y) < 0.001:
        return v0x / n0 * max_norm, v0y / n0 * max_norm
    n1 = math.hypot(v1x, v1y)
    if n0 < 0.001:
        return v1x / n1 * max_norm, v1y / n1 * max_norm
    ux = v1x / n1
    uy = v1y / n1
    m = ux * v0x + uy * v0y
    c = v0x * v0x + v0y * v0y - max_norm * max_norm
    s = -m + math.sqrt(m * m - c)
    return v0x + ux * s, v0y + uy * s


@njit(cache=True)
def limit_tilt(body_unit: np.ndarray, world_unit: np.ndarray, max_angle_rad: float) -> np.ndarray:
    """ControlMath::limitTilt: rotate ``body_unit`` toward ``world_unit`` so that their angle is at most
    ``max_angle_rad``."""
    dot = body_unit[0] * world_unit[0] + body_unit[1] * world_unit[1] + body_unit[2] * world_unit[2]
    angle = math.acos(min(1.0, max(-1.0, dot)))
    angle = min(angle, max_angle_rad)
    rej = body_unit - dot * world_unit
    nr2 = rej[0] * rej[0] + rej[1] * rej[1] + rej[2] * rej[2]
    if nr2 < FLT_EPSILON:
        rej[0] = 1.0
        nr2 = rej[0] * rej[0] + rej[1] * rej[1] + rej[2] * rej[2]
    rej = rej / math.sqrt(nr2)
    return math.cos(angle) * world_unit + math.sin(angle) * rej


@njit(cache=True)
def bodyz_to_attitude(body_z_ned: np.ndarray, yaw_sp_rad: float) -> np.ndarray:
    """ControlMath::bodyzToAttitude: attitude q_frd2ned whose body z axis is ``body_z_ned`` (any length)
    with heading ``yaw_sp_rad``."""
    bz = body_z_ned.copy()
    if bz[0] * bz[0] + bz[1] * bz[1] + bz[2] * bz[2] < FLT_EPSILON:
        bz[2] = 1.0
    bz = bz / math.sqrt(bz[0] * bz[0] + bz[1] * bz[1] + bz[2] * bz[2])
    yc = np.array([-math.sin(yaw_sp_rad), math.cos(yaw_sp_rad), 0.0])
    bx = np.cross(yc, bz)
    if bz[2] < 0.0:
        bx = -bx
    if abs(bz[2]) < 0.000001:
        bx[:] = 0.0
        bx[2] = 1.0
    bx = bx / math.sqrt(bx[0] * bx[0] + bx[1] * bx[1] + bx[2] * bx[2])
    by = np.cross(bz, bx)
    R = np.empty((3, 3))
    for i in range(3):
        R[i, 0] = bx[i]
        R[i, 1] = by[i]
        R[i, 2] = bz[i]
    return dcm_to_quat(R)


@njit(cache=True)
def thrust_to_attitude(thr_sp_ned: np.ndarray, yaw_sp_rad: float) -> tuple[np.ndarray, float]:
    """ControlMath::thrustToAttitude: (q_sp_frd2ned, collective thrust normalized >= 0)."""
    q = bodyz_to_attitude(-thr_sp_ned, yaw_sp_rad)
    t = math.sqrt(thr_sp_ned[0] ** 2 + thr_sp_ned[1] ** 2 + thr_sp_ned[2] ** 2)
    return q, t


# ----------------------------------------------------------------------------------------- PositionControl


@njit(cache=True)
def position_control(
    pos_ned_m: np.ndarray,
    vel_ned_m_s: np.ndarray,
    vel_dot_ned_m_s2: np.ndarray,
    pos_sp_ned_m: np.ndarray,
    vel_sp_ned_m_s: np.ndarray,
    acc_sp_ned_m_s2: np.ndarray,
    pc: np.ndarray,
    vel_int: np.ndarray,
    dt_s: float,
    out_thr_sp: np.ndarray,
    out_vel_sp: np.ndarray,
    out_acc_sp: np.ndarray,
) -> bool:
    """PositionControl::update for one period ``dt_s``.

    Setpoints may hold NaN per component as in PX4 (NaN position on an axis -> that axis is velocity
    controlled, NaN velocity too -> acceleration controlled; x and y come in pairs).  ``vel_int`` (3,) is the
    velocity integrator, updated in place.  Outputs (written in place): ``out_thr_sp`` the normalized
    thrust vector (NED), ``out_vel_sp`` and ``out_acc_sp`` the final velocity / acceleration setpoints.
    Returns False (outputs untouched or not finite) for an invalid input combination, as PX4.
    """
    # _inputValid
    valid = True
    for i in range(3):
        valid = valid and (
            math.isfinite(pos_sp_ned_m[i]) or math.isfinite(vel_sp_ned_m_s[i]) or math.isfinite(acc_sp_ned_m_s2[i])
        )
    valid = valid and (math.isfinite(pos_sp_ned_m[0]) == math.isfinite(pos_sp_ned_m[1]))
    valid = valid and (math.isfinite(vel_sp_ned_m_s[0]) == math.isfinite(vel_sp_ned_m_s[1]))
    valid = valid and (math.isfinite(acc_sp_ned_m_s2[0]) == math.isfinite(acc_sp_ned_m_s2[1]))
    for i in range(3):
        if math.isfinite(pos_sp_ned_m[i]):
            valid = valid and math.isfinite(pos_ned_m[i])
        if math.isfinite(vel_sp_ned_m_s[i]):
            valid = valid and math.isfinite(vel_ned_m_s[i]) and math.isfinite(vel_dot_ned_m_s2[i])
    if not valid:
        return False

    hover = pc[PC_HOVER]
    # _positionControl
    gp = (pc[PC_XY_P], pc[PC_XY_P], pc[PC_Z_P])
    vel_sp = np.empty(3)
    vsp_pos = np.empty(3)
    for i in range(3):
        vsp_pos[i] = (pos_sp_ned_m[i] - pos_ned_m[i]) * gp[i]
        vel_sp[i] = _add_if_not_nan(vel_sp_ned_m_s[i], vsp_pos[i])
        if not math.isfinite(vsp_pos[i]):
            vsp_pos[i] = 0.0
    vx, vy = constrain_xy(vsp_pos[0], vsp_pos[1], vel_sp[0] - vsp_pos[0], vel_sp[1] - vsp_pos[1], pc[PC_VEL_MAX_XY])
    vel_sp[0] = vx
    vel_sp[1] = vy
    vel_sp[2] = min(max(vel_sp[2], -pc[PC_VEL_MAX_UP]), pc[PC_VEL_MAX_DN])

    # _velocityControl
    vel_int[2] = min(max(vel_int[2], -GRAVITY_M_S2), GRAVITY_M_S2)
    gvp = (pc[PC_XY_VEL_P], pc[PC_XY_VEL_P], pc[PC_Z_VEL_P])
    gvi = (pc[PC_XY_VEL_I], pc[PC_XY_VEL_I], pc[PC_Z_VEL_I])
    gvd = (pc[PC_XY_VEL_D], pc[PC_XY_VEL_D], pc[PC_Z_VEL_D])
    vel_err = np.empty(3)
    acc_sp = np.empty(3)
    for i in range(3):
        vel_err[i] = vel_sp[i] - vel_ned_m_s[i]
        a = vel_err[i] * gvp[i] + vel_int[i] - vel_dot_ned_m_s2[i] * gvd[i]
        acc_sp[i] = _add_if_not_nan(acc_sp_ned_m_s2[i], a)

    # _accelerationControl (MPC_ACC_DECOUPLE default 1: vertical acceleration not used for the tilt)
    body_z = np.array([-acc_sp[0], -acc_sp[1], GRAVITY_M_S2])
    nbz = math.sqrt(body_z[0] ** 2 + body_z[1] ** 2 + body_z[2] ** 2)
    body_z = body_z / nbz
    body_z = limit_tilt(body_z, np.array([0.0, 0.0, 1.0]), pc[PC_TILT])
    thrust_ned_z = acc_sp[2] * (hover / GRAVITY_M_S2) - hover
    cos_ned_body = body_z[2]
    collective = min(thrust_ned_z / cos_ned_body, -pc[PC_THR_MIN])
    thr = body_z * collective

    lim_min = pc[PC_THR_MIN]
    lim_max = pc[PC_THR_MAX]
    # vertical anti-windup
    if (thr[2] >= -lim_min and vel_err[2] >= 0.0) or (thr[2] <= -lim_max and vel_err[2] <= 0.0):
        vel_err[2] = 0.0
    # prioritize vertical control, keep a horizontal margin
    txy = math.hypot(thr[0], thr[1])
    tmax2 = lim_max * lim_max
    alloc_h = min(txy, pc[PC_XY_MARGIN])
    tz_max2 = tmax2 - alloc_h * alloc_h
    thr[2] = max(thr[2], -math.sqrt(max(tz_max2, 0.0)))
    txy_max2 = tmax2 - thr[2] * thr[2]
    txy_max = math.sqrt(txy_max2) if txy_max2 > 0.0 else 0.0
    if txy > txy_max:
        thr[0] = thr[0] / txy * txy_max
        thr[1] = thr[1] / txy * txy_max
    # horizontal tracking anti-windup (Rundqwist)
    ax_prod = thr[0] * (GRAVITY_M_S2 / hover)
    ay_prod = thr[1] * (GRAVITY_M_S2 / hover)
    arw = 2.0 / pc[PC_XY_VEL_P]
    if acc_sp[0] ** 2 + acc_sp[1] ** 2 > ax_prod**2 + ay_prod**2:
        alx, aly = ax_prod, ay_prod
    else:
        alx, aly = acc_sp[0], acc_sp[1]
    vel_err[0] = vel_err[0] - arw * (acc_sp[0] - alx)
    vel_err[1] = vel_err[1] - arw * (acc_sp[1] - aly)
    for i in range(3):
        e = vel_err[i] if math.isfinite(vel_err[i]) else 0.0
        vel_int[i] += e * gvi[i] * dt_s

    ok = True
    for i in range(3):
        out_thr_sp[i] = thr[i]
        out_vel_sp[i] = vel_sp[i]
        out_acc_sp[i] = acc_sp[i]
        ok = ok and math.isfinite(thr[i]) and math.isfinite(acc_sp[i])
    return ok


# ----------------------------------------------------------------------------------------- AttitudeControl


@njit(cache=True)
def quat_from_two_vectors(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """matrix::Quaternion(src, dst): the shortest rotation taking ``src`` to ``dst`` (same frame)."""
    eps = 1e-5
    cr = np.cross(src, dst)
    dt = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    q = np.empty(4)
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < eps and dt < 0.0:
        a = np.abs(src)
        if a[0] < a[1]:
            ax = np.array([1.0, 0.0, 0.0]) if a[0] < a[2] else np.array([0.0, 0.0, 1.0])
        else:
            ax = np.array([0.0, 1.0, 0.0]) if a[1] < a[2] else np.array([0.0, 0.0, 1.0])
        q[0] = 0.0
        cr = np.cross(src, ax)
    else:
        q[0] = dt + math.sqrt((src[0] ** 2 + src[1] ** 2 + src[2] ** 2) * (dst[0] ** 2 + dst[1] ** 2 + dst[2] ** 2))
    q[1] = cr[0]
    q[2] = cr[1]
    q[3] = cr[2]
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    return q / n


@njit(cache=True)
def attitude_control(q_frd2ned: np.ndarray, q_sp_frd2ned: np.ndarray, yaw_rate_ff_rad_s: float, ac: np.ndarray) -> np.ndarray:
    """AttitudeControl::update: body rate setpoint (rad/s, FRD) from the attitude error.

    Tilt (reduced attitude) is prioritised, yaw mixed in with ``MC_YAW_WEIGHT``; the yaw gain is
    compensated by the weight as PX4's ``setProportionalGain``; ``yaw_rate_ff_rad_s`` (world z, NaN = none)
    is fed forward; each axis is limited to ``MC_*RATE_MAX``.
    """
    yaw_w = min(max(ac[AC_YAW_WEIGHT], 0.0), 1.0)
    kp = np.array([ac[AC_P], ac[AC_P + 1], ac[AC_P + 2]])
    if yaw_w > 1e-4:
        kp[2] = kp[2] / yaw_w
    q = q_frd2ned
    qd = q_sp_frd2ned
    R = quat_to_dcm(q)
    Rd = quat_to_dcm(qd)
    e_z = R[:, 2].copy()
    e_z_d = Rd[:, 2].copy()
    qd_red = quat_from_two_vectors(e_z, e_z_d)
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red = qd.copy()
    else:
        qd_red = quat_mul(qd_red, q)
    qinv_red = np.array([qd_red[0], -qd_red[1], -qd_red[2], -qd_red[3]])
    q_mix = quat_mul(qinv_red, qd)
    if q_mix[0] < 0.0:
        q_mix = -q_mix
    q_mix[0] = min(max(q_mix[0], -1.0), 1.0)
    q_mix[3] = min(max(q_mix[3], -1.0), 1.0)
    qyaw = np.array([math.cos(yaw_w * math.acos(q_mix[0])), 0.0, 0.0, math.sin(yaw_w * math.asin(q_mix[3]))])
    qd_mixed = quat_mul(qd_red, qyaw)
    qinv = np.array([q[0], -q[1], -q[2], -q[3]])
    qe = quat_mul(qinv, qd_mixed)
    s = 1.0 if qe[0] >= 0.0 else -1.0
    rates = np.empty(3)
    for i in range(3):
        rates[i] = 2.0 * s * qe[i + 1] * kp[i]
    if math.isfinite(yaw_rate_ff_rad_s):
        # world z expressed in body: last row of R (= last column of R^T)
        for i in range(3):
            rates[i] += R[2, i] * yaw_rate_ff_rad_s
    for i in range(3):
        lim = ac[AC_RATE_MAX + i]
        rates[i] = min(max(rates[i], -lim), lim)
    return rates


# --------------------------------------------------------------------------------------------- RateControl


@njit(cache=True)
def rate_control(
    rates_frd_rad_s: np.ndarray,
    rates_sp_frd_rad_s: np.ndarray,
    ang_accel_frd_rad_s2: np.ndarray,
    rc: np.ndarray,
    rate_int: np.ndarray,
    sat_pos: np.ndarray,
    sat_neg: np.ndarray,
    dt_s: float,
    landed: bool,
    out_torque: np.ndarray,
) -> None:
    """RateControl::update: normalized torque = P e + I + FF sp - D ang_accel (``rc`` (3, 6), see module
    docstring).  The integrator (``rate_int``, in place) stops while ``landed``, does not grow into an
    allocator saturation (``sat_pos``/``sat_neg`` flags from the previous allocation), uses PX4's I-factor
    (less integration for large errors, zero at 400 deg/s) and is clamped to ``MC_*_INT_LIM``."""
    for i in range(3):
        e = rates_sp_frd_rad_s[i] - rates_frd_rad_s[i]
        out_torque[i] = rc[i, RC_P] * e + rate_int[i] - rc[i, RC_D] * ang_accel_frd_rad_s2[i] + rc[i, RC_FF] * rates_sp_frd_rad_s[i]
        if not landed:
            if sat_pos[i]:
                e = min(e, 0.0)
            if sat_neg[i]:
                e = max(e, 0.0)
            f = e / math.radians(400.0)
            f = max(0.0, 1.0 - f * f)
            ri = rate_int[i] + f * rc[i, RC_I] * e * dt_s
            if math.isfinite(ri):
                rate_int[i] = min(max(ri, -rc[i, RC_INT_LIM]), rc[i, RC_INT_LIM])


# ------------------------------------------------------------------------------------------- allocation


def allocation_mix(effectiveness_per_norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PX4's normalized multirotor mixer from an effectiveness matrix.

    ``effectiveness_per_norm`` (4, n): rows ``[thrust up, tau_x, tau_y, tau_z]`` produced by each rotor at
    full normalized thrust (N, N m), i.e. :func:`firmware_profiles.allocation.effectiveness_matrix` times
    the rotor's max thrust.  Returns ``(mix (n, 4), scale (4,))``: columns ``[roll, pitch, yaw, thrust]``
    of the pseudo-inverse normalized like ``ControlAllocationPseudoInverse`` (roll and pitch by the same
    RMS-based factor, yaw by its largest entry, thrust by its mean magnitude), so a normalized torque of 1
    is the vehicle's full differential authority and a thrust of 1 puts every rotor at full thrust.
    ``scale`` converts a normalized control back: ``physical = normalized / scale``.
    """
    B = np.asarray(effectiveness_per_norm, dtype=float)
    P = np.linalg.pinv(B)  # (n, 4): columns thrust, tx, ty, tz
    mix = np.column_stack([P[:, 1], P[:, 2], P[:, 3], P[:, 0]])
    n_roll = int(np.sum(np.abs(mix[:, 0]) > 1e-3))
    n_pitch = int(np.sum(np.abs(mix[:, 1]) > 1e-3))
    rs = math.sqrt(float(mix[:, 0] @ mix[:, 0]) / (n_roll / 2.0)) if n_roll else 1.0
    ps = math.sqrt(float(mix[:, 1] @ mix[:, 1]) / (n_pitch / 2.0)) if n_pitch else 1.0
    scale = np.ones(4)
    scale[0] = scale[1] = max(rs, ps)
    scale[2] = float(np.max(mix[:, 2])) if np.max(mix[:, 2]) > 0 else 1.0
    nz = np.abs(mix[:, 3]) > FLT_EPSILON
    scale[3] = float(np.sum(np.abs(mix[:, 3])) / max(int(np.sum(nz)), 1))
    mixn = mix / scale
    mixn[np.abs(mixn) < 1e-3] = 0.0
    return np.ascontiguousarray(mixn), scale


@njit(cache=True)
def _desat_gain(d: np.ndarray, f: np.ndarray, lo: float, hi: float) -> float:
    k_min = 0.0
    k_max = 0.0
    for i in range(f.shape[0]):
        if abs(d[i]) < FLT_EPSILON:
            continue
        if f[i] < lo:
            k = (lo - f[i]) / d[i]
            k_min = min(k_min, k)
            k_max = max(k_max, k)
        if f[i] > hi:
            k = (hi - f[i]) / d[i]
            k_min = min(k_min, k)
            k_max = max(k_max, k)
    return k_min + k_max


@njit(cache=True)
def desaturate_px4(f: np.ndarray, d: np.ndarray, lo: float, hi: float, decrease_only: bool) -> None:
    """ControlAllocationSequentialDesaturation::desaturateActuators in place (``decrease_only``: the
    gain along ``d`` may only be negative, e.g. thrust may only be reduced)."""
    k = _desat_gain(d, f, lo, hi)
    if decrease_only and k > 0.0:
        return
    for i in range(f.shape[0]):
        f[i] += k * d[i]
    k = _desat_gain(d, f, lo, hi)
    if decrease_only and k > 0.0:
        return
    for i in range(f.shape[0]):
        f[i] += 0.5 * k * d[i]


@njit(cache=True)
def mix_px4(mix: np.ndarray, torque_norm: np.ndarray, thrust_norm: float, out_f: np.ndarray) -> None:
    """Sequential desaturation with airmode off (PX4's default ``MC_AIRMODE`` 0): roll, pitch and thrust
    first (thrust only ever reduced, then roll and pitch reduced if they alone do not fit), yaw added last
    and reduced to fit (with 15 % headroom above full, then thrust reduced).  ``out_f`` (n,) gets normalized
    rotor thrusts, clipped to [0, 1]."""
    mix_px4_ws(mix, torque_norm, thrust_norm, out_f, np.empty((4, mix.shape[0])))


@njit(cache=True)
def mix_px4_ws(mix: np.ndarray, torque_norm: np.ndarray, thrust_norm: float, out_f: np.ndarray, ws: np.ndarray) -> None:
    """:func:`mix_px4` with a caller-owned (4, n) scratch array (no allocation)."""
    n = mix.shape[0]
    d_t = ws[0]
    d_r = ws[1]
    d_p = ws[2]
    d_y = ws[3]
    for i in range(n):
        d_r[i] = mix[i, 0] * torque_norm[0]
        d_p[i] = mix[i, 1] * torque_norm[1]
        d_y[i] = mix[i, 2] * torque_norm[2]
        d_t[i] = mix[i, 3]
        out_f[i] = d_r[i] + d_p[i] + d_t[i] * thrust_norm
    desaturate_px4(out_f, d_t, 0.0, 1.0, True)
    desaturate_px4(out_f, d_r, 0.0, 1.0, False)
    desaturate_px4(out_f, d_p, 0.0, 1.0, False)
    for i in range(n):
        out_f[i] += d_y[i]
    desaturate_px4(out_f, d_y, 0.0, 1.15, False)
    desaturate_px4(out_f, d_t, 0.0, 1.0, True)
    for i in range(n):
        out_f[i] = min(max(out_f[i], 0.0), 1.0)
