"""VehicleSession against a real simplant process: discovery, typed requests with MAV_RESULTs, params,
telemetry generators, the PX4 arming delay, heartbeat loss."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import pytest

from flightsvc.errors import CommandDenied, ConnectionTimeout, HeartbeatLost, ParamError
from flightsvc.link import mavlink
from flightsvc.vehicle import (
    LANDED_ON_GROUND,
    PX4_AUTO_LOITER,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    VehicleSession,
    px4_mode_name,
)
from tests.sitl import SimplantProcess, free_udp_port

pytestmark = pytest.mark.sitl


def test_session_requests_params_telemetry_and_heartbeat_loss() -> None:
    async def main(sp: SimplantProcess) -> None:
        async with VehicleSession(sp.service_url, clock="lockstep", heartbeat_timeout_s=2.0) as v:
            # discovery by heartbeat: the autopilot's ids, PX4 autopilot type, simplant detected
            assert v.target_system == 1 and v.target_component == 1
            assert v.autopilot == mavlink.MAV_AUTOPILOT_PX4 and v.is_simplant
            # params: typed read, set with echo, unknown name -> ParamError
            loss_t = await v.get_param("COM_OF_LOSS_T")
            assert loss_t == pytest.approx(1.0)
            assert await v.set_param("MPC_XY_P", 0.9) == pytest.approx(0.9)
            assert await v.get_param("MPC_XY_P") == pytest.approx(0.9)
            with pytest.raises(ParamError, match="NO_SUCH_PARAM"):
                await v.get_param("NO_SUCH_PARAM", timeout_s=0.2, retries=2)
            # telemetry generator with vehicle time stamps, cleaned up on exit
            n = 0
            last_t = -1
            gen = v.messages("ATTITUDE")
            async for s in gen:
                assert s.t_us is not None and s.t_us > last_t
                last_t = s.t_us
                n += 1
                if n == 5:
                    break
            await gen.aclose()
            assert not v._subscribers
            # a refused command raises CommandDenied carrying the MAV_RESULT (OFFBOARD while armed without
            # a setpoint stream is TEMPORARILY_REJECTED by PX4; arming after the ~2 s boot delay is retried)
            await v.arm()
            assert v.armed
            with pytest.raises(CommandDenied) as ei:
                await v.set_mode(PX4_MAIN_OFFBOARD)
            assert ei.value.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            with pytest.raises(CommandDenied):  # PX4 refuses POSCTL without a manual-control link
                await v.set_mode(PX4_MAIN_POSCTL)
            await v.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
            assert px4_mode_name(v.custom_mode) == "AUTO_LOITER"
            await v.disarm()
            assert not v.armed and v.landed_state == LANDED_ON_GROUND
            # heartbeat loss: freeze the vehicle process, the session notices within its timeout
            assert sp.proc is not None
            os.kill(sp.proc.pid, signal.SIGSTOP)
            try:
                t0 = time.monotonic()
                with pytest.raises(HeartbeatLost):
                    await v.wait_for(lambda m: False, 10.0, what="nothing")
                assert 1.5 < time.monotonic() - t0 < 4.0
                assert v.heartbeat_lost
            finally:
                os.kill(sp.proc.pid, signal.SIGCONT)

    with SimplantProcess(profile="crazyflie21", clock="lockstep") as sp:
        asyncio.run(main(sp))


def test_no_vehicle_is_a_connection_timeout() -> None:
    async def main() -> None:
        t0 = time.monotonic()
        with pytest.raises(ConnectionTimeout, match="no vehicle answered"):
            async with VehicleSession(f"udp://127.0.0.1:{free_udp_port()}", connect_timeout_s=0.5):
                pass
        assert time.monotonic() - t0 < 3.0

    asyncio.run(main())


def _pty_udp_relay(master: int, udp_port: int, stop: list[bool]) -> None:
    """Bridge a pty (serial side) to the vehicle's UDP port: datagrams -> bytes; bytes -> one datagram per
    MAVLink frame (the vehicle parses each datagram on its own)."""
    import select
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", udp_port))
    peer = None
    buf = bytearray()
    while not stop[0]:
        r, _, _ = select.select([sock, master], [], [], 0.05)
        if sock in r:
            data, peer = sock.recvfrom(65536)
            os.write(master, data)
        if master in r:
            try:
                buf += os.read(master, 4096)
            except OSError:
                break
            while len(buf) >= 3:
                if buf[0] != 0xFD:
                    del buf[0]
                    continue
                n = 12 + buf[1] + (13 if buf[2] & 1 else 0)
                if len(buf) < n:
                    break
                if peer is not None:
                    sock.sendto(bytes(buf[:n]), peer)
                del buf[:n]
    sock.close()


def test_serial_link_flies_simplant_over_a_pty() -> None:
    import threading
    import tty

    master, slave = os.openpty()
    tty.setraw(master)
    port = free_udp_port()
    stop = [False]
    relay = threading.Thread(target=_pty_udp_relay, args=(master, port, stop), daemon=True)
    relay.start()

    async def main() -> None:
        async with VehicleSession(f"serial://{os.ttyname(slave)}:921600", clock="lockstep") as v:
            assert v.is_simplant and v.target_system == 1
            assert await v.get_param("COM_OF_LOSS_T") == pytest.approx(1.0)
            await v.arm()
            assert v.armed
            await v.disarm()
            assert not v.armed

    try:
        with SimplantProcess(profile="crazyflie21", clock="lockstep", client_port=port):
            asyncio.run(main())
    finally:
        stop[0] = True
        relay.join(2.0)
        os.close(master)
        os.close(slave)


def test_after_frame_taps_see_every_message_in_order_after_the_grant() -> None:
    """A tap added with ``after_frame=True`` (the flight log) sees the same messages in the same order as a
    synchronous tap, but only once the frame handler has answered the frame (lockstep)."""

    async def main(sp: SimplantProcess) -> None:
        async with VehicleSession(sp.service_url, clock="lockstep") as v:
            early: list[tuple[str, int | None]] = []
            late: list[tuple[str, int | None]] = []
            handled: list[int] = []
            order_ok: list[bool] = []

            def on_frame(t_k_us: int) -> None:
                handled.append(t_k_us)
                v.grant_pending()

            def late_tap(msg: mavlink.MAVLink_message, t_us: int | None) -> None:
                late.append((msg.get_type(), t_us))
                if msg.get_type() == "SYSTEM_TIME":  # its frame was handled (granted) before we see it
                    order_ok.append(bool(handled) and handled[-1] == msg.time_boot_ms * 1000)

            v.add_tap(lambda m, t: early.append((m.get_type(), t)))
            v.add_tap(late_tap, after_frame=True)
            v.frame_handler = on_frame
            await v.sleep_vehicle(0.3, timeout_s=10.0)
            v.frame_handler = None
            v.remove_tap(late_tap)
            n = len(late)
            assert n > 30 and early[:n] == late
            assert len(order_ok) >= 20 and all(order_ok)

    with SimplantProcess(profile="crazyflie21", clock="lockstep") as sp:
        asyncio.run(main(sp))


def test_fast_sample_construction_is_a_sample() -> None:
    """_publish builds the cache's Sample with tuple.__new__: the same NamedTuple, fields in place."""
    from flightsvc.vehicle import _tuple_new
    from flightsvc.vehicle_messages import Sample

    s = _tuple_new(Sample, ("m", 5, 1.5))
    assert type(s) is Sample and s == Sample("m", 5, 1.5) and (s.msg, s.t_us, s.rx_monotonic_s) == ("m", 5, 1.5)


def test_a_tap_with_names_sees_only_those_messages_lazy_or_not() -> None:
    """add_tap(names=...): the control runner's feed skips the rest, for pymavlink messages and for the
    lockstep path's LazyMessages alike; the cache and an unfiltered tap still get everything."""
    from flightsvc.link import MavCodec

    tx = MavCodec(1, 1)
    data = (tx.encode(mavlink.MAVLink_attitude_message(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
            + tx.encode(mavlink.MAVLink_local_position_ned_message(10, 1.0, -2.0, -3.0, 0.1, 0.2, 0.3)))
    v = VehicleSession("udpout://127.0.0.1:9", target_system=1)
    v.target_system = 1  # as after discovery
    some: list[str] = []
    every: list[str] = []
    v.add_tap(lambda m, t: some.append(m.get_type()), names={"LOCAL_POSITION_NED"})
    v.add_tap(lambda m, t: every.append(m.get_type()))
    with pytest.raises(ValueError):
        v.add_tap(lambda m, t: None, after_frame=True, names={"ATTITUDE"})
    plain = MavCodec().decode_datagram(data)
    _, later = MavCodec().scan_lazy(data, frozenset())
    for msgs in (plain, later()):
        for m in msgs:
            v._on_message(m)
    assert some == ["LOCAL_POSITION_NED"] * 2
    assert every == ["ATTITUDE", "LOCAL_POSITION_NED"] * 2
    assert v.cache["ATTITUDE"].msg.roll == pytest.approx(0.1) and v.cache["LOCAL_POSITION_NED"].t_us == 10_000
