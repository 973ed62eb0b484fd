"""MAVLink layer of simplant: codec (against pymavlink), per-datagram parsing, CLI errors, signals,
commands and targeting over real UDP, lockstep determinism."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v10 import common as mav1

from firmware_profiles.loader import load_profile
from firmware_profiles.mavlink_wire import dialect as mav2
from simplant.core import VehicleCore
from simplant.server.codec import Encoder, FrameBatch, RxStats, crc_mcrf4xx, parse_datagram, spec
from simplant.server.streams import Streams
from tests.sitl import (
    REPO,
    LockstepDriver,
    SimplantProcess,
    command_long,
    free_udp_port,
    position_sender,
    pymavlink_connection,
    wait_heartbeat,
)

M = mavutil.mavlink


# ------------------------------------------------------------------------------------------ codec units
def _pymav() -> mav2.MAVLink:
    m = mav2.MAVLink(None, 1, 1)
    m.robust_parsing = True
    return m


def test_every_stream_decodes_with_pymavlink_and_carries_the_core_state():
    profile = load_profile("crazyflie21")
    core = VehicleCore(profile, seed=3)
    core.advance(20_000)
    streams = Streams(core, profile, Encoder(1, 1))
    names = [*streams._producers]
    decoded = {}
    for name in names:
        frame = streams.produce(spec(name).msgid, core.t_us)
        msg = _pymav().decode(bytearray(frame))
        assert msg.get_type() == name
        decoded[name] = msg
    pos, vel, q, _ = core.estimate()
    lp = decoded["LOCAL_POSITION_NED"]
    assert np.allclose([lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz], [*pos, *vel], atol=1e-6)
    aq = decoded["ATTITUDE_QUATERNION"]
    assert np.allclose([aq.q1, aq.q2, aq.q3, aq.q4], q, atol=1e-6)
    assert decoded["ATTITUDE"].time_boot_ms == core.t_us // 1000
    od = decoded["ODOMETRY"]
    assert od.frame_id == M.MAV_FRAME_LOCAL_NED and od.child_frame_id == M.MAV_FRAME_BODY_FRD
    hb = decoded["HEARTBEAT"]
    assert hb.custom_mode == core.custom_mode and hb.autopilot == M.MAV_AUTOPILOT_PX4
    av = decoded["AUTOPILOT_VERSION"]
    for cap in (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
        assert av.capabilities & cap


def test_stream_values_fast_paths_equal_the_generic_ones():
    """The streams' fast paths (the core's flat accessors, constant messages kept as tuples) give the very
    values of the generic paths (the core's array accessors, MessageSpec.flat by field name), in flight
    and on the ground, in position and attitude control."""
    profile = load_profile("crazyflie21")
    core = VehicleCore(profile, seed=3)
    fast = Streams(core, profile, Encoder(1, 1), truth=True)
    slow = Streams(core, profile, Encoder(1, 1), truth=True)
    slow._truth_flat = slow._att_target_flat = slow._pos_target_flat = None

    def same(name: str, a: tuple, b: tuple) -> None:
        assert repr(a) == repr(b), name  # repr: NaN equals NaN, -0.0 differs from 0.0

    def check() -> None:
        t = core.t_us
        for name in ("ATTITUDE_TARGET", "POSITION_TARGET_LOCAL_NED", "LOCAL_POSITION_NED_COV",
                     "ATTITUDE_QUATERNION_COV", "BATTERY_STATUS", "HOME_POSITION", "SYS_STATUS"):
            same(name, fast._values[name][1](t), slow._values[name][1](t))
        tr = core.truth()
        p, v, q, w = (tr[k].tolist() for k in ("pos_ned_m", "vel_ned_m_s", "q_frd2ned", "rates_frd_rad_s"))
        nan = float("nan")
        same("tpos", fast._values["LOCAL_POSITION_NED_COV"][1](t), spec("LOCAL_POSITION_NED_COV").flat(
            time_usec=t, x=p[0], y=p[1], z=p[2], vx=v[0], vy=v[1], vz=v[2], ax=nan, ay=nan, az=nan,
            covariance=(nan,) + (0.0,) * 44, estimator_type=M.MAV_ESTIMATOR_TYPE_NAIVE))
        same("tatt", fast._values["ATTITUDE_QUATERNION_COV"][1](t), spec("ATTITUDE_QUATERNION_COV").flat(
            time_usec=t, q=q, rollspeed=w[0], pitchspeed=w[1], yawspeed=w[2], covariance=(nan,) + (0.0,) * 8))
        same("home", fast._values["HOME_POSITION"][1](t), spec("HOME_POSITION").flat(
            latitude=round(47.397742 * 1e7), longitude=round(8.545594 * 1e7), altitude=488000, q=(1.0, 0, 0, 0),
            time_usec=t))

    core.advance(2_100_000)
    check()
    core.set_position_target_local((0.0, 0.0, -1.0), None, None, 0.0, None)
    assert core.set_mode(6, 0) == 0 and core.arm() == 0
    for k in range(300):
        core.set_position_target_local((0.0, 0.0, -1.0), None, None, 0.0, None)
        core.advance(10_000)
        if k % 50 == 0:
            check()
    for k in range(100):
        assert core.set_attitude_target(np.array([1.0, 0.0, 0.01, 0.0]), 0.5, np.array([0.0, 0.0, 0.1]))
        core.advance(10_000)
        if k % 25 == 0:
            check()


def test_frame_batch_bytes_equal_encoder_one_by_one():
    """FrameBatch (one struct call + one compiled header/CRC pass) gives the bytes, frame ends and
    sequence numbers of Encoder.encode called message by message: random values, zero runs at the payload
    ends (MAVLink 2 truncation, all-zero payloads), char arrays, every combination size."""
    import random
    import re

    rng = random.Random(7)
    names = ["ATTITUDE", "HIGHRES_IMU", "ODOMETRY", "SYSTEM_TIME", "LOCAL_POSITION_NED_COV", "SERVO_OUTPUT_RAW",
             "HEARTBEAT", "BATTERY_STATUS", "NAMED_VALUE_FLOAT", "STATUSTEXT", "AUTOPILOT_VERSION"]

    def values(sp, zero: bool) -> tuple:
        out: list = []
        for cnt, ch in re.findall(r"(\d*)([a-zA-Z])", sp.st.format.lstrip("<")):
            k = int(cnt) if cnt else 1
            if ch == "s":
                out.append(bytes(0 if zero else rng.choice((0, 65)) for _ in range(k)))
                continue
            for _ in range(k):
                z = zero or rng.random() < 0.4
                out.append(0.0 if z else rng.uniform(-9, 9)) if ch in "fd" else out.append(0 if z else rng.randrange(100))
        return tuple(out)

    one, many = Encoder(1, 1), Encoder(1, 1)
    batch = FrameBatch(many)
    for _ in range(600):
        specs = [spec(rng.choice(names)) for _ in range(rng.randrange(0, 9))]
        vals = [values(sp, rng.random() < 0.1) for sp in specs]
        want = [one.encode(sp, v) for sp, v in zip(specs, vals)]
        assert batch.encode(specs, [x for v in vals for x in v]) == b"".join(want)
        assert batch.ends() == [sum(map(len, want[: i + 1])) for i in range(len(want))]
        assert many.seq == one.seq


def test_single_frame_datagram_fast_path_same_as_the_scan():
    """A datagram of exactly one frame (the parser's fast path) decodes like the same frame found by the
    general scan (behind a junk byte): valid, MAVLink 2 truncated, bad CRC, signed, unknown id, bad length."""
    import random

    rng = random.Random(3)
    enc = Encoder(255, 190)
    sp = spec("SET_POSITION_TARGET_LOCAL_NED")
    frames = [enc.encode(sp, (1000, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0.5, 0, 0b110111111000, 1, 1, 1)),
              enc.encode(spec("SYSTEM_TIME"), (0, 0)), enc.encode(spec("HEARTBEAT"), (0, 6, 8, 0, 0, 3))]
    for _ in range(400):
        fr = bytearray(rng.choice(frames))
        k = rng.randrange(5)
        if k == 1:
            fr[rng.randrange(10, len(fr))] ^= 0xFF  # bad CRC (payload or CRC byte)
        elif k == 2:
            fr[2] = 1  # signed flag without a signature
        elif k == 3:
            fr[7] = 0xEE  # unknown id
        elif k == 4:
            fr[1] = 0  # zero length
        a, b = RxStats(), RxStats()
        fast = parse_datagram(bytes(fr), a)
        scan = parse_datagram(b"\x00" + bytes(fr), b)
        assert repr(fast) == repr(scan)
        b.junk_bytes -= 1
        assert a == b


def test_parser_is_per_datagram_and_resynchronises():
    enc = Encoder(255, 190)
    sp = spec("SET_POSITION_TARGET_LOCAL_NED")
    frame = enc.encode(sp, (1000, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0.5, 0, 0b110111111000, 1, 1, 1))
    st = RxStats()
    # the PX4 failure: a frame one byte short, its last byte in the next datagram -> nothing accepted
    assert parse_datagram(frame[:-1], st) == []
    assert parse_datagram(frame[-1:], st) == []
    assert st.truncated == 1
    # several frames in one datagram, junk before/between, a corrupted copy in the middle
    bad = bytearray(frame)
    bad[15] ^= 0x10
    out = parse_datagram(b"\x00\xfdjunk" + frame + bytes(bad) + b"\xfe\x01" + frame, st)
    assert [m.name for m in out] == ["SET_POSITION_TARGET_LOCAL_NED"] * 2
    assert out[0].f.x == 1.0 and out[0].f.z == -3.0 and out[0].sysid == 255
    assert st.bad_crc >= 1
    # pymavlink frames decode: MAVLink 1 with its exact length, MAVLink 2 truncated payloads, signed frames
    v1 = mav1.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav1.MAVLink(None, 9, 9))
    (hb,) = parse_datagram(v1, st)
    assert hb.name == "HEARTBEAT" and hb.sysid == 9 and not hb.v2
    st_msg = mav2.MAVLink_system_time_message(0, 0).pack(mav2.MAVLink(None, 3, 3))  # all-zero payload
    (m,) = parse_datagram(st_msg, st)
    assert m.f.time_boot_ms == 0
    signed = bytearray(frame[:-2])
    signed[2] |= 0x01  # MAVLINK_IFLAG_SIGNED: 13 signature bytes follow the CRC (not verified here)
    crc = crc_mcrf4xx(bytes(signed[1:]) + sp.extra)
    signed += bytes((crc & 0xFF, crc >> 8)) + bytes(13)
    (m,) = parse_datagram(bytes(signed) + frame, st)[:1]
    assert m.f.x == 1.0
    assert len(parse_datagram(bytes(signed) + frame, st)) == 2
    # unknown incompatibility flags are dropped
    weird = bytearray(frame)
    weird[2] = 0x80
    n = st.bad_flags
    assert parse_datagram(bytes(weird), st) == [] and st.bad_flags == n + 1


def test_encoder_strips_trailing_zeros_and_counts_sequence():
    enc = Encoder(1, 1)
    sp = spec("ATTITUDE")
    a = enc.encode(sp, (5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    b = enc.encode(sp, (5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert a[1] == 1 and a[4] == 0 and b[4] == 1  # payload = 1 byte (time 5), seq 0 then 1
    assert _pymav().decode(bytearray(a)).time_boot_ms == 5


# ------------------------------------------------------------------------------------------ CLI
def _run_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "simplant", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=str(REPO))


@pytest.mark.sitl
@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["serve", "--profile", "no_such_vehicle"], "no_such_vehicle"),
        (["serve", "--speed", "fast"], "--speed"),
        (["serve", "--mavlink", "tcp://1.2.3.4:5"], "tcp://"),
        (["serve", "--sysid", "0"], "--sysid"),
        (["serve", "--wind", "hurricane"], "hurricane"),
        (["serve", "--clock", "sundial"], "--clock"),
    ],
)
def test_cli_errors_are_one_line_without_traceback(args, needle):
    r = _run_cli(*args, "--bind", f"127.0.0.1:{free_udp_port()}")
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert r.stdout == ""


@pytest.mark.sitl
def test_port_in_use_is_a_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        r = _run_cli("serve", "--bind", f"127.0.0.1:{port}")
    assert r.returncode != 0 and "port in use" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.sitl
@pytest.mark.parametrize(("sig", "clock"), [(signal.SIGTERM, "realtime"), (signal.SIGINT, "realtime"),
                                            (signal.SIGTERM, "lockstep")])
@pytest.mark.wallclock
def test_signals_end_it_cleanly(sig, clock):
    sp = SimplantProcess(clock=clock).start()
    try:
        assert sp.ready["clock"] == clock and sp.ready["bind"].startswith("127.0.0.1:")
        assert sp.ready["target"] == f"127.0.0.1:{sp.client_port}"
        time.sleep(0.3)
        sp.proc.send_signal(sig)
        assert sp.proc.wait(10) == 0
        err = sp.stderr_text()
        assert "Traceback" not in err and "stopped" in err
    finally:
        sp.stop()


# ------------------------------------------------------------------------------------------ over UDP
@pytest.fixture(scope="module")
def rt_vehicle():
    with SimplantProcess(clock="realtime", speed=2.0) as sp:
        conn = pymavlink_connection(sp.client_url)
        wait_heartbeat(conn)
        yield sp, conn
        conn.close()


@pytest.mark.sitl
def test_request_message_and_unsupported_commands(rt_vehicle):
    _, conn = rt_vehicle
    assert command_long(conn, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)[0].result == 0
    av = conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=2)
    assert av is not None and av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert command_long(conn, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)[0].result == 0
    assert conn.recv_match(type="HOME_POSITION", blocking=True, timeout=2) is not None
    assert command_long(conn, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_VFR_HUD)[0].result == M.MAV_RESULT_UNSUPPORTED
    assert command_long(conn, M.MAV_CMD_DO_SET_ROI)[0].result == M.MAV_RESULT_UNSUPPORTED  # (DO_REPOSITION: mission.py)
    assert command_long(conn, 31999)[0].result == M.MAV_RESULT_UNSUPPORTED
    # COMMAND_INT works too
    conn.mav.command_int_send(1, 1, 0, M.MAV_CMD_REQUEST_MESSAGE, 0, 0, M.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0)
    ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
    assert ack is not None and ack.command == M.MAV_CMD_REQUEST_MESSAGE and ack.result == 0
    # TIMESYNC request answered with the vehicle's time (ns) and our ts1
    conn.mav.timesync_send(0, 123456789)
    ts = conn.recv_match(type="TIMESYNC", blocking=True, timeout=2)
    assert ts is not None and ts.ts1 == 123456789 and ts.tc1 > 0


@pytest.mark.sitl
def test_messages_for_another_system_are_ignored(rt_vehicle):
    _, conn = rt_vehicle
    conn.mav.command_long_send(2, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    conn.mav.command_long_send(1, 42, M.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
    assert conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.7) is None
    hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
    assert (hb.custom_mode >> 16) & 0xFF != 6


@pytest.mark.sitl
def test_do_set_mode_double_ack(rt_vehicle):
    _, conn = rt_vehicle
    acks = command_long(conn, M.MAV_CMD_DO_SET_MODE, 1, 4, 3, n_acks=2)
    assert [a.result for a in acks] == [M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_ACCEPTED]
    acks = command_long(conn, M.MAV_CMD_DO_SET_MODE, 1, 4, 77, n_acks=2)  # no such AUTO sub mode
    assert acks[0].result == M.MAV_RESULT_ACCEPTED  # the receiver
    assert acks[1].result in (M.MAV_RESULT_DENIED, M.MAV_RESULT_TEMPORARILY_REJECTED)  # the commander
    hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
    assert hb.custom_mode == (4 << 16) | (3 << 24)  # still AUTO LOITER


# ------------------------------------------------------------------------------------------ determinism
def _lockstep_flight_bytes(seed: int) -> bytes:
    """Raw telemetry payloads (msgid + payload, no sequence numbers) of a short lockstep flight."""
    payloads: list[bytes] = []
    with SimplantProcess(clock="lockstep", seed=seed) as sp:
        conn = pymavlink_connection(sp.client_url)
        conn.target_system, conn.target_component = 1, 1
        drv = LockstepDriver(conn)
        drv.step()
        send = position_sender(conn, lambda: (0.3, -0.2, -0.8))

        def keep(t, msgs):
            for m in msgs:
                if m.get_type() not in ("HEARTBEAT", "COMMAND_ACK", "STATUSTEXT"):
                    payloads.append(bytes([m.get_msgId() & 0xFF]) + bytes(m.get_payload()))

        drv.run(2.5, send, keep)
        command_long(conn, M.MAV_CMD_DO_SET_MODE, 1, 6, 0, n_acks=2)
        command_long(conn, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        drv.run(3.0, send, keep)
        conn.close()
    return b"".join(payloads)


@pytest.mark.sitl
def test_lockstep_is_bit_identical_for_the_same_seed():
    a = _lockstep_flight_bytes(seed=5)
    b = _lockstep_flight_bytes(seed=5)
    assert len(a) > 50_000
    assert a == b
    c = _lockstep_flight_bytes(seed=6)
    assert c != a  # the seed matters (sensor noise)
