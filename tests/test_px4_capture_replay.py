"""The real PX4 v1.17 SITL traffic replayed into a VehicleSession over real UDP (issue 18): the stretch of
``false_heartbeat_loss.pcap.gz`` where the service declared "vehicle heartbeat lost" while PX4 kept sending.

In that capture PX4's heartbeat came 3.07 s after the previous one (a VM freeze; PX4 SIH's lockstep clock
stopped with it and its telemetry resumed with ``time_boot_ms`` barely advanced).  Replayed with its
recorded timing into a service that is *not* frozen itself, the awake clock sees no pause, so only the
vehicle-time rule can tell the link is alive.  The test's timeout is 2.5 s, shorter than that heartbeat gap
and longer than the capture's longest silence (1.99 s without any datagram), so awake time alone would
declare the loss for certain: the session must not, and when the replay ends (the vehicle really goes
silent) it must."""

from __future__ import annotations

import asyncio
import itertools
import socket
import threading
import time

import pytest

from flightsvc.errors import HeartbeatLost
from flightsvc.vehicle import TakeoffDone, VehicleSession
from tests.px4_capture import PX4_PORT, captures, datagrams
from tests.sitl import free_udp_port

CAPTURE = next((p for p in captures() if p.name == "false_heartbeat_loss.pcap.gz"), None)
pytestmark = pytest.mark.skipif(CAPTURE is None, reason="the PX4 captures (shared/data) are not here")

WINDOW_S = (48.0, 56.5)
"""Seconds from the capture's start: the second attempt's takeoff and the heartbeat gap 50.74 -> 53.81 s."""


def _px4_window(window_s: tuple[float, float] = WINDOW_S) -> list[tuple[float, bytes]]:
    assert CAPTURE is not None
    rows = list(datagrams(CAPTURE))
    t0 = rows[0][0]
    return [(t - t0, p) for t, s, _d, p in rows if s == PX4_PORT and window_s[0] <= t - t0 <= window_s[1]]


class Replay(threading.Thread):
    """Sends the captured PX4 datagrams to ``port`` with their recorded spacing."""

    def __init__(self, rows: list[tuple[float, bytes]], port: int) -> None:
        super().__init__(daemon=True)
        self.rows = rows
        self.addr = ("127.0.0.1", port)
        self.finished = threading.Event()

    def run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            start = time.monotonic() - self.rows[0][0]
            for t, p in self.rows:
                delay = start + t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                s.sendto(p, self.addr)
        self.finished.set()


def test_replayed_px4_freeze_is_not_a_heartbeat_loss() -> None:
    rows = _px4_window()
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(rows)]
    assert max(gaps) > 1.9  # the capture's freeze is in the window (no datagram for 1.99 s)
    port = free_udp_port()
    rep = Replay(rows, port)

    async def main() -> None:
        v = VehicleSession(f"udpin://127.0.0.1:{port}", heartbeat_timeout_s=2.5, connect_timeout_s=5.0)
        rep.start()
        await v.open()
        try:
            while not rep.finished.is_set():
                await asyncio.sleep(0.1)
                assert not v.heartbeat_lost, "false heartbeat loss on PX4's own traffic"
            assert v.heartbeats >= 6
            # then PX4 really stops (nothing more is sent): lost within the timeout plus a period
            with pytest.raises(HeartbeatLost):
                await v.wait_for(lambda m: False, 10.0, what="nothing")
        finally:
            await v.close()

    asyncio.run(main())


def test_replayed_px4_takeoff_ends_once_px4_holds() -> None:
    """The capture's first attempt timed out "waiting for takeoff to 1.00 m": PX4 took off (AUTO_TAKEOFF at
    13.95 s, takeoff detected 14.26 s) and switched to AUTO_LOITER at 18.12 s, but its altitude hold wandered
    between 0.3 and 1.4 m (its height estimate reset in flight: HOME_POSITION's local z jumped by up to
    1.2 m), so "within 0.1 m and below 0.2 m/s" never held at one instant in 30 s.  Replayed: the tight
    rule alone never ends the takeoff; with the settle rule it ends about 5 s of vehicle time after PX4
    entered AUTO_LOITER, within 0.5 m of the target."""
    rows = _px4_window((11.0, 27.0))
    port = free_udp_port()
    rep = Replay(rows, port)

    async def main() -> None:
        v = VehicleSession(f"udpin://127.0.0.1:{port}", heartbeat_timeout_s=3.0, connect_timeout_s=5.0)
        rep.start()
        await v.open()
        try:
            pos = v.position()
            assert pos is not None and abs(pos.pos_ned_m[2] - 0.09) < 0.05  # on the ground, before takeoff
            target_z = float(pos.pos_ned_m[2]) - 1.0
            tight = asyncio.ensure_future(v.wait_for(TakeoffDone(v, target_z, 0.1, 0.5, 1e9), 30.0, what="t"))
            done = TakeoffDone(v, target_z, 0.1, 0.5, 5.0)
            await v.wait_for(done, 20.0, what="takeoff (settle rule)")
            assert done.loiter_since_us is not None
            assert v.vehicle_t_us - done.loiter_since_us >= 5_000_000
            p = v.position()
            assert p is not None and abs(float(p.pos_ned_m[2]) - target_z) < 0.5
            await asyncio.to_thread(rep.finished.wait, 30.0)
            await asyncio.sleep(0.1)
            assert not tight.done()  # the tight rule alone is still waiting when the capture ends
            tight.cancel()
        finally:
            await v.close()

    asyncio.run(main())
