"""Connection URLs in MAVSDK's form.

* ``udp://:14540``, ``udp://0.0.0.0:14540``, ``udpin://0.0.0.0:14540``: listen on that port (answer whoever
  sends; the way a PX4 SITL's offboard port 14540 is used).
* ``udpout://127.0.0.1:14580``: send to that address from an ephemeral port.
* ``serial:///dev/ttyACM0:921600`` (or ``serial:///dev/ttyACM0``, 57600 baud).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from flightsvc.errors import LinkUrlError

DEFAULT_BAUD = 57600


@dataclass(frozen=True)
class LinkSpec:
    kind: Literal["udpin", "udpout", "serial", "memory"]
    """``memory``: an in-process link (``flightsvc.link.memory``), never parsed from a URL."""
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def url(self) -> str:
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        if self.kind == "memory":
            return "memory://"
        return f"{self.kind}://{self.host}:{self.port}"


def _port(text: str, url: str, allow_zero: bool = False) -> int:
    try:
        port = int(text)
    except ValueError:
        raise LinkUrlError(f"bad connection URL {url!r}: port {text!r} is not a number") from None
    if not (0 if allow_zero else 1) <= port < 65536:
        raise LinkUrlError(f"bad connection URL {url!r}: port {port} is out of range 1..65535")
    return port


def parse_url(url: str) -> LinkSpec:
    """Parse a MAVSDK-style connection URL; raises :class:`LinkUrlError` with the reason."""
    if not isinstance(url, str) or "://" not in url:
        raise LinkUrlError(f"bad connection URL {url!r}: expected udp://[host]:port, udpin://host:port, "
                           "udpout://host:port or serial:///dev/DEVICE[:baud]")
    scheme, rest = url.split("://", 1)
    scheme = scheme.lower()
    if scheme in ("udp", "udpin", "udpout"):
        if ":" not in rest:
            raise LinkUrlError(f"bad connection URL {url!r}: missing ':port'")
        host, port_text = rest.rsplit(":", 1)
        port = _port(port_text, url, allow_zero=scheme != "udpout")  # 0: any free port (listen)
        if scheme == "udpout":
            if not host:
                raise LinkUrlError(f"bad connection URL {url!r}: udpout needs a host to send to")
            return LinkSpec("udpout", host, port)
        return LinkSpec("udpin", host or "0.0.0.0", port)
    if scheme == "serial":
        if not rest.startswith("/"):
            raise LinkUrlError(f"bad connection URL {url!r}: expected serial:///dev/DEVICE[:baud]")
        device, baud = rest, DEFAULT_BAUD
        if ":" in rest:
            device, baud_text = rest.rsplit(":", 1)
            try:
                baud = int(baud_text)
            except ValueError:
                raise LinkUrlError(f"bad connection URL {url!r}: baud rate {baud_text!r} is not a number") from None
            if baud <= 0:
                raise LinkUrlError(f"bad connection URL {url!r}: baud rate must be positive")
        return LinkSpec("serial", device=device, baud=baud)
    raise LinkUrlError(f"bad connection URL {url!r}: unsupported scheme {scheme!r} (udp, udpin, udpout, serial)")
