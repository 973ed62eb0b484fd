"""MAVLink links: URL parsing, asyncio UDP/serial transports, the pymavlink MAVLink 2 codec."""

from flightsvc.link.codec import MavCodec, MAVLinkMessage, StreamDecoder, mavlink
from flightsvc.link.transport import Link, SerialLink, UdpLink, make_link, open_link
from flightsvc.link.url import LinkSpec, parse_url

__all__ = ["Link", "LinkSpec", "MAVLinkMessage", "MavCodec", "SerialLink", "StreamDecoder", "UdpLink",
           "make_link", "mavlink", "open_link", "parse_url"]
