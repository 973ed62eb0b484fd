"""MAVLink over a byte stream (PX4's TCP 4560 link, a serial port) for the HIL bridge (pure, no I/O).

Frames are encoded by simplant's codec (:class:`simplant.server.codec.Encoder`, the shared dialect and
CRC tables); :class:`StreamDecoder` cuts a byte stream into frames by the shared resynchronization rules
(:mod:`firmware_profiles.mavlink_wire.framing`, stream form: an incomplete frame waits for its bytes).
"""

from __future__ import annotations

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

from ..server.codec import SPECS, Rx, RxStats

__all__ = ["StreamDecoder"]

_MAX_FRAME = HEADER_V2 + 255 + 2 + 13


class StreamDecoder:
    """Feed bytes as they arrive, get the complete valid frames as :class:`~simplant.server.codec.Rx`."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.stats = RxStats()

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
