"""Heartbeat loss judged on evidence (issue 18): the awake clock, the loss rule, and a VehicleSession against
stand-in vehicles over real UDP whose clock stops, keeps running or slows down while the service's event loop
is blocked -- and one that really stops sending, which must still be reported within the timeout."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Callable, Coroutine
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from flightsvc.errors import HeartbeatLost
from flightsvc.link import mavlink
from flightsvc.liveness import AwakeClock, heartbeat_lost
from flightsvc.vehicle import WATCHDOG_PERIOD_S, VehicleSession
from tests.sitl import free_udp_port

# ----------------------------------------------------------------------------- pure parts


def test_awake_clock_discounts_a_pause_but_not_regular_ticks() -> None:
    c = AwakeClock(100.0, period_s=0.25, slack_s=0.25)
    for k in range(1, 9):  # two seconds of regular (slightly late) ticks
        c.tick(100.0 + 0.26 * k)
    assert c.paused_s == 0.0
    t = 100.0 + 0.26 * 8
    c.tick(t + 2.5)  # the process was frozen: one tick 2.5 s late
    assert c.pauses == 1
    assert c.paused_s == pytest.approx(2.25)
    assert c.awake(t + 2.5) == pytest.approx(t + 2.5 - 2.25)
    # an instant before the pause keeps its reading; one after it loses the pause
    assert c.awake_at(t) == pytest.approx(t)
    assert c.awake_at(t + 2.6) == pytest.approx(t + 2.6 - 2.25)


def test_awake_clock_books_an_open_pause_when_read() -> None:
    c = AwakeClock(0.0, period_s=0.25, slack_s=0.25)
    # nothing ticked for 3 s (a blocked loop): a reading right after it already discounts it
    assert c.awake(3.0) == pytest.approx(0.25)
    c.tick(3.01)
    assert c.pauses == 1


@given(st.lists(st.floats(0.0, 5.0), min_size=1, max_size=50))
def test_awake_time_never_runs_backwards_nor_faster_than_the_wall(gaps: list[float]) -> None:
    c = AwakeClock(0.0)
    t = 0.0
    last = c.awake(0.0)
    for g in gaps:
        t += g
        c.tick(t)
        a = c.awake(t)
        assert last - 1e-9 <= a <= last + g + 1e-9
        last = a


def test_loss_rule() -> None:
    T = 3.0
    # silent for less than the timeout: alive
    assert not heartbeat_lost(T, 12.0, 10.0, 11.9, 5_000_000, 6_900_000)
    # nothing at all for longer than the timeout: lost, whatever the vehicle's clock said last
    assert heartbeat_lost(T, 14.0, 10.0, 10.5, 5_000_000, 5_500_000)
    # heartbeats late but stamped telemetry still flowing with the vehicle's clock stopped / slow: alive
    assert not heartbeat_lost(T, 14.0, 10.0, 13.9, 5_000_000, 6_000_000)
    # ... with the vehicle's clock running past the timeout: lost (its heartbeat stream stopped)
    assert heartbeat_lost(T, 14.0, 10.0, 13.9, 5_000_000, 8_100_000)
    # clock unknown (no stamped messages): awake time decides
    assert heartbeat_lost(T, 14.0, 10.0, 13.9, None, None)
    # before the first heartbeat nothing is lost
    assert not heartbeat_lost(T, 100.0, None, None, None, None)


# ----------------------------------------------------------------------------- stand-in vehicles


class StandInVehicle(threading.Thread):
    """A vehicle in its own thread (it runs while the service's event loop is blocked): HEARTBEAT once per
    second of its own clock and stamped ATTITUDE at 20 Hz of wall time.  ``clock_rate`` scales its clock;
    ``frozen`` stops it entirely (no clock, no messages) as a frozen lockstep SITL; ``heartbeats`` off sends
    telemetry only; ``silent`` stops everything for good."""

    def __init__(self, port: int, *, clock_rate: float = 1.0, stamped: bool = True) -> None:
        super().__init__(daemon=True)
        self.addr = ("127.0.0.1", port)
        self.clock_rate = clock_rate
        self.stamped = stamped
        self.frozen = threading.Event()
        self.silent = threading.Event()
        self.heartbeats = True
        self.stop = threading.Event()
        self.sent_heartbeats = 0
        self._mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def run(self) -> None:
        t_v = 0.0  # the vehicle's clock (s)
        next_hb = 0.0
        last = time.monotonic()
        while not self.stop.is_set():
            time.sleep(0.05)
            now = time.monotonic()
            if self.frozen.is_set() or self.silent.is_set():
                last = now
                continue
            t_v += (now - last) * self.clock_rate
            last = now
            msgs = [mavlink.MAVLink_attitude_message(int(t_v * 1000), 0, 0, 0, 0, 0, 0) if self.stamped else
                    mavlink.MAVLink_sys_status_message(0, 0, 0, 500, 12000, -1, -1, 0, 0, 0, 0, 0, 0)]
            if self.heartbeats and t_v >= next_hb:
                next_hb += 1.0
                self.sent_heartbeats += 1
                msgs.append(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, mavlink.MAV_STATE_STANDBY, 3))
            for m in msgs:
                self._sock.sendto(m.pack(self._mav), self.addr)
        self._sock.close()


def run_with(vehicle: threading.Thread, main: Callable[[], Coroutine[Any, Any, None]]) -> None:
    """Run ``main`` with the stand-in ``vehicle`` sending; stop and join it after, whatever happened."""
    vehicle.start()
    try:
        asyncio.run(main())
    finally:
        vehicle.stop.set()  # type: ignore[attr-defined]
        vehicle.join()


async def _session(port: int, timeout_s: float) -> VehicleSession:
    v = VehicleSession(f"udpin://127.0.0.1:{port}", heartbeat_timeout_s=timeout_s, connect_timeout_s=5.0)
    await v.open()
    return v


def _block_loop(seconds: float) -> None:
    time.sleep(seconds)  # the whole event loop stops, as in a VM freeze of the service


@pytest.mark.parametrize("vehicle_clock", ["stops", "runs", "runs_pause_unnoticed"])
def test_no_false_loss_while_the_service_is_frozen(vehicle_clock: str) -> None:
    """The event loop blocked for 2.5 s with a 2 s timeout and a pending wait: the vehicle's clock either
    stops too (a lockstep SITL on the same frozen VM: its next heartbeat comes 1 s + the freeze later) or
    keeps running (its heartbeats queue in the socket, read before any verdict).  No loss either way, and
    the pending wait resolves when the vehicle's next heartbeats arrive.  ``runs_pause_unnoticed`` turns
    the awake clock's pause detection off and sends no stamped message (no vehicle clock), so only the read
    of every queued datagram saves it."""
    port = free_udp_port()
    veh = StandInVehicle(port, stamped=vehicle_clock != "runs_pause_unnoticed")

    async def main() -> None:
        v = await _session(port, timeout_s=2.0)
        assert v.awake is not None
        if vehicle_clock == "runs_pause_unnoticed":
            v.awake.slack_s = 1e9
        try:
            await asyncio.sleep(0.6)
            n0 = v.heartbeats
            wait = asyncio.ensure_future(v.wait_for(lambda m: v.heartbeats >= n0 + 3, 10.0, what="heartbeats"))
            await asyncio.sleep(0.3)
            for _ in range(2):
                if vehicle_clock == "stops":
                    veh.frozen.set()
                _block_loop(2.5)
                veh.frozen.clear()
                await asyncio.sleep(1.0)
            await wait  # raises HeartbeatLost on a false loss
            assert not v.heartbeat_lost
            if vehicle_clock != "runs_pause_unnoticed":
                assert v.awake.pauses >= 2 and v.awake.longest_pause_s > 2.0
        finally:
            await v.close()

    run_with(veh, main)


def test_slow_vehicle_clock_is_not_a_loss() -> None:
    """A lockstep vehicle running at 0.4x real time (a loaded SITL) sends its 1 Hz heartbeat every 2.5 s of
    wall time, beyond a 2 s timeout, while its stamped telemetry keeps coming: judged in vehicle time, it is
    alive."""
    port = free_udp_port()
    veh = StandInVehicle(port, clock_rate=0.4)

    async def main() -> None:
        v = await _session(port, timeout_s=2.0)
        try:
            n0 = v.heartbeats
            await v.wait_for(lambda m: v.heartbeats >= n0 + 3, 15.0, what="three slow heartbeats")
            assert not v.heartbeat_lost
        finally:
            await v.close()

    run_with(veh, main)


@pytest.mark.parametrize("how", ["silent", "heartbeats_stop"])
def test_real_loss_is_reported_within_the_timeout(how: str) -> None:
    """A vehicle that stops sending anything, or stops its heartbeat while its clock (and telemetry) runs,
    is reported lost within the timeout plus one watchdog period (plus the VM's pauses, which do not count)."""
    port = free_udp_port()
    veh = StandInVehicle(port)

    async def main() -> None:
        v = await _session(port, timeout_s=1.5)
        try:
            await asyncio.sleep(1.2)
            assert v.awake is not None
            if how == "silent":
                veh.silent.set()
            else:
                veh.heartbeats = False
            last_hb = v.awake.awake_at(v.last_heartbeat_s or 0.0)
            with pytest.raises(HeartbeatLost, match="heartbeat lost"):
                await v.wait_for(lambda m: False, 30.0, what="nothing")
            detected = v.awake_now()
            assert v.heartbeat_lost
            # never before the timeout, and within it plus one period (+ scheduling slack) of awake time
            assert detected - last_hb > 1.5
            assert detected - last_hb < 1.5 + WATCHDOG_PERIOD_S + 0.35
        finally:
            await v.close()

    run_with(veh, main)


def test_udp_read_pending_delivers_every_queued_datagram_in_order() -> None:
    from flightsvc.link import MavCodec, UdpLink, parse_url

    async def main() -> None:
        link = UdpLink(parse_url("udpin://127.0.0.1:0"), MavCodec())
        got: list[int] = []
        link.set_receiver(lambda m: got.append(m.time_boot_ms))
        await link.open()
        addr = link.local_address
        assert addr is not None
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for k in range(200):  # queued while the loop does not run
                s.sendto(mavlink.MAVLink_attitude_message(k, 0, 0, 0, 0, 0, 0).pack(mav), addr)
            await asyncio.sleep(0)  # not long enough for the loop to read 200 datagrams
            n = link.read_pending()
        assert got == list(range(200)) and n >= 190  # the loop itself reads one datagram per pass
        assert link.read_pending() == 0
        await link.close()

    asyncio.run(main())
