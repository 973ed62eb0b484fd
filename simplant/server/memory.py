"""simplant in the client's process: the real server and core on the lockstep clock, over an in-memory link.

:class:`MemoryVehicle` is what ``simplant serve --clock lockstep`` runs -- :func:`simplant.server.build`'s
``MavServer`` and ``VehicleCore``, the frame/marker/grant rule of :class:`~simplant.server.clock.LockstepFrames`
-- with :class:`MemoryEndpoint` in place of the UDP socket: the same datagrams (the same MTU packing), handed
to a callback instead of ``sendto``.  Nothing waits: the client calls :meth:`MemoryVehicle.receive` with
each datagram it sends; when one grants the frame the vehicle advances and emits the next frame's datagrams
through the callback, before ``receive`` returns.  The callback must not call ``receive`` back (the client
queues what it gets and handles it after its own send returns: ``flightsvc.link.memory.MemoryLink``).

Lockstep only: a realtime clock needs a wall-clock pacer, which this call-driven vehicle does not have.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Any

from .clock import LockstepFrames
from .endpoint import DatagramQueue

PEER = ("memory", 0)
"""The client's address as the vehicle sees it (the one peer of an in-memory link)."""

_WARMED: set[str] = set()
"""Profiles whose vehicle kernels this process has run already (:func:`simplant.server.warm_up` flies a
throwaway core: once per process and profile is enough, a campaign worker builds a vehicle per run)."""


class MemoryEndpoint(DatagramQueue):
    """The vehicle's end of an in-memory link: ``UdpEndpoint``'s send side, each datagram to ``deliver``."""

    def __init__(self, deliver: Callable[[bytes], None], *, mtu: int = 1400) -> None:
        super().__init__(mtu)
        self._emit = deliver  # type: ignore[method-assign]  # one call per datagram, no wrapper
        self.peer = PEER
        self.datagrams_out = 0
        self.send_errors = 0

    def connect(self, deliver: Callable[[bytes], None]) -> None:
        """Where the datagrams go from now on."""
        self._emit = deliver  # type: ignore[method-assign]

    def saw_valid_from(self, addr: tuple[str, int]) -> None:
        """The only peer is the client: nothing to learn."""

    def recv_all(self, limit: int = 4096) -> list[tuple[bytes, tuple[str, int]]]:
        return []  # datagrams come in through MemoryVehicle.receive

    def close(self) -> None:
        pass


class _Lines:
    """The vehicle's log lines (``simplant: ...``), last ``n`` kept, as the companion's stderr file is."""

    def __init__(self, n: int = 200) -> None:
        self.lines: collections.deque[str] = collections.deque(maxlen=n)
        self._part = ""

    def write(self, text: str) -> int:
        *done, self._part = (self._part + text).split("\n")
        self.lines.extend(ln for ln in done if ln.strip())
        return len(text)

    def flush(self) -> None:
        pass


class MemoryVehicle:
    """A lockstep simplant vehicle in this process (see the module doc).  No work until :meth:`start`."""

    def __init__(self, config: Any) -> None:
        from . import ServeConfig, ServeError

        if not isinstance(config, ServeConfig):
            raise ServeError(f"MemoryVehicle takes a ServeConfig, not {type(config).__name__}")
        if config.clock != "lockstep":
            raise ServeError(f"the in-memory link runs the lockstep clock only, not {config.clock!r} "
                             "(a realtime vehicle needs its own process: use the UDP link)")
        self.config = config
        self.server: Any = None
        self.lockstep: LockstepFrames | None = None
        self.log = _Lines()
        self._receive: Callable[[bytes, tuple[str, int]], bool] | None = None
        self._presence_frames = -1

    def prepare(self) -> None:
        """Build the vehicle: profile, core, server; its kernels compiled (or loaded from numba's cache).
        Sends nothing.  Raises :class:`~simplant.server.ServeError`."""
        from . import build, warm_up

        if self.server is not None:
            return
        server, _ = build(self.config, log_stream=self.log, endpoint=MemoryEndpoint(self._not_started))  # type: ignore[arg-type]
        key = str(self.config.profile)
        if key not in _WARMED:
            warm_up(server.core.profile if hasattr(server.core, "profile") else None)
            _WARMED.add(key)
        self.server = server

    @staticmethod
    def _not_started(data: bytes) -> None:
        raise RuntimeError("MemoryVehicle sent before start()")

    def start(self, deliver: Callable[[bytes], None]) -> None:
        """Send the first frame; from now on every datagram the vehicle sends goes to ``deliver``."""
        self.prepare()
        self.server.ep.connect(deliver)
        self.lockstep = LockstepFrames(self.server, self.config.lockstep_period_ms * 1000)
        self._receive = self.lockstep.on_datagram
        self.lockstep.start()

    def receive(self, data: bytes) -> None:
        """One datagram from the client: applied by the lockstep rule (the next frames emitted if it grants)."""
        r = self._receive
        if r is not None:
            r(data, PEER)

    def presence(self) -> None:
        """Call about once per wall second: re-sends HEARTBEAT and the marker when no frame has passed since
        the last call (``simplant serve``'s presence rule while it waits for a grant)."""
        ls = self.lockstep
        if ls is None:
            return
        if ls.frames == self._presence_frames:
            self.server.resend_presence()
        self._presence_frames = ls.frames

    @property
    def frames(self) -> int:
        return self.lockstep.frames if self.lockstep is not None else 0

    def stderr_tail(self) -> str:
        return self.log.lines[-1] if self.log.lines else ""

    def close(self) -> None:
        self._receive = None


__all__ = ["PEER", "MemoryEndpoint", "MemoryVehicle"]
