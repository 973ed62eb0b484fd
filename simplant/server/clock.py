"""The two clocks of ``simplant serve``.

realtime (default, as PX4 SITL): the vehicle runs in frames of ``frame_us`` of simulation time, each paced
to an absolute wall-clock deadline (``time.monotonic``) ``frame_us / speed`` after the previous one.
Input is handled the moment it arrives (commands acked at once, setpoints applied to the core, used from
the next physics step).  A vehicle that falls more than 0.2 s behind (overloaded machine) drops the lag
instead of racing to catch up (``overruns`` counts it).  Every timeout is on simulation time, so
``--speed K`` scales them all, like PX4's speed factor.

lockstep (deterministic; see docs/architecture.md "Lockstep protocol"): frames of ``period_us``.  At the
start of frame ``t_k`` the vehicle sends the streams due at ``t_k`` then ``SYSTEM_TIME(time_boot_ms =
t_k / 1000, time_unix_usec = 0)`` as the end-of-frame marker, and waits for a **grant**: a message from
its peer whose stamp is ``>= t_k`` (SYSTEM_TIME.time_boot_ms, an accepted SET_POSITION_TARGET_LOCAL_NED /
SET_ATTITUDE_TARGET time_boot_ms, an accepted SET_ACTUATOR_CONTROL_TARGET time_usec).  Messages are applied
in arrival order; the grant ends the frame's input (whatever arrived after it waits for the next frame),
so the same messages give the same telemetry bytes whatever the timing.  One message grants one frame.
While waiting the vehicle answers commands and parameters and re-sends HEARTBEAT and the marker once per
wall-clock second, so a late client can discover it and learn ``t_k``.  It waits for the grant by polling
the socket for ``spin_s`` (default :data:`SPIN_S` with two CPUs or more) before blocking in the kernel, so a
prompt client's grant wakes no sleeping process (timing only: the same bytes either way).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass

from .mavserver import MavServer


@dataclass
class ClockStats:
    frames: int = 0
    overruns: int = 0
    wall_s: float = 0.0


def realtime_frame_us(speed: float) -> int:
    """Simulation time per realtime frame: 2 ms (500 Hz) up to 2x, 5 ms up to 5x, 10 ms beyond."""
    if speed <= 2.0:
        return 2000
    if speed <= 5.0:
        return 5000
    return 10000


def run_realtime(server: MavServer, stop: Callable[[], bool], *, speed: float = 1.0,
                 frame_us: int | None = None, max_lag_s: float = 0.2) -> ClockStats:
    frame_us = frame_us or realtime_frame_us(speed)
    wall_per_frame = frame_us / 1e6 / speed
    ep = server.ep
    st = ClockStats()
    t_start = time.monotonic()
    deadline = t_start
    while not stop():
        server.begin_frame()
        deadline += wall_per_frame
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                break
            if ep.wait(remaining):
                server.receive()
                server.pump()
            if stop():
                break
        # input that arrived exactly at the deadline still counts for this frame
        server.receive()
        server.pump()
        server.advance(frame_us)
        st.frames += 1
        lag = time.monotonic() - deadline
        if lag > max_lag_s:
            st.overruns += 1
            deadline = time.monotonic()
    st.wall_s = time.monotonic() - t_start
    return st


def default_spin_s() -> float:
    """Lockstep grant wait: poll for :data:`SPIN_S` before blocking when this process may use two CPUs or
    more (the client answers on another one), else 0 (polling would only keep the client off the CPU)."""
    try:
        n_cpu = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - platforms without sched_getaffinity
        n_cpu = os.cpu_count() or 1
    return SPIN_S if n_cpu >= 2 else 0.0


SPIN_S = 200e-6
"""How long the lockstep loop polls the socket (non-blocking receives) for the grant before it blocks in the
kernel: a client that answers within it wakes no sleeping process (saves the scheduler wake-up latency of
every frame).  When a poll times out (a slower client) the next :data:`SPIN_BACKOFF_FRAMES` frames block at
once, so such a client costs at most ``SPIN_S / SPIN_BACKOFF_FRAMES`` of CPU per frame."""
SPIN_BACKOFF_FRAMES = 64


class LockstepFrames:
    """The lockstep frame rule, call-driven: the one place it lives (``run_lockstep`` over UDP and the
    in-memory vehicle, ``simplant.server.memory``, both drive it).

    ``start()`` sends the first frame's streams and marker; ``on_datagram(data, addr)`` applies what arrived
    (in order, up to the grant) and, when a message granted the frame, advances ``period_us`` and sends the
    next frame -- again while the messages left over from that datagram grant it.  Nothing here waits."""

    __slots__ = ("_advance", "_begin", "_core", "_pump", "_receive", "frames", "period_us", "server", "t_k_us")

    def __init__(self, server: MavServer, period_us: int) -> None:
        self.server = server
        self.period_us = int(period_us)
        self.frames = 0
        """Frames advanced (granted)."""
        self.t_k_us = 0
        """The frame waiting for its grant."""
        self._core = server.core
        self._receive = server.receive_datagram
        self._pump = server.pump
        self._advance = server.advance
        self._begin = server.begin_frame

    def start(self) -> None:
        """Begin the current frame (its streams + marker) and apply what is already pending."""
        self._begin()
        self.t_k_us = self._core.t_us
        self._settle()

    def _settle(self) -> None:
        server = self.server
        pump = self._pump
        while server.pending and pump(self.t_k_us):
            self._next_frame()

    def _next_frame(self) -> None:
        self._advance(self.period_us)
        self.frames += 1
        self._begin()
        self.t_k_us = self._core.t_us

    def on_datagram(self, data: bytes, addr: tuple[str, int]) -> bool:
        """Hand one datagram to the server; True if it granted at least one frame."""
        n = self.frames
        self._receive(data, addr)
        if self._pump(self.t_k_us):
            self._next_frame()
            self._settle()
        return self.frames != n


def run_lockstep(server: MavServer, stop: Callable[[], bool], *, period_us: int = 10000,
                 presence_interval_s: float = 1.0, spin_s: float | None = None) -> ClockStats:
    """:class:`LockstepFrames` over the UDP endpoint.  ``spin_s``: poll that long for the grant before
    blocking (None: :func:`default_spin_s`)."""
    ep = server.ep
    ep.set_blocking_timeout(0.2)  # one recvfrom per wait; wakes up at least every 0.2 s for stop/presence
    spin = default_spin_s() if spin_s is None else max(0.0, float(spin_s))
    st = ClockStats()
    t_start = time.monotonic()
    monotonic = time.monotonic
    recv_nowait = ep.recv_nowait
    recv_wait = ep.recv_wait
    lockstep = LockstepFrames(server, period_us)
    on_datagram = lockstep.on_datagram
    backoff = 0  # frames left that block at once (the last poll timed out)
    if not stop():
        lockstep.start()
    last_presence = monotonic()  # since the current frame began
    while not stop():
        got = None
        if spin and not backoff:
            until = monotonic() + spin
            got = recv_nowait()
            while got is None and monotonic() < until:
                got = recv_nowait()
            if got is None:  # a slower client: block at once for the next SPIN_BACKOFF_FRAMES frames
                backoff = SPIN_BACKOFF_FRAMES
        if got is None:
            got = recv_wait()
        if got is not None:
            n = lockstep.frames
            if on_datagram(*got):
                backoff = max(0, backoff - (lockstep.frames - n))
                last_presence = monotonic()
                continue
        now = monotonic()
        if now - last_presence >= presence_interval_s:
            server.resend_presence()
            last_presence = now
    st.frames = lockstep.frames
    st.wall_s = monotonic() - t_start
    return st


__all__ = ["SPIN_BACKOFF_FRAMES", "SPIN_S", "ClockStats", "LockstepFrames", "default_spin_s", "realtime_frame_us", "run_lockstep", "run_realtime"]
