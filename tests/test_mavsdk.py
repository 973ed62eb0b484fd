"""The real MAVSDK (4.x, libcmavsdk in the wheel, asyncio API) flies `simplant serve` as it would fly PX4
SITL: connect, read position / attitude / armed / flight mode, arm, offboard position setpoint + start,
reach a point within 0.1 m, stop offboard into hold, land, disarm.  Realtime clock at 2x."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import pytest

from tests.sitl import SimplantProcess, first, mavsdk_autopilot

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

pytestmark = [pytest.mark.sitl, pytest.mark.slow, pytest.mark.wallclock]

SPEED = 2.0


async def _fly(sp: SimplantProcess) -> dict:
    out: dict = {}
    async with mavsdk_autopilot(sp, timeout_s=15.0) as system:
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        pv = await first(tel.subscribe_position_velocity_ned())
        out["pos0"] = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
        att = await first(tel.subscribe_attitude_euler())
        out["att0"] = (att.roll_deg, att.pitch_deg, att.yaw_deg)
        out["armed0"] = await first(tel.subscribe_armed())
        out["mode0"] = await first(tel.subscribe_flight_mode())

        # arming is refused for the first 2 s of vehicle time (preflight), as PX4 SITL
        deadline = time.monotonic() + 20.0
        while True:
            try:
                await action.arm()
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.5)
        out["armed1"] = await first(tel.subscribe_armed(), lambda a: a)

        target = (0.4, -0.3, -1.0)
        await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -1.0, 0.0))
        await offboard.start()
        out["mode_offboard"] = await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD)
        await offboard.set_position_ned(PositionNedYaw(*target, 0.0))

        def near(p) -> bool:
            q = p.position
            return math.dist((q.north_m, q.east_m, q.down_m), target) < 0.1

        reached = await first(tel.subscribe_position_velocity_ned(), near, timeout_s=60.0)
        out["reached"] = (reached.position.north_m, reached.position.east_m, reached.position.down_m)

        await offboard.stop()
        out["mode_hold"] = await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD)
        await action.land()
        out["mode_land"] = await first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.LAND)

        def on_ground(p) -> bool:
            return p.position.down_m > -0.05

        await first(tel.subscribe_position_velocity_ned(), on_ground, timeout_s=60.0)
        # PX4 auto-disarms COM_DISARM_LAND after touchdown; disarm explicitly if it has not yet
        with contextlib.suppress(Exception):
            await action.disarm()
        out["armed_end"] = await first(tel.subscribe_armed(), lambda a: not a, timeout_s=20.0)
    return out


def test_mavsdk_offboard_flight():
    with SimplantProcess(profile="crazyflie21", clock="realtime", speed=SPEED) as sp:
        out = asyncio.run(asyncio.wait_for(_fly(sp), 240.0))
        assert sp.alive(), sp.stderr_text()
    x, y, z = out["pos0"]
    assert math.hypot(x, y) < 0.1 and abs(z) < 0.1  # on the ground at home
    assert all(abs(a) < 10.0 for a in out["att0"][:2])  # level (degrees)
    assert out["armed0"] is False and out["armed1"] is True
    assert out["mode0"] in (FlightMode.HOLD, FlightMode.POSCTL, FlightMode.READY)
    assert out["mode_offboard"] == FlightMode.OFFBOARD
    assert math.dist(out["reached"], (0.4, -0.3, -1.0)) < 0.1
    assert out["mode_hold"] == FlightMode.HOLD and out["mode_land"] == FlightMode.LAND
    assert out["armed_end"] is False
