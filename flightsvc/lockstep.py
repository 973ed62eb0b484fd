"""The time part of a :class:`~flightsvc.vehicle.VehicleSession`: the lockstep grant rule and every wait.

Lockstep (``clock="lockstep"``, simplant's deterministic clock, docs/architecture.md): the vehicle sends
``SYSTEM_TIME`` as the end-of-frame marker of ``t_k`` and waits for a grant.  The session keeps time *paused*
unless something waits on it: a frame handler (the control runner, which grants with its setpoint) or a
pending condition (an ack, a vehicle-time sleep, takeoff/landing), which grants with ``SYSTEM_TIME``.
Conditions are evaluated synchronously as messages arrive, so which frame a command lands in never depends on
the event loop's timing: a lockstep run repeats bit-identically.  Every wait's timeout runs on the session's
awake time (``time.monotonic()`` less the pauses the process noticed, :mod:`flightsvc.liveness`).

The lockstep fast paths (UDP) live here too: :meth:`LockstepClock.set_priority` (the control step's messages
first in each datagram) and :meth:`LockstepClock.set_drain` (poll for the next frame inside the callback).
"""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Callable, Iterable
from typing import Any

from flightsvc.errors import FlightError
from flightsvc.link import Link, MAVLinkMessage, mavlink
from flightsvc.link.transport import UdpLink
from flightsvc.liveness import AwakeClock

DRAIN_SPIN_S = 600e-6
"""Lockstep: how long the service polls for the vehicle's next frame before it blocks in the event loop (a
few times what the vehicle needs for a 10 ms frame; a larger profile or a slower machine simply falls back to
the loop's wake-up).  Figures: docs/architecture.md, "Service lockstep rule"."""


def default_drain_spin_s() -> float:
    """:data:`DRAIN_SPIN_S` when this process may use two CPUs or more (the vehicle runs on another one),
    else 0 (polling would only keep the vehicle off the CPU)."""
    try:
        n_cpu = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - platforms without sched_getaffinity
        n_cpu = os.cpu_count() or 1
    return DRAIN_SPIN_S if n_cpu >= 2 else 0.0


class WaitCondition:
    """A pending wait: ``check(msg)`` is called on every arriving message until it holds (``future``)."""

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


class LockstepClock:
    """Grants, pending conditions and waits (see the module doc): a part of VehicleSession, which provides
    the state below and ``send_args``."""

    # provided by VehicleSession
    clock: str
    link: Link | None
    awake: AwakeClock | None
    frame_handler: FrameHandler | None
    frames: int
    vehicle_t_us: int
    _vehicle_t_rx_s: float
    _pending_marker: int | None
    _last_granted: int
    _time_users: int
    _conditions: list[WaitCondition]
    _loop: asyncio.AbstractEventLoop | None
    send_args: Callable[..., None]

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
        keep: list[WaitCondition] = []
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
        self._conditions.append(WaitCondition(check, fut))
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
