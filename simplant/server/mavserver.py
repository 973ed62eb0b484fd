"""The MAVLink side of simplant: commands, parameters, setpoints and streams around a VehicleCore.

PX4-style behaviour (MAVLink 2, the dialect PX4 speaks: firmware_profiles.mavlink_wire):

* Commands (COMMAND_LONG and COMMAND_INT, answered with COMMAND_ACK): COMPONENT_ARM_DISARM (param1 exactly
  0 or 1, force with param2 = 21196), DO_SET_MODE (param1 with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 PX4
  main mode, param3 sub mode; answered with TWO acks as PX4: ACCEPTED at once from the "receiver", then the
  commander's verdict), NAV_TAKEOFF (param7 AMSL altitude; NaN or below home -> MIS_TAKEOFF_ALT), NAV_LAND,
  SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES; the navigator's
  (``mission.py``): DO_REPOSITION, DO_ORBIT, NAV_RETURN_TO_LAUNCH, DO_SET_MISSION_CURRENT, MISSION_START,
  GET_HOME_POSITION; anything else MAV_RESULT_UNSUPPORTED.
* The mission protocol (``mission.py``) and MAVLink FTP (``ftp.py``) have their own modules.  Non-finite or non-integral parameters where an integer is meant -> DENIED.
* Parameters: PARAM_REQUEST_LIST, PARAM_REQUEST_READ (name or index), PARAM_SET (echoed with PARAM_VALUE;
  a refused set echoes the unchanged value).  INT32 parameters travel bytewise in the float field
  (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, as PX4; MAVSDK decodes them so for PX4).  Unknown names
  get no PARAM_VALUE (as PX4) and a STATUSTEXT.
* Setpoints, applied to the core as they arrive:
  - SET_POSITION_TARGET_LOCAL_NED: MAV_FRAME_LOCAL_NED or MAV_FRAME_BODY_NED (the core rotates vectors
    by the current yaw and takes position and yaw relative to the current ones); type_mask with
    position / velocity / acceleration groups each fully used or fully ignored (partial groups refused),
    yaw and/or yaw rate; FORCE bit refused.
  - SET_ATTITUDE_TARGET: quaternion + thrust (rates ignored or as feed-forward), or body rates + thrust
    (attitude ignored); thrust normalized 0..1.
  - SET_ACTUATOR_CONTROL_TARGET (simplant extension; PX4 no longer accepts it): group_mlx 0, controls[i]
    = normalized command of motor i (0..1) in the profile's motor order for i < n_rotors; the rest ignored.
  The message and its type_mask are checked here, the values by the core with the shared checks and limits
  of :mod:`simplant.autopilot.setpoints` (finite, |pos| <= 10 km, |vel| <= 100 m/s, |acc| <= 100 m/s^2,
  |rates| <= 50 rad/s, |yaw| <= 4 pi, quaternion norm within 10 % of 1).  Anything else is refused (counted,
  logged at a limited rate with the reason), never applied.
* DEBUG_FLOAT_ARRAY name ``ARM_CMD`` (vehicles with a Delta arm, docs/architecture.md "Delta arm"): array_id 1
  joint targets (rad), 2 end-effector target (m, arm frame) in data[0:3]; refused with a STATUSTEXT (at most
  once per second) on a vehicle without an arm or outside the workspace.  Not a lockstep grant.
* Messages whose target system/component is another one are ignored (0 = broadcast accepted).
* Core events become STATUSTEXT (chunked beyond 50 characters).
* MAVLink 2 signing (``--signing-key FILE``, or SETUP_SIGNING): everything sent is signed (at the endpoint's
  queue); unsigned (except RADIO_STATUS), badly signed and replayed frames are refused before any handler
  sees them (not applied, no ack), counted in ``rx_stats`` (``unsigned``, ``bad_signature``, ``replayed``)
  and logged at a limited rate (never the key).  Only a sender of a validly signed frame can become the
  telemetry peer.  SETUP_SIGNING (256) as PX4's ``MavlinkSignControl``: without a key the first one is
  trusted (trust on first contact: whoever reaches the vehicle first sets the key); with a key only a
  signed one gets through (so only a key holder changes the key, or disables signing with a blank key and
  timestamp 0); refused while armed.  The key is not persisted (PX4 writes it to its storage): a restart
  starts with ``--signing-key`` or none.
* Debug options of ``simplant serve`` (see ``streams.py``): ``--truth`` adds the exact-state channel
  (LOCAL_POSITION_NED_COV + ATTITUDE_QUATERNION_COV, 50 Hz, stamped with simulation time);
  ``--thrust-stand`` clamps the vehicle on a load cell (``stand.py``) and streams NAMED_VALUE_FLOAT
  ``STAND_N`` (measured total thrust, N, 50 Hz).
"""

from __future__ import annotations

import contextlib
import math
import struct
import sys
import time
from collections import deque
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np

from firmware_profiles.mavlink_wire import IFLAG_SIGNED
from firmware_profiles.mavlink_wire.signing import Signing, SigningKey, SigningKeyError
from simplant.autopilot import setpoints as spv

from .codec import Encoder, FrameBatch, MessageSpec, Rx, RxStats, cstr, mavlink2, parse_datagram, spec
from .endpoint import UdpEndpoint
from .ftp import FtpServer
from .mission import MissionServer
from .streams import HOME_ALT_AMSL_M, Streams

M = mavlink2

ARM_CMD_JOINTS = 1
ARM_CMD_END_EFFECTOR = 2
FORCE_MAGIC = 21196.0

# SET_POSITION_TARGET type_mask bits (POSITION_TARGET_TYPEMASK)
_PT_POS = 0x007
_PT_VEL = 0x038
_PT_ACC = 0x1C0
_PT_FORCE = 0x200
_PT_YAW = 0x400
_PT_YAW_RATE = 0x800
# SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK)
_AT_RATES = 0x07
_AT_THRUST = 0x40
_AT_ATTITUDE = 0x80

_PARAM_INT_TYPES = {
    M.MAV_PARAM_TYPE_UINT8, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_UINT16, M.MAV_PARAM_TYPE_INT16,
    M.MAV_PARAM_TYPE_UINT32, M.MAV_PARAM_TYPE_INT32,
}
_F32 = struct.Struct("<f")
_I32 = struct.Struct("<i")
_PARAM_VALUE_INT = struct.Struct("<iHH16sB")  # PARAM_VALUE wire layout with the value's raw int32 bits


class RateLimitedLog:
    """At most one line per key per ``interval_s`` (wall clock) on ``stream``; counts the rest."""

    def __init__(self, stream: TextIO | None = None, interval_s: float = 1.0) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, key: str, text: str) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.interval_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        more = f" ({n} similar suppressed)" if n else ""
        try:
            self.stream.write(f"simplant: {text}{more}\n")
            self.stream.flush()
        except (OSError, ValueError):
            pass


_PSP_BITS = struct.Struct("<11d")  # SET_POSITION_TARGET_LOCAL_NED x..yaw_rate, compared bit for bit

def _finite_int(x: float, lo: int, hi: int) -> int | None:
    """An integral finite float within [lo, hi] as int, else None."""
    if not math.isfinite(x) or x != math.floor(x) or not lo <= x <= hi:
        return None
    return int(x)


class MavServer:
    """Protocol logic; the clock (``clock.py``) drives ``begin_frame``/``pump``/``advance``."""

    def __init__(
        self,
        core: Any,
        profile: Any,
        endpoint: UdpEndpoint,
        *,
        sysid: int = 1,
        compid: int = M.MAV_COMP_ID_AUTOPILOT1,
        lockstep: bool = False,
        log: Callable[[str, str], None] | None = None,
        truth: bool = False,
        pose_loss: float = 0.0,
        seed: int = 0,
        load_cell: Any = None,
        as_px4: bool = False,
        world: Any = None,
        signing: Signing | None = None,
    ) -> None:
        self.core = core
        self.world = world if world else None
        """Obstacles (``firmware_profiles.world.World``) checked against the true position after every advance."""
        self.collisions: list[tuple[int, int, float]] = []
        """(t_us, obstacle index, clearance_m) of every collision (one per entry into an obstacle)."""
        self._inside: set[int] = set()
        self.as_px4 = as_px4
        """Answer as stock PX4 SITL does (``--as-px4``): no simplant identity in AUTOPILOT_VERSION and no
        actuator setpoints (SET_ACTUATOR_CONTROL_TARGET ignored, as PX4 v1.17 ignores it)."""
        self.profile = profile
        self.ep = endpoint
        self.sysid = sysid
        self.compid = compid
        self.lockstep = lockstep
        self.enc = Encoder(sysid, compid)
        self._batch = FrameBatch(self.enc)
        self._frame_specs: list[MessageSpec] = []
        self._frame_values: list[Any] = []
        self.rx_stats = RxStats()
        self.counters: dict[str, int] = {
            "foreign_target": 0, "rejected_setpoints": 0, "rejected_commands": 0, "unsupported_commands": 0,
            "param_errors": 0, "ignored_messages": 0, "setpoints": 0, "commands": 0, "signing_setups": 0,
            "signing_setups_refused": 0,
        }
        self.signing: Signing | None = None
        self.set_signing(signing)
        self.log = log or RateLimitedLog()
        self.streams = Streams(core, profile, self.enc, counters=self._errors_comm, lockstep=lockstep, truth=truth,
                               load_cell=load_cell, pose_loss=pose_loss, seed=seed, world=self.world)
        if as_px4:
            self.streams.custom_version = bytes.fromhex("0f5e3b9a1c2d4e6f")  # a stand-in for PX4's git hash
        self.pending: deque[tuple[Rx, tuple[str, int]]] = deque()
        self._param_names: list[str] = list(core.params.names())
        self._param_index = {n: i for i, n in enumerate(self._param_names)}
        self._statustext_id = 0
        self._sp_ack = spec("COMMAND_ACK")
        self._sp_time = spec("SYSTEM_TIME")
        self._sp_param = spec("PARAM_VALUE")
        self._sp_text = spec("STATUSTEXT")
        self._sp_tsync = spec("TIMESYNC")
        self._sp_interval = spec("MESSAGE_INTERVAL")
        self._n_motors = profile.geometry.n_rotors
        # the core's fast path for LOCAL_NED position targets of Python floats (same checks and result)
        self._set_pos_local: Callable[..., bool] | None = getattr(core, "set_position_target_local", None)
        self._restamp_pos: Callable[[], bool] | None = getattr(core, "restamp_position_target", None)
        self._psp_key: tuple[bytes, tuple] | None = None  # the last LOCAL_NED position target accepted
        self._handlers: dict[str, Callable[[Rx, tuple[str, int]], bool]] = {
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "SET_ACTUATOR_CONTROL_TARGET": self._on_set_actuator_target,
            "SYSTEM_TIME": self._on_system_time,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": self._on_timesync,
            "HEARTBEAT": self._no_grant,
            "SETUP_SIGNING": self._on_setup_signing,
            "DEBUG_FLOAT_ARRAY": self._on_debug_float_array,
        }
        self._arm_refused_at_us = -(10**12)
        self._after_ack: list[bytes] = []
        self._grant_at_us: int | None = None
        self._granted = False
        self._cmd_table: dict[int, Callable[[tuple, Rx], Any]] = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
            M.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_NAV_LAND: self._cmd_land,
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            M.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_caps,
        }
        # the mission protocol, DO_REPOSITION, DO_ORBIT, RTL (mission.py)
        self.mission = MissionServer(self)
        if hasattr(core, "commander"):
            self._handlers.update(self.mission.handlers())
            self._cmd_table.update(self.mission.commands())
        self.ftp = FtpServer(self)  # MAVLink FTP: the packed parameter file, directory listing (ftp.py)
        self._handlers.update(self.ftp.handlers())

    # ================================================================ frame / IO plumbing
    def _errors_comm(self) -> int:
        return self.rx_stats.dropped + self.counters["rejected_setpoints"] + self.counters["rejected_commands"]

    def begin_frame(self) -> None:
        """Send every stream due at the current time (+ STATUSTEXT of new core events); in lockstep also
        the end-of-frame SYSTEM_TIME marker.  Flushes."""
        t = self.core.t_us
        ep = self.ep
        specs = self._frame_specs
        values = self._frame_values
        specs.clear()
        values.clear()
        self.streams.due_into(t, specs, values)
        events = getattr(self.core, "events", None)
        marker = self.lockstep
        if marker and not events:  # the marker goes with the streams (the same bytes, one encoding)
            specs.append(self._sp_time)
            values += (0, t // 1000)
            marker = False
        if specs:
            batch = self._batch
            ep.queue_frames(batch.encode(specs, values), batch.ends)
        if self.mission.active:
            self.mission.poll(t)
        if events:
            self._drain_events()
        if marker:
            ep.queue(self.enc.encode(self._sp_time, (0, t // 1000)))
        ep.flush()

    def resend_presence(self) -> None:
        """Lockstep, while waiting for a grant: HEARTBEAT (+ the frame marker) once per wall second."""
        t = self.core.t_us
        self.ep.queue(self.streams.heartbeat(t))
        if self.lockstep:
            self.ep.queue(self.enc.encode(self._sp_time, (0, t // 1000)))
        self.ep.flush()

    def receive(self) -> None:
        """Drain the socket into the pending queue (each datagram parsed on its own)."""
        for data, addr in self.ep.recv_all():
            self.receive_datagram(data, addr)

    def set_signing(self, signing: Signing | None) -> None:
        """Sign everything sent and check everything received with ``signing`` (None: no signing)."""
        self.signing = signing
        self.ep.signing = signing
        self.enc.iflags = IFLAG_SIGNED if signing is not None else 0  # in the header before the CRC

    def receive_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        stats = self.rx_stats
        before = stats.dropped
        refused = stats.refused
        signing = self.signing
        msgs = parse_datagram(data, stats, signing)
        if msgs:
            if signing is None or any(m.signed for m in msgs):  # unsigned RADIO_STATUS never steers us
                self.ep.saw_valid_from(addr)
            for m in msgs:
                self.pending.append((m, addr))
        if stats.dropped != before:
            self.log("rx", f"dropped malformed input: {stats}")
        if stats.refused != refused:
            self.log("signing", f"refused {stats.refused - refused} frame(s) from {addr[0]}:{addr[1]} "
                                f"(in all: unsigned={stats.unsigned} bad_signature={stats.bad_signature} "
                                f"replayed={stats.replayed})")

    def pump(self, grant_at_us: int | None = None) -> bool:
        """Apply pending messages in arrival order.  With ``grant_at_us`` (lockstep), stop right after the
        first message that grants the frame starting at that time; return whether it was granted."""
        self._grant_at_us = grant_at_us
        self._granted = False
        pending = self.pending
        handlers = self._handlers
        while pending:
            rx, addr = pending.popleft()
            h = handlers.get(rx.name)
            if h is None:
                self.counters["ignored_messages"] += 1
            else:
                try:
                    h(rx, addr)
                except Exception as e:  # never let one message kill the vehicle
                    self.counters["ignored_messages"] += 1
                    self.log("handler", f"error handling {rx.name}: {type(e).__name__}: {e}")
            if self._granted:
                break
        self.ep.flush()
        return self._granted

    def advance(self, dt_us: int) -> None:
        self.core.advance(dt_us)
        if self.world is not None:
            self._check_collisions()

    def _check_collisions(self) -> None:
        """Entering an obstacle (true position, at the frame's end) is a crash: a STATUSTEXT and a forced
        disarm (the motors stop; the vehicle falls).  One event per entry."""
        tf = getattr(self.core, "truth_flat", None)
        pos = tf()[0:3] if tf is not None else self.core.truth()["pos_ned_m"]
        for i, c in enumerate(self.world.clearances_m(pos).tolist()):
            if c < 0.0 and i not in self._inside:
                self._inside.add(i)
                t = int(self.core.t_us)
                self.collisions.append((t, i, float(c)))
                o = self.world.obstacles[i]
                self.core.events.append((t, f"collision: obstacle {i} ({o.kind}) at t={t / 1e6:.3f}s, "
                                            f"clearance {c:.3f} m: motors off"))
                if getattr(self.core, "armed", False):
                    self.core.disarm(force=True)
            elif c >= 0.0:
                self._inside.discard(i)

    def _stamp(self, stamp_us: int, addr: tuple[str, int]) -> None:
        g = self._grant_at_us
        if g is not None and stamp_us >= g and addr == self.ep.peer:
            self._granted = True

    def _send(self, frame: bytes) -> None:
        self.ep.queue(frame)

    def _for_me(self, ts: int, tc: int) -> bool:
        if (ts == self.sysid or ts == 0) and (tc == self.compid or tc == 0):
            return True
        self.counters["foreign_target"] += 1
        return False

    def _no_grant(self, rx: Rx, addr: tuple[str, int]) -> bool:
        return False

    # ================================================================ events
    def _drain_events(self) -> None:
        ev = getattr(self.core, "events", None)
        if not ev:
            return
        items = list(ev)
        with contextlib.suppress(AttributeError):
            ev.clear()
        for item in items:
            text = item[1] if isinstance(item, tuple) and len(item) >= 2 else str(item)
            low = text.lower()
            sev = M.MAV_SEVERITY_WARNING if ("failsafe" in low or "reject" in low or "denied" in low) else M.MAV_SEVERITY_INFO
            self.statustext(text, sev)

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        raw = text.encode("ascii", "replace")
        if len(raw) <= 50:
            self._send(self.enc.encode(self._sp_text, (severity, raw, 0, 0)))
            return
        self._statustext_id = (self._statustext_id % 65535) + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        for k, c in enumerate(chunks):
            self._send(self.enc.encode(self._sp_text, (severity, c, self._statustext_id, k)))
        if len(chunks[-1]) == 50:
            self._send(self.enc.encode(self._sp_text, (severity, b"", self._statustext_id, len(chunks))))

    # ================================================================ setpoints
    def _reject_sp(self, what: str) -> bool:
        self.counters["rejected_setpoints"] += 1
        self.log("setpoint", f"rejected setpoint: {what}")
        return False

    def _core_reason(self) -> str:
        return getattr(self.core, "last_setpoint_error", "") or "refused by the core"

    def _on_set_position_target(self, rx: Rx, addr: tuple[str, int]) -> bool:
        f = rx.f
        # a repeat of the last accepted LOCAL_NED target (every field but the stamp equal, floats bit for bit):
        # it passes the same checks, so only its stamp moves on (a client streaming one hover point)
        key = (_PSP_BITS.pack(*f[1:12]), f[12:])
        if key == self._psp_key and self._restamp_pos is not None and self._restamp_pos():
            self.counters["setpoints"] += 1
            self._stamp(f.time_boot_ms * 1000, addr)
            return True
        self._psp_key = None
        if f.target_system != self.sysid or f.target_component not in (self.compid, 0):
            self.counters["foreign_target"] += 1
            return False
        mask = f.type_mask & 0xFFF
        if mask & _PT_FORCE:
            return self._reject_sp("SET_POSITION_TARGET_LOCAL_NED force setpoints are not supported")
        frame = f.coordinate_frame
        if frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED):
            return self._reject_sp(f"SET_POSITION_TARGET_LOCAL_NED frame {frame} unsupported")
        # each axis group: all ignored (None) or all given (the core checks the values); partial masks refused
        pos = vel = acc = None
        m = mask & _PT_POS
        if m == 0:
            pos = (f.x, f.y, f.z)
        elif m != _PT_POS:
            return self._reject_sp(f"SET_POSITION_TARGET_LOCAL_NED partial axis mask 0x{f.type_mask:x}")
        m = mask & _PT_VEL
        if m == 0:
            vel = (f.vx, f.vy, f.vz)
        elif m != _PT_VEL:
            return self._reject_sp(f"SET_POSITION_TARGET_LOCAL_NED partial axis mask 0x{f.type_mask:x}")
        m = mask & _PT_ACC
        if m == 0:
            acc = (f.afx, f.afy, f.afz)
        elif m != _PT_ACC:
            return self._reject_sp(f"SET_POSITION_TARGET_LOCAL_NED partial axis mask 0x{f.type_mask:x}")
        yaw = None if mask & _PT_YAW else f.yaw
        yaw_rate = None if mask & _PT_YAW_RATE else f.yaw_rate
        if frame == M.MAV_FRAME_LOCAL_NED and self._set_pos_local is not None:
            ok = self._set_pos_local(pos, vel, acc, yaw, yaw_rate)
            if ok:
                self._psp_key = key
        else:
            kind = "body_ned" if frame == M.MAV_FRAME_BODY_NED else "local_ned"
            ok = self.core.set_position_target(pos, vel, acc, yaw, yaw_rate, frame=kind)
        if not ok:
            return self._reject_sp(f"SET_POSITION_TARGET_LOCAL_NED: {self._core_reason()}")
        self.counters["setpoints"] += 1
        self._stamp(f.time_boot_ms * 1000, addr)
        return True

    def _on_set_attitude_target(self, rx: Rx, addr: tuple[str, int]) -> bool:
        f = rx.f
        if f.target_system != self.sysid or f.target_component not in (self.compid, 0):
            self.counters["foreign_target"] += 1
            return False
        mask = f.type_mask
        if mask & _AT_THRUST:
            return self._reject_sp("SET_ATTITUDE_TARGET without thrust")
        thrust = f.thrust
        rbits = mask & _AT_RATES
        if rbits not in (0, _AT_RATES):
            return self._reject_sp(f"SET_ATTITUDE_TARGET partial rate mask 0x{mask:x}")
        rates = None
        if rbits == 0:
            rates = (f.body_roll_rate, f.body_pitch_rate, f.body_yaw_rate)
        if mask & _AT_ATTITUDE:
            if rates is None:
                return self._reject_sp("SET_ATTITUDE_TARGET with neither attitude nor rates")
            ok = self.core.set_rates_target(rates, float(thrust))
        else:
            try:
                qa = spv.wire_quaternion(f.q)
            except spv.SetpointError as e:
                return self._reject_sp(f"SET_ATTITUDE_TARGET: {e}")
            ok = self.core.set_attitude_target(qa, float(thrust), None if rates is None else np.array(rates))
        if not ok:
            return self._reject_sp(f"SET_ATTITUDE_TARGET: {self._core_reason()}")
        self.counters["setpoints"] += 1
        self._stamp(f.time_boot_ms * 1000, addr)
        return True

    def _on_set_actuator_target(self, rx: Rx, addr: tuple[str, int]) -> bool:
        if self.as_px4:  # PX4 has no handler for it: silently ignored, no grant
            self.counters["ignored_messages"] += 1
            return False
        f = rx.f
        if f.target_system != self.sysid or f.target_component not in (self.compid, 0):
            self.counters["foreign_target"] += 1
            return False
        if f.group_mlx != 0:
            return self._reject_sp(f"SET_ACTUATOR_CONTROL_TARGET group {f.group_mlx} (only 0)")
        ok = self.core.set_actuator_target(f.controls[: self._n_motors])
        if not ok:
            return self._reject_sp(f"SET_ACTUATOR_CONTROL_TARGET: {self._core_reason()}")
        self.counters["setpoints"] += 1
        self._stamp(int(f.time_usec), addr)
        return True

    def _on_debug_float_array(self, rx: Rx, addr: tuple[str, int]) -> bool:
        """DEBUG_FLOAT_ARRAY name ``ARM_CMD``: the Delta arm's setpoint (docs/architecture.md "Delta arm"):
        array_id 1 = joint targets data[0:3] (rad), 2 = end-effector target data[0:3] (m, arm frame).
        Refused (counted, STATUSTEXT at most once per second of sim time) without an arm, with another
        array_id or a target outside the joint limits / workspace.  Not a lockstep grant."""
        f = rx.f
        if cstr(f.name) != "ARM_CMD":
            self.counters["ignored_messages"] += 1
            return False
        core = self.core
        kind = int(f.array_id)
        target = tuple(f.data[0:3])
        if not getattr(core, "has_arm", False):
            return self._arm_refused(f"ARM_CMD refused: profile {self.profile.name} has no arm")
        if kind == ARM_CMD_JOINTS:
            ok = core.set_arm_joint_target(target)
        elif kind == ARM_CMD_END_EFFECTOR:
            ok = core.set_arm_ee_target(target)
        else:
            return self._arm_refused(f"ARM_CMD refused: array_id {kind} (1 joints rad, 2 end-effector m)")
        if not ok:
            return self._arm_refused(f"ARM_CMD refused: {self._core_reason()}")
        self.counters["setpoints"] += 1
        return False

    def _arm_refused(self, why: str) -> bool:
        self._reject_sp(why)
        t = int(self.core.t_us)
        if t - self._arm_refused_at_us >= 1_000_000:
            self._arm_refused_at_us = t
            self.statustext(why, M.MAV_SEVERITY_ERROR)
        return False

    def _on_system_time(self, rx: Rx, addr: tuple[str, int]) -> bool:
        self._stamp(rx.f.time_boot_ms * 1000, addr)
        return False

    def _on_timesync(self, rx: Rx, addr: tuple[str, int]) -> bool:
        f = rx.f
        if f.tc1 == 0:  # a request: answer with our (simulation) time in ns
            self._send(self.enc.encode(self._sp_tsync, (self.core.t_us * 1000, f.ts1)))
        return False

    def _on_setup_signing(self, rx: Rx, addr: tuple[str, int]) -> bool:
        """SETUP_SIGNING (see the module doc).  No ack exists for it in MAVLink: the sender sees the result
        in whether the vehicle's frames are signed with its key."""
        f = rx.f
        if not self._for_me(f.target_system, f.target_component):
            return False
        if self.signing is not None and not rx.signed:  # (parse_datagram refuses these already)
            return self._setup_refused("unsigned SETUP_SIGNING while a key is set")
        if self.core.armed:
            return self._setup_refused("SETUP_SIGNING while armed")
        key = bytes(f.secret_key)
        if not any(key) and f.initial_timestamp == 0:
            if self.signing is not None:
                self.set_signing(None)
                self.counters["signing_setups"] += 1
                self.log("signing", f"signing disabled by a signed SETUP_SIGNING from {addr[0]}:{addr[1]}")
            return False
        try:
            new = SigningKey(key)
        except SigningKeyError as e:  # pragma: no cover - the field is 32 bytes
            return self._setup_refused(str(e))
        t0 = int(f.initial_timestamp)
        if self.signing is not None:
            t0 = max(t0, self.signing.now())
        self.set_signing(Signing(new, initial_timestamp=t0))
        self.counters["signing_setups"] += 1
        self.log("signing", f"signing key set by SETUP_SIGNING from {addr[0]}:{addr[1]}")
        return False

    def _setup_refused(self, why: str) -> bool:
        self.counters["signing_setups_refused"] += 1
        self.log("signing", f"refused: {why}")
        return False

    # ================================================================ commands
    def _on_command_long(self, rx: Rx, addr: tuple[str, int]) -> bool:
        f = rx.f
        if not self._for_me(f.target_system, f.target_component):
            return False
        self._command(f.command, (f.param1, f.param2, f.param3, f.param4, f.param5, f.param6, f.param7), rx)
        return False

    def _on_command_int(self, rx: Rx, addr: tuple[str, int]) -> bool:
        f = rx.f
        if not self._for_me(f.target_system, f.target_component):
            return False
        self._command(f.command, (f.param1, f.param2, f.param3, f.param4, float(f.x), float(f.y), f.z), rx)
        return False

    def _ack(self, command: int, result: int, rx: Rx, result_param2: int = 0) -> None:
        self._send(self.enc.encode(self._sp_ack, (command, result, 0, result_param2, rx.sysid, rx.compid)))

    def _command(self, command: int, p: tuple, rx: Rx) -> None:
        self.counters["commands"] += 1
        h = self._cmd_table.get(command)
        if h is None:
            self.counters["unsupported_commands"] += 1
            self.log("cmd", f"unsupported command {command}")
            self._ack(command, M.MAV_RESULT_UNSUPPORTED, rx)
            return
        self._after_ack.clear()
        result = h(p, rx)
        results = result if isinstance(result, list) else [result]
        for r in results:
            r = int(r)
            if r in (M.MAV_RESULT_DENIED, M.MAV_RESULT_FAILED, M.MAV_RESULT_TEMPORARILY_REJECTED):
                self.counters["rejected_commands"] += 1
            self._ack(command, r, rx)
        for frame in self._after_ack:  # replies (REQUEST_MESSAGE...) follow the ack, as PX4
            self._send(frame)
        self._after_ack.clear()

    def _denied(self, what: str) -> int:
        self.log("cmd", f"denied: {what}")
        return M.MAV_RESULT_DENIED

    def _cmd_arm(self, p: tuple, rx: Rx) -> int:
        action = p[0]
        if action not in (0.0, 1.0):
            return self._denied(f"COMPONENT_ARM_DISARM param1={action} (must be 0 or 1)")
        force = p[1] == FORCE_MAGIC
        return self.core.arm(force=force) if action == 1.0 else self.core.disarm(force=force)

    def _cmd_set_mode(self, p: tuple, rx: Rx) -> list[int]:
        # PX4: the MAVLink receiver acks DO_SET_MODE at once, the commander answers later with the verdict
        base = _finite_int(p[0], 0, 255)
        main = _finite_int(p[1], 0, 255)
        sub = _finite_int(p[2], 0, 255) if not (p[2] == 0.0 or math.isnan(p[2])) else 0
        if base is None or not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or main is None or sub is None:
            return [M.MAV_RESULT_ACCEPTED, self._denied(f"DO_SET_MODE params {p[:3]}")]
        return [M.MAV_RESULT_ACCEPTED, self.core.set_mode(main, sub)]

    def _cmd_takeoff(self, p: tuple, rx: Rx) -> int:
        alt_amsl = p[6]
        alt_m = None  # NaN: MIS_TAKEOFF_ALT (PX4)
        if not math.isnan(alt_amsl):
            if not math.isfinite(alt_amsl) or abs(alt_amsl) > 1e5:
                return self._denied(f"NAV_TAKEOFF altitude {alt_amsl}")
            rel = alt_amsl - HOME_ALT_AMSL_M
            alt_m = rel if rel > 0.0 else None
        return self.core.takeoff(alt_m)

    def _cmd_land(self, p: tuple, rx: Rx) -> int:
        return self.core.land()

    def _cmd_set_interval(self, p: tuple, rx: Rx) -> int:
        msgid = _finite_int(p[0], 0, 2**24 - 1)
        interval = _finite_int(p[1], -1, 2**31 - 1)
        if msgid is None or interval is None:
            return self._denied(f"SET_MESSAGE_INTERVAL params {p[:2]}")
        if not self.streams.set_interval(msgid, interval, self.core.t_us):
            return self._denied(f"SET_MESSAGE_INTERVAL: message {msgid} is not a stream of this vehicle")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_get_interval(self, p: tuple, rx: Rx) -> int:
        msgid = _finite_int(p[0], 0, 2**24 - 1)
        if msgid is None:
            return self._denied(f"GET_MESSAGE_INTERVAL param1={p[0]}")
        iv = self.streams.get_interval(msgid)
        self._after_ack.append(self.enc.encode(self._sp_interval, (iv if iv is not None else 0, msgid & 0xFFFF)))
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: tuple, rx: Rx) -> int:
        msgid = _finite_int(p[0], 0, 2**24 - 1)
        if msgid is None:
            return self._denied(f"REQUEST_MESSAGE param1={p[0]}")
        if msgid == M.MAVLINK_MSG_ID_PARAM_VALUE:
            idx = _finite_int(p[1], 0, len(self._param_names) - 1)
            if idx is None:
                return self._denied(f"REQUEST_MESSAGE PARAM_VALUE index {p[1]}")
            fr = self._param_frame(self._param_names[idx])
            if fr is not None:
                self._after_ack.append(fr)
            return M.MAV_RESULT_ACCEPTED
        frame = self.streams.produce(msgid, self.core.t_us)
        if frame is None:
            return M.MAV_RESULT_UNSUPPORTED
        self._after_ack.append(frame)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_caps(self, p: tuple, rx: Rx) -> int:
        self._after_ack.append(self.streams.autopilot_version(self.core.t_us))
        return M.MAV_RESULT_ACCEPTED

    # ================================================================ parameters
    def _param_frame(self, name: str) -> bytes | None:
        try:
            pv = self.core.params.get(name)
        except Exception:
            return None
        idx = self._param_index.get(name, 65535)
        count = len(self._param_names)
        pid = name.encode("ascii")[:16]
        if getattr(pv, "type", "float") == "int32":
            payload_vals = (int(pv.value), count, idx, pid, M.MAV_PARAM_TYPE_INT32)
            return self.enc.encode_payload(self._sp_param, _PARAM_VALUE_INT.pack(*payload_vals))
        return self.enc.encode(self._sp_param, (float(pv.value), count, idx, pid, M.MAV_PARAM_TYPE_REAL32))

    def _send_param(self, name: str) -> bool:
        fr = self._param_frame(name)
        if fr is None:
            return False
        self._send(fr)
        return True

    def _on_param_request_list(self, rx: Rx, addr: tuple[str, int]) -> bool:
        f = rx.f
        if not self._for_me(f.target_system, f.target_component):
            return False
        for name in self._param_names:
            self._send_param(name)
        return False

    def _on_param_request_read(self, rx: Rx, addr: tuple[str, int]) -> bool:
        f = rx.f
        if not self._for_me(f.target_system, f.target_component):
            return False
        if f.param_index >= 0:
            if f.param_index >= len(self._param_names):
                self._param_error(f"PARAM_REQUEST_READ index {f.param_index} out of range")
                return False
            name = self._param_names[f.param_index]
        else:
            name = cstr(f.param_id)
        if not self._send_param(name):
            self._param_error(f"unknown param: {name}")
        return False

    def _param_error(self, text: str) -> None:
        self.counters["param_errors"] += 1
        self.log("param", text)
        self.statustext(f"[pm] {text}"[:50], M.MAV_SEVERITY_ERROR)

    def _on_param_set(self, rx: Rx, addr: tuple[str, int]) -> bool:
        f = rx.f
        if not self._for_me(f.target_system, f.target_component):
            return False
        name = cstr(f.param_id)
        if name not in self._param_index:
            self._param_error(f"unknown param: {name}")
            return False
        cur = self.core.params.get(name)
        is_int = getattr(cur, "type", "float") == "int32"
        value: float | int
        if f.param_type in _PARAM_INT_TYPES:
            value = _I32.unpack(_F32.pack(f.param_value))[0]  # bytewise encoding
            if f.param_type == M.MAV_PARAM_TYPE_UINT32:
                value &= 0xFFFFFFFF
            if not is_int:
                value = float(value)
        else:
            value = float(f.param_value)
            if not math.isfinite(value):
                self._param_error(f"{name}: non-finite value")
                self._send_param(name)
                return False
            if is_int:
                if value != math.floor(value):
                    self._param_error(f"{name}: {value} is not an integer")
                    self._send_param(name)
                    return False
                value = int(value)
        try:
            self.core.params.set(name, value)
        except Exception as e:
            self._param_error(f"{name}: {e}"[:60])
        self._send_param(name)
        return False


__all__ = ["MavServer", "RateLimitedLog"]
