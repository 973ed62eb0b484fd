"""Non-blocking UDP endpoint of simplant (no asyncio: one socket, ``selectors``, batched sends).

Like PX4 SITL: it binds its own port (default 127.0.0.1:14580) and sends to the offboard API port
(default 127.0.0.1:14540) until a peer talks to it; the first address that sends a *valid* MAVLink frame
becomes the peer (junk never redirects the telemetry), a new address takes over only after the peer has
been silent for ``peer_timeout_s`` (wall clock), and the configured target always wins once it speaks.  Outgoing frames are queued and flushed as
datagrams of at most ``mtu`` bytes (several MAVLink frames per datagram, as PX4 does on UDP).
"""

from __future__ import annotations

import errno
import selectors
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


class EndpointError(Exception):
    """The endpoint cannot be opened (bad address, port in use)."""


@dataclass(frozen=True)
class UdpAddress:
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.host}:{self.port}"


def parse_host_port(text: str, *, default_host: str = "127.0.0.1") -> UdpAddress:
    """``127.0.0.1:14580``, ``:14580`` or ``udp://127.0.0.1:14540`` (also ``udpout://``/``udpin://``)."""
    s = text.strip()
    for prefix in ("udp://", "udpout://", "udpin://", "udpout:", "udpin:", "udp:"):
        if s.startswith(prefix):
            s = s[len(prefix):]
            break
    if "://" in s:
        raise EndpointError(f"unsupported MAVLink URL {text!r} (expected udp://HOST:PORT)")
    host, sep, port = s.rpartition(":")
    if not sep:
        raise EndpointError(f"bad address {text!r} (expected HOST:PORT)")
    try:
        p = int(port)
    except ValueError:
        raise EndpointError(f"bad port in {text!r}") from None
    if not 0 <= p <= 65535:
        raise EndpointError(f"port out of range in {text!r}")
    return UdpAddress(host or default_host, p)


class DatagramQueue:
    """Outgoing MAVLink frames queued and flushed as datagrams of at most ``mtu`` bytes (several frames per
    datagram, as PX4 does on UDP); a subclass's ``_emit(data)`` sends one datagram.

    ``signing`` (a :class:`firmware_profiles.mavlink_wire.signing.Signing`, set by the server when it has a
    key): every frame queued is signed here, whichever encoder made it (one place: nothing leaves unsigned)."""

    def __init__(self, mtu: int = 1400) -> None:
        self.mtu = mtu
        self._tx: list[bytes] = []
        self._tx_len = 0
        self.signing: Any = None

    def _emit(self, data: bytes) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def queue(self, frame: bytes) -> None:
        if self.signing is not None:
            frame = self.signing.sign_frame(frame)
        self._queue_one(frame)

    def _queue_one(self, frame: bytes) -> None:
        if self._tx_len + len(frame) > self.mtu and self._tx:
            self.flush()
        self._tx.append(frame)
        self._tx_len += len(frame)

    def queue_all(self, frames: list[bytes]) -> None:
        """``queue`` each frame (one length check when they all fit the current datagram)."""
        if self.signing is not None:
            frames = [self.signing.sign_frame(f) for f in frames]
        self._queue_signed(frames)

    def _queue_signed(self, frames: list[bytes]) -> None:
        n = self._tx_len + sum(map(len, frames))
        if n <= self.mtu:
            self._tx.extend(frames)
            self._tx_len = n
        else:
            for f in frames:
                self._queue_one(f)

    def queue_frames(self, data: bytes, ends: Callable[[], list[int]]) -> None:
        """``queue`` each of the consecutive frames in ``data`` (``ends()``: where each ends, asked only when
        they do not all fit the current datagram)."""
        if self.signing is not None:
            self._queue_signed(self.signing.sign_frames(data, ends()))
            return
        n = self._tx_len + len(data)
        if n <= self.mtu:
            self._tx.append(data)
            self._tx_len = n
            return
        a = 0
        for b in ends():
            self._queue_one(data[a:b])
            a = b

    def flush(self) -> None:
        if not self._tx:
            return
        data = b"".join(self._tx) if len(self._tx) > 1 else self._tx[0]
        self._tx.clear()
        self._tx_len = 0
        self._emit(data)


class UdpEndpoint(DatagramQueue):
    """One UDP socket: ``recv_all()`` drains datagrams, ``queue()``/``flush()`` send to the peer."""

    def __init__(self, bind: UdpAddress, target: UdpAddress, *, mtu: int = 1400, peer_timeout_s: float = 5.0) -> None:
        try:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        except OSError as e:  # pragma: no cover
            raise EndpointError(f"cannot create UDP socket: {e}") from None
        super().__init__(mtu)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
            self.sock.bind((bind.host, bind.port))
        except OSError as e:
            self.sock.close()
            if e.errno == errno.EADDRINUSE:
                raise EndpointError(f"cannot bind {bind}: port in use") from None
            raise EndpointError(f"cannot bind {bind}: {e.strerror or e}") from None
        self.sock.setblocking(False)
        host, port = self.sock.getsockname()[:2]
        self.bound = UdpAddress(host, port)
        self.target = target
        self.peer: tuple[str, int] = (target.host, target.port)
        self._peer_latched = False
        self._target_heard = False
        self._peer_seen = 0.0
        self.peer_timeout_s = peer_timeout_s
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.sock, selectors.EVENT_READ)
        self.send_errors = 0
        self.datagrams_out = 0
        self._recv = self.sock.recvfrom
        self._sendto = self.sock.sendto

    # ------------------------------------------------------------ receive
    def wait(self, timeout_s: float | None) -> bool:
        """Block until readable or timeout; True if readable."""
        return bool(self.sel.select(timeout_s))

    def recv_all(self, limit: int = 4096) -> list[tuple[bytes, tuple[str, int]]]:
        out = []
        recv = self._recv
        flags = 0 if self.sock.getblocking() is False else socket.MSG_DONTWAIT
        for _ in range(limit):
            try:
                out.append(recv(65536, flags))
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ECONNREFUSED from an earlier send on some stacks
                continue
        return out

    def set_blocking_timeout(self, timeout_s: float) -> None:
        """Lockstep mode: a blocking socket whose receives time out in the kernel (SO_RCVTIMEO), so
        waiting for the next datagram is one ``recvfrom`` system call instead of poll + recv."""
        sec = int(timeout_s)
        usec = int((timeout_s - sec) * 1e6)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", sec, usec))
        self.sock.setblocking(True)
        self._recv = self.sock.recvfrom

    def recv_wait(self) -> tuple[bytes, tuple[str, int]] | None:
        """Blocking mode: the next datagram, or None after the kernel timeout."""
        try:
            return self._recv(65536)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return None
        except OSError:
            return None

    def recv_nowait(self) -> tuple[bytes, tuple[str, int]] | None:
        """Blocking mode: a datagram if one is queued, else None (MSG_DONTWAIT)."""
        try:
            return self._recv(65536, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return None
        except OSError:
            return None

    def saw_valid_from(self, addr: tuple[str, int]) -> None:
        """Peer learning: call for each datagram that held at least one valid frame.

        The configured target, once it has spoken, is the peer for good; any other address becomes the
        peer only while no peer has been heard for ``peer_timeout_s`` (a stale client of an earlier run
        that still sends to this port cannot keep the telemetry away from the configured one)."""
        now = time.monotonic()
        if addr == self.peer:
            self._peer_latched = True
            self._peer_seen = now
            return
        target = (self.target.host, self.target.port)
        if addr == target:
            self.peer = addr
            self._peer_latched = True
            self._peer_seen = now
            self._target_heard = True
            return
        if self._target_heard and now - self._peer_seen <= self.peer_timeout_s:
            return
        if not self._peer_latched or now - self._peer_seen > self.peer_timeout_s:
            self.peer = addr
            self._peer_latched = True
            self._peer_seen = now

    def _emit(self, data: bytes) -> None:
        try:
            self._sendto(data, self.peer)
            self.datagrams_out += 1
        except OSError:
            self.send_errors += 1

    def close(self) -> None:
        try:
            self.sel.close()
        finally:
            self.sock.close()


__all__ = ["DatagramQueue", "EndpointError", "UdpAddress", "UdpEndpoint", "parse_host_port"]
