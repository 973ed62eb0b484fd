"""Sensors: noise statistics from the profile, bias, attitude noise as a rotation, seeded determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.frames import GRAVITY_M_S2, euler_to_quat, quat_conj, quat_error_frd, quat_mul
from simplant.physics.plant import PlantSim
from simplant.physics.sensors import (
    SENSORS,
    AttitudeSensor,
    Sensor,
    SensorError,
    SensorSuite,
    make_sensor,
    rotvec_to_quat,
)

N = 20_000


def flying_state() -> np.ndarray:
    x = np.zeros(17)
    x[0:3] = [1.0, -2.0, -3.0]
    x[3:6] = [0.5, 0.1, -0.2]
    x[6:10] = euler_to_quat(0.1, -0.2, 1.0)
    x[10:13] = [0.3, -0.1, 0.05]
    return x


@pytest.mark.parametrize("name", sorted(SENSORS))
def test_every_registered_sensor_honours_the_contract(name):
    s = make_sensor(name, noise_std=0.01, seed=5)
    assert isinstance(s, Sensor) and s.name == name
    x = flying_state()
    sf = np.array([0.1, 0.0, -9.8])
    y = s.measure(x, sf)
    assert y.dtype == np.float64 and np.all(np.isfinite(y))
    assert y.shape == ((4,) if name == "attitude" else (3,))
    # same seed -> identical, different seed -> different
    a = make_sensor(name, noise_std=0.01, seed=5)
    b = make_sensor(name, noise_std=0.01, seed=6)
    ya = [a.measure(x, sf) for _ in range(3)]
    assert np.array_equal(np.array(ya[0]), y)
    assert not np.array_equal(np.array(ya), np.array([b.measure(x, sf) for _ in range(3)]))
    with pytest.raises(SensorError):
        make_sensor(name, noise_std=-1.0)


def test_unknown_sensor_or_parameter_is_a_clear_error():
    with pytest.raises(SensorError, match="unknown sensor 'lidar'"):
        make_sensor("lidar")
    with pytest.raises(SensorError, match="gyro"):
        make_sensor("gyro", sigma=1.0)


def test_suite_noise_matches_profile_table():
    p = load_profile("crazyflie21")
    noise = p.sensors
    suite = SensorSuite(noise, seed=11)
    x = flying_state()
    est = [suite.estimate(x) for _ in range(N)]
    pos = np.array([e.pos_ned_m for e in est]) - x[0:3]
    vel = np.array([e.vel_ned_m_s for e in est]) - x[3:6]
    rates = np.array([e.rates_frd_rad_s for e in est]) - x[10:13]
    att = np.array([quat_error_frd(x[6:10], e.q_frd2ned) for e in est])
    for err, sigma in (
        (pos, noise.pos_noise_m),
        (vel, noise.vel_noise_m_s),
        (rates, noise.gyro_noise_rad_s),
        (att, noise.att_noise_rad),
    ):
        np.testing.assert_allclose(err.std(axis=0), sigma, rtol=0.05)
        np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=5 * sigma / np.sqrt(N))
    # attitude samples stay unit quaternions
    q = np.array([e.q_frd2ned for e in est[:100]])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)


def test_imu_bias_and_noise():
    p = load_profile("crazyflie21")
    noise = dataclasses.replace(
        p.sensors, gyro_bias_rad_s=(0.01, -0.02, 0.03), accel_bias_m_s2=(0.2, 0.0, -0.1)
    )
    suite = SensorSuite(noise, seed=2)
    x = flying_state()
    sf = np.array([0.0, 0.0, -GRAVITY_M_S2])
    imu = [suite.imu(x, sf) for _ in range(N)]
    acc = np.array([s.accel_frd_m_s2 for s in imu])
    gyr = np.array([s.gyro_frd_rad_s for s in imu])
    np.testing.assert_allclose(
        acc.mean(axis=0), sf + np.array([0.2, 0.0, -0.1]), atol=5 * noise.accel_noise_m_s2 / np.sqrt(N)
    )
    np.testing.assert_allclose(acc.std(axis=0), noise.accel_noise_m_s2, rtol=0.05)
    np.testing.assert_allclose(
        gyr.mean(axis=0), x[10:13] + np.array([0.01, -0.02, 0.03]), atol=5 * noise.gyro_noise_rad_s / np.sqrt(N)
    )
    np.testing.assert_allclose(gyr.std(axis=0), noise.gyro_noise_rad_s, rtol=0.05)


def test_disabled_suite_returns_truth():
    p = load_profile("crazyflie21")
    suite = SensorSuite(p.sensors, seed=0, enabled=False)
    x = flying_state()
    e = suite.estimate(x)
    np.testing.assert_array_equal(e.pos_ned_m, x[0:3])
    np.testing.assert_array_equal(e.q_frd2ned, x[6:10])
    i = suite.imu(x, np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(i.accel_frd_m_s2, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(i.gyro_frd_rad_s, x[10:13])


def test_same_seed_bit_identical_with_plant():
    p = load_profile("crazyflie21")
    out = []
    for seed in (4, 4, 5):
        sim = PlantSim(p)
        suite = SensorSuite(p.sensors, seed=seed)
        sim.set_motor_commands([0.8] * 4)
        rows = []
        for _ in range(50):
            sim.step(10)
            e = suite.estimate(sim.state)
            i = suite.imu(sim.state, sim.specific_force_frd_m_s2)
            rows.append(
                np.concatenate([e.pos_ned_m, e.vel_ned_m_s, e.q_frd2ned, i.accel_frd_m_s2, i.gyro_frd_rad_s])
            )
        out.append(np.array(rows))
    np.testing.assert_array_equal(out[0], out[1])
    assert not np.array_equal(out[0], out[2])


def test_attitude_noise_is_a_rotation_in_body_frame():
    q_true = euler_to_quat(0.0, 0.0, 0.5)
    s = AttitudeSensor(noise_std=0.05, seed=1)
    x = np.zeros(17)
    x[6:10] = q_true
    qm = s.measure(x, np.zeros(3))
    dq = quat_mul(quat_conj(q_true), qm)
    rv = quat_error_frd(q_true, qm)
    np.testing.assert_allclose(rotvec_to_quat(rv), dq * np.sign(dq[0]), atol=1e-12)
    assert 0.0 < np.linalg.norm(rv) < 0.5
