"""Unit tests of the PX4 cascade kernels (after PX4's PositionControlTest / AttitudeControlTest) and the
Crazyflie PID: directions and signs in NED/FRD, NaN handling, saturation, desaturation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.allocation import effectiveness_matrix
from firmware_profiles.frames import euler_to_quat, quat_to_dcm, quat_to_euler
from simplant.autopilot import crazyflie_pid as cf
from simplant.autopilot import px4_control as px4

NAN3 = np.full(3, np.nan)
HOVER = 0.5


def pc_params(**kw: float) -> np.ndarray:
    pc = np.zeros(px4.PC_N)
    pc[px4.PC_XY_P] = 0.95
    pc[px4.PC_Z_P] = 1.0
    pc[px4.PC_XY_VEL_P] = 1.8
    pc[px4.PC_XY_VEL_I] = 0.4
    pc[px4.PC_XY_VEL_D] = 0.2
    pc[px4.PC_Z_VEL_P] = 4.0
    pc[px4.PC_Z_VEL_I] = 2.0
    pc[px4.PC_Z_VEL_D] = 0.0
    pc[px4.PC_VEL_MAX_XY] = 12.0
    pc[px4.PC_VEL_MAX_UP] = 3.0
    pc[px4.PC_VEL_MAX_DN] = 1.5
    pc[px4.PC_HOVER] = HOVER
    pc[px4.PC_THR_MIN] = 0.12
    pc[px4.PC_THR_MAX] = 1.0
    pc[px4.PC_TILT] = math.radians(45.0)
    pc[px4.PC_XY_MARGIN] = 0.3
    for k, v in kw.items():
        pc[getattr(px4, k)] = v
    return pc


def run_pc(pos_sp, vel_sp=NAN3, acc_sp=NAN3, pos=(0, 0, 0), vel=(0, 0, 0), pc=None, vel_int=None):
    pc = pc_params() if pc is None else pc
    vel_int = np.zeros(3) if vel_int is None else vel_int
    thr = np.zeros(3)
    vsp = np.zeros(3)
    asp = np.zeros(3)
    ok = px4.position_control(
        np.asarray(pos, float), np.asarray(vel, float), np.zeros(3), np.asarray(pos_sp, float),
        np.asarray(vel_sp, float), np.asarray(acc_sp, float), pc, vel_int, 0.02, thr, vsp, asp,
    )
    return ok, thr, vsp, asp


def tilt_rad(thr: np.ndarray) -> float:
    return math.acos(-thr[2] / np.linalg.norm(thr))


# ------------------------------------------------------------------------------------- PositionControl


def test_hover_at_setpoint_gives_hover_thrust_straight_up():
    ok, thr, _, _ = run_pc((0, 0, -1), pos=(0, 0, -1))
    assert ok
    np.testing.assert_allclose(thr, [0.0, 0.0, -HOVER], atol=1e-9)


def test_setpoint_above_thrusts_up_more_than_hover():
    ok, thr, vsp, _ = run_pc((0, 0, -2))  # 2 m above (NED z negative)
    assert ok
    assert thr[2] < -HOVER  # up is negative z, and more than hover
    assert abs(thr[0]) < 1e-9 and abs(thr[1]) < 1e-9
    assert vsp[2] < 0.0


def test_setpoint_below_thrusts_less_than_hover_but_at_least_min():
    ok, thr, _, _ = run_pc((0, 0, 5))
    assert ok
    assert -HOVER < thr[2] <= -0.12 + 1e-9


def test_setpoint_north_tilts_thrust_north():
    ok, thr, _, _ = run_pc((1, 0, 0))
    assert ok
    assert thr[0] > 0.0 and abs(thr[1]) < 1e-9 and thr[2] < 0.0
    q, t = px4.thrust_to_attitude(thr, 0.0)
    roll, pitch, yaw = quat_to_euler(q)
    assert pitch < 0.0  # nose down to accelerate north
    assert abs(roll) < 1e-9 and abs(yaw) < 1e-9
    assert t == pytest.approx(np.linalg.norm(thr))


def test_setpoint_east_rolls_right():
    _ok, thr, _, _ = run_pc((0, 1, 0))
    q, _ = px4.thrust_to_attitude(thr, 0.0)
    assert quat_to_euler(q)[0] > 0.0  # right side down


def test_tilt_limited():
    ok, thr, _, _ = run_pc((100, 0, 0))
    assert ok
    assert tilt_rad(thr) <= math.radians(45.0) + 1e-6
    pc = pc_params(PC_TILT=math.radians(20.0))
    ok, thr, _, _ = run_pc((100, 0, 0), pc=pc)
    assert tilt_rad(thr) <= math.radians(20.0) + 1e-6


def test_thrust_limited_and_vertical_prioritised():
    ok, thr, vsp, _ = run_pc((0, 0, -100))
    assert ok
    assert np.linalg.norm(thr) <= 1.0 + 1e-9
    assert vsp[2] == pytest.approx(-3.0)  # MPC_Z_VEL_MAX_UP
    ok, thr, _, _ = run_pc((100, 0, -100))
    assert np.linalg.norm(thr) <= 1.0 + 1e-9
    assert -thr[2] >= math.sqrt(1.0 - 0.3**2) - 1e-6  # vertical gets all but the horizontal margin


def test_velocity_limits():
    _, _, vsp, _ = run_pc((0, 0, 100))
    assert vsp[2] == pytest.approx(1.5)
    _, _, vsp, _ = run_pc((100, 100, 0))
    assert np.hypot(vsp[0], vsp[1]) == pytest.approx(12.0)


def test_nan_position_means_velocity_control():
    ok, thr, vsp, _ = run_pc((np.nan, np.nan, np.nan), vel_sp=(1.0, 0.0, 0.0))
    assert ok
    np.testing.assert_allclose(vsp, [1.0, 0.0, 0.0])
    assert thr[0] > 0.0


def test_nan_velocity_and_position_means_acceleration_control():
    ok, thr, _, asp = run_pc(NAN3, acc_sp=(0.0, 2.0, 0.0))
    assert ok
    np.testing.assert_allclose(asp, [0.0, 2.0, 0.0])
    assert thr[1] > 0.0


def test_feed_forward_velocity_adds():
    _, _, vsp, _ = run_pc((0, 0, 0), vel_sp=(0.5, 0, 0))
    assert vsp[0] == pytest.approx(0.5)


def test_invalid_inputs_rejected_like_px4():
    assert not run_pc(NAN3)[0]  # nothing on any axis
    assert not run_pc((1.0, np.nan, 0.0))[0]  # x without y
    assert not run_pc((0, 0, 0), pos=(np.nan, 0, 0))[0]  # state invalid for a controlled axis


def test_integrator_anti_windup_vertical():
    vel_int = np.zeros(3)
    for _ in range(200):
        run_pc((0, 0, -100), vel_int=vel_int)
    assert abs(vel_int[2]) <= 9.80665 + 1e-9


# ------------------------------------------------------------------------------------- ControlMath


def test_bodyz_to_attitude_level_and_yaw():
    q = px4.bodyz_to_attitude(np.array([0.0, 0.0, 1.0]), 0.0)
    np.testing.assert_allclose(q, [1, 0, 0, 0], atol=1e-12)
    q = px4.bodyz_to_attitude(np.array([0.0, 0.0, 1.0]), math.pi / 2)
    assert quat_to_euler(q)[2] == pytest.approx(math.pi / 2)
    # body z of the result is the requested direction
    bz = np.array([0.3, -0.2, 1.0])
    q = px4.bodyz_to_attitude(bz, 0.7)
    np.testing.assert_allclose(quat_to_dcm(q)[:, 2], bz / np.linalg.norm(bz), atol=1e-12)


def test_constrain_xy_keeps_priority_vector():
    vx, vy = px4.constrain_xy(3.0, 0.0, 0.0, 4.0, 5.0)
    assert math.hypot(vx, vy) == pytest.approx(5.0)
    assert vx == pytest.approx(3.0)
    vx, vy = px4.constrain_xy(10.0, 0.0, 0.0, 4.0, 5.0)
    assert (vx, vy) == pytest.approx((5.0, 0.0))


# ------------------------------------------------------------------------------------- AttitudeControl

AC = np.array([6.5, 6.5, 2.8, 0.4, math.radians(220), math.radians(220), math.radians(200)])


@pytest.mark.parametrize(
    ("euler_sp", "axis"),
    [((0.1, 0, 0), 0), ((0, 0.1, 0), 1), ((0, 0, 0.1), 2), ((-0.1, 0, 0), 0), ((0, 0, -0.3), 2)],
)
def test_attitude_error_gives_rate_of_same_sign(euler_sp, axis):
    q = np.array([1.0, 0, 0, 0])
    q_sp = euler_to_quat(*euler_sp)
    r = px4.attitude_control(q, q_sp, np.nan, AC)
    sign = math.copysign(1.0, sum(euler_sp))
    assert r[axis] * sign > 0
    for other in {0, 1, 2} - {axis}:
        assert abs(r[other]) < 1e-9
    if axis < 2:
        assert abs(r[axis]) == pytest.approx(6.5 * 0.1, rel=0.01)
    else:
        assert abs(r[axis]) == pytest.approx(2.8 * abs(euler_sp[2]), rel=0.02)


def test_attitude_rate_limits_and_yaw_feed_forward():
    q = np.array([1.0, 0, 0, 0])
    r = px4.attitude_control(q, euler_to_quat(1.5, 0, 0), np.nan, AC)
    assert r[0] == pytest.approx(math.radians(220))
    r = px4.attitude_control(q, q, 0.5, AC)
    np.testing.assert_allclose(r, [0, 0, 0.5], atol=1e-12)


def test_attitude_yaw_weight_prioritises_tilt():
    q = np.array([1.0, 0, 0, 0])
    q_sp = euler_to_quat(0.2, 0.0, 1.0)
    r = px4.attitude_control(q, q_sp, np.nan, AC)
    assert r[0] > 0 and r[2] > 0


# ------------------------------------------------------------------------------------- RateControl

RC = np.array([[0.15, 0.2, 0.003, 0.0, 0.3, 1.0]] * 2 + [[0.2, 0.1, 0.0, 0.0, 0.3, 1.0]])


def test_rate_control_sign_and_integrator_limit():
    rate_int = np.zeros(3)
    f = np.zeros(3, dtype=np.bool_)
    tq = np.zeros(3)
    px4.rate_control(np.zeros(3), np.array([1.0, -1.0, 0.5]), np.zeros(3), RC, rate_int, f, f, 0.001, False, tq)
    assert tq[0] > 0 and tq[1] < 0 and tq[2] > 0
    for _ in range(100000):
        px4.rate_control(np.zeros(3), np.array([1.0, -1.0, 0.5]), np.zeros(3), RC, rate_int, f, f, 0.001, False, tq)
    np.testing.assert_allclose(np.abs(rate_int), 0.3)


def test_rate_integrator_frozen_when_landed_or_saturated():
    rate_int = np.zeros(3)
    f = np.zeros(3, dtype=np.bool_)
    tq = np.zeros(3)
    px4.rate_control(np.zeros(3), np.ones(3), np.zeros(3), RC, rate_int, f, f, 0.01, True, tq)
    assert np.all(rate_int == 0.0)
    t = np.ones(3, dtype=np.bool_)
    px4.rate_control(np.zeros(3), np.ones(3), np.zeros(3), RC, rate_int, t, f, 0.01, False, tq)
    assert np.all(rate_int == 0.0)
    px4.rate_control(np.zeros(3), -np.ones(3), np.zeros(3), RC, rate_int, t, f, 0.01, False, tq)
    assert np.all(rate_int < 0.0)  # unwinding out of the saturation is allowed


def test_rate_d_term_opposes_angular_acceleration():
    rate_int = np.zeros(3)
    f = np.zeros(3, dtype=np.bool_)
    tq = np.zeros(3)
    px4.rate_control(np.zeros(3), np.zeros(3), np.array([10.0, 0, 0]), RC, rate_int, f, f, 0.001, False, tq)
    assert tq[0] == pytest.approx(-0.03)


# ------------------------------------------------------------------------------------- allocation


@pytest.fixture(scope="module")
def px4_mix():
    prof = load_profile("px4_sih_quadx")
    B = np.asarray(effectiveness_matrix(prof.geometry)) * prof.plant.command.max_thrust_n
    mix, scale = px4.allocation_mix(B)
    return B, mix, scale


def wrench(B, f):
    return B @ f  # [thrust up, tx, ty, tz]


def test_allocation_unsaturated_is_exact_and_signed(px4_mix):
    B, mix, scale = px4_mix
    f = np.zeros(mix.shape[0])
    px4.mix_px4(mix, np.zeros(3), 0.5, f)
    np.testing.assert_allclose(f, 0.5)
    for axis in range(3):
        tq = np.zeros(3)
        tq[axis] = 0.1
        px4.mix_px4(mix, tq, 0.5, f)
        w = wrench(B, f)
        assert w[1 + axis] == pytest.approx(0.1 / scale[axis], rel=1e-6)
        for other in {0, 1, 2} - {axis}:
            assert abs(w[1 + other]) < 1e-9
        assert w[0] == pytest.approx(wrench(B, np.full(mix.shape[0], 0.5))[0])


def test_allocation_full_thrust_keeps_roll_reduces_thrust(px4_mix):
    B, mix, scale = px4_mix
    f = np.zeros(mix.shape[0])
    px4.mix_px4(mix, np.array([0.3, 0.0, 0.0]), 1.0, f)
    assert np.all((f >= 0.0) & (f <= 1.0))
    w = wrench(B, f)
    assert w[1] == pytest.approx(0.3 / scale[0], rel=1e-6)  # roll kept
    assert w[0] < wrench(B, np.ones(mix.shape[0]))[0]  # thrust reduced


def test_allocation_yaw_sacrificed_first(px4_mix):
    B, mix, scale = px4_mix
    f = np.zeros(mix.shape[0])
    px4.mix_px4(mix, np.array([0.4, 0.0, 1.0]), 0.5, f)
    w = wrench(B, f)
    assert w[1] == pytest.approx(0.4 / scale[0], rel=1e-6)
    assert 0.0 < w[3] < 1.0 / scale[2]
    assert np.all((f >= 0.0) & (f <= 1.0))


def test_allocation_no_thrust_increase_at_zero():
    prof = load_profile("px4_sih_quadx")
    B = np.asarray(effectiveness_matrix(prof.geometry)) * prof.plant.command.max_thrust_n
    mix, _ = px4.allocation_mix(B)
    f = np.zeros(mix.shape[0])
    px4.mix_px4(mix, np.array([0.5, 0.0, 0.0]), 0.0, f)
    # airmode off: thrust is never raised to make room, so the torque is cut
    assert np.sum(f) <= 1e-9 + 0.5 * mix.shape[0]
    assert np.all(f >= 0.0)


# ------------------------------------------------------------------------------------- Crazyflie PID


def test_crazyflie_pid_signs_and_mixer():
    prof = load_profile("crazyflie21")
    g = cf.cf_gain_table(prof.autopilot.crazyflie)
    s = np.zeros((6, 2))
    r = np.zeros(3)
    cf.cf_attitude_pid(np.zeros(3), np.array([5.0, -5.0, 10.0]), g, s, 0.002, r)
    assert r[0] > 0 and r[1] < 0 and r[2] > 0
    cmd = np.zeros(3)
    cf.cf_reset(s)
    cf.cf_rate_pid(np.zeros(3), np.array([10.0, 0.0, 0.0]), g, s, 0.002, cmd)
    assert cmd[0] > 0
    assert abs(cmd[0]) <= cf.CF_INT16_MAX
    B = np.asarray(effectiveness_matrix(prof.geometry))
    signs = cf.cf_mixer_signs(B)
    for axis in range(3):
        c = np.zeros(3)
        c[axis] = 2000.0
        m = np.zeros(4)
        cf.cf_power_distribution(30000.0, c, signs, m)
        tq = B[1:] @ (m - 30000.0)
        assert tq[axis] > 0
    # M1 front-right: thrust - r/2 + p/2 + y (firmware legacy mixer)
    m = np.zeros(4)
    cf.cf_power_distribution(30000.0, np.array([1000.0, 0.0, 0.0]), signs, m)
    assert m[0] == pytest.approx(29500.0) and m[2] == pytest.approx(30500.0)


def test_crazyflie_rate_output_saturates_int16_and_motors_uint16():
    prof = load_profile("crazyflie21")
    g = cf.cf_gain_table(prof.autopilot.crazyflie)
    s = np.zeros((6, 2))
    cmd = np.zeros(3)
    cf.cf_rate_pid(np.zeros(3), np.array([1e6, -1e6, 1e6]), g, s, 0.002, cmd)
    np.testing.assert_allclose(np.abs(cmd), cf.CF_INT16_MAX)
    m = np.zeros(4)
    cf.cf_power_distribution(65000.0, cmd, cf.cf_mixer_signs(effectiveness_matrix(prof.geometry)), m)
    assert np.all((m >= 0) & (m <= 65535))
