"""The real PX4 v1.17 SITL traffic in ``../shared/data/px4-v1.17-sitl/*.pcap.gz`` (gzip pcap, Ethernet,
IPv4/UDP; PX4 sends from 14580 to 14540), read as ``(t_s, src_port, dst_port, payload)`` datagrams."""

from __future__ import annotations

import gzip
import struct
from collections.abc import Iterator
from pathlib import Path

CAPTURE_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "px4-v1.17-sitl"
PX4_PORT = 14580
SERVICE_PORT = 14540


def captures() -> list[Path]:
    """The capture files, sorted (empty when the shared data is not there)."""
    for d in (CAPTURE_DIR, Path("/work/shared/data/px4-v1.17-sitl")):
        if d.is_dir():
            return sorted(d.glob("*.pcap.gz"))
    return []


def datagrams(path: Path) -> Iterator[tuple[float, int, int, bytes]]:
    """Every UDP datagram of a gzip pcap capture (Ethernet link type, IPv4), in capture order."""
    with gzip.open(path, "rb") as f:
        data = f.read()
    if struct.unpack_from("<I", data, 0)[0] != 0xA1B2C3D4:
        raise ValueError(f"{path}: not a little-endian microsecond pcap file")
    if struct.unpack_from("<I", data, 20)[0] != 1:
        raise ValueError(f"{path}: link type is not Ethernet")
    off = 24
    while off + 16 <= len(data):
        ts, t_frac_us, incl, _orig = struct.unpack_from("<IIII", data, off)
        pkt = data[off + 16:off + 16 + incl]
        off += 16 + incl
        if struct.unpack_from(">H", pkt, 12)[0] != 0x0800:  # IPv4 only
            continue
        ip = pkt[14:]
        if ip[9] != 17:  # UDP
            continue
        udp = ip[(ip[0] & 0x0F) * 4:]
        src, dst, length = struct.unpack_from(">HHH", udp, 0)
        yield ts + t_frac_us * 1e-6, src, dst, bytes(udp[8:length])
