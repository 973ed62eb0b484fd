"""Missions, goto (DO_REPOSITION) and orbit (DO_ORBIT) flown by the real MAVSDK (4.x) against
`simplant serve --profile px4_sih_quadx` (realtime clock at 6x): a 3-waypoint mission uploaded, downloaded
equal, flown (waypoints passed in order within 0.35 m, progress 0..3/3), Return and landing at the end;
then a goto that reaches its point and an orbit that circles at its radius (|r - R| bound) while the vehicle
reports ORBIT_EXECUTION_STATUS.  Plus the protocol's refusals on the in-process vehicle."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import time

import pytest
from pymavlink.dialects.v20 import development as pm

from firmware_profiles.frames import geodetic_to_ned, ned_to_geodetic
from simplant.autopilot.mission import MissionError, MissionItem, check_item
from simplant.server import ServeConfig, build
from simplant.server.memory import PEER, MemoryEndpoint
from simplant.server.streams import HOME_ALT_AMSL_M, HOME_LAT_DEG, HOME_LON_DEG
from tests.sitl import SimplantProcess, first, mavsdk_autopilot

REF = (HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_AMSL_M)
WAYPOINTS_NE_M = ((3.0, 0.0), (3.0, 3.0), (0.0, 3.0))
ALT_M = 2.0
SPEED = 6.0


def _latlon(n: float, e: float) -> tuple[float, float]:
    lat, lon, _ = ned_to_geodetic(n, e, 0.0, *REF)
    return lat, lon


async def _fly(sp: SimplantProcess) -> dict:
    from mavsdk.asyncio.plugins.action import ActionAsync, OrbitYawBehavior
    from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
    from mavsdk.asyncio.plugins.mission import MissionAsync, MissionPlan
    from mavsdk.asyncio.plugins.mission import MissionItem as MI
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    out: dict = {"track": [], "progress": [], "orbit_status": []}
    async with mavsdk_autopilot(sp, timeout_s=20.0) as system:
        tel, action, mission = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)
        direct = MavlinkDirectAsync(system)

        async def track():
            async for pv in tel.subscribe_position_velocity_ned():
                p = pv.position
                out["track"].append((time.monotonic(), p.north_m, p.east_m, p.down_m))

        async def progress():
            async for pr in mission.subscribe_mission_progress():
                out["progress"].append((time.monotonic(), pr.current, pr.total))

        async def orbit_status():
            async for m in direct.subscribe_message("ORBIT_EXECUTION_STATUS"):
                out["orbit_status"].append(m.fields_json)

        tasks = [asyncio.ensure_future(f()) for f in (track, progress, orbit_status)]
        t_connect = time.monotonic()
        nan = float("nan")
        items = []
        for n, e in WAYPOINTS_NE_M:
            lat, lon = _latlon(n, e)
            items.append(MI(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=ALT_M, speed_m_s=2.0,
                            is_fly_through=True, gimbal_pitch_deg=nan, gimbal_yaw_deg=nan, camera_action=0,
                            loiter_time_s=nan, camera_photo_interval_s=nan, acceptance_radius_m=0.3, yaw_deg=nan,
                            camera_photo_distance_m=nan, vehicle_action=0))
        await mission.set_return_to_launch_after_mission(True)
        await mission.upload_mission(MissionPlan(items))
        down = await mission.download_mission()
        out["uploaded"] = [(i.latitude_deg, i.longitude_deg, i.relative_altitude_m, i.speed_m_s,
                            i.acceptance_radius_m) for i in items]
        out["downloaded"] = [(i.latitude_deg, i.longitude_deg, i.relative_altitude_m, i.speed_m_s,
                              i.acceptance_radius_m) for i in down.mission_items]
        deadline = time.monotonic() + 20.0
        while True:  # refused for the first 2 s of vehicle time (preflight), as PX4 SITL
            try:
                await action.arm()
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.3)
        out["t_start"] = time.monotonic()
        await mission.start_mission()
        await first(tel.subscribe_in_air(), lambda a: a, timeout_s=30.0)
        await first(tel.subscribe_armed(), lambda a: not a, timeout_s=60.0)  # landed at home, auto-disarmed
        out["t_mission_end"] = time.monotonic()
        out["finished"] = await mission.is_mission_finished()

        # goto: take off, then DO_REPOSITION to a point 2 m north, -2 m east, 3 m up
        await action.set_takeoff_altitude(2.0)
        deadline = time.monotonic() + 20.0
        while True:
            try:
                await action.arm()
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.3)
        await action.takeoff()
        await asyncio.sleep(0.5)
        goto = (2.0, -2.0, -3.0)
        lat, lon = _latlon(goto[0], goto[1])
        await action.goto_location(lat, lon, HOME_ALT_AMSL_M - goto[2], 0.0)
        pv = await first(tel.subscribe_position_velocity_ned(),
                         lambda pv: math.dist((pv.position.north_m, pv.position.east_m, pv.position.down_m), goto)
                         < 0.15, timeout_s=30.0)
        out["goto_reached"] = pv is not None

        # orbit: 2 m radius at 1.5 m/s about a centre 2 m north of the goto point (the vehicle is on the circle)
        center = (goto[0] + 2.0, goto[1])
        lat, lon = _latlon(*center)
        out["t_orbit"] = time.monotonic()
        await action.do_orbit(2.0, 1.5, OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER, lat, lon,
                              HOME_ALT_AMSL_M - goto[2])
        state = {"last": None, "turned": 0.0}

        def one_turn(pv) -> bool:  # accumulate the angle about the centre: one full circle and a quarter
            a = math.atan2(pv.position.east_m - center[1], pv.position.north_m - center[0])
            if state["last"] is not None:
                state["turned"] += math.remainder(a - state["last"], 2 * math.pi)
            state["last"] = a
            return state["turned"] > 2.5 * math.pi

        out["orbit_done"] = await first(tel.subscribe_position_velocity_ned(), one_turn, timeout_s=40.0) is not None
        out["t_orbit_end"] = time.monotonic()
        out["orbit_center"] = center
        out["t_connect"] = t_connect
        for t in tasks:
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
    return out


@pytest.mark.wallclock
@pytest.mark.sitl
def test_mavsdk_mission_goto_orbit():
    pytest.importorskip("mavsdk")
    with SimplantProcess(profile="px4_sih_quadx", clock="realtime", speed=SPEED) as sp:
        t0 = time.monotonic()
        out = asyncio.run(asyncio.wait_for(_fly(sp), 240.0))
        assert sp.alive(), sp.stderr_text()
    print(f"connect {out['t_connect'] - t0:.1f} s, mission {out['t_mission_end'] - out['t_start']:.1f} s, "
          f"goto+orbit {out['t_orbit_end'] - out['t_mission_end']:.1f} s")
    # downloaded equal to what was uploaded (degE7 on the wire)
    assert len(out["downloaded"]) == 3
    for up, dn in zip(out["uploaded"], out["downloaded"]):
        assert dn[0] == pytest.approx(up[0], abs=2e-7) and dn[1] == pytest.approx(up[1], abs=2e-7)
        assert dn[2:] == pytest.approx(up[2:], abs=1e-4)
    # flown: each waypoint passed within 0.35 m, in order
    track = [x for x in out["track"] if out["t_start"] <= x[0] <= out["t_mission_end"]]
    t_closest = []
    for n, e in WAYPOINTS_NE_M:
        d, t = min((math.dist((x[1], x[2], x[3]), (n, e, -ALT_M)), x[0]) for x in track)
        assert d < 0.35, (n, e, d)
        t_closest.append(t)
    assert t_closest == sorted(t_closest)
    print("waypoint closest approach m:", [round(min(math.dist((x[1], x[2], x[3]), (n, e, -ALT_M)) for x in track), 3)
                                            for n, e in WAYPOINTS_NE_M])
    # progress: the items one after the other up to 3/3, finished
    prog = [c for t, c, total in out["progress"] if out["t_start"] <= t <= out["t_mission_end"]]
    assert prog == sorted(prog) and prog[-1] == 3 and {1, 2} <= set(prog) and out["finished"]
    # ended with Return: on the ground near home
    end = track[-1]
    assert math.hypot(end[1], end[2]) < 0.3 and abs(end[3]) < 0.1
    assert out["goto_reached"]
    # orbit: clockwise (positive radius and speed) a full circle and a quarter; after the first quarter
    # turn (the spin-up) the distance to the centre stays within 0.3 m of 2 m
    assert out["orbit_done"]
    cn, ce = out["orbit_center"]
    orbit = [x for x in out["track"] if out["t_orbit"] <= x[0] <= out["t_orbit_end"]]
    ang = [math.atan2(x[2] - ce, x[1] - cn) for x in orbit]
    turned = [0.0]
    for a, b in itertools.pairwise(ang):
        turned.append(turned[-1] + math.remainder(b - a, 2 * math.pi))
    radii = [math.hypot(x[1] - cn, x[2] - ce) for x, t in zip(orbit, turned) if t > 0.5 * math.pi]
    assert len(radii) > 20 and max(abs(r - 2.0) for r in radii) < 0.3, (min(radii), max(radii))
    print(f"orbit radius m: min {min(radii):.3f} max {max(radii):.3f} (R = 2)")
    assert out["orbit_status"], "no ORBIT_EXECUTION_STATUS"
    assert '"radius":2' in out["orbit_status"][-1].replace(" ", "")


# ---------------------------------------------------------------- the protocol's refusals (in process)


class _Gcs:
    def __init__(self) -> None:
        self.out: list[bytes] = []
        self.server, _ = build(ServeConfig(profile="px4_sih_quadx", clock="lockstep"),
                               endpoint=MemoryEndpoint(self.out.append))
        self.mav = pm.MAVLink(None, srcSystem=255, srcComponent=190)

    def send(self, msg) -> list:
        self.out.clear()
        self.server.receive_datagram(bytes(msg.pack(self.mav)), PEER)
        self.server.pump()
        self.server.ep.flush()
        p = pm.MAVLink(None)
        p.robust_parsing = True
        got = []
        for d in self.out:
            got += p.parse_buffer(d) or []
        return got


def _one(msgs, name):
    found = [m for m in msgs if m.get_type() == name]
    assert len(found) == 1, [m.get_type() for m in msgs]
    return found[0]


def _item(seq, cmd=pm.MAV_CMD_NAV_WAYPOINT, frame=pm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=473978000, y=85456000,
          z=2.0, p1=0.0):
    return pm.MAVLink_mission_item_int_message(1, 1, seq, frame, cmd, 0, 1, p1, 0, 0, math.nan, x, y, z, 0)


def test_mission_protocol_refusals_and_current():
    g = _Gcs()
    assert _one(g.send(pm.MAVLink_mission_count_message(1, 1, 3, 0)), "MISSION_REQUEST_INT").seq == 0
    assert _one(g.send(_item(0)), "MISSION_REQUEST_INT").seq == 1
    assert _one(g.send(_item(0)), "MISSION_REQUEST_INT").seq == 1  # a repeat: the expected one again
    assert _one(g.send(_item(2)), "MISSION_REQUEST_INT").seq == 1  # out of order: likewise
    ack = _one(g.send(_item(1, frame=pm.MAV_FRAME_BODY_FRD)), "MISSION_ACK")
    assert ack.type == pm.MAV_MISSION_UNSUPPORTED_FRAME
    assert _one(g.send(_item(0)), "MISSION_ACK").type == pm.MAV_MISSION_ERROR  # no upload in progress now
    assert _one(g.send(pm.MAVLink_mission_count_message(1, 1, 2000, 0)), "MISSION_ACK").type == pm.MAV_MISSION_NO_SPACE
    g.send(pm.MAVLink_mission_count_message(1, 1, 2, 0))
    g.send(_item(0))
    assert _one(g.send(_item(1, cmd=pm.MAV_CMD_DO_JUMP)), "MISSION_ACK").type == pm.MAV_MISSION_UNSUPPORTED
    g.send(pm.MAVLink_mission_count_message(1, 1, 2, 0))
    g.send(_item(0))
    assert _one(g.send(_item(1, p1=math.inf)), "MISSION_ACK").type == pm.MAV_MISSION_INVALID_PARAM1
    # a good one; the download gives it back; the current item is settable within range only
    g.send(pm.MAVLink_mission_count_message(1, 1, 2, 0))
    g.send(_item(0))
    assert _one(g.send(_item(1, x=473979000)), "MISSION_ACK").type == pm.MAV_MISSION_ACCEPTED
    assert _one(g.send(pm.MAVLink_mission_request_list_message(1, 1, 0)), "MISSION_COUNT").count == 2
    it = _one(g.send(pm.MAVLink_mission_request_int_message(1, 1, 1, 0)), "MISSION_ITEM_INT")
    assert (it.seq, it.x, it.y, it.z, it.current) == (1, 473979000, 85456000, 2.0, 0)
    bad = _one(g.send(pm.MAVLink_mission_request_int_message(1, 1, 5, 0)), "MISSION_ACK")
    assert bad.type == pm.MAV_MISSION_INVALID_SEQUENCE
    cmd = pm.MAVLink_command_long_message(1, 1, pm.MAV_CMD_DO_SET_MISSION_CURRENT, 0, 1, 0, 0, 0, 0, 0, 0)
    msgs = g.send(cmd)
    assert _one(msgs, "COMMAND_ACK").result == pm.MAV_RESULT_ACCEPTED and _one(msgs, "MISSION_CURRENT").seq == 1
    cmd = pm.MAVLink_command_long_message(1, 1, pm.MAV_CMD_DO_SET_MISSION_CURRENT, 0, 7, 0, 0, 0, 0, 0, 0)
    assert _one(g.send(cmd), "COMMAND_ACK").result == pm.MAV_RESULT_DENIED
    assert _one(g.send(pm.MAVLink_mission_clear_all_message(1, 1, 0)), "MISSION_ACK").type == pm.MAV_MISSION_ACCEPTED
    assert _one(g.send(pm.MAVLink_mission_request_list_message(1, 1, 0)), "MISSION_COUNT").count == 0
    # goto / orbit need a flying vehicle (PX4: temporarily rejected on the ground)
    for c in (pm.MAV_CMD_DO_REPOSITION, pm.MAV_CMD_DO_ORBIT):
        msgs = g.send(pm.MAVLink_command_int_message(1, 1, pm.MAV_FRAME_GLOBAL_INT, c, 0, 0, 2.0, 1, 0, math.nan,
                                                     473978000, 85456000, 490.0))
        assert _one(msgs, "COMMAND_ACK").result == pm.MAV_RESULT_TEMPORARILY_REJECTED


def test_item_checks_and_global_ned_round_trip():
    with pytest.raises(MissionError) as e:
        check_item(MissionItem(0, pm.MAV_FRAME_GLOBAL_INT, pm.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, 0, 0, 5.0))
    assert e.value.result == pm.MAV_MISSION_INVALID_PARAM5_X  # a waypoint needs a position
    n, e_, d = geodetic_to_ned(*ned_to_geodetic(12.5, -7.25, -3.0, *REF), *REF)
    assert (n, e_, d) == pytest.approx((12.5, -7.25, -3.0), abs=1e-9)
    # 1e-7 degree (the wire's resolution) is about 1.1 cm north
    assert geodetic_to_ned(REF[0] + 1e-7, REF[1], REF[2], *REF)[0] == pytest.approx(0.0111, abs=1e-4)


def test_executor_and_orbit_pure():
    """The executor on a scripted path: DO items passed over, waypoints reached in order only inside the
    acceptance radius and after their hold time, then hold; the orbit's speed limit and direction."""
    from simplant.autopilot.mission import MissionExecutor, to_nav_items
    from simplant.autopilot.orbit import Orbit

    def wp(seq, n, e, hold=0.0, cmd=pm.MAV_CMD_NAV_WAYPOINT, p2=0.5):
        lat, lon = _latlon(n, e)
        return MissionItem(seq, pm.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1, hold, p2, 0, math.nan,
                           round(lat * 1e7), round(lon * 1e7), 2.0)

    items = [wp(0, 4.0, 0.0), MissionItem(1, 2, pm.MAV_CMD_DO_CHANGE_SPEED, 0, 1, 1, 1.5, -1, 0, 0, 0, 0.0),
             wp(2, 4.0, 4.0, hold=1.0)]
    ex = MissionExecutor(to_nav_items(items, *REF))
    sp = ex.step(0, (0.0, 0.0, -2.0), True, False, 0.0, 0.0)
    assert sp.kind == "position" and sp.pos_ned_m == pytest.approx((4.0, 0.0, -2.0), abs=0.02) and not ex.reached
    ex.step(1, (3.4, 0.0, -2.0), True, False, 0.0, 0.0)  # 0.6 m off: outside the 0.5 m radius
    assert not ex.reached
    ex.step(2, (3.6, 0.0, -2.0), True, False, 0.0, 0.0)
    assert ex.reached == [0]
    sp = ex.step(3, (3.6, 0.0, -2.0), True, False, 0.0, 0.0)  # the speed item, then waypoint 2 at 1.5 m/s
    assert sp.pos_ned_m == pytest.approx((4.0, 4.0, -2.0), abs=0.02) and sp.vel_max_xy_m_s == 1.5
    ex.step(1_000_000, (4.0, 3.9, -2.0), True, False, 0.0, 0.0)
    ex.step(1_900_000, (4.0, 3.9, -2.0), True, False, 0.0, 0.0)
    assert ex.reached == [0] and not ex.finished  # holding param1 = 1 s
    ex.step(2_000_000, (4.0, 3.9, -2.0), True, False, 0.0, 0.0)
    assert ex.reached == [0, 2] and ex.finished
    assert ex.step(2_100_000, (4.1, 3.9, -2.0), True, False, 0.0, 0.0).kind == "hold"
    # orbit: clockwise seen from above (north -> east), speed limited to sqrt(a r)
    o = Orbit(0.0, 0.0, -3.0, 2.0, 5.0)
    s = o.step((2.0, 0.0, -3.0), 0.0, acc_hor_m_s2=2.0, vel_max_m_s=10.0, cruise_m_s=5.0)
    assert s.vel_ned_m_s == pytest.approx((0.0, 2.0, 0.0)) and s.acc_ned_m_s2 == pytest.approx((-2.0, 0.0, 0.0))
    assert abs(math.remainder(s.yaw_rad - math.pi, 2 * math.pi)) < 1e-9  # front to the centre (south)
    s = Orbit(0.0, 0.0, -3.0, -2.0, 1.0).step((2.0, 0.0, -3.0), 0.0, 3.0, 10.0, 5.0)
    assert s.vel_ned_m_s == pytest.approx((0.0, -1.0, 0.0))  # negative radius: counter-clockwise
    assert Orbit(0.0, 0.0, -3.0, 2.0, 1.0).step((10.0, 0.0, -3.0), 0.0, 3.0, 10.0, 5.0).approaching
