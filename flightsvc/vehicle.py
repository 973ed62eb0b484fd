"""VehicleSession: one MAVLink vehicle over one link (asyncio).

* Discovery by heartbeat (the first autopilot heartbeat fixes ``target_system`` / ``target_component``),
  heartbeat-loss detection judged on evidence (:mod:`flightsvc.liveness`): silence is counted only while this
  process ran (the watchdog notices its own oversleep), every queued datagram is read before a loss is
  declared, and where the vehicle's clock is known the loss also needs that much vehicle time.  Every wait's
  timeout runs on the same awake time.
* A telemetry cache: the newest message of every type with its vehicle time (``t_us``, when the message
  carries a boot-time stamp) and the monotonic time it arrived.
* Typed async requests -- :meth:`arm`, :meth:`disarm`, :meth:`set_mode`, :meth:`takeoff`, :meth:`land`,
  :meth:`get_param`, :meth:`set_param` -- that match COMMAND_ACK by command id, retry, time out, and raise
  :class:`~flightsvc.errors.CommandDenied` (carrying the MAV_RESULT) or
  :class:`~flightsvc.errors.CommandTimeout` (:mod:`flightsvc.vehicle_commands`, a part of the class).
* Telemetry as async generators (:meth:`messages`, :meth:`positions`), cleaned up in ``finally``.
* Lockstep (``clock="lockstep"``, simplant's deterministic clock, docs/architecture.md): the vehicle sends
  ``SYSTEM_TIME`` as the end-of-frame marker of ``t_k`` and waits for a grant.  The session keeps time
  *paused* unless something waits on it: a frame handler (the control runner, which grants with its
  setpoint) or a pending condition (an ack, a vehicle-time sleep, takeoff/landing), which grants with
  ``SYSTEM_TIME``.  Conditions are evaluated synchronously as messages arrive, so which frame a command
  lands in never depends on the event loop's timing: a lockstep run repeats bit-identically.

Lifecycle is explicit: ``async with VehicleSession(url) as v: ...``; the constructor does no I/O.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from firmware_profiles.mavlink_wire.px4_modes import px4_custom_mode, px4_mode_name, px4_mode_parts  # noqa: F401
from flightsvc.errors import (
    CommandTimeout,
    ConnectionTimeout,
    FlightError,
    HeartbeatLost,
    ParamError,
)
from flightsvc.link import Link, LinkSpec, MAVLinkMessage, make_link, mavlink
from flightsvc.link.codec import LazyMessage
from flightsvc.link.transport import UdpLink
from flightsvc.liveness import AwakeClock, heartbeat_lost
from flightsvc.px4_events import VehicleEvent, decode_event

# the commands' constants (PX4 modes, landed states, results), importable from here as before
from flightsvc.vehicle_commands import (  # noqa: F401
    ACCEPTED,
    IN_PROGRESS,
    LANDED_IN_AIR,
    LANDED_ON_GROUND,
    LANDED_UNDEFINED,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_MISSION,
    PX4_AUTO_READY,
    PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF,
    PX4_MAIN_ACRO,
    PX4_MAIN_ALTCTL,
    PX4_MAIN_AUTO,
    PX4_MAIN_MANUAL,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_MAIN_STABILIZED,
    TakeoffDone,
    VehicleCommands,
    _same_mode,
)

_monotonic = time.monotonic
_tuple_new = tuple.__new__

DRAIN_SPIN_S = 600e-6
"""Lockstep: how long the service polls for the vehicle's next frame before it blocks in the event loop (a
few times what the vehicle needs for a 10 ms frame; a larger profile or a slower machine simply falls back to
the loop's wake-up).  Figures: docs/architecture.md, "Service lockstep rule"."""


WATCHDOG_PERIOD_S = 0.25
"""How often the watchdog ticks the awake clock and checks the heartbeat (the GCS heartbeat goes out every
second tick, 2 Hz).  A real loss is reported within the timeout plus one period."""

DEFAULT_HEARTBEAT_TIMEOUT_S = 5.0
"""Heartbeat timeout for a real link: five of PX4's 1 Hz heartbeats (a radio link drops a few in a row;
MAVSDK uses 3 s, QGroundControl about 3.5 s, PX4's own GCS-loss failsafe COM_DL_LOSS_T 10 s)."""


def default_drain_spin_s() -> float:
    """:data:`DRAIN_SPIN_S` when this process may use two CPUs or more (the vehicle runs on another one),
    else 0 (polling would only keep the vehicle off the CPU)."""
    try:
        n_cpu = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - platforms without sched_getaffinity
        n_cpu = os.cpu_count() or 1
    return DRAIN_SPIN_S if n_cpu >= 2 else 0.0


class Sample(NamedTuple):
    """A cached telemetry message with its times (immutable; a tuple: one is made per message)."""

    msg: MAVLinkMessage
    t_us: int | None
    """Vehicle time (microseconds since boot) of the message, if it carries one."""
    rx_monotonic_s: float
    """``time.monotonic()`` when it arrived."""


@dataclass(frozen=True)
class Position:
    """Pose from ODOMETRY / LOCAL_POSITION_NED (+ ATTITUDE_QUATERNION)."""

    t_us: int
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    q_frd2ned: np.ndarray | None
    rates_frd_rad_s: np.ndarray | None


def message_time_us(msg: MAVLinkMessage) -> int | None:
    """Boot-time stamp of a message in microseconds, if it has one."""
    ms = getattr(msg, "time_boot_ms", None)
    if ms is not None:
        return int(ms) * 1000
    us = getattr(msg, "time_usec", None)
    if us is not None and 0 < us < 10**15:  # larger: a UNIX time, not time since boot
        return int(us)
    return None


def _stamp_field(cls: type) -> str | None:
    names = getattr(cls, "fieldnames", None)
    if names is None:
        return "?"  # not a generated message class: look at the instance
    if "time_boot_ms" in names:
        return "time_boot_ms"
    if "time_usec" in names:
        return "time_usec"
    return None


_STAMP: dict[type, str | None] = {}


def _message_time_us(msg: MAVLinkMessage) -> int | None:
    """:func:`message_time_us` with the stamp field looked up once per message class."""
    cls = type(msg)
    if cls is LazyMessage:
        return msg.stamp_us()
    try:
        field = _STAMP[cls]
    except KeyError:
        field = _STAMP[cls] = _stamp_field(cls)
    if field is None:
        return None
    if field == "time_boot_ms":
        return int(msg.time_boot_ms) * 1000
    if field == "time_usec":
        us = msg.time_usec
        return int(us) if 0 < us < 10**15 else None  # larger: a UNIX time, not time since boot
    return message_time_us(msg)


POSE_LIMIT = 1e5
"""|position| (m), |velocity| (m/s) and |rates| (rad/s) above this are not a vehicle's telemetry."""
_POSE_FIELDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "LOCAL_POSITION_NED": (("x", "y", "z", "vx", "vy", "vz"), ()),
    "ATTITUDE_QUATERNION": (("rollspeed", "pitchspeed", "yawspeed"), ("q1", "q2", "q3", "q4")),
}


def _plausible_pose(msg: Any, name: str) -> bool:
    """Finite values within :data:`POSE_LIMIT` and, for a quaternion, a norm within 10 % of 1 (the
    vehicle's own setpoint check)."""
    fields, quat = _POSE_FIELDS[name]
    if type(msg) is LazyMessage:  # the unpacked wire values (no message object built)
        vals, idx = msg._values, msg._lean.index
        v = [vals[idx[f]] for f in fields]
        q = [vals[idx[f]] for f in quat]
    else:
        v = [getattr(msg, f) for f in fields]
        q = [getattr(msg, f) for f in quat]
    for x in v:
        if not (-POSE_LIMIT <= x <= POSE_LIMIT):  # NaN fails too
            return False
    if q:
        n = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
        if not (0.81 <= n <= 1.21):
            return False
    return True


def odometry_to_position(msg: MAVLinkMessage) -> Position | None:
    """ODOMETRY (frame LOCAL_NED / child BODY_FRD as PX4 sends it) -> NED pose and velocity."""
    from firmware_profiles.frames import rotate_frd2ned

    q = np.array(msg.q, dtype=float)
    pos = np.array((msg.x, msg.y, msg.z), dtype=float)
    vel = np.array((msg.vx, msg.vy, msg.vz), dtype=float)
    rates = np.array((msg.rollspeed, msg.pitchspeed, msg.yawspeed), dtype=float)
    if not np.all(np.isfinite(pos)):
        return None
    q_ok = bool(np.all(np.isfinite(q))) and abs(float(q @ q) - 1.0) < 0.1
    if msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD and q_ok and np.all(np.isfinite(vel)):
        # PX4 sends the twist in the child frame (body FRD)
        vel = rotate_frd2ned(q, vel)
    return Position(message_time_us(msg) or 0, pos, vel, q if q_ok else None,
                    rates if np.all(np.isfinite(rates)) else None)


class _Condition:
    __slots__ = ("check", "future")

    def __init__(self, check: Callable[[MAVLinkMessage | None], bool], future: asyncio.Future[Any]) -> None:
        self.check = check
        self.future = future


_SESSION_MSG_IDS = frozenset((
    mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
    mavlink.MAVLINK_MSG_ID_STATUSTEXT, mavlink.MAVLINK_MSG_ID_PARAM_VALUE,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    mavlink.MAVLINK_MSG_ID_EVENT, mavlink.MAVLINK_MSG_ID_CURRENT_MODE))
"""What the session itself reads (state, lockstep marker, requests): never deferred by ``set_priority``."""

FrameHandler = Callable[[int], None]
MessageTap = Callable[[MAVLinkMessage, "int | None"], None]
BatchTap = Callable[[list[tuple[MAVLinkMessage, "int | None"]]], None]


class VehicleSession(VehicleCommands):
    """One vehicle over one MAVLink link.  ``async with VehicleSession("udp://:14540") as v: ...``"""

    def __init__(self, url: str | LinkSpec | Link, *, clock: str = "realtime",
                 connect_timeout_s: float = 10.0, heartbeat_timeout_s: float = DEFAULT_HEARTBEAT_TIMEOUT_S,
                 target_system: int | None = None, src_system: int = 255, src_component: int = 190,
                 signing_key: Any = None) -> None:
        if clock not in ("realtime", "lockstep"):
            from flightsvc.errors import ConfigError

            raise ConfigError(f"clock must be 'realtime' or 'lockstep', got {clock!r}")
        self._url = url
        self.clock = clock
        self.connect_timeout_s = float(connect_timeout_s)
        if not (math.isfinite(heartbeat_timeout_s) and heartbeat_timeout_s > 0):
            from flightsvc.errors import ConfigError

            raise ConfigError(f"heartbeat timeout must be a positive number of seconds, got {heartbeat_timeout_s}")
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self._want_system = target_system
        self._src = (src_system, src_component)
        self._signing_key: Any = None
        if signing_key is not None:
            from firmware_profiles.mavlink_wire.signing import SigningKey, SigningKeyError
            from flightsvc.errors import ConfigError

            try:
                self._signing_key = SigningKey.coerce(signing_key)
            except SigningKeyError as e:
                raise ConfigError(str(e)) from None
        self.signing: Any = None
        """MAVLink 2 signing state of the link (``firmware_profiles.mavlink_wire.signing.Signing``) when a
        key was given: everything sent is signed, vehicle frames without a valid fresh signature are dropped
        (counted: :attr:`rx_unsigned`, :attr:`rx_bad_signature`, :attr:`rx_replayed`)."""
        self.link: Link | None = None
        self.target_system: int | None = None
        self.target_component: int | None = None
        self.autopilot: int | None = None
        self.vehicle_type: int | None = None
        self.autopilot_version: MAVLinkMessage | None = None
        self.is_simplant = False
        self.param_bytewise = True
        # state from telemetry
        self.armed = False
        self.custom_mode: int | None = None
        self.system_status: int | None = None
        self.landed_state = LANDED_UNDEFINED
        self.last_heartbeat_s: float | None = None
        """``time.monotonic()`` of the last heartbeat."""
        self.heartbeats = 0
        self.heartbeat_lost = False
        self.rx_implausible = 0
        """Pose messages dropped for values no vehicle sends (see ``_publish``)."""
        self.vehicle_t_us = 0
        self._vehicle_t_rx_s = 0.0  # monotonic arrival of the newest stamp (0: no stamped message yet)
        self._last_rx_s = 0.0  # monotonic arrival of the vehicle's last message
        self._hb_vehicle_us: int | None = None  # vehicle time when the last heartbeat came (None: unknown)
        self.awake: AwakeClock | None = None
        """The session's awake clock (monotonic minus its own pauses), ticked by the watchdog task once open."""
        self.cache: dict[str, Sample] = {}
        self.statustext: deque[tuple[int, int, str]] = deque(maxlen=200)
        self.vehicle_events: deque[VehicleEvent] = deque(maxlen=200)
        """PX4 EVENT messages as they came (flightsvc.px4_events), newest last."""
        self.intended_custom_mode: int | None = None
        """CURRENT_MODE's intended mode (PX4: the mode asked for, when the vehicle could not enter it)."""
        # lockstep
        self._pending_marker: int | None = None
        self._last_granted: int = -1
        self.frame_handler: FrameHandler | None = None
        self.frames = 0
        self._time_users = 0
        # waiting
        self._conditions: list[_Condition] = []
        self._subscribers: list[asyncio.Queue[Sample]] = []
        self._taps: list[MessageTap] = []
        self._tap_names: list[frozenset[str] | None] = []  # per early tap: the message types it wants (None: all)
        self._late_taps: list[MessageTap] = []
        self._batch_taps: list[BatchTap] = []
        self._late: list[tuple[MAVLinkMessage, int | None]] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._params: dict[str, tuple[float, int]] = {}
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> VehicleSession:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def open(self) -> None:
        """Open the link and wait for the vehicle's heartbeat (``connect_timeout_s``)."""
        from flightsvc.link import MavCodec

        self._loop = asyncio.get_running_loop()
        self.awake = AwakeClock(time.monotonic(), period_s=WATCHDOG_PERIOD_S)
        self._tasks.append(asyncio.create_task(self._heartbeat_task(), name="gcs-heartbeat"))
        if isinstance(self._url, Link):
            self.link = self._url
            self.link.set_receiver(self._on_message, self._run_late_taps)
            self._start_signing()
            if self.link.closed:
                await self.link.open()
        else:
            self.link = make_link(self._url, MavCodec(*self._src))
            self.link.set_receiver(self._on_message, self._run_late_taps)
            self._start_signing()
            await self.link.open()
        try:
            await self._wait_heartbeat()
        except FlightError:
            where = self.link.spec.url
            await self.link.close()
            sg = self.signing
            if sg is not None and sg.refused and not sg.accepted:
                from flightsvc.errors import SigningError

                raise SigningError(self._signing_failure(where)) from None
            raise ConnectionTimeout(f"no vehicle answered on {where} within {self.connect_timeout_s:.0f} s "
                                    "(no MAVLink heartbeat)") from None
        if self.clock == "lockstep" and self._pending_marker is None:
            # we may have missed the end-of-frame marker the vehicle waits on: ask for the time
            self.send(mavlink.MAVLink_command_long_message(
                self.target_system, self.target_component, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 0, 0, 0, 0, 0, 0))
        await self._identify()

    def _start_signing(self) -> None:
        """With a key: the link's signing state, its clock set now (link set-up)."""
        assert self.link is not None
        if self._signing_key is not None:
            from firmware_profiles.mavlink_wire.signing import Signing

            self.signing = self.link.codec.signing = Signing(self._signing_key)
        else:
            self.signing = self.link.codec.signing

    SIGNING_GIVE_UP_S = 3.0
    """Signing on: the vehicle's frames have all been refused for this long (awake time, at least 3 of them,
    none accepted): it does not sign or has another key -- one clear error, before the connect timeout."""

    async def _wait_heartbeat(self) -> None:
        """Wait for the vehicle's heartbeat (``connect_timeout_s``); FlightError on a timeout, or as soon as
        a signing link has refused everything the vehicle sent for :attr:`SIGNING_GIVE_UP_S`."""
        sg = self.signing
        if sg is None:
            await self.wait_for(lambda m: self.target_system is not None, self.connect_timeout_s,
                                what="", grant=False)
            return
        start = self.awake_now()
        first_refused: float | None = None
        while self.target_system is None:
            left = self.connect_timeout_s - (self.awake_now() - start)
            if left <= 0:
                raise FlightError("no heartbeat")
            with contextlib.suppress(FlightError):
                await self.wait_for(lambda m: self.target_system is not None, min(left, 0.25), what="",
                                    grant=False)
            if sg.accepted or not sg.refused:
                first_refused = None
                continue
            now = self.awake_now()
            if first_refused is None:
                first_refused = now
            elif sg.refused >= 3 and now - first_refused >= self.SIGNING_GIVE_UP_S:
                raise FlightError("only refused frames")

    def _signing_failure(self, where: str) -> str:
        sg = self.signing
        assert sg is not None
        if sg.unsigned and not sg.bad_signature:
            why = "the vehicle does not sign its messages (no signing key on it?)"
        elif sg.bad_signature and not sg.unsigned:
            why = "the vehicle signs with another key (key mismatch)"
        else:
            why = "the vehicle does not sign with our key (no key on it, or another one)"
        return (f"MAVLink signing: {why}: no validly signed message on {where} ({sg.unsigned} unsigned, "
                f"{sg.bad_signature} badly signed, {sg.replayed} replayed frames refused)")

    @property
    def rx_unsigned(self) -> int:
        """Signing on: vehicle frames dropped for having no signature."""
        return self.signing.unsigned if self.signing is not None else 0

    @property
    def rx_bad_signature(self) -> int:
        """Signing on: frames dropped for a wrong signature (another key, or altered)."""
        return self.signing.bad_signature if self.signing is not None else 0

    @property
    def rx_replayed(self) -> int:
        """Signing on: frames dropped for a timestamp not newer than their stream's (replays)."""
        return self.signing.replayed if self.signing is not None else 0

    @property
    def rx_signed(self) -> int:
        """Signing on: frames accepted with a valid signature."""
        return self.signing.accepted if self.signing is not None else 0

    async def _identify(self) -> None:
        try:
            ack = await self.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                     (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0),
                                     timeout_s=0.5, retries=3, check=False)
            if ack == ACCEPTED and self.autopilot_version is None:
                await self.wait_for(lambda m: self.autopilot_version is not None, 0.5, what="")
        except (CommandTimeout, FlightError):
            pass
        av = self.autopilot_version
        if av is not None:
            caps = int(av.capabilities)
            self.param_bytewise = not (caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST) or \
                bool(caps & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
            custom = bytes(bytearray(av.flight_custom_version)).rstrip(b"\0").lower()
            if custom.startswith(b"simpla") or custom.startswith(b"splant"):
                self.is_simplant = True
        if not self.is_simplant:
            # simplant also exposes its extension as a read-only parameter
            with contextlib.suppress(ParamError, CommandTimeout):
                await self.get_param("SPL_ACT_TARGET", timeout_s=0.3, retries=1)
                self.is_simplant = True

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks.clear()
        for c in self._conditions:
            if not c.future.done():
                c.future.cancel()
        self._conditions.clear()
        if self.link is not None:
            # in lockstep leave the vehicle able to go on: grant the frame it waits on
            if self.clock == "lockstep" and self._pending_marker is not None:
                self.grant(self._pending_marker)
            await self.link.close()

    # ------------------------------------------------------------------ sending
    def send(self, msg: MAVLinkMessage) -> None:
        if self.link is not None:
            self.link.send(msg)

    def send_args(self, cls: type, *args: Any) -> None:
        """``send(cls(*args))`` without building the message object (the setpoint hot path)."""
        link = self.link
        if link is not None:
            link.send_bytes(link.codec.encode_args(cls, *args))

    def grant(self, t_k_us: int) -> None:
        """Lockstep: let the vehicle advance past frame ``t_k_us`` (SYSTEM_TIME with its stamp)."""
        self._pending_marker = None
        self._last_granted = t_k_us
        self.send_args(mavlink.MAVLink_system_time_message, 0, t_k_us // 1000)

    def granted_setpoint(self, t_k_us: int) -> None:
        """The control runner sent a setpoint stamped ``t_k_us`` (which grants that frame)."""
        if self._pending_marker is not None and t_k_us >= self._pending_marker:
            self._pending_marker = None
        self._last_granted = max(self._last_granted, t_k_us)

    @property
    def pending_marker(self) -> int | None:
        """Lockstep: the frame the vehicle waits on (not granted yet), if its marker has arrived."""
        return self._pending_marker

    def _grant_if_idle(self) -> None:
        if self.clock == "lockstep" and self.frame_handler is None and self._pending_marker is not None:
            self.grant(self._pending_marker)

    def grant_pending(self) -> None:
        """Grant the frame the vehicle waits on, if any (lockstep)."""
        if self._pending_marker is not None:
            self.grant(self._pending_marker)

    # ------------------------------------------------------------------ receiving
    def set_priority(self, msg_ids: Iterable[int] | None) -> None:
        """Lockstep fast path: decode and handle these message ids (plus the session's own: heartbeat,
        frame marker, acks, status text, parameters, landed state) first in each datagram, the rest after
        them -- so the frame handler (the control step, at the frame's marker) runs before the messages it
        does not need are decoded; those are still delivered, in order, before the late taps, as
        :class:`~flightsvc.link.codec.LazyMessage` (checked and unpacked; the pymavlink object is built when
        something reads an attribute -- during a flight only the log reads them, from the values).  ``None``
        turns it off (UDP links only; a serial link delivers in arrival order)."""
        if self.link is None:
            return
        self.link.priority = None if msg_ids is None else frozenset(msg_ids) | _SESSION_MSG_IDS
        self.link.full = _SESSION_MSG_IDS - {mavlink.MAVLINK_MSG_ID_SYSTEM_TIME}

    def set_drain(self, on: bool, *, frames: int = 16, spin_s: float | None = None) -> None:
        """Lockstep fast path (UDP): after a frame, wait for the next one by polling the socket for up to
        ``spin_s`` (default :func:`default_drain_spin_s`) inside the same callback and handle it there, up
        to ``frames`` frames in a row before the event loop runs again -- instead of a poll and a scheduler
        wake-up per frame.  The event loop's other work (tasks, timers) waits at most that many frames
        (a few milliseconds), and never a frame longer than the spin: when nothing comes the loop resumes."""
        link = self.link
        if not isinstance(link, UdpLink):
            return
        spin = default_drain_spin_s() if spin_s is None else max(0.0, float(spin_s))
        link.drain_spin_s = spin
        link.drain_max = int(frames) if on else 0

    def add_tap(self, tap: MessageTap, *, after_frame: bool = False, names: Iterable[str] | None = None) -> None:
        """Call ``tap(msg, t_us)`` synchronously for every message from the vehicle (estimators, logging),
        or only for the message types in ``names`` (the control runner's estimator feed: the lockstep path
        skips the call for the other messages).

        ``after_frame=True`` (for taps that only record, like the flight log): the tap still sees every
        message, in order, from the same receive callback, but after the whole datagram has been handled --
        in lockstep after the frame handler has sent its setpoint (the grant), so the vehicle computes the
        next frame while the tap runs."""
        if after_frame:
            if names is not None:
                raise ValueError("names filters the taps that run in the frame (after_frame=False) only")
            self._late_taps.append(tap)
            return
        self._taps.append(tap)
        self._tap_names.append(None if names is None else frozenset(names))

    def add_batch_tap(self, tap: BatchTap) -> None:
        """Like ``add_tap(after_frame=True)``, but ``tap(batch)`` is called once per datagram (serial: per
        read) with the list of its ``(msg, t_us)``, in order: one call per lockstep frame for a recorder."""
        self._batch_taps.append(tap)

    def remove_tap(self, tap: MessageTap | BatchTap) -> None:
        if tap in self._taps:
            k = self._taps.index(tap)  # type: ignore[arg-type]
            del self._taps[k], self._tap_names[k]
        for taps in (self._late_taps, self._batch_taps):
            with contextlib.suppress(ValueError):
                taps.remove(tap)  # type: ignore[arg-type]

    def _run_late_taps(self) -> None:
        late = self._late
        if not late:
            return
        self._late = []
        for tap in self._late_taps:
            for msg, t_us in late:
                tap(msg, t_us)
        for btap in self._batch_taps:
            btap(late)

    def _on_message(self, msg: MAVLinkMessage) -> None:
        if type(msg) is LazyMessage and self.target_system is not None:
            # the lockstep path: telemetry and the frame marker (never a message the session reads itself,
            # see set_priority), with the stamp from the unpacked values
            if msg._src != self.target_system:
                return
            now = self._last_rx_s = _monotonic()
            t_us = msg.stamp_us()
            if t_us is not None and t_us >= self.vehicle_t_us:
                self.vehicle_t_us = t_us
                self._vehicle_t_rx_s = now
                if self._hb_vehicle_us is None:  # first stamp after a heartbeat that came before any
                    self._hb_vehicle_us = t_us
            self._publish(msg, msg._lean.name, t_us, now)
            return
        name = msg.get_type()
        src = msg.get_srcSystem()
        if self.target_system is None:
            if name != "HEARTBEAT" or msg.type == mavlink.MAV_TYPE_GCS or \
                    msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            if self._want_system is not None and src != self._want_system:
                return
            self.target_system = src
            self.target_component = msg.get_srcComponent()
            self.autopilot = msg.autopilot
            self.vehicle_type = msg.type
        elif src != self.target_system:
            return
        now = self._last_rx_s = time.monotonic()
        t_us = _message_time_us(msg)  # SYSTEM_TIME: its time_boot_ms (the field looked at first)
        if t_us is not None and t_us >= self.vehicle_t_us:
            self.vehicle_t_us = t_us
            self._vehicle_t_rx_s = now
            if self._hb_vehicle_us is None:  # first stamp after a heartbeat that came before any
                self._hb_vehicle_us = t_us
        if name == "HEARTBEAT":
            if msg.get_srcComponent() != self.target_component:
                return
            if msg.type != self.vehicle_type or msg.autopilot != self.autopilot:
                # a vehicle does not change its type or autopilot: on an unsigned link such a heartbeat
                # is a forgery or line noise with a valid CRC (bench/fuzz_soak.py found one in 210,000
                # spoofed packets disarming the service's view), so it must not set arming or mode
                self.rx_implausible += 1
                return
            self.last_heartbeat_s = now
            self._hb_vehicle_us = self.vehicle_t_us if self._vehicle_t_rx_s > 0 else None
            self.heartbeat_lost = False
            self.heartbeats += 1
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = int(msg.custom_mode)
            self.system_status = int(msg.system_status)
        elif name == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif name == "AUTOPILOT_VERSION":
            self.autopilot_version = msg
        elif name == "STATUSTEXT":
            self.statustext.append((self.vehicle_t_us, int(msg.severity), str(msg.text)))
        elif name == "PARAM_VALUE":
            self._params[str(msg.param_id)] = (float(msg.param_value), int(msg.param_type))
        elif name == "EVENT":
            self.vehicle_events.append(decode_event(msg))
        elif name == "CURRENT_MODE":
            self.intended_custom_mode = int(msg.intended_custom_mode)
        self._publish(msg, name, t_us, now)

    def _publish(self, msg: MAVLinkMessage, name: str, t_us: int | None, now: float) -> None:
        """Cache, taps, subscribers, conditions, then the lockstep marker.  A pose message with values no
        vehicle sends (non-finite, beyond :data:`POSE_LIMIT`, a quaternion far from unit norm) is dropped
        here, counted in ``rx_implausible``: one such frame must not reach the controller (found by
        bench/fuzz_soak.py: a NaN or 1e30 LOCAL_POSITION_NED stalled a lockstep flight)."""
        if name in _POSE_FIELDS and not _plausible_pose(msg, name):
            self.rx_implausible += 1
            return
        sample = _tuple_new(Sample, (msg, t_us, now))  # Sample(msg, t_us, now) without its Python __new__
        self.cache[name] = sample
        if self._taps:
            for tap, names in zip(self._taps, self._tap_names):
                if names is None or name in names:
                    tap(msg, t_us)
        if self._late_taps or self._batch_taps:
            self._late.append((msg, t_us))
        for q in self._subscribers:
            if q.qsize() < 1000:
                q.put_nowait(sample)
        if self._conditions:
            self._check_conditions(msg)
        if name == "SYSTEM_TIME" and self.clock == "lockstep" and t_us is not None:
            self._on_marker(t_us)

    def _on_marker(self, t_k_us: int) -> None:
        if t_k_us <= self._last_granted:
            return  # a repeated marker (e.g. answer to REQUEST_MESSAGE) for a frame already granted
        self.frames += 1
        self._pending_marker = t_k_us
        if self.frame_handler is not None:
            self.frame_handler(t_k_us)
        elif self._time_users:
            self.grant(t_k_us)
        elif self._conditions:
            self._conditions = [c for c in self._conditions if not c.future.done()]
            if self._conditions:  # somebody waits on the vehicle: let time run
                self.grant(t_k_us)

    def _check_conditions(self, msg: MAVLinkMessage | None) -> None:
        keep: list[_Condition] = []
        for c in self._conditions:
            if c.future.done():
                continue
            try:
                ok = c.check(msg)
            except Exception as e:  # a broken predicate must not break the receive path
                c.future.set_exception(e)
                continue
            if ok:
                c.future.set_result(msg)
            else:
                keep.append(c)
        self._conditions = keep

    # ------------------------------------------------------------------ waiting
    def vehicle_now_us(self) -> int:
        """Best estimate of the vehicle's current time: newest stamp, plus wall time since (realtime)."""
        if self.clock == "lockstep":
            # the last frame we granted: deterministic, unlike the newest stamp (which depends on whether
            # the next frame's messages have already been read when a coroutine resumes)
            return max(self._last_granted, 0)
        return self.vehicle_t_us + int((time.monotonic() - self._vehicle_t_rx_s) * 1e6)

    def condition(self, check: Callable[[MAVLinkMessage | None], bool], *, grant: bool = True
                  ) -> asyncio.Future[Any]:
        """Register a predicate checked on every arriving message; the future resolves with the message
        that satisfied it.  In lockstep, a pending condition lets time advance (unless ``grant`` is off)."""
        assert self._loop is not None, "session is not open"
        fut: asyncio.Future[Any] = self._loop.create_future()
        try:
            if check(None):
                fut.set_result(None)
                return fut
        except Exception as e:
            fut.set_exception(e)
            return fut
        self._conditions.append(_Condition(check, fut))
        if grant and self.clock == "lockstep" and self.frame_handler is None and \
                self._pending_marker is not None:
            self.grant(self._pending_marker)
        return fut

    def awake_now(self) -> float:
        """The session's awake time (s): ``time.monotonic()`` less the pauses this process noticed."""
        now = time.monotonic()
        return self.awake.awake(now) if self.awake is not None else now

    async def wait_awake(self, aws: set[asyncio.Future[Any]], timeout_s: float) -> set[asyncio.Future[Any]]:
        """``asyncio.wait(aws, FIRST_COMPLETED)`` whose timeout runs on awake time (:meth:`awake_now`);
        returns the done set (empty on timeout; nothing is cancelled)."""
        start = self.awake_now()
        remaining = timeout_s
        while True:
            done, _ = await asyncio.wait(aws, timeout=max(remaining, 0.0), return_when=asyncio.FIRST_COMPLETED)
            if done:
                return done
            remaining = timeout_s - (self.awake_now() - start)
            if remaining <= 1e-3:
                return done

    async def wait_for(self, check: Callable[[MAVLinkMessage | None], bool], timeout_s: float,
                       what: str = "condition", *, grant: bool = True) -> Any:
        """Wait until ``check`` holds (checked on each message); raises FlightError after ``timeout_s``
        of awake time (this process's own pauses do not count), HeartbeatLost if the vehicle goes silent."""
        fut = self.condition(check, grant=grant)
        try:
            if not await self.wait_awake({fut}, timeout_s):
                raise FlightError(f"timed out after {timeout_s:.1f} s waiting for {what}")
            return fut.result()
        finally:
            if not fut.done():
                fut.cancel()

    async def sleep_vehicle(self, duration_s: float, timeout_s: float | None = None) -> None:
        """Sleep ``duration_s`` of vehicle time (lockstep: grants frames; realtime: wall time)."""
        if self.clock != "lockstep":
            await asyncio.sleep(duration_s)
            return
        end = self.vehicle_now_us() + int(duration_s * 1e6)
        await self.wait_for(lambda m: self._last_granted >= end, timeout_s or max(10.0, duration_s * 5),
                            what=f"{duration_s:.2f} s of vehicle time")

    async def messages(self, *names: str) -> AsyncIterator[Sample]:
        """Async generator of telemetry samples (all, or only the given message types)."""
        q: asyncio.Queue[Sample] = asyncio.Queue()
        self._subscribers.append(q)
        wanted = set(names)
        self._time_users += 1  # lockstep: while somebody listens, time runs
        self._grant_if_idle()
        try:
            while True:
                s = await q.get()
                if not wanted or s.msg.get_type() in wanted:
                    yield s
        finally:
            self._time_users -= 1
            with contextlib.suppress(ValueError):
                self._subscribers.remove(q)

    async def positions(self) -> AsyncIterator[Position]:
        """Async generator of poses (ODOMETRY, else LOCAL_POSITION_NED + the latest attitude)."""
        async for s in self.messages("ODOMETRY", "LOCAL_POSITION_NED"):
            p = self._position_from(s.msg)
            if p is not None:
                yield p

    def _position_from(self, msg: MAVLinkMessage) -> Position | None:
        if msg.get_type() == "ODOMETRY":
            return odometry_to_position(msg)
        att = self.cache.get("ATTITUDE_QUATERNION")
        q = np.array((att.msg.q1, att.msg.q2, att.msg.q3, att.msg.q4)) if att is not None else None
        rates = np.array((att.msg.rollspeed, att.msg.pitchspeed, att.msg.yawspeed)) if att is not None else None
        return Position(message_time_us(msg) or 0, np.array((msg.x, msg.y, msg.z), dtype=float),
                        np.array((msg.vx, msg.vy, msg.vz), dtype=float), q, rates)

    def position(self) -> Position | None:
        """The newest pose in the cache (ODOMETRY preferred when it is the newer one)."""
        cands = [self.cache[n] for n in ("ODOMETRY", "LOCAL_POSITION_NED") if n in self.cache]
        if not cands:
            return None
        best = max(cands, key=lambda s: (s.t_us or 0, s.rx_monotonic_s))
        return self._position_from(best.msg)

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.custom_mode)

    def in_mode(self, main_mode: int, sub_mode: int = 0) -> bool:
        return self.custom_mode is not None and _same_mode(self.custom_mode, main_mode, sub_mode)

    async def _heartbeat_task(self) -> None:
        """Tick the awake clock, send the GCS heartbeat (2 Hz) and judge the vehicle's (flightsvc.liveness)."""
        hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                               mavlink.MAV_STATE_ACTIVE, 3)
        assert self.awake is not None
        n = 0
        while True:
            if self.target_system is not None and n % 2 == 0:
                self.send(hb)
            n += 1
            await asyncio.sleep(WATCHDOG_PERIOD_S)
            self.awake.tick(time.monotonic())
            if self.heartbeat_lost or not self._silent():
                continue
            if self.link is not None:
                self.link.read_pending()  # heartbeats may still wait in the socket after a pause
            if self._silent():
                self.heartbeat_lost = True
                aw = self.awake
                last = aw.awake_at(self.last_heartbeat_s or 0.0)
                err = HeartbeatLost(f"vehicle heartbeat lost (none for {aw.awake(time.monotonic()) - last:.1f} s "
                                    f"of running time; timeout {self.heartbeat_timeout_s:.1f} s)")
                for c in self._conditions:
                    if not c.future.done():
                        c.future.set_exception(err)
                self._conditions = []

    def _silent(self) -> bool:
        """:func:`flightsvc.liveness.heartbeat_lost` on this session's evidence, now."""
        aw = self.awake
        if aw is None or self.last_heartbeat_s is None:
            return False
        return heartbeat_lost(self.heartbeat_timeout_s, aw.awake(time.monotonic()), aw.awake_at(self.last_heartbeat_s),
                              aw.awake_at(self._last_rx_s), self._hb_vehicle_us,
                              self.vehicle_t_us if self._vehicle_t_rx_s > 0 else None)

    def abort(self, err: BaseException) -> None:
        """Fail every pending wait with ``err`` (e.g. the companion simulator died)."""
        self.heartbeat_lost = True
        for c in self._conditions:
            if not c.future.done():
                c.future.set_exception(err)
        self._conditions = []
