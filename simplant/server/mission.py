"""The MAVLink mission protocol, DO_REPOSITION and DO_ORBIT as PX4 speaks them (``MavlinkMissionManager``,
``src/modules/mavlink/mavlink_mission.cpp``), around the pure executor in :mod:`simplant.autopilot.mission`.

* Upload: MISSION_COUNT -> MISSION_REQUEST_INT(0..n-1) <- MISSION_ITEM_INT (or the float MISSION_ITEM) ->
  MISSION_ACK.  Every item is checked as it arrives (frame, command, parameters: the
  :class:`~simplant.autopilot.mission.MissionError` result, e.g. MAV_MISSION_UNSUPPORTED_FRAME, ends the
  transfer); an item out of order is answered by requesting the expected one again (PX4 does so); a new
  MISSION_COUNT restarts the transfer; more than ``MAX_ITEMS`` -> MAV_MISSION_NO_SPACE; count 0 clears.  The
  mission becomes active at the last item (the current item: the one flagged ``current``, else 0).
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT, MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT (the items as
  uploaded, ``current`` set on the current one), MISSION_REQUEST (float) -> MISSION_ITEM; a sequence number
  out of range -> MISSION_ACK MAV_MISSION_INVALID_SEQUENCE; the client's final MISSION_ACK ends it.
* MISSION_CLEAR_ALL -> MISSION_ACK ACCEPTED; MISSION_SET_CURRENT and MAV_CMD_DO_SET_MISSION_CURRENT set
  the current item (MISSION_CURRENT answers; out of range: the command is DENIED, the message gets a
  STATUSTEXT as PX4).  Fence (1) and rally (2) missions are stored and served back (PX4 serves all three
  types), not enforced.
* Progress: MISSION_CURRENT (seq, total, mission_state, mission_mode) at 1 Hz and on every change;
  MISSION_ITEM_REACHED for each position item reached.
* MAV_CMD_DO_REPOSITION (192): param1 ground speed (<= 0 or NaN: cruise), param2 bit 0 change mode to Hold,
  param4 yaw in radians as PX4 reads it (NaN: keep), lat/lon/alt (COMMAND_INT: degE7, INT32_MAX = unchanged,
  altitude AMSL or above home by the frame; COMMAND_LONG: degrees, NaN = unchanged, AMSL).
* MAV_CMD_DO_ORBIT (34): param1 radius (m, sign = direction), param2 speed (m/s), param3 yaw behaviour,
  centre lat/lon/alt as for DO_REPOSITION; while orbiting, ORBIT_EXECUTION_STATUS at 5 Hz (MAV_FRAME_GLOBAL:
  centre lat/lon degE7, altitude AMSL, signed radius) as PX4.
* MAV_CMD_NAV_RETURN_TO_LAUNCH (20) -> AUTO_RTL; MAV_CMD_MISSION_START (300) -> AUTO_MISSION from item
  param1 (as PX4); MAV_CMD_GET_HOME_POSITION (410) -> HOME_POSITION after the ack.

PX4 re-sends its MISSION_REQUESTs on a timeout; here the client's own retries drive a stalled transfer
(a repeated item or count is answered again), so no wall clock enters the vehicle.
"""

from __future__ import annotations

import math
from typing import Any

from firmware_profiles.frames import geodetic_to_ned, ned_to_geodetic
from firmware_profiles.mavlink_wire.px4_modes import MAIN_AUTO, SUB_AUTO_MISSION, SUB_AUTO_RTL
from simplant.autopilot.commander import AUTO_MISSION, ORBIT
from simplant.autopilot.mission import (
    MAX_ITEMS,
    MissionError,
    MissionExecutor,
    MissionItem,
    check_item,
    to_nav_items,
)

from .codec import Rx, mavlink2, spec
from .streams import HOME_ALT_AMSL_M, HOME_LAT_DEG, HOME_LON_DEG

M = mavlink2

INT32_MAX = 2**31 - 1
_TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)
MISSION_CURRENT_PERIOD_US = 1_000_000
ORBIT_STATUS_PERIOD_US = 200_000


class MissionServer:
    """Mission protocol + the navigator commands of one :class:`~simplant.server.mavserver.MavServer`."""

    def __init__(self, server: Any) -> None:
        self.srv = server
        self.stored: dict[int, list[MissionItem]] = {t: [] for t in _TYPES}
        self._up: dict[str, Any] | None = None  # the upload in progress
        self._sp = {n: spec(n) for n in ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_INT",
                                         "MISSION_REQUEST", "MISSION_ACK", "MISSION_CURRENT", "MISSION_ITEM_REACHED",
                                         "ORBIT_EXECUTION_STATUS")}
        self._last_current: tuple | None = None
        self._next_current_us = 0
        self._next_orbit_us = 0
        self.counters = {"uploads": 0, "upload_errors": 0, "downloads": 0}
        self.active = False
        """Set by the first mission message or navigator command: only then does :meth:`poll` send progress
        (PX4 sends MISSION_CURRENT from boot; here flights that never use missions keep their exact bytes)."""

    # ---------------------------------------------------------------- wiring
    def handlers(self) -> dict:
        """Message name -> handler (``MavServer`` signature)."""
        table = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item_int,
            "MISSION_ITEM": self._on_item_float,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request_int,
            "MISSION_REQUEST": self._on_request_float,
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear_all,
            "MISSION_SET_CURRENT": self._on_set_current,
        }
        return {name: self._activating(h) for name, h in table.items()}

    def commands(self) -> dict:
        """MAV_CMD -> handler (``MavServer`` command signature)."""
        table = {
            M.MAV_CMD_DO_SET_MISSION_CURRENT: self._cmd_set_current,
            M.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            M.MAV_CMD_DO_ORBIT: self._cmd_orbit,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            M.MAV_CMD_MISSION_START: self._cmd_mission_start,
            M.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home,
        }
        return {cmd: self._activating(h) for cmd, h in table.items()}

    def _activating(self, h: Any) -> Any:
        def run(*a: Any) -> Any:
            self.active = True
            return h(*a)

        return run

    @property
    def _com(self) -> Any:
        return self.srv.core.commander

    def _send(self, name: str, **fields: Any) -> None:
        sp = self._sp[name]
        self.srv._send(self.srv.enc.encode(sp, sp.flat(**fields)))

    def _ack(self, rx: Rx, result: int, mission_type: int) -> None:
        self._send("MISSION_ACK", target_system=rx.sysid, target_component=rx.compid, type=result,
                   mission_type=mission_type)

    def _for_me(self, f: Any) -> bool:
        return self.srv._for_me(f.target_system, f.target_component)

    # ---------------------------------------------------------------- upload
    def _on_count(self, rx: Rx, addr: tuple) -> bool:
        f = rx.f
        if not self._for_me(f):
            return False
        mt = f.mission_type
        if mt not in _TYPES:
            self._ack(rx, M.MAV_MISSION_UNSUPPORTED, mt)
            return False
        if f.count > MAX_ITEMS:
            self._up = None
            self.counters["upload_errors"] += 1
            self._ack(rx, M.MAV_MISSION_NO_SPACE, mt)
            return False
        if f.count == 0:
            self._up = None
            self._commit(mt, [])
            self._ack(rx, M.MAV_MISSION_ACCEPTED, mt)
            return False
        self._up = {"type": mt, "count": f.count, "items": [], "peer": (rx.sysid, rx.compid)}
        self._request(rx, 0, mt)
        return False

    def _request(self, rx: Rx, seq: int, mt: int) -> None:
        self._send("MISSION_REQUEST_INT", seq=seq, target_system=rx.sysid, target_component=rx.compid,
                   mission_type=mt)

    def _on_item_int(self, rx: Rx, addr: tuple) -> bool:
        f = rx.f
        return self._on_item(rx, f, int(f.x), int(f.y))

    def _on_item_float(self, rx: Rx, addr: tuple) -> bool:
        f = rx.f
        global_frame = f.frame in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_INT,
                                   M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        if global_frame and math.isfinite(f.x) and math.isfinite(f.y) and abs(f.x) <= 90 and abs(f.y) <= 180:
            x, y = round(f.x * 1e7), round(f.y * 1e7)
        elif global_frame:
            x, y = INT32_MAX, INT32_MAX  # refused by the check below
        else:
            x, y = (round(f.x), round(f.y)) if math.isfinite(f.x) and math.isfinite(f.y) else (0, 0)
        return self._on_item(rx, f, x, y)

    def _on_item(self, rx: Rx, f: Any, x: int, y: int) -> bool:
        if not self._for_me(f):
            return False
        up = self._up
        mt = f.mission_type
        if up is None or up["type"] != mt:
            self._ack(rx, M.MAV_MISSION_ERROR, mt)  # PX4: no upload in progress
            return False
        expected = len(up["items"])
        if f.seq != expected:
            if f.seq < expected or f.seq >= up["count"]:
                self._request(rx, expected, mt)  # a repeat (our request was lost): ask again
                return False
            self._request(rx, expected, mt)
            return False
        it = MissionItem(int(f.seq), int(f.frame), int(f.command), int(f.current), int(f.autocontinue),
                         float(f.param1), float(f.param2), float(f.param3), float(f.param4), x, y, float(f.z), mt)
        if mt == M.MAV_MISSION_TYPE_MISSION:
            try:
                check_item(it)
            except MissionError as e:
                self._up = None
                self.counters["upload_errors"] += 1
                self.srv.log("mission", f"mission upload refused: {e}")
                self.srv.statustext(f"Mission rejected: {e}"[:50], M.MAV_SEVERITY_ERROR)
                self._ack(rx, e.result, mt)
                return False
        up["items"].append(it)
        if len(up["items"]) < up["count"]:
            self._request(rx, len(up["items"]), mt)
            return False
        self._up = None
        try:
            self._commit(mt, up["items"])
        except MissionError as e:
            self.counters["upload_errors"] += 1
            self._ack(rx, e.result, mt)
            return False
        self.counters["uploads"] += 1
        self._ack(rx, M.MAV_MISSION_ACCEPTED, mt)
        return False

    def _commit(self, mt: int, items: list[MissionItem]) -> None:
        if mt == M.MAV_MISSION_TYPE_MISSION:
            com = self._com
            if items:
                nav = to_nav_items(items, HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_AMSL_M, float(com.home_ned_m[2]))
                current = next((i for i, it in enumerate(items) if it.current), 0)
                ex = MissionExecutor(nav)
                ex.set_current(current)
                com.set_mission(ex)
            else:
                com.set_mission(None)
        self.stored[mt] = list(items)

    # ---------------------------------------------------------------- download
    def _on_request_list(self, rx: Rx, addr: tuple) -> bool:
        f = rx.f
        if not self._for_me(f):
            return False
        mt = f.mission_type
        if mt not in _TYPES:
            self._ack(rx, M.MAV_MISSION_UNSUPPORTED, mt)
            return False
        self.counters["downloads"] += 1
        self._send("MISSION_COUNT", count=len(self.stored[mt]), target_system=rx.sysid, target_component=rx.compid,
                   mission_type=mt)
        return False

    def _item_fields(self, it: MissionItem, rx: Rx) -> dict:
        ex = self._com.mission
        cur = 1 if (it.mission_type == 0 and ex is not None and it.seq == ex.current) else 0
        return dict(param1=it.param1, param2=it.param2, param3=it.param3, param4=it.param4, z=it.z, seq=it.seq,
                    command=it.command, target_system=rx.sysid, target_component=rx.compid, frame=it.frame,
                    current=cur, autocontinue=it.autocontinue, mission_type=it.mission_type)

    def _lookup(self, rx: Rx) -> MissionItem | None:
        f = rx.f
        if not self._for_me(f):
            return None
        items = self.stored.get(f.mission_type)
        if items is None or not 0 <= f.seq < len(items):
            self._ack(rx, M.MAV_MISSION_INVALID_SEQUENCE, f.mission_type)
            return None
        return items[f.seq]

    def _on_request_int(self, rx: Rx, addr: tuple) -> bool:
        it = self._lookup(rx)
        if it is not None:
            self._send("MISSION_ITEM_INT", x=it.x, y=it.y, **self._item_fields(it, rx))
        return False

    def _on_request_float(self, rx: Rx, addr: tuple) -> bool:
        it = self._lookup(rx)
        if it is not None:
            glob = it.frame not in (M.MAV_FRAME_MISSION,)
            x, y = (it.x * 1e-7, it.y * 1e-7) if glob else (float(it.x), float(it.y))
            self._send("MISSION_ITEM", x=x, y=y, **self._item_fields(it, rx))
        return False

    def _on_ack(self, rx: Rx, addr: tuple) -> bool:
        return False  # the end of a download: nothing to do

    def _on_clear_all(self, rx: Rx, addr: tuple) -> bool:
        f = rx.f
        if not self._for_me(f):
            return False
        mt = f.mission_type
        if mt == M.MAV_MISSION_TYPE_ALL:
            for t in _TYPES:
                self._commit(t, [])
        elif mt in _TYPES:
            self._commit(mt, [])
        else:
            self._ack(rx, M.MAV_MISSION_UNSUPPORTED, mt)
            return False
        self._up = None
        self._ack(rx, M.MAV_MISSION_ACCEPTED, mt)
        return False

    # ---------------------------------------------------------------- current item
    def _set_current(self, seq: int) -> bool:
        ex = self._com.mission
        return ex is not None and ex.set_current(seq)

    def _on_set_current(self, rx: Rx, addr: tuple) -> bool:
        f = rx.f
        if not self._for_me(f):
            return False
        if not self._set_current(int(f.seq)):
            self.srv.statustext(f"[mission] invalid current item {f.seq}"[:50], M.MAV_SEVERITY_ERROR)
        self._send_current()
        return False

    def _cmd_set_current(self, p: tuple, rx: Rx) -> int:
        seq = p[0]
        if not math.isfinite(seq) or seq != math.floor(seq) or not self._set_current(int(seq)):
            return self.srv._denied(f"DO_SET_MISSION_CURRENT {seq}")
        self._send_current()
        return M.MAV_RESULT_ACCEPTED

    def _cmd_mission_start(self, p: tuple, rx: Rx) -> int:
        first = p[0]
        if math.isfinite(first) and first >= 0 and not self._set_current(int(first)):
            return self.srv._denied(f"MISSION_START first item {first}")
        return self.srv.core.set_mode(MAIN_AUTO, SUB_AUTO_MISSION)

    def _cmd_get_home(self, p: tuple, rx: Rx) -> int:
        frame = self.srv.streams.produce(M.MAVLINK_MSG_ID_HOME_POSITION, self.srv.core.t_us)
        if frame is None:
            return M.MAV_RESULT_FAILED
        self.srv._after_ack.append(frame)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, p: tuple, rx: Rx) -> int:
        return self.srv.core.set_mode(MAIN_AUTO, SUB_AUTO_RTL)

    # ---------------------------------------------------------------- reposition / orbit
    def _target(self, p: tuple, rx: Rx) -> tuple[float, float, float] | None:
        """(north_m, east_m, down_m) of the command's lat/lon/alt (NaN: unchanged); None if out of range."""
        home_d = float(self._com.home_ned_m[2])
        if rx.name == "COMMAND_INT":
            xi, yi, z = p[4], p[5], p[6]
            lat = math.nan if xi == INT32_MAX else xi * 1e-7
            lon = math.nan if yi == INT32_MAX else yi * 1e-7
            rel = rx.f.frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        else:
            lat, lon, z = p[4], p[5], p[6]
            rel = False
        if math.isinf(lat) or math.isinf(lon) or math.isinf(z):
            return None
        if (math.isfinite(lat) and abs(lat) > 90) or (math.isfinite(lon) and abs(lon) > 180):
            return None
        n = e = math.nan
        if math.isfinite(lat) and math.isfinite(lon):
            n, e, _ = geodetic_to_ned(lat, lon, HOME_ALT_AMSL_M, HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_AMSL_M)
            if math.hypot(n, e) > 1e5:
                return None
        d = math.nan
        if math.isfinite(z):
            d = home_d - z if rel else HOME_ALT_AMSL_M - z
        return n, e, d

    def _cmd_reposition(self, p: tuple, rx: Rx) -> int:
        tgt = self._target(p, rx)
        if tgt is None or math.isinf(p[0]) or math.isinf(p[3]):
            return self.srv._denied(f"DO_REPOSITION {p}")
        change = math.isfinite(p[1]) and (int(p[1]) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE) != 0
        return self._com.reposition(self.srv.core.t_us, tgt, p[0], p[3], change)

    def _cmd_orbit(self, p: tuple, rx: Rx) -> int:
        tgt = self._target(p, rx)
        if tgt is None or any(math.isinf(v) for v in p[:3]) or (math.isfinite(p[0]) and p[0] == 0.0):
            return self.srv._denied(f"DO_ORBIT {p}")
        return self._com.start_orbit(self.srv.core.t_us, tgt[:2], tgt[2], p[0], p[1], p[2])

    # ---------------------------------------------------------------- progress (once per frame)
    def _current_key(self) -> tuple[int, int, int, int]:
        com = self._com
        ex = com.mission
        total = len(ex.items) if ex is not None else 0
        in_mission = com.nav_mode == AUTO_MISSION
        if ex is None or total == 0:
            return 0, 0, M.MISSION_STATE_NO_MISSION, int(in_mission)
        if ex.finished:
            state = M.MISSION_STATE_COMPLETE
        elif in_mission and com.armed:
            state = M.MISSION_STATE_ACTIVE
        elif ex.current > 0:
            state = M.MISSION_STATE_PAUSED
        else:
            state = M.MISSION_STATE_NOT_STARTED
        return min(ex.current, total - 1), total, state, int(in_mission)

    def _send_current(self) -> None:
        key = self._last_current = self._current_key()
        self._send("MISSION_CURRENT", seq=key[0], total=key[1], mission_state=key[2], mission_mode=key[3])

    def poll(self, t_us: int) -> None:
        """Progress messages due at ``t_us`` (called at the start of every frame)."""
        com = getattr(self.srv.core, "commander", None)
        if com is None:
            return
        ex = com.mission
        if ex is not None and ex.reached:
            for seq in ex.reached:
                self._send("MISSION_ITEM_REACHED", seq=seq)
            ex.reached.clear()
            self._next_current_us = 0
        if t_us >= self._next_current_us or self._current_key() != self._last_current:
            self._send_current()
            self._next_current_us = t_us + MISSION_CURRENT_PERIOD_US
        if com.nav_mode == ORBIT and com.orbit is not None and t_us >= self._next_orbit_us:
            self._next_orbit_us = t_us + ORBIT_STATUS_PERIOD_US
            o = com.orbit
            lat, lon, alt = ned_to_geodetic(o.center_n_m, o.center_e_m, o.down_m, HOME_LAT_DEG, HOME_LON_DEG,
                                          HOME_ALT_AMSL_M)
            self._send("ORBIT_EXECUTION_STATUS", time_usec=t_us, radius=o.radius_m, frame=M.MAV_FRAME_GLOBAL,
                       x=round(lat * 1e7), y=round(lon * 1e7), z=alt)


__all__ = ["MissionServer"]
