"""Live view: the flight served to Foxglove over its WebSocket protocol while it is flown (foxglove-sdk).

``flightsvc fly --live [HOST:PORT]`` (default ``127.0.0.1:8765``, loopback only; ``0.0.0.0:8765`` to serve the
network) or ``FlightService(..., live="127.0.0.1:8765")``: every message the MCAP log gets is also published on a
Foxglove channel of the same topic, encoding (``json``) and JSON schema (``/pose``, ``/tf``, ``/reference``,
``/setpoint``, ``/estimate``, ``/truth``, ``/events``, ``/mavlink/*``, ...), with the vehicle's time as log time:
open Foxglove, "Open connection", ``ws://127.0.0.1:8765``, and the 3D panel shows ``/pose`` and ``/tf`` as in a
recorded log.  The server runs on foxglove-sdk's own threads (Rust); publishing a message is one call, and a
message nobody subscribed to costs next to nothing.  The log file and the flight never wait on a viewer.
"""

from __future__ import annotations

from typing import Any

__all__ = ["DEFAULT_LIVE_ADDRESS", "LiveView", "parse_live_address"]

DEFAULT_LIVE_ADDRESS = "127.0.0.1:8765"


def parse_live_address(text: str | None) -> tuple[str, int]:
    """``"HOST:PORT"``, ``":PORT"`` or ``"PORT"`` -> (host, port); host defaults to 127.0.0.1 (loopback)."""
    from flightsvc.errors import ConfigError

    raw = (text or DEFAULT_LIVE_ADDRESS).strip()
    host, _, port = raw.rpartition(":") if ":" in raw else ("", "", raw)
    host = host.strip("[]") or "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(f"--live {raw!r}: expected HOST:PORT, e.g. 127.0.0.1:8765") from None
    if not 0 <= p <= 65535:
        raise ConfigError(f"--live {raw!r}: port {p} outside 0..65535")
    return host, p


class LiveView:
    """A Foxglove WebSocket server mirroring a :class:`~flightsvc.telemetry.mcap_log.McapLogWriter` (a sink of
    it: :meth:`publish`).  Built without I/O; :meth:`start` opens the socket, :meth:`stop` closes it."""

    def __init__(self, address: str | None = None, name: str = "flightsvc") -> None:
        self.host, self.port = parse_live_address(address)
        self.name = name
        self._server: Any = None
        self._ctx: Any = None
        self._channels: dict[str, Any] = {}
        self.published = 0

    def start(self) -> None:
        from flightsvc.errors import ConfigError

        try:
            import foxglove
        except ImportError:
            raise ConfigError("the live view needs the foxglove-sdk package: pip install 'flightsvc[live]'") from None
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=self.port, context=self._ctx)
        except Exception as e:  # the SDK raises its own error types (address in use, ...)
            raise ConfigError(f"--live {self.host}:{self.port}: cannot serve: {e}") from None
        self.port = int(self._server.port)  # the real port when 0 was asked

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def publish(self, topic: str, schema_name: str, schema_json: bytes, data: bytes, log_time_ns: int) -> None:
        """One message (the log's JSON bytes) on the topic's channel, created on first use with the log's
        schema."""
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove

            schema = foxglove.Schema(name=schema_name, encoding="jsonschema", data=schema_json)
            ch = self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                          context=self._ctx)
        ch.log(data, log_time=int(log_time_ns))
        self.published += 1

    def stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
