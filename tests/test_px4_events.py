"""PX4 events (issue 18): named from the ids of known event names, checked on a real PX4 v1.17 capture, and
shown to the user when the vehicle refuses to arm or to change mode (a stand-in vehicle over real UDP)."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest

from flightsvc.errors import CommandDenied
from flightsvc.link import MavCodec, mavlink
from flightsvc.px4_events import KNOWN_EVENTS, decode_event, event_id
from flightsvc.vehicle import (
    PX4_AUTO_LOITER,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    VehicleSession,
    px4_custom_mode,
)
from tests.px4_capture import PX4_PORT, captures, datagrams
from tests.sitl import free_udp_port


@pytest.mark.skipif(not captures(), reason="the PX4 captures (shared/data) are not here")
def test_capture_events_are_named_where_px4_said_the_same_in_text() -> None:
    """In the helix capture PX4 says "Armed by external command", "Takeoff detected", "Landing detected"
    and "Disarmed by landing" as STATUSTEXT; the EVENT of the same moment carries the matching name."""
    path = next(p for p in captures() if p.name == "offboard_helix.pcap.gz")
    codec = MavCodec()
    events, texts = [], []
    for _t, src, _d, data in datagrams(path):
        if src != PX4_PORT:
            continue
        for m in codec.decode_datagram(data):
            if m.get_type() == "EVENT":
                events.append(decode_event(m))
            elif m.get_type() == "STATUSTEXT":
                texts.append(str(m.text))
    assert codec.rx_errors == 0 and codec.rx_unknown == 0
    names = [e.name for e in events]
    for name, said in (("commander_armed_by", "Armed by external command"),
                       ("commander_takeoff_detected", "Takeoff detected"),
                       ("commander_landing_detected", "Landing detected"),
                       ("commander_disarmed_by", "Disarmed by landing"),
                       ("navigator_takeoff_default_alt", "Using default takeoff altitude")):
        assert name in names, name
        assert any(t.startswith(said) for t in texts), said
    order = [n for n in names if n in ("commander_armed_by", "commander_takeoff_detected",
                                       "commander_landing_detected", "commander_disarmed_by")]
    assert order == ["commander_armed_by", "commander_takeoff_detected", "commander_landing_detected",
                     "commander_disarmed_by"]
    assert all(e.level == "info" for e in events if e.name in ("commander_armed_by", "commander_disarmed_by"))
    assert len({event_id(n) for n in KNOWN_EVENTS}) == len(KNOWN_EVENTS)  # no two names share an id


class RefusingVehicle(threading.Thread):
    """A PX4 stand-in that refuses arming (EVENT commander_arm_denied_throttle_center, no STATUSTEXT) and
    refuses OFFBOARD while reporting, in CURRENT_MODE, that it meant to enter it."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.addr = ("127.0.0.1", port)
        self.stop = threading.Event()
        self._mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.settimeout(0.05)
        self.seq = 0

    def _send(self, m: object) -> None:
        self._sock.sendto(m.pack(self._mav), self.addr)  # type: ignore[attr-defined]

    def run(self) -> None:
        t0 = time.monotonic()
        loiter = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
        intended = loiter
        next_hb = 0.0
        while not self.stop.is_set():
            t = time.monotonic() - t0
            ms = int(t * 1000)
            if t >= next_hb:
                next_hb += 0.5
                self._send(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    loiter, mavlink.MAV_STATE_STANDBY, 3))
                self._send(mavlink.MAVLink_current_mode_message(0, loiter, intended))
                self._send(mavlink.MAVLink_attitude_message(ms, 0, 0, 0, 0, 0, 0))
            try:
                data = self._sock.recv(2048)
            except TimeoutError:
                continue
            for m in self._mav.parse_buffer(data) or []:
                if m.get_type() != "COMMAND_LONG":
                    continue
                if m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and m.param1 == 1:
                    self.seq += 1
                    self._send(mavlink.MAVLink_event_message(
                        0, 0, event_id("commander_arm_denied_throttle_center"), ms, self.seq, 0x62, [0] * 40))
                    self._send(mavlink.MAVLink_command_ack_message(m.command, mavlink.MAV_RESULT_DENIED))
                elif m.command == mavlink.MAV_CMD_DO_SET_MODE:
                    intended = px4_custom_mode(int(m.param2), int(m.param3))
                    self._send(mavlink.MAVLink_current_mode_message(0, loiter, intended))
                    self._send(mavlink.MAVLink_command_ack_message(m.command, mavlink.MAV_RESULT_TEMPORARILY_REJECTED))
                else:
                    self._send(mavlink.MAVLink_command_ack_message(m.command, mavlink.MAV_RESULT_UNSUPPORTED))
        self._sock.close()


def test_refusals_say_what_px4_said() -> None:
    port = free_udp_port()
    veh = RefusingVehicle(port)

    async def main() -> None:
        v = VehicleSession(f"udpin://127.0.0.1:{port}", connect_timeout_s=5.0)
        veh.start()
        await v.open()
        try:
            with pytest.raises(CommandDenied, match=r"arming denied: throttle above centre.*\(critical\)"):
                await v.arm(within_s=0.0)
            with pytest.raises(CommandDenied, match="vehicle in AUTO_LOITER, intended OFFBOARD"):
                await v.set_mode(PX4_MAIN_OFFBOARD)
            assert v.vehicle_events and v.vehicle_events[-1].name == "commander_arm_denied_throttle_center"
        finally:
            await v.close()

    try:
        asyncio.run(main())
    finally:
        veh.stop.set()
        veh.join()
