"""MAVLink over a byte stream (PX4's TCP 4560 link, a serial port) for the HIL bridge (pure, no I/O).

Frames are encoded by :class:`FramePacker` (one precompiled struct per message: header and payload in one
``pack``, the shared dialect's layouts and CRC extras; byte-equal to pymavlink's and to simplant's codec
:class:`simplant.server.codec.Encoder`, tested); :class:`StreamDecoder` cuts a byte stream into frames by the
shared resynchronization rules (:mod:`firmware_profiles.mavlink_wire.framing`, stream form: an incomplete
frame waits for its bytes).  The bridge's hot path has compiled versions of both (:mod:`._kernels`).
"""

from __future__ import annotations

import struct

from firmware_profiles.mavlink_wire import (
    HEADER_V1,
    HEADER_V2,
    MAGIC_V1,
    MAGIC_V2,
    crc_raw,
    frame_length,
    frame_msgid,
    unknown_frame_skippable,
    valid_frame_length,
)

from ..server.codec import SPECS, Encoder, MessageSpec, Rx, RxStats

__all__ = ["FramePacker", "StreamDecoder"]

_MAX_FRAME = HEADER_V2 + 255 + 2 + 13
_CRC_LE = struct.Struct("<H")


class FramePacker:
    """MAVLink 2 frames of one message from one (sysid, compid): the header and the full payload packed by
    one precompiled ``struct`` (the message's wire layout behind the 10 header bytes), then MAVLink 2's
    trailing-zero truncation (one payload byte kept) and the CRC-16/MCRF4XX with the message's CRC extra.
    The sequence number is ``encoder.seq`` (shared by every packer of that encoder, as one MAVLink channel)."""

    __slots__ = ("_extra", "_hdr", "_st", "encoder", "size")

    def __init__(self, sp: MessageSpec, encoder: Encoder) -> None:
        self._st = struct.Struct("<BBBBBBBHB" + sp.st.format.lstrip("<"))
        self.size = sp.size
        self._extra = sp.extra
        self._hdr = (encoder.sysid, encoder.compid, sp.msgid & 0xFFFF, sp.msgid >> 16)
        self.encoder = encoder

    def pack(self, *values: object) -> bytes:
        """One frame; ``values`` are the flat wire-order fields (arrays expanded), as ``MessageSpec.st``."""
        enc = self.encoder
        seq = enc.seq
        enc.seq = (seq + 1) & 0xFF
        sysid, compid, lo, hi = self._hdr
        raw = self._st.pack(MAGIC_V2, self.size, enc.iflags, 0, seq, sysid, compid, lo, hi, *values)
        if raw[-1] == 0:  # MAVLink 2 truncation of the payload's trailing zeros (at least one byte stays)
            plen = max(1, len(raw.rstrip(b"\x00")) - HEADER_V2)
            raw = b"%c%c" % (MAGIC_V2, plen) + raw[2:HEADER_V2 + plen]
        return raw + _CRC_LE.pack(crc_raw(self._extra, crc_raw(raw[1:], 0xFFFF)))


class StreamDecoder:
    """Feed bytes as they arrive, get the complete valid frames as :class:`~simplant.server.codec.Rx`."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.stats = RxStats()

    @property
    def pending(self) -> int:
        """Bytes held back (an incomplete frame waiting for the rest)."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Rx]:
        n = len(data)
        if not self._buf and n >= HEADER_V2 + 3 and data[0] == MAGIC_V2 and not data[2] and n == data[1] + HEADER_V2 + 2:
            # the common read: exactly one unsigned MAVLink 2 frame (what the general scan accepts)
            msgid = data[7] | (data[8] << 8) | (data[9] << 16)
            sp = SPECS.get(msgid)
            plen = data[1]
            if sp is not None and 0 < plen <= sp.size and crc_raw(data[1:n - 2] + sp.extra, 0xFFFF) == (
                    data[n - 2] | (data[n - 1] << 8)):
                f = sp.unpack_at(data, HEADER_V2) if plen == sp.size else sp.unpack(data[HEADER_V2:n - 2])
                self.stats.frames_ok += 1
                return [Rx(sp.name, msgid, data[5], data[6], data[4], f, True)]
        buf = self._buf
        buf += data
        out: list[Rx] = []
        n = len(buf)
        i = 0
        st = self.stats
        while i < n:
            c = buf[i]
            if c != MAGIC_V2 and c != MAGIC_V1:  # rule 1: junk up to the next marker
                a = buf.find(b"\xfd", i)
                b = buf.find(b"\xfe", i)
                j = b if a < 0 else (a if b < 0 else min(a, b))
                if j < 0:
                    st.junk_bytes += n - i
                    i = n
                    break
                st.junk_bytes += j - i
                i = j
                continue
            length = frame_length(buf, i, n)
            hl = HEADER_V2 if c == MAGIC_V2 else HEADER_V1
            if length == 0 or i + max(length, hl) > n:  # rule 2 (stream): wait for the rest
                break
            v = valid_frame_length(buf, i, n)
            if v > 0:  # rule 4
                msgid = frame_msgid(buf, i)
                sp = SPECS[msgid]
                plen = buf[i + 1]
                payload = bytes(buf[i + hl:i + hl + plen])
                sysid, compid, seq = (buf[i + 5], buf[i + 6], buf[i + 4]) if c == MAGIC_V2 else (
                    buf[i + 3], buf[i + 4], buf[i + 2])
                out.append(Rx(sp.name, msgid, sysid, compid, seq, sp.unpack(payload), c == MAGIC_V2))
                st.frames_ok += 1
                i += v
                continue
            if frame_msgid(buf, i) not in SPECS:  # rule 5
                st.unknown_id += 1
                i = i + length if unknown_frame_skippable(buf, i, length, n, stream=True) else i + 1
                continue
            st.bad_crc += 1  # rule 3: a known id failing its check costs one byte
            i += 1
        del buf[:i]
        if len(buf) > _MAX_FRAME:  # cannot hold a frame start that is still incomplete
            del buf[:1]
        return out
