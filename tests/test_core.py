"""VehicleCore closed loop: the PX4 baseline (onboard cascade with position setpoints) hovering and
tracking a circle under the profiles' default sensor noise, parameter changes, the other offboard
setpoint kinds, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import quat_to_euler
from firmware_profiles.mavlink_wire import dialect as mav
from simplant.autopilot.commander import PREFLIGHT_DELAY_US
from simplant.core import VehicleCore

FRAME_US = 10_000
PROFILES = ["px4_sih_quadx", "crazyflie21"]


@pytest.fixture(scope="module", params=PROFILES)
def profile(request):
    return load_profile(request.param)


def offboard_hover(profile, z: float = -1.0, seconds: float = 12.0, seed: int = 0, xy=(0.0, 0.0)) -> VehicleCore:
    core = VehicleCore(profile, seed=seed)
    core.advance(PREFLIGHT_DELAY_US + FRAME_US)
    sp = [xy[0], xy[1], z]
    core.set_position_target(sp, None, None, 0.0)
    assert core.set_mode(6, 0) == mav.MAV_RESULT_ACCEPTED
    assert core.arm() == mav.MAV_RESULT_ACCEPTED
    for _ in range(round(seconds * 1e6 / FRAME_US)):
        core.set_position_target(sp, None, None, 0.0)
        core.advance(FRAME_US)
    return core


def test_hover_within_5cm_under_default_noise(profile):
    core = offboard_hover(profile, z=-1.0, seconds=14.0)
    assert core.sensors_enabled and profile.sensors.pos_noise_m > 0
    err = []
    est_err = []
    for _ in range(500):  # 5 s
        core.set_position_target([0.0, 0.0, -1.0], None, None, 0.0)
        core.advance(FRAME_US)
        p = core.truth()["pos_ned_m"]
        err.append(np.linalg.norm(p - [0.0, 0.0, -1.0]))
        est_err.append(np.linalg.norm(core.estimate()[0] - p))
    assert max(err) < 0.05
    # the estimate is noisy (truth + profile noise), the flight is not
    assert np.std(est_err) > 0.2 * profile.sensors.pos_noise_m


def circle_rmse(profile, seed: int = 3) -> float:
    R, v, z = 1.0, 0.5, -1.0
    core = offboard_hover(profile, z=z, seconds=12.0, seed=seed, xy=(R, 0.0))
    w = v / R
    errs = []
    n = round(2 * math.pi / w / 0.01)  # one lap after a settling lap
    for k in range(2 * n):
        t = k * 0.01
        c, s = math.cos(w * t), math.sin(w * t)
        core.set_position_target([R * c, R * s, z], [-R * w * s, R * w * c, 0.0], [-R * w * w * c, -R * w * w * s, 0.0], 0.0)
        core.advance(FRAME_US)
        if k >= n:
            tt = t + 0.01
            ref = np.array([R * math.cos(w * tt), R * math.sin(w * tt), z])
            errs.append(np.linalg.norm(core.truth()["pos_ned_m"] - ref))
    return float(np.sqrt(np.mean(np.square(errs))))


def test_tracks_circle(profile):
    rmse = circle_rmse(profile)
    print(f"circle_rmse_{profile.name}: {rmse:.4f} m")
    # px4_sih_quadx has SIH's linear drag (1 N/(m/s) on 1 kg): PX4's cascade with position + velocity +
    # acceleration feed-forward lags by the drag the velocity integrator has to learn (as PX4 SIH does).
    bound = 0.35 if profile.name == "px4_sih_quadx" else 0.08
    assert rmse < bound


def step_time_to_half(profile, xy_p: float | None) -> float:
    core = offboard_hover(profile, z=-1.0, seconds=10.0)
    if xy_p is not None:
        assert core.params.set("MPC_XY_P", xy_p).value == pytest.approx(xy_p)
    for k in range(1000):
        core.set_position_target([1.0, 0.0, -1.0], None, None, 0.0)
        core.advance(FRAME_US)
        if core.truth()["pos_ned_m"][0] > 0.5:
            return (k + 1) * 0.01
    return math.inf


def test_param_set_changes_behaviour():
    profile = load_profile("px4_sih_quadx")
    t_default = step_time_to_half(profile, None)
    t_slow = step_time_to_half(profile, 0.3)
    assert t_default < 3.0
    assert t_slow > 1.5 * t_default


def test_determinism_bit_identical():
    profile = load_profile("crazyflie21")

    def run(seed: int) -> list[np.ndarray]:
        core = offboard_hover(profile, z=-0.5, seconds=3.0, seed=seed)
        out = []
        for k in range(100):
            core.set_position_target([0.1 * math.sin(0.05 * k), 0.0, -0.5], None, None, 0.0)
            core.advance(FRAME_US if k % 3 else 7_000)  # odd frame lengths too
            out.append(np.concatenate(core.estimate() + core.imu()))
        return out

    a, b, c = run(5), run(5), run(6)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_time_is_exact_and_split_independent():
    profile = load_profile("px4_sih_quadx")
    a = VehicleCore(profile, seed=1)
    b = VehicleCore(profile, seed=1)
    a.advance(3_000_000)
    for _ in range(3000):
        b.advance(1_000)
    assert a.t_us == b.t_us == 3_000_000
    np.testing.assert_array_equal(a.truth()["pos_ned_m"], b.truth()["pos_ned_m"])


def hover_command(profile) -> float:
    """Offboard attitude/rates thrust that holds the weight: the motor command (PX4: linear SIH thrust;
    Crazyflie: 16-bit command / 65535) giving m g / n per rotor on the profile's curve."""
    return float(profile.plant.command.u_for_thrust(profile.hover_thrust_n / profile.geometry.n_rotors))


def test_attitude_target_thrust_and_tilt(profile):
    core = offboard_hover(profile, z=-1.5, seconds=10.0)
    hover = hover_command(profile)
    q_sp = np.array([math.cos(0.05), 0.0, math.sin(0.05), 0.0])  # pitch +0.1 rad (nose up)
    for _ in range(50):
        assert core.set_attitude_target(q_sp, hover)
        core.advance(FRAME_US)
    roll, pitch, _ = quat_to_euler(core.truth()["q_frd2ned"])
    assert pitch == pytest.approx(0.1, abs=0.03)
    assert abs(roll) < 0.03
    assert core.truth()["vel_ned_m_s"][0] < 0.0  # nose up: accelerates south
    z0 = core.truth()["pos_ned_m"][2]
    for _ in range(50):
        core.set_attitude_target([1.0, 0.0, 0.0, 0.0], min(1.0, hover * 1.3))
        core.advance(FRAME_US)
    assert core.truth()["pos_ned_m"][2] < z0  # more thrust than hover: climbs (z decreases)
    _q, t, _ = core.attitude_target()
    assert t == pytest.approx(min(1.0, hover * 1.3))


def test_rates_target_sign(profile):
    core = offboard_hover(profile, z=-1.5, seconds=10.0)
    hover = hover_command(profile)
    for _ in range(15):
        assert core.set_rates_target([0.5, 0.0, 0.0], hover)
        core.advance(FRAME_US)
    tr = core.truth()
    assert tr["rates_frd_rad_s"][0] == pytest.approx(0.5, abs=0.15)
    assert quat_to_euler(tr["q_frd2ned"])[0] > 0.03  # rolled right


def test_actuator_target_direct_motors(profile):
    core = VehicleCore(profile)
    core.advance(PREFLIGHT_DELAY_US + FRAME_US)
    u = np.full(profile.geometry.n_rotors, 0.95)
    assert core.set_actuator_target(u)
    core.set_mode(6, 0)
    assert core.arm() == mav.MAV_RESULT_ACCEPTED
    for _ in range(50):
        core.set_actuator_target(u)
        core.advance(FRAME_US)
    np.testing.assert_allclose(core.motor_outputs_norm(), u)
    assert core.truth()["pos_ned_m"][2] < -0.05  # full-ish thrust lifts off


def test_body_ned_velocity_rotated_by_yaw():
    profile = load_profile("px4_sih_quadx")
    core = VehicleCore(profile, seed=2)
    core.advance(PREFLIGHT_DELAY_US + FRAME_US)
    yaw = math.pi / 2
    for _ in range(2):
        core.set_position_target([0.0, 0.0, -2.0], None, None, yaw)
    core.set_mode(6, 0)
    core.arm()
    for _ in range(1000):
        core.set_position_target([0.0, 0.0, -2.0], None, None, yaw)
        core.advance(FRAME_US)
    assert quat_to_euler(core.truth()["q_frd2ned"])[2] == pytest.approx(yaw, abs=0.05)
    for _ in range(200):
        core.set_position_target(None, [1.0, 0.0, 0.0], None, 0.0, frame="body_ned")  # forward = east
        core.advance(FRAME_US)
    v = core.truth()["vel_ned_m_s"]
    assert v[1] > 0.6 and abs(v[0]) < 0.15  # (SIH drag: the velocity integrator is still catching up)


def test_telemetry_accessors(profile):
    core = offboard_hover(profile, z=-1.0, seconds=6.0)
    pos, vel, q, rates = core.estimate()
    acc, gyro = core.imu()
    assert pos.shape == vel.shape == rates.shape == acc.shape == gyro.shape == (3,)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert acc[2] == pytest.approx(-9.8, abs=1.0)  # hovering: specific force points up (-z FRD)
    p_sp, v_sp, _a_sp, yaw_sp = core.position_target()
    assert np.all(np.isfinite(v_sp)) and math.isfinite(yaw_sp)
    np.testing.assert_allclose(p_sp, [0.0, 0.0, -1.0])
    assert core.motor_outputs_norm().shape == (profile.geometry.n_rotors,)
    assert not core.landed and core.armed


def test_time_dependent_disturbance_acts_at_its_start_time():
    """A known north force step starting at 16 s pushes the hovering vehicle north, not before."""
    prof = load_profile("px4_sih_quadx")
    core = VehicleCore(prof, seed=0, disturbance="force_step:north_n=2.0,start_s=16.0")
    core.advance(PREFLIGHT_DELAY_US + FRAME_US)
    core.set_position_target([0.0, 0.0, -1.0], None, None, 0.0)
    assert core.set_mode(6, 0) == mav.MAV_RESULT_ACCEPTED
    assert core.arm() == mav.MAV_RESULT_ACCEPTED
    while core.t_us < 16_000_000:
        core.set_position_target([0.0, 0.0, -1.0], None, None, 0.0)
        core.advance(FRAME_US)
    x_before = core.truth()["pos_ned_m"][0]
    for _ in range(30):  # 0.3 s after the step: pushed north before the integrator catches up
        core.set_position_target([0.0, 0.0, -1.0], None, None, 0.0)
        core.advance(FRAME_US)
    assert abs(x_before) < 0.02
    assert core.truth()["pos_ned_m"][0] - x_before > 0.01


def test_telemetry_flat_matches_estimate_and_imu(profile):
    """The streams' fast path (one compiled call per frame) carries exactly the estimate and IMU values,
    the Euler angles of the estimated attitude and the estimated velocity in FRD."""
    from firmware_profiles.frames import rotate_ned2frd
    from simplant.core import MAG_NED_GAUSS, TEL_N

    core = offboard_hover(profile, seconds=2.0)
    core.advance(FRAME_US)
    tel = core.telemetry_flat()
    assert len(tel) == TEL_N
    pos, vel, q, rates = core.estimate()
    acc, gyro = core.imu()
    assert tel[0:13] == [*pos.tolist(), *vel.tolist(), *q.tolist(), *rates.tolist()]
    assert tel[22:28] == [*acc.tolist(), *gyro.tolist()]
    assert tel[13:16] == quat_to_euler(q).tolist()
    assert tel[16:19] == rotate_ned2frd(q, np.array(MAG_NED_GAUSS)).tolist()
    assert tel[19:22] == rotate_ned2frd(q, vel).tolist()
    # hovering: the accelerometer reads about +g upward (FRD z negative), the estimate is near the truth
    assert tel[24] == pytest.approx(-9.81, abs=1.5)
    assert np.linalg.norm(pos - core.truth()["pos_ned_m"]) < 0.1
    # cached per advance, a new sample after the next one
    assert core.telemetry_flat() is tel
    core.advance(FRAME_US)
    assert core.telemetry_flat() != tel


def test_local_position_target_fast_path_same_as_generic():
    """set_position_target_local (the server's fast path) accepts and refuses exactly what
    set_position_target(frame="local_ned") does, and the two give bit-identical flights."""
    p = load_profile("crazyflie21")
    nan, inf = math.nan, math.inf
    cases = [
        ((0.0, 0.0, -1.0), None, None, 0.0, None),
        (None, (0.5, 0.0, -0.2), None, None, 0.3),
        ((1.0, 2.0, -1.0), (0.1, 0.0, 0.0), (0.0, 0.0, 0.5), 1.0, None),
        ((nan, 0.0, -1.0), None, None, None, None),
        ((0.0, inf, -1.0), None, None, None, None),
        ((2e5, 0.0, -1.0), None, None, None, None),
        (None, (101.0, 0.0, 0.0), None, None, None),
        (None, None, (0.0, 0.0, -101.0), None, None),
        (None, None, None, 0.0, None),
        ((0.0, 0.0, -1.0), None, None, 13.0, None),
        ((0.0, 0.0, -1.0), None, None, nan, None),
        ((0.0, 0.0, -1.0), None, None, None, 51.0),
        ((0.0, 0.0, -1.0), None, None, None, nan),
    ]
    a, b = VehicleCore(p, seed=4), VehicleCore(p, seed=4)
    for c in cases:
        ra = a.set_position_target(*c, frame="local_ned")
        rb = b.set_position_target_local(*c)
        assert ra == rb, c
        assert a.rejected_setpoints == b.rejected_setpoints
        if ra:
            oa, ob = a.commander.offboard, b.commander.offboard
            for name in ("pos_ned_m", "vel_ned_m_s", "acc_ned_m_s2"):
                va, vb = getattr(oa, name), getattr(ob, name)
                assert (va is None) == (vb is None)
                if va is not None:
                    assert va.tolist() == vb.tolist()
            assert repr((oa.yaw_rad, oa.yaw_rate_rad_s)) == repr((ob.yaw_rad, ob.yaw_rate_rad_s))
    for core in (a, b):
        core.advance(PREFLIGHT_DELAY_US + FRAME_US)
        core.set_position_target((0.2, 0.0, -1.0), None, None, 0.0)
        assert core.set_mode(6, 0) == mav.MAV_RESULT_ACCEPTED
        assert core.arm() == mav.MAV_RESULT_ACCEPTED
    for _ in range(600):
        a.set_position_target((0.2, 0.0, -1.0), None, None, 0.0, frame="local_ned")
        b.set_position_target_local((0.2, 0.0, -1.0), None, None, 0.0, None)
        a.advance(FRAME_US)
        b.advance(FRAME_US)
    assert a.truth()["pos_ned_m"].tolist() == b.truth()["pos_ned_m"].tolist()
    assert a.truth()["pos_ned_m"][2] < -0.5  # it took off toward the setpoint


def test_the_same_local_setpoint_is_restamped_bit_for_bit():
    """Receiving the same LOCAL_NED setpoint again only moves its stamp on (the offboard setpoint object is
    kept, so the controllers need not reload it); any bit of difference, -0.0 against 0.0 included, or
    another setpoint in between makes a new one."""
    core = VehicleCore(load_profile("crazyflie21"), seed=1)
    sp = ((0.0, 0.0, -1.0), None, None, 0.0, None)
    assert core.set_position_target_local(*sp)
    first = core.commander.offboard
    core.advance(FRAME_US)
    assert core.set_position_target_local(*sp)
    assert core.commander.offboard is first and first.t_us == FRAME_US
    assert core.set_position_target_local((-0.0, 0.0, -1.0), None, None, 0.0, None)
    signed = core.commander.offboard
    assert signed is not first and math.copysign(1.0, signed.pos_ned_m[0]) == -1.0
    assert core.set_position_target_local((-0.0, 0.0, -1.0), None, None, 0.0, None)
    assert core.commander.offboard is signed
    assert core.set_position_target_local((-0.0, 0.0, -1.0), None, None, None, None)  # yaw now not given
    assert core.commander.offboard is not signed
    last = core.commander.offboard
    assert core.set_position_target([-0.0, 0.0, -1.0], None, None, None)  # the generic path in between
    assert core.commander.offboard is not last
    assert core.set_position_target_local((-0.0, 0.0, -1.0), None, None, None, None)
    assert core.commander.offboard is not last
    assert not core.set_position_target_local((math.nan, 0.0, -1.0), None, None, None, None)


def test_actuator_target_sequence_path_same_as_array_path():
    """set_actuator_target with a tuple or list (the server's path: scalar checks) accepts and refuses
    exactly what the array path does, with the same commands."""
    p = load_profile("crazyflie21")
    nan, inf = math.nan, math.inf
    cases = [
        (0.5, 0.5, 0.5, 0.5), [0.0, 1.0, 0.25, 0.75], (0.5, 0.5, 0.5), (0.5, 0.5, 0.5, 0.5, 0.5),
        (0.5, nan, 0.5, 0.5), (0.5, 0.5, inf, 0.5), (0.5, 0.5, 0.5, -0.1), (1.1, 0.5, 0.5, 0.5),
        [[0.5, 0.5], [0.5, 0.5]], ("0.5", "0.5", "0.5", "0.5"), (1, 0, 1, 0), (True, False, True, False),
        (-0.0, 0.0, 0.0, 0.0),
    ]
    a, b = VehicleCore(p, seed=2), VehicleCore(p, seed=2)
    for c in cases:
        ra = a.set_actuator_target(np.array(c))
        rb = b.set_actuator_target(c)
        assert ra == rb, c
        assert a.rejected_setpoints == b.rejected_setpoints
        if ra:
            ua, ub = a.commander.offboard.u_norm, b.commander.offboard.u_norm
            assert ua.dtype == ub.dtype == np.float64 and repr(ua.tolist()) == repr(ub.tolist()), c
