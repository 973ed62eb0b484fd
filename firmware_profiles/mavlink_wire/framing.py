"""MAVLink framing shared by the service's and the vehicle's decoders: constants, the CRC, the dialect's
per-id metadata, and the resynchronization rules every decoder follows.

Resynchronization (one datagram, or a serial buffer, scanned from its first byte; ``i`` = scan position):

1. A byte that is not a marker (0xFD MAVLink 2, 0xFE MAVLink 1) is junk: skip to the next marker.
2. A marker whose header or frame would run past the end of the data is *truncated* (an error): resume at
   ``i + 1`` -- a false header with a long length never ends the datagram.  (A stream decoder instead
   keeps the bytes from ``i`` until more arrive: the frame may still complete.)
3. A frame of a known id that fails its check (CRC, length, flags) is an error: resume at ``i + 1``.
4. A valid frame is accepted: continue after it.
5. A complete frame of an id the dialect does not define cannot be CRC-checked: it is counted as *unknown*
   (never as an error) and skipped whole only when that is safe: no valid frame (rule 4, or one still
   incomplete in a stream) starts inside it, and the byte after it is the end of the data or a marker;
   otherwise resume at ``i + 1``.  Skipping only spans without a valid frame start means an unknown frame or
   a false header never costs a valid frame after it; a false header inside junk may be counted as unknown.

:func:`valid_frame_length` is the validity test of rule 5 (a superset of what each decoder accepts: known
id, complete, CRC-valid); the decoders' hot paths inline rules 1-4 and call :func:`unknown_frame_skippable`
for rule 5 (rare: the dialect defines what PX4 sends).  flightsvc's compiled scanner implements the same
rules in numba (tested equal to its plain decoder).
"""

from __future__ import annotations

import numpy as np
from fastcrc import crc16 as _crc16

from .dialect import mavlink_map

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HEADER_V2 = 10
HEADER_V1 = 6
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01

crc_raw = _crc16.mcrf4xx
"""``crc_raw(data, initial)``: CRC-16/MCRF4XX (MAVLink's X.25) continued from ``initial``."""


def crc_mcrf4xx(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25 checksum) of ``data``, init 0xFFFF."""
    return crc_raw(bytes(data), 0xFFFF)


KNOWN_IDS: frozenset[int] = frozenset(mavlink_map)
"""Every message id of the dialect."""

CRC_EXTRAS: dict[int, int] = {i: c.crc_extra for i, c in mavlink_map.items()}
"""Message id -> CRC extra byte."""

CRC_EXTRA_TABLE = np.zeros(65536, np.uint8)
"""CRC extra by message id (ids < 65536; the dialect has no larger one), for compiled scanners."""
KNOWN_ID_TABLE = np.zeros(65536, np.uint8)
"""1 where the dialect defines the message id."""
for _i, _extra in CRC_EXTRAS.items():
    if _i < 65536:
        CRC_EXTRA_TABLE[_i] = _extra
        KNOWN_ID_TABLE[_i] = 1
CRC_EXTRA_TABLE.flags.writeable = False
KNOWN_ID_TABLE.flags.writeable = False


def frame_length(buf: bytes | bytearray | memoryview, i: int, n: int) -> int:
    """Length of the frame whose marker is ``buf[i]`` (signature included), or 0 if ``buf[:n]`` ends before
    its length byte(s) (MAVLink 2 needs the incompatibility flags for the signature)."""
    if buf[i] == MAGIC_V2:
        if i + 3 > n:
            return 0
        return HEADER_V2 + buf[i + 1] + 2 + (SIGNATURE_LEN if buf[i + 2] & IFLAG_SIGNED else 0)
    if i + 2 > n:
        return 0
    return HEADER_V1 + buf[i + 1] + 2


def frame_msgid(buf: bytes | bytearray | memoryview, i: int) -> int:
    """Message id of the (complete-header) frame at ``buf[i]``."""
    if buf[i] == MAGIC_V2:
        return buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
    return buf[i + 5]


def valid_frame_length(buf: bytes | bytearray, i: int, n: int) -> int:
    """Length of the frame at ``buf[i]`` if it is complete within ``buf[:n]``, of a known id and
    CRC-valid; 0 if not; -1 if it runs past ``n`` (it could still be valid in a stream)."""
    c = buf[i]
    if c != MAGIC_V2 and c != MAGIC_V1:
        return 0
    length = frame_length(buf, i, n)
    hl = HEADER_V2 if c == MAGIC_V2 else HEADER_V1
    if length == 0 or i + length > n or i + hl > n:
        return -1
    extra = CRC_EXTRAS.get(frame_msgid(buf, i))
    if extra is None:
        return 0
    end = i + length - (SIGNATURE_LEN if c == MAGIC_V2 and buf[i + 2] & IFLAG_SIGNED else 0)
    crc = crc_raw(bytes((extra,)), crc_raw(bytes(buf[i + 1:end - 2]), 0xFFFF))
    return length if crc == buf[end - 2] | (buf[end - 1] << 8) else 0


def unknown_frame_skippable(buf: bytes | bytearray, i: int, length: int, n: int, *,
                            stream: bool = False) -> bool:
    """Rule 5: whether the complete unknown-id frame ``buf[i:i + length]`` may be skipped whole: the data
    ends right after it or a marker follows, and no valid frame starts inside it (in a ``stream``, no frame
    that is still incomplete either)."""
    e = i + length
    if e < n and buf[e] != MAGIC_V2 and buf[e] != MAGIC_V1:
        return False
    j = i + 1
    while j < e:
        a = buf.find(b"\xfd", j, e)
        b = buf.find(b"\xfe", j, e)
        if a < 0 or 0 <= b < a:
            a = b
        if a < 0:
            return True
        v = valid_frame_length(buf, a, n)
        if v > 0 or (v < 0 and stream):
            return False
        j = a + 1
    return True
