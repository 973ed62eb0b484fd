"""An in-process MAVLink link: the vehicle is an object in this process, the bytes are the same as on UDP.

:class:`MemoryLink` talks to a *peer* (simplant's ``simplant.server.memory.MemoryVehicle``; anything with
the :class:`MemoryPeer` methods) datagram by datagram, call-driven, in the event loop's thread:

* ``send_bytes(data)`` hands the datagram to ``peer.receive(data)`` at once (a lockstep grant makes the
  vehicle advance and emit its next frame inside that call);
* what the peer emits is queued and handled by the same receive path as a UDP datagram
  (:meth:`Link._decode_deliver`: the lockstep scanner, the session's callback, the batch taps) -- never
  inside the send that caused it: right after the datagram being handled (the next lockstep frame follows
  the current one in the same callback, as ``UdpLink``'s drain does), else from the event loop
  (``call_soon``), at most :data:`BATCH` datagrams per callback before the loop's other work runs;
* once per wall second ``peer.presence()`` (the vehicle re-sends its heartbeat while it waits for a grant).

Nothing polls, sleeps or blocks, and no thread runs besides the one that builds the peer at ``open``.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
from typing import Protocol

from flightsvc.link.codec import MavCodec
from flightsvc.link.transport import Link
from flightsvc.link.url import LinkSpec

BATCH = 16
"""Datagrams handled per event-loop callback before the loop's other tasks and timers get their turn (the
UDP drain's 16 frames)."""

PRESENCE_INTERVAL_S = 1.0


class MemoryPeer(Protocol):
    """The far end of a :class:`MemoryLink`."""

    def prepare(self) -> None:
        """The slow part of starting (may run in a worker thread): no datagram yet."""

    def start(self, deliver: Callable[[bytes], None]) -> None:
        """Begin; every datagram the peer sends from now on goes to ``deliver`` (never re-entering us)."""

    def receive(self, data: bytes) -> None:
        """One datagram from us."""

    def presence(self) -> None:
        """Called once per wall second while the link is open."""

    def close(self) -> None: ...


class MemoryLink(Link):
    """A link to a :class:`MemoryPeer` in this process (see the module doc)."""

    def __init__(self, peer: MemoryPeer, codec: MavCodec | None = None, *, batch: int = BATCH) -> None:
        super().__init__(LinkSpec("memory"), codec)
        self.peer = peer
        self.batch = max(1, int(batch))
        self.rx_datagrams = 0
        self.tx_datagrams = 0
        self._inbox: deque[bytes] = deque()
        self._delivering = False
        self._scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._presence: asyncio.TimerHandle | None = None

    async def open(self) -> None:
        loop = self._loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, self.peer.prepare)  # loads and compiles: keeps the loop responsive
        self.closed = False
        self.peer.start(self._from_peer)
        self._presence = loop.call_later(PRESENCE_INTERVAL_S, self._on_presence)

    def _from_peer(self, data: bytes) -> None:
        self._inbox.append(data)
        if not self._delivering and not self._scheduled and self._loop is not None:
            self._scheduled = True
            self._loop.call_soon(self._pump)

    def _pump(self) -> None:
        """The event loop's callback: up to ``batch`` datagrams (the next frames among them)."""
        self._scheduled = False
        self._handle(self.batch)

    def _handle(self, limit: int) -> int:
        """Handle up to ``limit`` queued datagrams, including those the handling itself makes the peer send;
        the rest is left to the event loop."""
        inbox = self._inbox
        if self.closed:
            inbox.clear()
            return 0
        if self._delivering:  # called from inside a delivery: the running one goes on with the queue
            return 0
        self._delivering = True
        n = 0
        try:
            handle = self._decode_deliver
            while inbox and n < limit:
                n += 1
                self.rx_datagrams += 1
                handle(inbox.popleft())
        finally:
            self._delivering = False
            if inbox and not self.closed and not self._scheduled and self._loop is not None:
                self._scheduled = True
                self._loop.call_soon(self._pump)
        return n

    def read_pending(self) -> int:
        """Deliver now what the peer has already sent (not what it sends meanwhile: time may be running)."""
        return self._handle(len(self._inbox))

    def _on_presence(self) -> None:
        if self.closed or self._loop is None:
            return
        self.peer.presence()
        self._presence = self._loop.call_later(PRESENCE_INTERVAL_S, self._on_presence)

    def send_bytes(self, data: bytes) -> None:
        if self.closed:
            return
        self.tx_datagrams += 1
        self.peer.receive(data)

    async def close(self) -> None:
        self.closed = True
        if self._presence is not None:
            self._presence.cancel()
            self._presence = None
        self._inbox.clear()
        self.peer.close()


__all__ = ["BATCH", "MemoryLink", "MemoryPeer"]
