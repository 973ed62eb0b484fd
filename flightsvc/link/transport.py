"""asyncio transports: a UDP endpoint (listen or send) and a serial port, carrying MAVLink messages.

A :class:`Link` decodes what arrives (per datagram on UDP, as a stream on serial) and hands every message
to one receiver callback, synchronously in the event loop (no queue hop: the lockstep runner answers a
frame from inside that callback).  ``send`` never blocks.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import socket
import time
from collections.abc import Callable
from typing import Any

from flightsvc.errors import LinkError
from flightsvc.link.codec import MavCodec, MAVLinkMessage, StreamDecoder
from flightsvc.link.url import LinkSpec, parse_url

Receiver = Callable[[MAVLinkMessage], None]
BatchDone = Callable[[], None]


class Link:
    """Base: a MAVLink link with one receiver."""

    spec: LinkSpec

    def __init__(self, spec: LinkSpec, codec: MavCodec | None = None) -> None:
        self.spec = spec
        self.codec = codec or MavCodec()
        self._receiver: Receiver | None = None
        self._batch_done: BatchDone | None = None
        self.closed = True
        self.priority: frozenset[int] | None = None
        """The lockstep path (UDP, :meth:`VehicleSession.set_priority`): when set, each datagram goes through
        :meth:`MavCodec.scan_lazy` -- these ids are delivered first, the others after them, still before
        ``batch_done`` -- as :class:`~flightsvc.link.codec.LazyMessage` (decoded when read), except the ids
        in ``full``, decoded whole."""
        self.full: frozenset[int] | None = None

    def set_receiver(self, receiver: Receiver | None, batch_done: BatchDone | None = None) -> None:
        """``receiver(msg)`` for every message, in order; then ``batch_done()`` once per datagram (UDP) or
        read (serial), after the last message of it."""
        self._receiver = receiver
        self._batch_done = batch_done

    def _deliver(self, msgs: list[MAVLinkMessage], later: Callable[[], list[MAVLinkMessage]] | None = None) -> None:
        """Hand ``msgs`` to the receiver, then those ``later()`` decodes (after the first ones were handled:
        the priority path), then ``batch_done`` once."""
        r = self._receiver
        if r is None:
            return
        for m in msgs:
            r(m)
        if later is not None:
            for m in later():
                r(m)
        if self._batch_done is not None:
            self._batch_done()

    def _decode_deliver(self, data: bytes, peer: tuple[str, int] | None = None) -> None:
        """One datagram: decoded whole, or through the lockstep scanner when ``priority`` is set.  ``peer``
        (signing links): becomes the link's peer, before any delivery, if the datagram holds a frame with a
        valid signature."""
        signing = self.codec.signing if peer is not None else None
        before = signing.accepted if signing is not None else 0
        hot = self.priority
        if hot is None:
            msgs = self.codec.decode_datagram(data)
            if signing is not None and signing.accepted != before:
                self._learn_peer(peer)  # type: ignore[arg-type]
            if msgs:
                self._deliver(msgs)
            return
        msgs, later = self.codec.scan_lazy(data, hot, self.full)
        if signing is not None and signing.accepted != before:
            self._learn_peer(peer)  # type: ignore[arg-type]
        self._deliver(msgs, later)

    def _learn_peer(self, addr: tuple[str, int]) -> None:
        pass

    async def open(self) -> None:
        raise NotImplementedError

    def read_pending(self) -> int:
        """Read and deliver, now, whatever already waits to be read (the event loop reads one datagram per
        pass, so after a pause several can be queued); returns how many reads were handled."""
        return 0

    def send(self, msg: MAVLinkMessage) -> None:
        self.send_bytes(self.codec.encode(msg))

    def send_bytes(self, data: bytes) -> None:
        raise NotImplementedError

    async def close(self) -> None:
        raise NotImplementedError

    @property
    def local_address(self) -> tuple[str, int] | None:
        return None


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable etc.: not fatal on UDP
        self.link.tx_errors += 1


class UdpLink(Link):
    """``udpin``: bind and answer the peer: the first sender of a CRC-valid frame, then another address only
    when it sends a HEARTBEAT after the peer fell silent (a restarted vehicle); other addresses' datagrams are
    dropped (with signing: the
    last sender of a validly signed frame, so an intruder cannot turn our traffic to itself); ``udpout``: send
    to a fixed peer."""

    def __init__(self, spec: LinkSpec, codec: MavCodec | None = None) -> None:
        super().__init__(spec, codec)
        self._transport: asyncio.DatagramTransport | None = None
        self._sock: socket.socket | None = None
        self.peer: tuple[str, int] | None = None
        self.peer_changes = 0  # listening link: how often a sender became the peer
        self.rx_foreign = 0  # listening link, unsigned: datagrams from another address dropped
        self.peer_takeover_s = 3.0
        """Unsigned listening link: how long the peer must have been silent before another address's HEARTBEAT
        takes the link over (longer than this VM's 1-2 s freezes)."""
        self._peer_seen = 0.0
        self.tx_errors = 0
        self.rx_datagrams = 0
        self.drain_max = 0
        """Lockstep fast path (:meth:`VehicleSession.set_drain`): after a datagram is handled, read up to this
        many more straight from the socket in the same callback, polling up to ``drain_spin_s`` for each,
        instead of going back to the event loop (its poll and wake-up) between frames; 0 turns it off."""
        self.drain_spin_s = 0.0
        self.drained = 0
        """Datagrams read by the drain (counted in ``rx_datagrams`` too)."""

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            if self.spec.kind == "udpin":
                host = self.spec.host
                sock.bind((host, self.spec.port))
            else:
                sock.bind(("0.0.0.0" if self.spec.host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
                self.peer = (socket.gethostbyname(self.spec.host), self.spec.port)
        except OSError as e:
            sock.close()
            if e.errno == errno.EADDRINUSE:
                raise LinkError(f"UDP port {self.spec.port} on {self.spec.host} is already in use "
                                f"(another ground station or service listening?)") from None
            raise LinkError(f"cannot open {self.spec.url}: {e.strerror or e}") from None
        except socket.gaierror as e:
            sock.close()
            raise LinkError(f"cannot resolve host {self.spec.host!r}: {e}") from None
        sock.setblocking(False)
        self._transport, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(self), sock=sock)
        self._sock = sock
        self.closed = False

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        self._handle_datagram(data, addr)
        if self.drain_max > 0:
            self._drain()

    def _drain(self) -> None:
        """Handle the datagrams that follow (see ``drain_max``); returns to the event loop when none comes
        within ``drain_spin_s``, after ``drain_max`` of them, or as soon as the drain is turned off."""
        sock = self._sock
        if sock is None:
            return
        recv = sock.recvfrom
        mono = time.monotonic
        n = self.drain_max
        while n > 0 and self.drain_max > 0 and self._sock is not None:
            try:
                data, addr = recv(65536)
            except BlockingIOError:
                until = mono() + self.drain_spin_s
                while True:
                    if mono() >= until:
                        return
                    try:
                        data, addr = recv(65536)
                        break
                    except BlockingIOError:
                        continue
                    except OSError:
                        return
            except OSError:  # e.g. ICMP port unreachable reported on the socket: the loop's reader handles it
                return
            n -= 1
            self.drained += 1
            self._handle_datagram(data, addr)

    def read_pending(self, limit: int = 100_000) -> int:
        sock = self._sock
        n = 0
        while sock is not None and n < limit:
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on the socket
                break
            n += 1
            self._handle_datagram(data, addr)
            sock = self._sock
        return n

    def _handle_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        self.rx_datagrams += 1
        if self.spec.kind == "udpin":
            if self.codec.signing is not None:  # only a sender of a validly signed frame becomes the peer
                self._decode_deliver(data, addr)
                return
            if addr != self.peer:
                # Unsigned: a new sender becomes the peer only with a CRC-valid frame, and once a peer is
                # known only with a HEARTBEAT after the peer has been silent for ``peer_takeover_s`` (a
                # vehicle restarted on another port); anything else from another address is dropped, so junk,
                # stray telemetry or forged heartbeats from another socket can neither take the link from a
                # live vehicle nor reach the session (after the vehicle went silent a forger still can: only
                # signing stops that).
                ids = self.codec.frame_ids(data)
                if not ids or (self.peer is not None and (
                        0 not in ids or time.monotonic() - self._peer_seen < self.peer_takeover_s)):
                    self.rx_foreign += 1
                    return
                self.peer = addr
                self.peer_changes += 1
            self._peer_seen = time.monotonic()
        elif addr != self.peer:
            return
        self._decode_deliver(data)

    def _learn_peer(self, addr: tuple[str, int]) -> None:
        self.peer = addr

    def send_bytes(self, data: bytes) -> None:
        if self._transport is None or self.peer is None:
            return  # nobody to talk to yet (listening and no vehicle has sent anything)
        self._transport.sendto(data, self.peer)

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._transport is None:
            return None
        return self._transport.get_extra_info("sockname")

    async def close(self) -> None:
        self._sock = None
        self.drain_max = 0
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self.closed = True


class SerialLink(Link):
    """A serial port (or pseudo-terminal) opened raw and non-blocking, read via the loop's reader."""

    def __init__(self, spec: LinkSpec, codec: MavCodec | None = None) -> None:
        super().__init__(spec, codec)
        self._serial: Any = None
        self._fd = -1
        self._stream = StreamDecoder(self.codec)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pending = bytearray()

    async def open(self) -> None:
        try:
            import serial  # pyserial
        except ImportError:  # pragma: no cover
            raise LinkError("serial links need pyserial (pip install pyserial)") from None
        try:
            self._serial = serial.Serial(self.spec.device, self.spec.baud, timeout=0, write_timeout=0,
                                         exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            raise LinkError(f"cannot open serial port {self.spec.device}: {e}") from None
        self._fd = self._serial.fileno()
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._fd, self._on_readable)
        self.closed = False

    def _on_readable(self) -> int:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return 0
        except OSError:
            data = b""
        if not data:
            return 0
        msgs = self._stream.feed(data)
        if msgs:
            self._deliver(msgs)
        return len(data)

    def read_pending(self, limit: int = 10_000) -> int:
        n = 0
        while self._fd >= 0 and n < limit and self._on_readable():
            n += 1
        return n

    def send_bytes(self, data: bytes) -> None:
        if self._fd < 0:
            return
        self._pending += data
        self._flush()

    def _flush(self) -> None:
        while self._pending:
            try:
                n = os.write(self._fd, self._pending)
            except BlockingIOError:
                n = 0
            except OSError:
                self._pending.clear()
                return
            if n <= 0:
                if self._loop is not None:
                    self._loop.add_writer(self._fd, self._on_writable)
                return
            del self._pending[:n]

    def _on_writable(self) -> None:
        if self._loop is not None:
            self._loop.remove_writer(self._fd)
        self._flush()

    async def close(self) -> None:
        if self._fd >= 0 and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._fd)
                self._loop.remove_writer(self._fd)
        if self._serial is not None:
            with contextlib.suppress(Exception):
                self._serial.close()
        self._serial = None
        self._fd = -1
        self.closed = True


def make_link(url_or_spec: str | LinkSpec, codec: MavCodec | None = None) -> Link:
    spec = parse_url(url_or_spec) if isinstance(url_or_spec, str) else url_or_spec
    if spec.kind == "serial":
        return SerialLink(spec, codec)
    return UdpLink(spec, codec)


async def open_link(url_or_spec: str | LinkSpec, receiver: Receiver | None = None,
                    codec: MavCodec | None = None) -> Link:
    link = make_link(url_or_spec, codec)
    link.set_receiver(receiver)
    await link.open()
    return link
