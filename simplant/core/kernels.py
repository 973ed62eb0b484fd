"""The VehicleCore's compiled kernels: one control period (the outer update, then the physics steps with
the inner loops interleaved), the onboard attitude estimator and the frame's telemetry.

Every packed vector is indexed through the constants of :mod:`simplant.core.layouts` (and the plant's of
:mod:`simplant.physics.rigid_body`); the period takes its fixed arrays from the arena
(:mod:`simplant.core.arena`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_profiles.frames import quat_mul, quat_to_euler, rotate_ned2frd, yaw_from_quat
from simplant.autopilot import crazyflie_pid as cf
from simplant.autopilot import px4_control as px4
from simplant.physics import rigid_body as rb

from .arena import (
    A_AC,
    A_BN,
    A_CF_GAINS,
    A_CF_S,
    A_CF_SIGNS,
    A_DV,
    A_MIX,
    A_OB,
    A_PC,
    A_PC_BASE,
    A_RC,
    A_SC,
    A_SIG,
    A_SP,
    A_ST,
    A_TEL_BUF,
    A_TEL_PAR,
    A_U_DIRECT,
    A_U_OUT,
    A_WORK,
    slot1,
    slot2,
)
from .layouts import (
    DV_ACC,
    DV_KIND,
    DV_POS,
    DV_Q,
    DV_RATES,
    DV_RESET,
    DV_THRUST,
    DV_VEL,
    DV_VMAX_DN,
    DV_VMAX_UP,
    DV_VMAX_XY,
    DV_YAW,
    DV_YAW_RATE,
    IZ_ATT,
    IZ_GYRO,
    KIND_CRAZYFLIE,
    KIND_PX4,
    MODE_ACTUATOR,
    MODE_ATTITUDE,
    MODE_OFF,
    MODE_RATES,
    OB_ACC_SP,
    OB_ALPHA_VELD,
    OB_INIT,
    OB_PC_FAIL,
    OB_POS,
    OB_POS_DT,
    OB_Q,
    OB_RATES,
    OB_THR_SP,
    OB_THRUST,
    OB_VEL,
    OB_VEL_DOT,
    OB_VEL_INT,
    OB_VEL_PREV,
    OB_VEL_SP,
    OB_YAW_SP,
    OZ_ATT,
    OZ_POS,
    OZ_RATES,
    OZ_VEL,
    SC_ALPHA_DG,
    SC_ALPHA_G,
    SC_ATT_GAIN,
    SC_DT,
    SC_K_ATT,
    SC_K_RATE,
    SC_KIND,
    SC_RAW_MAX,
    SC_RAW_MIN,
    SC_THR_FAC,
    SG_ATT,
    SG_GYRO,
    SG_POS,
    SG_VEL,
    SP_MODE,
    SP_Q,
    SP_RATES,
    SP_THRUST,
    SP_YAW_RATE_FF,
    ST_DGYRO_F,
    ST_GYRO_F,
    ST_GYRO_PREV,
    ST_INIT,
    ST_LANDED,
    ST_QEST,
    ST_RATE_INT,
    ST_RATES_SP,
    ST_SAT,
    ST_TORQUE,
    TEL_ACC,
    TEL_GYRO,
    TEL_MAG,
    TEL_POS,
    TEL_Q,
    TEL_RATES,
    TEL_RPY,
    TEL_VEL,
    TEL_VEL_FRD,
    TP_ACC_BIAS,
    TP_GYRO_BIAS,
    TP_MAG,
    TP_SIG_ACC,
    TP_SIG_ATT,
    TP_SIG_GYRO,
    TP_SIG_POS,
    TP_SIG_VEL,
    TZ_ACC,
    TZ_ATT,
    TZ_GYRO,
    TZ_POS,
    TZ_RATES,
    TZ_VEL,
)


@njit(cache=True)
def small_rot(q: np.ndarray, rv: np.ndarray) -> np.ndarray:
    """q * exp(rv / 2) (rv a rotation vector in the body frame)."""
    a = math.sqrt(rv[0] * rv[0] + rv[1] * rv[1] + rv[2] * rv[2])
    d = np.empty(4)
    if a < 1e-12:
        d[0] = 1.0
        d[1] = 0.5 * rv[0]
        d[2] = 0.5 * rv[1]
        d[3] = 0.5 * rv[2]
    else:
        s = math.sin(0.5 * a) / a
        d[0] = math.cos(0.5 * a)
        d[1] = rv[0] * s
        d[2] = rv[1] * s
        d[3] = rv[2] * s
    out = quat_mul(q, d)
    n = math.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2 + out[3] ** 2)
    return out / n



@njit(cache=True)
def tel_all(
    x: np.ndarray, z: np.ndarray, tp: np.ndarray, pp: np.ndarray, force: np.ndarray, wind: np.ndarray, landed: bool,
    out: np.ndarray,
) -> None:
    """Every telemetry value of one frame into ``out`` (:data:`TEL_N`) from the truth ``x`` and the frame's
    noise row ``z`` (``TEL_NOISE``); ``tp`` the ``TEL_PARAMS`` vector."""
    for j in range(3):
        out[TEL_POS + j] = x[rb.IX_POS + j] + tp[TP_SIG_POS] * z[TZ_POS + j]
        out[TEL_VEL + j] = x[rb.IX_VEL + j] + tp[TP_SIG_VEL] * z[TZ_VEL + j]
        out[TEL_RATES + j] = x[rb.IX_RATES + j] + tp[TP_SIG_GYRO] * z[TZ_RATES + j]
    rv = np.empty(3)
    for j in range(3):
        rv[j] = tp[TP_SIG_ATT] * z[TZ_ATT + j]
    q = small_rot(x[rb.IX_Q : rb.IX_Q + 4], rv)
    for j in range(4):
        out[TEL_Q + j] = q[j]
    rpy = quat_to_euler(q)
    mag = rotate_ned2frd(q, tp[TP_MAG : TP_MAG + 3])
    vb = rotate_ned2frd(q, out[TEL_VEL : TEL_VEL + 3])
    sf = np.empty(3)
    rb.specific_force_frd(x, pp, force, wind, landed, sf)
    for j in range(3):
        out[TEL_RPY + j] = rpy[j]
        out[TEL_MAG + j] = mag[j]
        out[TEL_VEL_FRD + j] = vb[j]
        out[TEL_ACC + j] = sf[j] + tp[TP_SIG_ACC] * z[TZ_ACC + j] + tp[TP_ACC_BIAS + j]
        out[TEL_GYRO + j] = x[rb.IX_RATES + j] + tp[TP_SIG_GYRO] * z[TZ_GYRO + j] + tp[TP_GYRO_BIAS + j]


@njit(cache=True)
def _euler_deg_into(q: np.ndarray, deg: float, out: np.ndarray) -> None:
    """``quat_to_euler(q) * deg`` into ``out`` (3,) (the same arithmetic, no allocation)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0] = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)) * deg
    s = 2.0 * (w * y - z * x)
    s = min(1.0, max(-1.0, s))
    out[1] = math.asin(s) * deg
    out[2] = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)) * deg



@njit(cache=True)
def _att_estimator_step(st: np.ndarray, x: np.ndarray, gyro: np.ndarray, nz: np.ndarray, row: int, kc: float, dt: float) -> None:
    """Complementary filter, allocation free: q_est <- q_est * exp((gyro + kc * e) dt / 2) with e the
    small-angle error toward the measurement q_meas = q_true * exp(noise / 2) (both in FRD)."""
    # measurement (first-order exp of the small noise rotation, renormalized)
    tw, tx, ty, tz = x[rb.IX_Q], x[rb.IX_Q + 1], x[rb.IX_Q + 2], x[rb.IX_Q + 3]
    hx, hy, hz = 0.5 * nz[row, IZ_ATT], 0.5 * nz[row, IZ_ATT + 1], 0.5 * nz[row, IZ_ATT + 2]
    mw = tw - tx * hx - ty * hy - tz * hz
    mx = tw * hx + tx + ty * hz - tz * hy
    my = tw * hy - tx * hz + ty + tz * hx
    mz = tw * hz + tx * hy - ty * hx + tz
    ew, ex, ey, ez = st[ST_QEST], st[ST_QEST + 1], st[ST_QEST + 2], st[ST_QEST + 3]
    # error quaternion q_est^-1 * q_meas
    dw = ew * mw + ex * mx + ey * my + ez * mz
    dx = ew * mx - ex * mw - ey * mz + ez * my
    dy = ew * my + ex * mz - ey * mw - ez * mx
    dz = ew * mz - ex * my + ey * mx - ez * mw
    sg = 2.0 if dw >= 0.0 else -2.0
    wx = (gyro[0] + kc * sg * dx) * dt * 0.5
    wy = (gyro[1] + kc * sg * dy) * dt * 0.5
    wz = (gyro[2] + kc * sg * dz) * dt * 0.5
    nw = ew - ex * wx - ey * wy - ez * wz
    nx = ew * wx + ex + ey * wz - ez * wy
    ny = ew * wy - ex * wz + ey + ez * wx
    nz_ = ew * wz + ex * wy - ey * wx + ez
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz_ * nz_)
    st[ST_QEST] = nw / n
    st[ST_QEST + 1] = nx / n
    st[ST_QEST + 2] = ny / n
    st[ST_QEST + 3] = nz_ / n


@njit(cache=True)
def _thrust_model_inverse(f: float, fac: float) -> float:
    """PX4's thrust model: normalized thrust f = (1 - fac) u + fac u^2 -> command u (THR_MDL_FAC)."""
    if fac <= 1e-6:
        return f
    b = 1.0 - fac
    return (-b + math.sqrt(max(b * b + 4.0 * fac * f, 0.0))) / (2.0 * fac)


@njit(cache=True)
def _outer_update(
    x: np.ndarray, nz: np.ndarray, sig: np.ndarray, dv: np.ndarray, pc_base: np.ndarray, pc: np.ndarray, ob: np.ndarray, sp: np.ndarray, sc: np.ndarray
) -> None:
    """One position-control period: estimate (truth + noise row ``nz`` (12,) x ``sig`` (4,)), velocity
    derivative, PX4 PositionControl + thrustToAttitude for a position directive, else the directive's
    attitude / rates / actuator setpoint, into the inner-loop setpoint vector ``sp``."""
    for j in range(3):
        ob[OB_POS + j] = x[rb.IX_POS + j] + sig[SG_POS] * nz[OZ_POS + j]
        ob[OB_VEL + j] = x[rb.IX_VEL + j] + sig[SG_VEL] * nz[OZ_VEL + j]
        ob[OB_RATES + j] = x[rb.IX_RATES + j] + sig[SG_GYRO] * nz[OZ_RATES + j]
    q = small_rot(x[rb.IX_Q : rb.IX_Q + 4], sig[SG_ATT] * nz[OZ_ATT : OZ_ATT + 3])
    for j in range(4):
        ob[OB_Q + j] = q[j]
    pdt = ob[OB_POS_DT]
    if ob[OB_INIT] < 0.5:
        for j in range(3):
            ob[OB_VEL_PREV + j] = ob[OB_VEL + j]
            ob[OB_VEL_DOT + j] = 0.0
        ob[OB_INIT] = 1.0
    a = ob[OB_ALPHA_VELD]
    for j in range(3):
        d = (ob[OB_VEL + j] - ob[OB_VEL_PREV + j]) / pdt
        ob[OB_VEL_DOT + j] += a * (d - ob[OB_VEL_DOT + j])
        ob[OB_VEL_PREV + j] = ob[OB_VEL + j]
    kind = int(dv[DV_KIND])
    vel_int = ob[OB_VEL_INT : OB_VEL_INT + 3]
    if dv[DV_RESET] > 0.5 or kind != 1:
        for j in range(3):
            vel_int[j] = 0.0
    if kind == 1:
        for j in range(pc.shape[0]):
            pc[j] = pc_base[j]
        if math.isfinite(dv[DV_VMAX_UP]):
            pc[px4.PC_VEL_MAX_UP] = min(pc[px4.PC_VEL_MAX_UP], dv[DV_VMAX_UP])
        if math.isfinite(dv[DV_VMAX_DN]):
            pc[px4.PC_VEL_MAX_DN] = min(pc[px4.PC_VEL_MAX_DN], dv[DV_VMAX_DN])
        if math.isfinite(dv[DV_VMAX_XY]):
            pc[px4.PC_VEL_MAX_XY] = min(pc[px4.PC_VEL_MAX_XY], dv[DV_VMAX_XY])
        pos = ob[OB_POS : OB_POS + 3]
        vel = ob[OB_VEL : OB_VEL + 3]
        veld = ob[OB_VEL_DOT : OB_VEL_DOT + 3]
        thr = ob[OB_THR_SP : OB_THR_SP + 3]
        vsp = ob[OB_VEL_SP : OB_VEL_SP + 3]
        asp = ob[OB_ACC_SP : OB_ACC_SP + 3]
        ok = px4.position_control(pos, vel, veld, dv[DV_POS : DV_POS + 3], dv[DV_VEL : DV_VEL + 3], dv[DV_ACC : DV_ACC + 3], pc, vel_int, pdt, thr, vsp, asp)
        if not ok:
            # PX4: invalid setpoint -> failsafe setpoint (velocity 0)
            ob[OB_PC_FAIL] += 1.0
            nan3 = np.full(3, np.nan)
            px4.position_control(pos, vel, veld, nan3, np.zeros(3), nan3, pc, vel_int, pdt, thr, vsp, asp)
        yaw_sp = dv[DV_YAW]
        if not math.isfinite(yaw_sp):
            yaw_sp = yaw_from_quat(q)
        ob[OB_YAW_SP] = yaw_sp
        q_sp, thrust = px4.thrust_to_attitude(thr, yaw_sp)
        ob[OB_THRUST] = thrust
        if int(sc[SC_KIND]) == KIND_CRAZYFLIE:
            # PX4's force-linear collective thrust -> the Crazyflie's 16-bit thrust command / 65535 through
            # PX4's thrust model (THR_MDL_FAC): f = (1 - fac) u + fac u^2
            thrust = _thrust_model_inverse(thrust, sc[SC_THR_FAC])
        sp[SP_MODE] = MODE_ATTITUDE
        for j in range(4):
            sp[SP_Q + j] = q_sp[j]
        sp[SP_THRUST] = thrust
        ys = dv[DV_YAW_RATE]
        sp[SP_YAW_RATE_FF] = ys if math.isfinite(ys) else 0.0
    elif kind == 2:
        sp[SP_MODE] = MODE_ATTITUDE
        for j in range(4):
            sp[SP_Q + j] = dv[DV_Q + j]
        sp[SP_THRUST] = dv[DV_THRUST]
        sp[SP_YAW_RATE_FF] = dv[DV_YAW_RATE]
    elif kind == 3:
        sp[SP_MODE] = MODE_RATES
        for j in range(3):
            sp[SP_RATES + j] = dv[DV_RATES + j]
        sp[SP_THRUST] = dv[DV_THRUST]
    elif kind == 4:
        sp[SP_MODE] = MODE_ACTUATOR
    else:
        sp[SP_MODE] = MODE_OFF
        sp[SP_THRUST] = 0.0



@njit(cache=True)
def control_period(
    x: np.ndarray,
    pp: np.ndarray,
    n_steps: int,
    step0: int,
    do_outer: bool,
    forces: np.ndarray,
    torques: np.ndarray,
    winds: np.ndarray,
    nz_in: np.ndarray,
    i0: int,
    nz_out: np.ndarray,
    i_out: int,
    arena: np.ndarray,
    lay: np.ndarray,
    nz_tel: np.ndarray,
    i_tel: int,
) -> bool:
    """Optionally the outer update, then ``n_steps`` physics steps with the inner loops interleaved
    (inner noise rows ``nz_in[i0 + i]``: gyro (3) and attitude (3), already scaled); the fixed arrays are
    the slots of ``arena`` (:data:`simplant.core.arena.ARENA_SLOTS`).  With ``i_tel >= 0`` (the last period of an advance) also
    the frame's telemetry (:func:`tel_all` with noise row ``nz_tel[i_tel]``) into the ``tel_buf`` slot."""
    sig = slot1(arena, lay, A_SIG)
    dv = slot1(arena, lay, A_DV)
    pc_base = slot1(arena, lay, A_PC_BASE)
    pc = slot1(arena, lay, A_PC)
    ob = slot1(arena, lay, A_OB)
    sp = slot1(arena, lay, A_SP)
    u_direct = slot1(arena, lay, A_U_DIRECT)
    sc = slot1(arena, lay, A_SC)
    ac = slot1(arena, lay, A_AC)
    rc = slot2(arena, lay, A_RC)
    mix = slot2(arena, lay, A_MIX)
    bn = slot2(arena, lay, A_BN)
    cfg = slot2(arena, lay, A_CF_GAINS)
    cf_signs = slot2(arena, lay, A_CF_SIGNS)
    st = slot1(arena, lay, A_ST)
    cf_s = slot2(arena, lay, A_CF_S)
    u_out = slot1(arena, lay, A_U_OUT)
    work = slot1(arena, lay, A_WORK)
    if do_outer:
        _outer_update(x, nz_out[i_out], sig, dv, pc_base, pc, ob, sp, sc)
    landed = _inner_steps(
        x, pp, n_steps, step0, forces, torques, winds, nz_in, i0, sp, u_direct, sc, ac, rc, mix, bn, cfg, cf_signs, st, cf_s, u_out, work
    )
    if i_tel >= 0:
        k = n_steps - 1
        tel_all(x, nz_tel[i_tel], slot1(arena, lay, A_TEL_PAR), pp, forces[k], winds[k], landed, slot1(arena, lay, A_TEL_BUF))
    return landed


@njit(cache=True)
def _inner_steps(
    x: np.ndarray,
    pp: np.ndarray,
    n_steps: int,
    step0: int,
    forces: np.ndarray,
    torques: np.ndarray,
    winds: np.ndarray,
    nz_in: np.ndarray,
    i0: int,
    sp: np.ndarray,
    u_direct: np.ndarray,
    sc: np.ndarray,
    ac: np.ndarray,
    rc: np.ndarray,
    mix: np.ndarray,
    bn: np.ndarray,
    cfg: np.ndarray,
    cf_signs: np.ndarray,
    st: np.ndarray,
    cf_s: np.ndarray,
    u_out: np.ndarray,
    work: np.ndarray,
) -> bool:
    """``n_steps`` physics steps with the inner loops interleaved; returns the physics ``landed`` flag."""
    dt = sc[SC_DT]
    k_att = int(sc[SC_K_ATT])
    k_rate = int(sc[SC_K_RATE])
    kind = int(sc[SC_KIND])
    mode = int(sp[SP_MODE])
    n = u_out.shape[0]
    ctrl_landed = st[ST_LANDED] > 0.5  # the land detector's verdict (rate integrators frozen)
    on_ground = False
    q_sp = sp[SP_Q : SP_Q + 4]
    rates_sp = st[ST_RATES_SP : ST_RATES_SP + 3]
    torque = st[ST_TORQUE : ST_TORQUE + 3]
    rate_int = st[ST_RATE_INT : ST_RATE_INT + 3]
    sat_pos = st[ST_SAT : ST_SAT + 3] > 0.5
    sat_neg = st[ST_SAT + 3 : ST_SAT + 6] > 0.5
    gyro_f = st[ST_GYRO_F : ST_GYRO_F + 3]
    dgyro_f = st[ST_DGYRO_F : ST_DGYRO_F + 3]
    gyro_prev = st[ST_GYRO_PREV : ST_GYRO_PREV + 3]
    f_rot = np.zeros(n)
    gyro = np.empty(3)
    ang_acc = np.empty(3)
    cf_cmd = np.zeros(3)
    motors = np.zeros(n)
    mix_ws = np.empty((4, n))
    cf_ws = np.empty((5, 3))  # Crazyflie scratch: attitude, its setpoint, rate sp (deg), gyro, rate sp (deg/s)
    e_deg = cf_ws[0]
    e_sp_deg = cf_ws[1]
    r_deg = cf_ws[2]
    g_deg = cf_ws[3]
    rsp_deg = cf_ws[4]
    rate_dt = dt * k_rate
    att_dt = dt * k_att
    for i in range(n_steps):
        s = step0 + i
        # gyro: truth + noise, low-passed every physics step (PX4 IMU_GYRO_CUTOFF / Crazyflie gyro LPF)
        for j in range(3):
            gyro[j] = x[rb.IX_RATES + j] + nz_in[i0 + i, IZ_GYRO + j]
        if st[ST_INIT] < 0.5:
            for j in range(3):
                gyro_f[j] = gyro[j]
                gyro_prev[j] = gyro[j]
                dgyro_f[j] = 0.0
            for j in range(4):
                st[ST_QEST + j] = x[rb.IX_Q + j]
            st[ST_INIT] = 1.0
        # onboard attitude estimate: integrate the gyro, pull toward the noisy attitude measurement
        _att_estimator_step(st, x, gyro, nz_in, i0 + i, sc[SC_ATT_GAIN], dt)
        q_est = st[ST_QEST : ST_QEST + 4]
        a_g = sc[SC_ALPHA_G]
        for j in range(3):
            gyro_f[j] += a_g * (gyro[j] - gyro_f[j])
        if mode == MODE_OFF:
            for j in range(n):
                u_out[j] = 0.0
            for j in range(3):
                rate_int[j] = 0.0
                torque[j] = 0.0
            cf.cf_reset(cf_s)
        elif mode == MODE_ACTUATOR:
            for j in range(n):
                u_out[j] = min(max(u_direct[j], 0.0), 1.0)
        elif kind == KIND_PX4:
            if mode == MODE_ATTITUDE and s % k_att == 0:
                r = px4.attitude_control(q_est, q_sp, sp[SP_YAW_RATE_FF], ac)
                for j in range(3):
                    rates_sp[j] = r[j]
            elif mode == MODE_RATES:
                for j in range(3):
                    rates_sp[j] = sp[SP_RATES + j]
            if s % k_rate == 0:
                a_dg = sc[SC_ALPHA_DG]
                for j in range(3):
                    d = (gyro_f[j] - gyro_prev[j]) / rate_dt
                    gyro_prev[j] = gyro_f[j]
                    dgyro_f[j] += a_dg * (d - dgyro_f[j])
                    ang_acc[j] = dgyro_f[j]
                px4.rate_control(gyro_f, rates_sp, ang_acc, rc, rate_int, sat_pos, sat_neg, rate_dt, ctrl_landed, torque)
                thrust = sp[SP_THRUST]
                px4.mix_px4_ws(mix, torque, thrust, f_rot, mix_ws)
                # saturation feedback for the integrators (PX4 control_allocator_status)
                for a in range(3):
                    alloc = 0.0
                    for j in range(n):
                        alloc += bn[a, j] * f_rot[j]
                    un = torque[a] - alloc
                    sat_pos[a] = un > 1e-5
                    sat_neg[a] = un < -1e-5
                    st[ST_SAT + a] = 1.0 if sat_pos[a] else 0.0
                    st[ST_SAT + 3 + a] = 1.0 if sat_neg[a] else 0.0
                fac = sc[SC_THR_FAC]
                for j in range(n):
                    u_out[j] = _thrust_model_inverse(f_rot[j], fac)
        else:  # Crazyflie PID at its own rate
            if s % k_rate == 0:
                thrust_u16 = sp[SP_THRUST] * cf.CF_UINT16_MAX
                if thrust_u16 <= 0.0:
                    cf.cf_reset(cf_s)
                    for j in range(n):
                        u_out[j] = 0.0
                else:
                    deg = 180.0 / math.pi
                    if mode == MODE_ATTITUDE:
                        _euler_deg_into(q_est, deg, e_deg)
                        _euler_deg_into(q_sp, deg, e_sp_deg)
                        cf.cf_attitude_pid(e_deg, e_sp_deg, cfg, cf_s, att_dt, r_deg)
                        for j in range(3):
                            rates_sp[j] = r_deg[j] / deg
                    else:
                        for j in range(3):
                            rates_sp[j] = sp[SP_RATES + j]
                    for j in range(3):
                        g_deg[j] = gyro_f[j] * deg
                        rsp_deg[j] = rates_sp[j] * deg
                    cf.cf_rate_pid(g_deg, rsp_deg, cfg, cf_s, rate_dt, cf_cmd)
                    for j in range(3):
                        torque[j] = cf_cmd[j] / cf.CF_INT16_MAX
                    cf.cf_power_distribution(thrust_u16, cf_cmd, cf_signs, motors)
                    span = sc[SC_RAW_MAX] - sc[SC_RAW_MIN]
                    for j in range(n):
                        u_out[j] = min(max((motors[j] - sc[SC_RAW_MIN]) / span, 0.0), 1.0)
        rb.rk4_step_ws(x, u_out, pp, forces[i], torques[i], winds[i], dt, work)
        on_ground = rb.ground_contact(x, pp)
    return on_ground


