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
* Lockstep (``clock="lockstep"``, simplant's deterministic clock): time stays paused unless something waits
  on it; the grant rule and every wait are :mod:`flightsvc.lockstep` (a part of the class).  What the
  messages mean (stamps, plausible poses, :class:`~flightsvc.vehicle_messages.Position`) is
  :mod:`flightsvc.vehicle_messages`.

Lifecycle is explicit: ``async with VehicleSession(url) as v: ...``; the constructor does no I/O.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Iterable
from typing import Any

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
from flightsvc.liveness import AwakeClock, heartbeat_lost
from flightsvc.lockstep import FrameHandler, LockstepClock, WaitCondition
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
from flightsvc.vehicle_messages import (
    POSE_FIELDS,
    Position,
    Sample,
    fast_message_time_us,
    message_time_us,
    odometry_to_position,
    plausible_pose,
)

_monotonic = time.monotonic
_tuple_new = tuple.__new__

WATCHDOG_PERIOD_S = 0.25
"""How often the watchdog ticks the awake clock and checks the heartbeat (the GCS heartbeat goes out every
second tick, 2 Hz).  A real loss is reported within the timeout plus one period."""

DEFAULT_HEARTBEAT_TIMEOUT_S = 5.0
"""Heartbeat timeout for a real link: five of PX4's 1 Hz heartbeats (a radio link drops a few in a row;
MAVSDK uses 3 s, QGroundControl about 3.5 s, PX4's own GCS-loss failsafe COM_DL_LOSS_T 10 s)."""


MessageTap = Callable[[MAVLinkMessage, "int | None"], None]
BatchTap = Callable[[list[tuple[MAVLinkMessage, "int | None"]]], None]


class VehicleSession(LockstepClock, VehicleCommands):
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
        self._conditions: list[WaitCondition] = []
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

    # ------------------------------------------------------------------ receiving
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
        t_us = fast_message_time_us(msg)  # SYSTEM_TIME: its time_boot_ms (the field looked at first)
        if t_us is not None and t_us >= self.vehicle_t_us:
            self.vehicle_t_us = t_us
            self._vehicle_t_rx_s = now
            if self._hb_vehicle_us is None:  # first stamp after a heartbeat that came before any
                self._hb_vehicle_us = t_us
        if name == "HEARTBEAT":
            if msg.get_srcComponent() != self.target_component:
                return
            if msg.type != self.vehicle_type or msg.autopilot != self.autopilot:
                # a vehicle does not change its type or autopilot: on an unsigned link such a heartbeat is
                # a forgery or noise that passed the CRC, and must not set arming or mode (ground_tools.md)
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
        vehicle sends (non-finite, beyond :data:`~flightsvc.vehicle_messages.POSE_LIMIT`, a quaternion far
        from unit norm) is dropped here, counted in ``rx_implausible``: one such frame must not reach the
        controller (found by bench/fuzz_soak.py: a NaN or 1e30 LOCAL_POSITION_NED stalled a lockstep
        flight)."""
        if name in POSE_FIELDS and not plausible_pose(msg, name):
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

    # ------------------------------------------------------------------ telemetry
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
