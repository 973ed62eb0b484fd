"""Telemetry streams of `simplant serve` (realtime clock, real UDP, pymavlink): PX4's onboard-link rates,
honoured within 10 % over a few seconds, and SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL semantics."""

from __future__ import annotations

import time
from collections import defaultdict

import pytest
from pymavlink import mavutil

from simplant.server.streams import DEFAULT_RATES_HZ
from tests.sitl import SimplantProcess, command_long, pymavlink_connection, wait_heartbeat

M = mavutil.mavlink
pytestmark = [pytest.mark.sitl, pytest.mark.wallclock]

TIME_FIELD = {"HIGHRES_IMU": "time_usec", "ODOMETRY": "time_usec", "SERVO_OUTPUT_RAW": "time_usec"}


def _collect(conn, duration_s: float) -> dict[str, list]:
    got: dict[str, list] = defaultdict(list)
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is not None:
            got[m.get_type()].append((time.monotonic(), m))
    return got


def _sim_rate(msgs: list, name: str) -> float:
    """Rate on the vehicle's own clock (the messages' time stamps)."""
    field = TIME_FIELD.get(name, "time_boot_ms")
    scale = 1e-6 if field == "time_usec" else 1e-3
    t = [getattr(m, field) * scale for _, m in msgs]
    return (len(t) - 1) / (t[-1] - t[0])


def _wall_rate(msgs: list) -> float:
    return (len(msgs) - 1) / (msgs[-1][0] - msgs[0][0])


@pytest.fixture(scope="module")
def vehicle():
    with SimplantProcess(profile="crazyflie21", clock="realtime") as sp:
        conn = pymavlink_connection(sp.client_url)
        wait_heartbeat(conn)
        yield sp, conn
        conn.close()


def test_default_rates_within_10_percent(vehicle):
    _, conn = vehicle
    got = _collect(conn, 4.0)
    for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "LOCAL_POSITION_NED", "ODOMETRY",
                 "ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "SERVO_OUTPUT_RAW", "SYS_STATUS"):
        hz = DEFAULT_RATES_HZ[name]
        msgs = got[name]
        assert len(msgs) >= 3 * hz, (name, len(msgs))
        if name != "SYS_STATUS":  # (no time stamp)
            assert abs(_sim_rate(msgs, name) / hz - 1) < 0.10, (name, _sim_rate(msgs, name))
        assert abs(_wall_rate(msgs) / hz - 1) < 0.10, (name, _wall_rate(msgs))
    # low-rate ones: present, and not faster than their rate
    for name in ("HEARTBEAT", "SYSTEM_TIME", "EXTENDED_SYS_STATE"):
        assert 0.9 * DEFAULT_RATES_HZ[name] * 3 <= len(got[name]) <= DEFAULT_RATES_HZ[name] * 4 + 1, name
    hb = got["HEARTBEAT"][-1][1]
    assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert got["EXTENDED_SYS_STATE"][-1][1].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    # GLOBAL_POSITION_INT at 5 Hz (MAVSDK's position telemetry needs it; PX4's onboard link sends 50 Hz)
    assert 0.9 * 5.0 * 3 <= len(got["GLOBAL_POSITION_INT"]) <= 5.0 * 4 + 1


def test_set_message_interval_changes_rates(vehicle):
    _, conn = vehicle
    att = M.MAVLINK_MSG_ID_ATTITUDE
    assert command_long(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, att, 50000)[0].result == 0  # 20 Hz
    assert command_long(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100000)[0].result == 0
    assert command_long(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, -1)[0].result == 0
    assert command_long(conn, M.MAV_CMD_GET_MESSAGE_INTERVAL, att)[0].result == 0
    mi = conn.recv_match(type="MESSAGE_INTERVAL", blocking=True, timeout=2)
    assert mi is not None and mi.message_id == att and mi.interval_us == 50000
    _collect(conn, 0.3)
    got = _collect(conn, 3.0)
    assert abs(_wall_rate(got["ATTITUDE"]) / 20.0 - 1) < 0.10
    assert abs(_sim_rate(got["ATTITUDE"], "ATTITUDE") / 20.0 - 1) < 0.10
    assert abs(_wall_rate(got["GLOBAL_POSITION_INT"]) / 10.0 - 1) < 0.10
    gp = got["GLOBAL_POSITION_INT"][-1][1]
    assert abs(gp.lat - 473977420) < 100 and abs(gp.relative_alt) < 200  # on the ground at home
    assert "HIGHRES_IMU" not in got  # -1 disables
    # 0 restores the default rate
    assert command_long(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0)[0].result == 0
    assert command_long(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIGHRES_IMU, 0)[0].result == 0
    _collect(conn, 0.3)
    got = _collect(conn, 2.0)
    assert abs(_wall_rate(got["ATTITUDE"]) / 100.0 - 1) < 0.10
    assert abs(_wall_rate(got["HIGHRES_IMU"]) / 50.0 - 1) < 0.10
    # a message this vehicle cannot stream, and garbage, are refused
    assert command_long(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, 1e5)[0].result == M.MAV_RESULT_DENIED
    assert command_long(conn, M.MAV_CMD_SET_MESSAGE_INTERVAL, att, float("nan"))[0].result == M.MAV_RESULT_DENIED


def test_telemetry_content_on_the_ground(vehicle):
    _, conn = vehicle
    got = _collect(conn, 1.0)
    imu = got["HIGHRES_IMU"][-1][1]
    assert abs(imu.zacc - -9.81) < 0.5  # FRD specific force at rest: -g on z
    so = got["SERVO_OUTPUT_RAW"][-1][1]
    assert [so.servo1_raw, so.servo2_raw, so.servo3_raw, so.servo4_raw] == [0, 0, 0, 0]  # disarmed
    att = got["ATTITUDE"][-1][1]
    assert abs(att.roll) < 0.1 and abs(att.pitch) < 0.1
    lp = got["LOCAL_POSITION_NED"][-1][1]
    assert abs(lp.z) < 0.1
    sys_status = got["SYS_STATUS"][-1][1]
    assert sys_status.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK


def test_speed_factor_scales_vehicle_time_against_the_wall_clock():
    with SimplantProcess(profile="crazyflie21", clock="realtime", speed=5.0) as sp:
        conn = pymavlink_connection(sp.client_url)
        wait_heartbeat(conn)
        got = _collect(conn, 2.0)
        conn.close()
    att = got["ATTITUDE"]
    sim_span_s = (att[-1][1].time_boot_ms - att[0][1].time_boot_ms) / 1000.0
    wall_span_s = att[-1][0] - att[0][0]
    assert abs(sim_span_s / wall_span_s / 5.0 - 1) < 0.10, (sim_span_s, wall_span_s)
    # streams are scheduled on vehicle time: 100 Hz of vehicle time = 500 messages per wall second
    assert abs(_sim_rate(att, "ATTITUDE") / 100.0 - 1) < 0.10
