"""Missions as PX4's navigator flies them (multicopter), as a pure state machine on simulation time.

The wire items (:class:`MissionItem`, the fields of MISSION_ITEM_INT) are checked and turned into
:class:`NavItem` (local NED, metres) by :func:`to_nav_items` against a geodetic reference (the NED origin:
simplant's home point).  :class:`MissionExecutor` then says, once per commander period, what to fly
(:class:`NavSetpoint`) and records progress (the current item, items reached) for the MAVLink layer
(``simplant.server.mission``), which sends MISSION_CURRENT and MISSION_ITEM_REACHED.

What it follows from PX4 v1.17 (``src/modules/navigator``: ``mission_base.cpp``, ``mission_block.cpp``):

* NAV_WAYPOINT (16): fly to the point (straight, at the cruise speed ``MPC_XY_CRUISE`` or the last
  DO_CHANGE_SPEED); reached when closer horizontally than the acceptance radius (``param2`` if > 0, else
  ``NAV_ACC_RAD``) and vertically than ``NAV_MC_ALT_RAD``; then ``param1`` seconds of hold; yaw ``param4``
  (NaN: keep the heading).
* NAV_TAKEOFF (22): climb at the current horizontal position to the item's altitude.  If the mission starts
  on the ground with another item first, the vehicle first climbs vertically to
  ``max(MIS_TAKEOFF_ALT, the item's altitude)`` (PX4's mission takeoff "climb" work item).
* NAV_LOITER_TIME (19): fly to the point, hold ``param1`` s.  NAV_LOITER_UNLIM (17): fly there, hold forever.
* NAV_LAND (21): fly to the point at the current altitude (NaN/0 lat-lon: land here), then descend at
  ``MPC_LAND_SPEED``; reached at touchdown (the commander's land detector); the mission ends there.
* NAV_RETURN_TO_LAUNCH (20): the commander switches to Return (AUTO_RTL), as PX4 hands it to RTL.
* DO_CHANGE_SPEED (178): ``param2`` m/s (> 0) becomes the cruise speed of the following legs; other DO_*
  commands the vehicle does not have (camera, gimbal, ROI...) are passed over as PX4 passes over commands
  for absent payloads.
* after the last item: hold at the last position (PX4: loiter), the mission is complete.
* MISSION_ITEM_REACHED is reported for position items (waypoints, takeoff, loiter, land, return).

Simplifications (said in the docs): no corner smoothing (``NAV_ACC_RAD`` fly-through), no yaw alignment
before a leg (``MIS_YAW_TMT``), no terrain frames; NAV_ACC_RAD / NAV_MC_ALT_RAD take PX4's defaults when
the profile does not declare them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from firmware_profiles.frames import geodetic_to_ned
from firmware_profiles.mavlink_wire import dialect as M

NAN = math.nan

# commands (MAV_CMD) the executor knows
NAV_WAYPOINT = M.MAV_CMD_NAV_WAYPOINT
NAV_LOITER_UNLIM = M.MAV_CMD_NAV_LOITER_UNLIM
NAV_LOITER_TIME = M.MAV_CMD_NAV_LOITER_TIME
NAV_RETURN_TO_LAUNCH = M.MAV_CMD_NAV_RETURN_TO_LAUNCH
NAV_LAND = M.MAV_CMD_NAV_LAND
NAV_TAKEOFF = M.MAV_CMD_NAV_TAKEOFF
DO_CHANGE_SPEED = M.MAV_CMD_DO_CHANGE_SPEED
POSITION_COMMANDS = frozenset((NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH, NAV_LAND,
                               NAV_TAKEOFF))
_PASSED_OVER_NAMES = (
    "DO_SET_ROI", "DO_SET_ROI_LOCATION", "DO_SET_ROI_NONE", "DO_MOUNT_CONTROL", "DO_MOUNT_CONFIGURE",
    "DO_GIMBAL_MANAGER_PITCHYAW", "DO_GIMBAL_MANAGER_CONFIGURE", "IMAGE_START_CAPTURE", "IMAGE_STOP_CAPTURE",
    "VIDEO_START_CAPTURE", "VIDEO_STOP_CAPTURE", "DO_SET_CAM_TRIGG_DIST", "DO_TRIGGER_CONTROL", "SET_CAMERA_MODE",
    "SET_CAMERA_ZOOM", "SET_CAMERA_FOCUS", "DO_DIGICAM_CONTROL", "NAV_DELAY", "DO_SET_SERVO", "DO_VTOL_TRANSITION",
    "DO_LAND_START", "DO_SET_CAM_TRIGG_INTERVAL", "DO_CONTROL_VIDEO",
)
PASSED_OVER = frozenset(getattr(M, "MAV_CMD_" + n) for n in _PASSED_OVER_NAMES if hasattr(M, "MAV_CMD_" + n))
SUPPORTED_COMMANDS = POSITION_COMMANDS | {DO_CHANGE_SPEED} | PASSED_OVER

# frames (MAV_FRAME) of mission items
_ABS_FRAMES = frozenset((M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT))
_REL_FRAMES = frozenset((M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
SUPPORTED_FRAMES = _ABS_FRAMES | _REL_FRAMES | {M.MAV_FRAME_MISSION}

NAV_ACC_RAD_M = 10.0
"""PX4's default NAV_ACC_RAD (used when the profile has no such parameter)."""
NAV_MC_ALT_RAD_M = 0.8
"""PX4's default NAV_MC_ALT_RAD."""
MAX_ITEMS = 1000
"""Mission capacity (PX4's dataman keeps 1000 items per mission storage)."""


class MissionError(ValueError):
    """An item PX4 would refuse; ``result`` is the MAV_MISSION_RESULT to answer with."""

    def __init__(self, result: int, text: str) -> None:
        super().__init__(text)
        self.result = result


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One mission item as MISSION_ITEM_INT carries it (lat/lon as degE7 in ``x``/``y`` for global frames)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0


@dataclass(slots=True)
class NavItem:
    """A mission item in local NED (NaN components where the item leaves them to the vehicle)."""

    seq: int
    command: int
    pos_ned_m: tuple[float, float, float]
    hold_s: float = 0.0
    acceptance_m: float = NAN
    speed_m_s: float = NAN
    yaw_rad: float = NAN


@dataclass(slots=True)
class NavSetpoint:
    """What the commander flies this period."""

    kind: str
    """``position`` (go to ``pos_ned_m`` with ``vel_max_xy_m_s``), ``land`` (descend at ``pos_ned_m``'s
    horizontal position), ``rtl`` (hand over to Return) or ``hold`` (the mission is over: hold)."""
    pos_ned_m: tuple[float, float, float] = (NAN, NAN, NAN)
    vel_max_xy_m_s: float = NAN
    yaw_rad: float = NAN
    climb: bool = False
    """A takeoff climb (the commander limits the climb to MPC_TKO_SPEED)."""


def check_item(it: MissionItem) -> None:
    """Raise :class:`MissionError` for an item PX4's mission check would refuse."""
    if it.frame not in SUPPORTED_FRAMES:
        raise MissionError(M.MAV_MISSION_UNSUPPORTED_FRAME, f"item {it.seq}: frame {it.frame} unsupported")
    if it.command not in SUPPORTED_COMMANDS:
        raise MissionError(M.MAV_MISSION_UNSUPPORTED, f"item {it.seq}: command {it.command} unsupported")
    for k, v in enumerate((it.param1, it.param2, it.param3, it.param4, it.z)):
        if math.isinf(v) or (not math.isnan(v) and abs(v) > 1e7):
            code = (M.MAV_MISSION_INVALID_PARAM1 + k) if k < 4 else M.MAV_MISSION_INVALID_PARAM7
            raise MissionError(code, f"item {it.seq}: parameter {k + 1 if k < 4 else 7} = {v}")
    if it.command in POSITION_COMMANDS and it.frame != M.MAV_FRAME_MISSION and it.command != NAV_RETURN_TO_LAUNCH:
        has_xy = not (it.x == 0 and it.y == 0)
        if has_xy and not (-900_000_000 <= it.x <= 900_000_000):
            raise MissionError(M.MAV_MISSION_INVALID_PARAM5_X, f"item {it.seq}: latitude {it.x / 1e7}")
        if has_xy and not (-1_800_000_000 <= it.y <= 1_800_000_000):
            raise MissionError(M.MAV_MISSION_INVALID_PARAM6_Y, f"item {it.seq}: longitude {it.y / 1e7}")
        if it.command == NAV_WAYPOINT and not has_xy:
            raise MissionError(M.MAV_MISSION_INVALID_PARAM5_X, f"item {it.seq}: waypoint without a position")


def to_nav_items(items: Sequence[MissionItem], ref_lat_deg: float, ref_lon_deg: float, ref_alt_amsl_m: float,
                 home_down_m: float = 0.0) -> list[NavItem]:
    """The items in local NED about the reference (``home_down_m``: the home's NED down, the zero of the
    relative-altitude frames).  Lat/lon 0/0 or NaN altitude: that component is left to the vehicle (NaN)."""
    out: list[NavItem] = []
    for it in items:
        check_item(it)
        n = e = d = NAN
        if it.frame in _ABS_FRAMES or it.frame in _REL_FRAMES:
            if not (it.x == 0 and it.y == 0):
                n, e, _ = geodetic_to_ned(it.x * 1e-7, it.y * 1e-7, ref_alt_amsl_m, ref_lat_deg, ref_lon_deg,
                                        ref_alt_amsl_m)
            if math.isfinite(it.z):
                d = (ref_alt_amsl_m - it.z) if it.frame in _ABS_FRAMES else home_down_m - it.z
        hold = it.param1 if it.command in (NAV_WAYPOINT, NAV_LOITER_TIME) and math.isfinite(it.param1) else 0.0
        acc = it.param2 if it.command == NAV_WAYPOINT and math.isfinite(it.param2) and it.param2 > 0 else NAN
        speed = it.param2 if it.command == DO_CHANGE_SPEED and math.isfinite(it.param2) and it.param2 > 0 else NAN
        yaw = math.radians(it.param4) if it.command in (NAV_WAYPOINT, NAV_TAKEOFF, NAV_LAND) else NAN
        out.append(NavItem(it.seq, it.command, (n, e, d), max(0.0, hold), acc, speed, yaw))
    return out


@dataclass
class MissionExecutor:
    """Flies a list of :class:`NavItem` (see the module docstring); progress in ``current`` / ``reached``."""

    items: list[NavItem]
    current: int = 0
    cruise_m_s: float = 5.0
    acc_rad_m: float = NAV_ACC_RAD_M
    alt_rad_m: float = NAV_MC_ALT_RAD_M
    takeoff_alt_m: float = 2.5
    reached: list[int] = field(default_factory=list)
    """Sequence numbers reached and not yet reported (the MAVLink layer drains it)."""
    finished: bool = False
    speed_m_s: float = NAN
    _hold_since_us: int | None = None
    _climb_z: float | None = None
    _last_xy: tuple[float, float] | None = None
    _hold_pos: tuple[float, float, float] | None = None

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.items):
            return False
        self.current = seq
        self.finished = False
        self._hold_since_us = None
        self._hold_pos = None
        return True

    def restart_if_finished(self) -> None:
        if self.finished:
            self.set_current(0)

    def _speed(self) -> float:
        return self.speed_m_s if math.isfinite(self.speed_m_s) else self.cruise_m_s

    def _reach(self, it: NavItem) -> None:
        self.reached.append(it.seq)
        self._hold_since_us = None
        self.current += 1
        if self.current >= len(self.items):
            self.finished = True

    def step(self, t_us: int, pos_ned_m: Sequence[float], flying: bool, landed: bool, home_down_m: float,
             yaw_rad: float) -> NavSetpoint:
        """One commander period at the estimate ``pos_ned_m``."""
        px, py, pz = float(pos_ned_m[0]), float(pos_ned_m[1]), float(pos_ned_m[2])
        items = self.items
        # the mission starts on the ground: climb first (PX4's mission takeoff), unless it starts with takeoff
        if not flying and not self.finished and self.current < len(items) and self._climb_z is None:
            first = items[self.current]
            if first.command not in (NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH):
                z_item = first.pos_ned_m[2]
                z_to = home_down_m - self.takeoff_alt_m
                self._climb_z = min(z_to, z_item) if math.isfinite(z_item) else z_to
                self._last_xy = (px, py)
        if self._climb_z is not None:
            xy = self._last_xy or (px, py)
            if abs(pz - self._climb_z) < self.alt_rad_m and flying:
                self._climb_z = None
            else:
                return NavSetpoint("position", (xy[0], xy[1], self._climb_z), yaw_rad=NAN, climb=True)
        for _ in range(len(items) + 1):  # pass over DO items (bounded)
            if self.current >= len(items):
                self.finished = True
                if self._hold_pos is None:
                    self._hold_pos = (px, py, pz)
                return NavSetpoint("hold", self._hold_pos)
            it = items[self.current]
            cmd = it.command
            if cmd == DO_CHANGE_SPEED:
                if math.isfinite(it.speed_m_s):
                    self.speed_m_s = it.speed_m_s
                self.current += 1
                continue
            if cmd not in POSITION_COMMANDS:
                self.current += 1
                continue
            break
        n, e, d = it.pos_ned_m
        tx = n if math.isfinite(n) else (self._last_xy[0] if self._last_xy else px)
        ty = e if math.isfinite(e) else (self._last_xy[1] if self._last_xy else py)
        tz = d if math.isfinite(d) else pz
        if cmd == NAV_RETURN_TO_LAUNCH:
            self._reach(it)
            return NavSetpoint("rtl")
        if cmd == NAV_TAKEOFF:
            if not math.isfinite(d):
                tz = home_down_m - self.takeoff_alt_m
            tx, ty = self._last_xy or (px, py)
            if self._last_xy is None:
                self._last_xy = (px, py)
            if flying and abs(pz - tz) < self.alt_rad_m:
                self._reach(it)
                return NavSetpoint("position", (tx, ty, tz), self._speed(), it.yaw_rad)
            return NavSetpoint("position", (tx, ty, tz), self._speed(), it.yaw_rad, climb=True)
        dxy = math.hypot(px - tx, py - ty)
        if cmd == NAV_LAND:
            if landed and not flying:
                self._reach(it)
                self.current = len(items)
                self.finished = True
                self._hold_pos = (px, py, pz)
                return NavSetpoint("land", (tx, ty, NAN))
            if dxy > 0.5 and flying:
                return NavSetpoint("position", (tx, ty, pz), self._speed(), it.yaw_rad)
            return NavSetpoint("land", (tx, ty, NAN), yaw_rad=it.yaw_rad)
        acc = it.acceptance_m if math.isfinite(it.acceptance_m) else self.acc_rad_m
        sp = NavSetpoint("position", (tx, ty, tz), self._speed(), it.yaw_rad)
        if cmd == NAV_LOITER_UNLIM:
            return sp
        if self._hold_since_us is None and dxy < acc and abs(pz - tz) < self.alt_rad_m:
            self._hold_since_us = t_us
        if self._hold_since_us is not None and t_us - self._hold_since_us >= it.hold_s * 1e6:
            self._last_xy = (tx, ty)
            self._reach(it)
            self._hold_pos = (tx, ty, tz)
        return sp


__all__ = [
    "MAX_ITEMS",
    "SUPPORTED_COMMANDS",
    "SUPPORTED_FRAMES",
    "MissionError",
    "MissionExecutor",
    "MissionItem",
    "NavItem",
    "NavSetpoint",
    "check_item",
    "to_nav_items",
]
