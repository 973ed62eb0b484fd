"""MAVLink 2 codec (pymavlink, common dialect).

On UDP every datagram is parsed on its own (:meth:`MavCodec.decode_datagram`): a frame truncated at the end
of a datagram is dropped, never completed by the next datagram's bytes (PX4's parser keeps state across
datagrams, which turns fuzzed garbage into valid commands).  A serial link is a byte stream, so
:class:`StreamDecoder` keeps the unfinished tail between reads.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

MAVLinkMessage = mavlink.MAVLink_message

_KNOWN = frozenset(mavlink.mavlink_map)
_V2 = 0xFD
_V1 = 0xFE
_V2_HEADER = 10
_V1_HEADER = 6
_SIGNATURE = 13


def _frame_length(buf: bytes | bytearray | memoryview, i: int, n: int) -> int:
    """Length of the frame starting at ``buf[i]`` (a marker byte), or 0 if its header is incomplete."""
    if buf[i] == _V2:
        if i + 3 > n:
            return 0
        length = _V2_HEADER + buf[i + 1] + 2
        if buf[i + 2] & 0x01:
            length += _SIGNATURE
        return length
    if i + 2 > n:
        return 0
    return _V1_HEADER + buf[i + 1] + 2


class MavCodec:
    """Encoder (our system/component id, sequence numbers) and frame decoder."""

    def __init__(self, src_system: int = 255, src_component: int = 190) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
        self.rx_errors = 0
        self.rx_messages = 0
        self.tx_messages = 0

    @property
    def mav(self) -> mavlink.MAVLink:
        """The pymavlink object, for its ``*_encode`` message constructors."""
        return self._mav

    def encode(self, msg: MAVLinkMessage) -> bytes:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.tx_messages += 1
        return bytes(buf)

    def _decode_frames(self, data: bytes | bytearray, out: list[MAVLinkMessage], *, keep_tail: bool) -> int:
        """Decode every complete frame in ``data``; returns the index where an incomplete tail starts
        (``len(data)`` if none, or if ``keep_tail`` is false)."""
        n = len(data)
        i = 0
        decode = self._mav.decode
        while i < n:
            b = data[i]
            if b != _V2 and b != _V1:
                i += 1
                continue
            length = _frame_length(data, i, n)
            if length == 0 or i + length > n:
                if keep_tail:
                    return i
                self.rx_errors += 1
                return n
            try:
                msg = decode(bytearray(data[i:i + length]))
            except Exception:  # bad CRC, unknown id, bad payload: resync on the next marker
                self.rx_errors += 1
                i += 1
                continue
            if msg.get_msgId() not in _KNOWN:  # unknown id: its CRC cannot be checked, drop it
                self.rx_errors += 1
                i += 1
                continue
            out.append(msg)
            self.rx_messages += 1
            i += length
        return n

    def decode_datagram(self, data: bytes | bytearray) -> list[MAVLinkMessage]:
        """All valid frames in one datagram (no state carried to the next one)."""
        out: list[MAVLinkMessage] = []
        self._decode_frames(data, out, keep_tail=False)
        return out


class StreamDecoder:
    """Frame decoder for a byte stream (serial): keeps an unfinished frame until more bytes arrive."""

    MAX_TAIL = 300

    def __init__(self, codec: MavCodec) -> None:
        self._codec = codec
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[MAVLinkMessage]:
        self._buf += data
        out: list[MAVLinkMessage] = []
        tail = self._codec._decode_frames(self._buf, out, keep_tail=True)
        del self._buf[:tail]
        if len(self._buf) > self.MAX_TAIL:  # cannot be a frame start: drop a byte and resync later
            del self._buf[:1]
        return out
