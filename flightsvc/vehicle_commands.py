"""The vehicle's typed requests, as a part of :class:`~flightsvc.vehicle.VehicleSession`: COMMAND_LONG with
acks and retries, arming, PX4 modes, takeoff and landing, parameters, and what the vehicle said about a
refusal.  Every wait runs on the session's awake time (``wait_awake`` / ``wait_for``).

PX4 specifics (measured on PX4 v1.17 SITL): DO_SET_MODE gets two COMMAND_ACKs (ACCEPTED from the MAVLink
receiver at once, then the commander's verdict) -- the second one or the heartbeat's custom_mode decide;
arming is refused for ~2 s after boot (``arm`` retries within a bounded time); after landing and auto-disarm
the heartbeat keeps the last user mode, so landing is detected from EXTENDED_SYS_STATE's landed_state and the
armed flag, never from the mode.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
import time
from collections import deque
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

import numpy as np

from firmware_profiles.mavlink_wire import px4_modes
from firmware_profiles.mavlink_wire.px4_modes import px4_custom_mode, px4_mode_name
from flightsvc.errors import CommandDenied, CommandTimeout, FlightError, ParamError
from flightsvc.link import MAVLinkMessage, mavlink
from flightsvc.px4_events import VehicleEvent

if TYPE_CHECKING:
    from flightsvc.vehicle import VehicleSession

# PX4 custom modes (main mode << 16 | sub mode << 24): the wire module's table under these names
PX4_MAIN_MANUAL = px4_modes.MAIN_MANUAL
PX4_MAIN_ALTCTL = px4_modes.MAIN_ALTCTL
PX4_MAIN_POSCTL = px4_modes.MAIN_POSCTL
PX4_MAIN_AUTO = px4_modes.MAIN_AUTO
PX4_MAIN_ACRO = px4_modes.MAIN_ACRO
PX4_MAIN_OFFBOARD = px4_modes.MAIN_OFFBOARD
PX4_MAIN_STABILIZED = px4_modes.MAIN_STABILIZED
PX4_AUTO_READY = px4_modes.SUB_AUTO_READY
PX4_AUTO_TAKEOFF = px4_modes.SUB_AUTO_TAKEOFF
PX4_AUTO_LOITER = px4_modes.SUB_AUTO_LOITER
PX4_AUTO_MISSION = px4_modes.SUB_AUTO_MISSION
PX4_AUTO_RTL = px4_modes.SUB_AUTO_RTL
PX4_AUTO_LAND = px4_modes.SUB_AUTO_LAND
_same_mode = px4_modes.px4_same_mode

LANDED_UNDEFINED = mavlink.MAV_LANDED_STATE_UNDEFINED
LANDED_ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
LANDED_IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS


class VehicleCommands:
    """The requests part of a VehicleSession (it provides the state and waits these methods use)."""

    # provided by VehicleSession
    target_system: int | None
    target_component: int | None
    armed: bool
    custom_mode: int | None
    intended_custom_mode: int | None
    landed_state: int
    vehicle_t_us: int
    param_bytewise: bool
    statustext: deque[tuple[int, int, str]]
    vehicle_events: deque[VehicleEvent]
    _params: dict[str, tuple[float, int]]
    _src: tuple[int, int]

    def start_command(self, command: int, params: Iterable[float], confirmation: int = 0,
                      acks: int = 1) -> asyncio.Future[Any]:
        """Send COMMAND_LONG now and return a future resolving with the deciding COMMAND_ACK: the first
        ack whose result is final (not IN_PROGRESS) and, when ``acks`` is 2 (DO_SET_MODE on PX4), the
        second ACCEPTED one, or the first refusal.  Synchronous, so the lockstep runner can call it."""
        p = [float(x) for x in params] + [0.0] * 7
        seen = [0]

        def check(m: MAVLinkMessage | None) -> bool:
            if m is None or m.get_type() != "COMMAND_ACK" or m.command != command:
                return False
            tgt = getattr(m, "target_system", 0)
            if tgt not in (0, self._src[0]):
                return False
            if m.result == IN_PROGRESS:
                return False
            if m.result != ACCEPTED:
                return True
            seen[0] += 1
            return seen[0] >= acks

        fut = self.condition(check, grant=False)
        self.send(mavlink.MAVLink_command_long_message(self.target_system or 1, self.target_component or 1,
                                                       command, confirmation, *p[:7]))
        self._grant_if_idle()
        return fut

    async def command(self, command: int, params: Iterable[float] = (), *, timeout_s: float = 1.0,
                      retries: int = 3, check: bool = True) -> int:
        """COMMAND_LONG with retries; returns the MAV_RESULT (raises CommandDenied if ``check`` and not
        ACCEPTED, CommandTimeout if no ack)."""
        params = tuple(params)
        for attempt in range(retries):
            fut = self.start_command(command, params, confirmation=attempt)
            if not await self.wait_awake({fut}, timeout_s):
                fut.cancel()
                continue
            ack = fut.result()
            if check and ack.result != ACCEPTED:
                raise CommandDenied(command, ack.result)
            return int(ack.result)
        raise CommandTimeout(command, retries, timeout_s * retries)

    async def arm(self, *, force: bool = False, within_s: float = 5.0) -> None:
        """Arm; a refusal (PX4 refuses for ~2 s after boot, or until its estimator is ready) is retried
        every 0.25 s of vehicle time until ``within_s`` (vehicle time) has passed."""
        start_us = self.vehicle_now_us()
        deadline = time.monotonic() + max(within_s * 4, 10.0)
        while True:
            result = await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, 21196 if force else 0),
                                        check=False)
            if result == ACCEPTED:
                with contextlib.suppress(FlightError):  # the heartbeat shows it (bounded)
                    await self.wait_for(lambda m: self.armed, 3.0, what="armed heartbeat")
                self.armed = True
                return
            if result not in (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, mavlink.MAV_RESULT_DENIED,
                              mavlink.MAV_RESULT_FAILED) or \
                    self.vehicle_now_us() - start_us > within_s * 1e6 or time.monotonic() > deadline:
                raise CommandDenied(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, result,
                                    f"arming refused by the vehicle: {_result(result)}"
                                    f"{self._last_text()}")
            await self.sleep_vehicle(0.25)

    async def disarm(self, *, force: bool = False) -> None:
        await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (0, 21196 if force else 0))
        with contextlib.suppress(FlightError):
            await self.wait_for(lambda m: not self.armed, 3.0, what="disarmed heartbeat")

    def start_set_mode(self, main_mode: int, sub_mode: int = 0) -> asyncio.Future[Any]:
        """Send DO_SET_MODE now; the future resolves with the verdict (second ACK on PX4, the first refusal,
        or a heartbeat already showing the mode)."""
        return self.start_command(mavlink.MAV_CMD_DO_SET_MODE,
                                  (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main_mode, sub_mode), acks=2)

    async def set_mode(self, main_mode: int, sub_mode: int = 0, *, timeout_s: float = 1.5,
                       retries: int = 3) -> None:
        """Switch the PX4 custom mode; success = the commander's ACCEPTED (PX4's second ack) or the
        heartbeat showing the mode; raises CommandDenied with the commander's MAV_RESULT."""
        want = px4_mode_name(px4_custom_mode(main_mode, sub_mode))
        for _ in range(retries):
            fut = self.start_set_mode(main_mode, sub_mode)
            hb = self.condition(lambda m: self.in_mode(main_mode, sub_mode))
            try:
                done = await self.wait_awake({fut, hb}, timeout_s)
            finally:
                hb.cancel()
            if hb in done or (fut in done and fut.result().result == ACCEPTED):
                fut.cancel()
                return
            if fut in done:
                raise CommandDenied(mavlink.MAV_CMD_DO_SET_MODE, fut.result().result,
                                    f"mode {want} refused by the vehicle: {_result(fut.result().result)}"
                                    f"{self._last_text()}")
            fut.cancel()
        raise CommandTimeout(mavlink.MAV_CMD_DO_SET_MODE, retries, timeout_s * retries,
                             f"mode {want}: no verdict from the vehicle after {retries} attempts")

    async def set_message_interval(self, msg_id: int, interval_us: int) -> None:
        await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us))

    async def takeoff(self, alt_m: float, *, tolerance_m: float = 0.1, timeout_s: float = 30.0,
                      settle_tolerance_m: float = 0.5, settle_after_s: float = 5.0) -> None:
        """Arm and take off to ``alt_m`` above the current ground position; done when there (within
        ``tolerance_m``, below 0.2 m/s) and out of AUTO_TAKEOFF -- or, once the vehicle has finished its own
        takeoff (AUTO_TAKEOFF, then AUTO_LOITER), when it has held for ``settle_after_s`` of vehicle time
        and is within ``settle_tolerance_m``.  The second rule is for a vehicle whose altitude hold wanders
        more than ``tolerance_m`` (PX4 SIH on a VM that freezes: its height estimate resets in flight and
        the hold bobs by +-0.5 m, so the tight rule may never hold at one instant)."""
        if not math.isfinite(alt_m) or alt_m <= 0:
            from flightsvc.errors import ConfigError

            raise ConfigError(f"takeoff altitude must be a positive number of metres, got {alt_m}")
        with contextlib.suppress(ParamError, CommandTimeout):
            await self.set_param("MIS_TAKEOFF_ALT", float(alt_m))
        pos = self.position()
        z0 = float(pos.pos_ned_m[2]) if pos is not None else 0.0
        if not self.armed:
            await self.arm()
        nan = float("nan")
        await self.command(mavlink.MAV_CMD_NAV_TAKEOFF, (nan, 0, 0, nan, nan, nan, nan), timeout_s=1.0)
        done = TakeoffDone(self, z0 - alt_m, tolerance_m, settle_tolerance_m, settle_after_s)
        await self.wait_for(done, timeout_s, what=f"takeoff to {alt_m:.2f} m")

    async def land(self, *, timeout_s: float = 60.0, wait_disarm: bool = True) -> None:
        """Land (AUTO_LAND) and wait until on the ground (EXTENDED_SYS_STATE landed_state, or disarmed) and,
        if ``wait_disarm``, disarmed (PX4 auto-disarms after COM_DISARM_LAND)."""
        await self.command(mavlink.MAV_CMD_NAV_LAND, (0, 0, 0, float("nan"), float("nan"), float("nan"), 0))
        await self.wait_for(lambda m: self.landed_state == LANDED_ON_GROUND or not self.armed, timeout_s,
                            what="landing")
        if wait_disarm:  # a condition, not an `if self.armed`: decided per message (lockstep determinism)
            try:
                await self.wait_for(lambda m: not self.armed, 15.0, what="auto-disarm after landing")
            except FlightError:
                await self.disarm()

    async def hold(self) -> None:
        await self.set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)

    # ------------------------------------------------------------------ parameters
    def _decode_param(self, value: float, ptype: int) -> float:
        if ptype in (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_REAL64) or not self.param_bytewise:
            return value
        raw = struct.pack("<f", value)
        fmt = {mavlink.MAV_PARAM_TYPE_INT32: "<i", mavlink.MAV_PARAM_TYPE_UINT32: "<I"}.get(ptype)
        if fmt is not None:
            return float(struct.unpack(fmt, raw)[0])
        if ptype in (mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8):
            return float(struct.unpack("<b" if ptype == mavlink.MAV_PARAM_TYPE_INT8 else "<B", raw[:1])[0])
        if ptype in (mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT16):
            return float(struct.unpack("<h" if ptype == mavlink.MAV_PARAM_TYPE_INT16 else "<H", raw[:2])[0])
        return value

    def _encode_param(self, value: float, ptype: int) -> float:
        if ptype in (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_REAL64) or not self.param_bytewise:
            return float(value)
        fmt = "<I" if ptype == mavlink.MAV_PARAM_TYPE_UINT32 else "<i"
        return struct.unpack("<f", struct.pack(fmt, round(value)))[0]

    async def get_param(self, name: str, *, timeout_s: float = 0.5, retries: int = 3) -> float:
        """Read one parameter by name (PARAM_REQUEST_READ); ParamError if the vehicle has no such one."""
        pid = name.encode()[:16]
        for _ in range(retries):
            fut = self.condition(lambda m: m is not None and m.get_type() == "PARAM_VALUE" and
                                 m.param_id == name, grant=False)
            self.send(mavlink.MAVLink_param_request_read_message(self.target_system or 1,
                                                                 self.target_component or 1, pid, -1))
            self._grant_if_idle()
            try:
                m = await asyncio.wait_for(fut, timeout_s)
            except TimeoutError:
                continue
            return self._decode_param(float(m.param_value), int(m.param_type))
        raise ParamError(f"parameter {name}: the vehicle does not answer (no such parameter?)")

    async def set_param(self, name: str, value: float, *, timeout_s: float = 0.5, retries: int = 3) -> float:
        """Set one parameter and wait for the PARAM_VALUE echo; returns the value read back."""
        if name not in self._params:
            await self.get_param(name, timeout_s=timeout_s, retries=retries)
        ptype = self._params[name][1]
        enc = self._encode_param(value, ptype)
        pid = name.encode()[:16]
        for _ in range(retries):
            fut = self.condition(lambda m: m is not None and m.get_type() == "PARAM_VALUE" and
                                 m.param_id == name, grant=False)
            self.send(mavlink.MAVLink_param_set_message(self.target_system or 1, self.target_component or 1,
                                                        pid, enc, ptype))
            self._grant_if_idle()
            try:
                m = await asyncio.wait_for(fut, timeout_s)
            except TimeoutError:
                continue
            got = self._decode_param(float(m.param_value), int(m.param_type))
            if not math.isclose(got, float(value), rel_tol=1e-5, abs_tol=1e-6):
                raise ParamError(f"parameter {name}: set to {value} but the vehicle kept {got}")
            return got
        raise ParamError(f"parameter {name}: no PARAM_VALUE echo after {retries} attempts")

    def _last_text(self, window_s: float = 3.0) -> str:
        """What the vehicle said about a refusal just now: its last STATUSTEXT, the warning-or-worse PX4
        events of the last ``window_s`` of vehicle time, and the mode it meant to be in (CURRENT_MODE) when
        that differs from the one it is in."""
        parts: list[str] = []
        if self.statustext:
            parts.append(self.statustext[-1][2].strip())
        since = self.vehicle_t_us - int(window_s * 1e6)
        parts += [e.text for e in self.vehicle_events if e.severe and e.t_us >= since][-3:]
        im = self.intended_custom_mode
        if im is not None and self.custom_mode is not None and im != self.custom_mode:
            parts.append(f"vehicle in {px4_mode_name(self.custom_mode)}, intended {px4_mode_name(im)}")
        return f" ({'; '.join(parts)})" if parts else ""


class TakeoffDone:
    """The takeoff's end, checked on each message (see :meth:`VehicleSession.takeoff`)."""

    def __init__(self, vehicle: VehicleSession, target_z_m: float, tolerance_m: float, settle_tolerance_m: float,
                 settle_after_s: float) -> None:
        self.v = vehicle
        self.target_z_m = target_z_m
        self.tolerance_m = tolerance_m
        self.settle_tolerance_m = settle_tolerance_m
        self.settle_after_us = settle_after_s * 1e6
        self.seen_takeoff = False
        self.loiter_since_us: int | None = None

    def __call__(self, m: MAVLinkMessage | None) -> bool:
        v = self.v
        p = v.position()
        if p is None:
            return False
        in_takeoff = v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)
        dz = abs(float(p.pos_ned_m[2]) - self.target_z_m)
        if dz < self.tolerance_m and float(np.linalg.norm(p.vel_ned_m_s)) < 0.2 and not in_takeoff:
            return True
        self.seen_takeoff = self.seen_takeoff or in_takeoff
        if not (self.seen_takeoff and v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)):
            self.loiter_since_us = None
            return False
        if self.loiter_since_us is None:
            self.loiter_since_us = v.vehicle_t_us
        return v.vehicle_t_us - self.loiter_since_us >= self.settle_after_us and dz < self.settle_tolerance_m


def _result(result: int | None) -> str:
    from flightsvc.errors import mav_result_name

    return mav_result_name(result)
