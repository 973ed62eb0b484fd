"""simplant's truth debug channel (``--truth``): LOCAL_POSITION_NED_COV + ATTITUDE_QUATERNION_COV carry the
exact state, stamped with simulation time, at 50 Hz, changeable with SET_MESSAGE_INTERVAL; the normal
telemetry still carries the noisy estimate; without ``--truth`` the vehicle has no such streams."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_profiles import load_profile
from firmware_profiles.mavlink_wire import dialect as mavlink
from simplant.server import ServeConfig, build
from tests.sitl import (
    LockstepDriver,
    SimplantProcess,
    command_long,
    lockstep_takeoff_offboard,
    pymavlink_connection,
    wait_heartbeat,
)

ID_TPOS = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV
ID_TATT = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION_COV
CMD_SET_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
CMD_GET_INTERVAL = mavlink.MAV_CMD_GET_MESSAGE_INTERVAL


def _quat_angle(q1, q2) -> float:
    d = abs(float(np.dot(q1, q2)) / (np.linalg.norm(q1) * np.linalg.norm(q2)))
    return 2.0 * math.acos(min(1.0, d))


def test_truth_frames_equal_the_core_truth_in_process():
    """Encoded truth == core.truth() (to float32) at the frame's own time, while flying (wind on)."""
    srv, ep = build(ServeConfig(profile="crazyflie21", bind="127.0.0.1:0", truth=True, wind="paper_wind:seed=1"))
    try:
        core = srv.core
        mav = mavlink.MAVLink(None)
        core.advance(2_100_000)
        assert core.takeoff(1.0) == 0 and core.arm() == 0
        seen = 0
        for _ in range(400):
            core.advance(10_000)
            tr = core.truth()
            for fr in srv.streams.due(core.t_us):
                m = mav.parse_char(fr)
                if m.get_type() == "LOCAL_POSITION_NED_COV":
                    assert m.time_usec == core.t_us and m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_NAIVE
                    np.testing.assert_array_equal([m.x, m.y, m.z], tr["pos_ned_m"].astype(np.float32))
                    np.testing.assert_array_equal([m.vx, m.vy, m.vz], tr["vel_ned_m_s"].astype(np.float32))
                    assert math.isnan(m.covariance[0]) and math.isnan(m.ax)
                    seen += 1
                elif m.get_type() == "ATTITUDE_QUATERNION_COV":
                    assert m.time_usec == core.t_us
                    np.testing.assert_array_equal(m.q, tr["q_frd2ned"].astype(np.float32))
                    np.testing.assert_array_equal([m.rollspeed, m.pitchspeed, m.yawspeed],
                                                  tr["rates_frd_rad_s"].astype(np.float32))
                    seen += 1
        assert seen == 2 * 200  # 50 Hz each over 4 s
        assert core.truth()["pos_ned_m"][2] < -0.5  # it really flew
    finally:
        ep.close()


def test_truth_channel_over_udp_exact_vs_noisy_telemetry_and_intervals():
    p = load_profile("crazyflie21")
    with SimplantProcess(profile="crazyflie21", clock="lockstep", extra_args=["--truth", "--seed", "5"]) as sp:
        assert sp.ready.get("truth") == "1"
        conn = pymavlink_connection(sp.client_url)
        wait_heartbeat(conn)
        drv = LockstepDriver(conn)
        send = lockstep_takeoff_offboard(conn, drv, z_m=-1.0, settle_s=4.0)

        tpos, tatt, lpos, attq, frames = {}, {}, {}, {}, []

        def collect(t, msgs):
            frames.append(t)
            for m in msgs:
                ty = m.get_type()
                if ty == "LOCAL_POSITION_NED_COV":
                    tpos[m.time_usec] = m
                elif ty == "ATTITUDE_QUATERNION_COV":
                    tatt[m.time_usec] = m
                elif ty == "LOCAL_POSITION_NED":
                    lpos[m.time_boot_ms * 1000] = m
                elif ty == "ATTITUDE_QUATERNION":
                    attq[m.time_boot_ms * 1000] = m

        drv.run(3.0, send, on_frame=collect)
        # 50 Hz on simulation time, stamped with the frame's own time
        assert 149 <= len(tpos) <= 151 and set(tpos) == set(tatt)
        assert all(t % 20_000 == 0 and t in frames for t in tpos)
        ts = sorted(tpos)
        P = np.array([[tpos[t].x, tpos[t].y, tpos[t].z] for t in ts])
        V = np.array([[tpos[t].vx, tpos[t].vy, tpos[t].vz] for t in ts])
        assert np.all(P[:, 2] < -0.5) and abs(P[-1, 2] + 1.0) < 0.05  # climbing to / holding 1 m (NED z = -1)
        # the truth is self-consistent: position increments = trapezoid of the velocity (no noise)
        dt = np.diff(ts) * 1e-6
        resid = np.diff(P, axis=0) - 0.5 * (V[1:] + V[:-1]) * dt[:, None]
        assert np.max(np.abs(resid)) < 2e-4
        # the normal telemetry is the noisy estimate: truth + the profile's white noise
        common = [t for t in ts if t in lpos]
        assert len(common) >= 50
        dp = np.array([[lpos[t].x - tpos[t].x, lpos[t].y - tpos[t].y, lpos[t].z - tpos[t].z] for t in common])
        sig = p.sensors.pos_noise_m
        assert np.all(np.abs(dp.mean(axis=0)) < 0.5 * sig)
        assert np.all((0.6 * sig < dp.std(axis=0)) & (dp.std(axis=0) < 1.4 * sig))
        ca = [t for t in ts if t in attq]
        ang = np.array([_quat_angle([attq[t].q1, attq[t].q2, attq[t].q3, attq[t].q4], tatt[t].q) for t in ca])
        rms = float(np.sqrt(np.mean(ang**2)))
        assert 0.5 * p.sensors.att_noise_rad < rms < 3.0 * p.sensors.att_noise_rad

        # SET_MESSAGE_INTERVAL: position truth to 10 Hz, attitude truth stays at 50 Hz
        acks = command_long(conn, CMD_SET_INTERVAL, ID_TPOS, 100_000)
        assert acks[0].result == mavlink.MAV_RESULT_ACCEPTED
        conn.mav.command_long_send(conn.target_system, conn.target_component, CMD_GET_INTERVAL, 0, ID_TPOS,
                                   0, 0, 0, 0, 0, 0)
        got = []

        def on_interval(t, msgs):
            got.extend(m for m in msgs if m.get_type() == "MESSAGE_INTERVAL")
            collect(t, msgs)

        tpos.clear()
        tatt.clear()
        drv.run(2.0, send, on_frame=on_interval)
        assert got and got[0].message_id == ID_TPOS and got[0].interval_us == 100_000
        assert 19 <= len(tpos) <= 21 and 99 <= len(tatt) <= 101
        acks = command_long(conn, CMD_SET_INTERVAL, ID_TATT, -1)  # off
        assert acks[0].result == mavlink.MAV_RESULT_ACCEPTED
        tatt.clear()
        drv.run(0.5, send, on_frame=collect)
        assert not tatt
        drv.grant()


def test_no_truth_without_the_flag():
    with SimplantProcess(profile="crazyflie21", clock="lockstep") as sp:
        conn = pymavlink_connection(sp.client_url)
        wait_heartbeat(conn)
        drv = LockstepDriver(conn)
        drv.step()
        acks = command_long(conn, CMD_SET_INTERVAL, ID_TPOS, 20_000)
        assert acks[0].result == mavlink.MAV_RESULT_DENIED
        seen = []
        drv.run(1.0, on_frame=lambda t, msgs: seen.extend(
            m for m in msgs if m.get_type() in ("LOCAL_POSITION_NED_COV", "ATTITUDE_QUATERNION_COV",
                                                "NAMED_VALUE_FLOAT")))
        assert not seen
        drv.grant()


@pytest.mark.parametrize("bad", [["--thrust-stand", "--wind", "paper_wind"]])
def test_stand_refuses_disturbances(bad):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "simplant", "serve", "--bind", "127.0.0.1:0", *bad],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.startswith("simplant: error:") and "--thrust-stand" in r.stderr


def test_serve_time_dependent_disturbance_starts_on_time():
    """simplant serve's --disturbance reaches the core, and a force step is zero before its start time and
    on after it (Disturbance.sample takes integer microseconds)."""
    srv, ep = build(ServeConfig(profile="crazyflie21", bind="127.0.0.1:0",
                                disturbance="force_step:north_n=0.05,start_s=1.0"))
    try:
        d = srv.core.disturbance
        f, _, _ = d.sample(998_000, 1000, 4, np.zeros(17))
        np.testing.assert_array_equal(f[:, 0], [0.0, 0.0, 0.05, 0.05])
        # its effect on a flying vehicle: tests/test_core.py::test_time_dependent_disturbance_acts_at_its_start_time
    finally:
        ep.close()
