"""MAVLink 2 codec (the dialect PX4 speaks, :mod:`firmware_profiles.mavlink_wire`, with a lean fast path).

On UDP every datagram is parsed on its own (:meth:`MavCodec.decode_datagram`): a frame truncated at the end
of a datagram is dropped, never completed by the next datagram's bytes (PX4's parser keeps state across
datagrams, which turns fuzzed garbage into valid commands).  A serial link is a byte stream, so
:class:`StreamDecoder` keeps the unfinished tail between reads.

Fast path: pymavlink's ``MAVLink.decode`` costs ~25 us per message (struct calls for the header and CRC, a
pure-Python CRC accumulator, a generic field-reordering loop, the generated ``__init__``) and its ``pack``
~8 us.  For every message without ``char[]`` fields (all the hot telemetry and the setpoints) a
:class:`LeanSpec` is built once from pymavlink's generated metadata (wire ``struct`` format, CRC extra,
field order, array lengths) with a compiled regrouping function; decoding is then one CRC call (``fastcrc``,
a pymavlink dependency), one ``struct.unpack`` and the construction of *the same pymavlink message object*
(same class, same instance attributes, header included) without running its ``__init__``.  Messages with
``char[]`` fields (STATUSTEXT, PARAM_VALUE, ...) go through pymavlink.  The result is identical to
pymavlink's (tests/test_link.py checks every lean message type against it), including its acceptance rules:
a MAVLink 2 payload shorter than the message is zero-extended, a longer one is cut.

Resynchronization follows the wire module's rules (:mod:`firmware_profiles.mavlink_wire.framing`): a bad or
truncated frame costs one byte (the scan resumes at the next one, so a false header never ends a datagram),
a frame of an id the dialect lacks is counted in ``rx_unknown`` (not ``rx_errors``) and skipped whole only
where no valid frame can start inside it.
"""

from __future__ import annotations

import keyword
import struct
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit
from numba import types as _nb_types

from firmware_profiles.mavlink_wire import (
    CRC_EXTRA_TABLE,
    KNOWN_ID_TABLE,
    KNOWN_IDS,
    crc_mcrf4xx,
    crc_raw,
    unknown_frame_skippable,
)
from firmware_profiles.mavlink_wire import dialect as mavlink
from firmware_profiles.mavlink_wire.signing import UNSIGNED, Signing

MAVLinkMessage = mavlink.MAVLink_message

_KNOWN = KNOWN_IDS
_V2 = 0xFD
_V1 = 0xFE
_V2_HEADER = 10
_V1_HEADER = 6
_SIGNATURE = 13
_SIGNED = 0x01
_crc = crc_raw
_HDR_V2 = struct.Struct("<BBBBBBBHB")
_new = object.__new__
_Header = mavlink.MAVLink_header


__all__ = ["LEAN", "LEAN_BY_CLASS", "LazyMessage", "LeanSpec", "MAVLinkMessage", "MavCodec", "StreamDecoder",
           "crc_mcrf4xx", "lazy_record", "mavlink", "message_fields", "message_record"]


class LeanSpec:
    """Everything needed to decode / encode one message type without pymavlink's generic code."""

    __slots__ = ("args", "cls", "extra", "flat", "group", "index", "msgid", "name", "record_dict", "size",
                 "st", "stamp")

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.name: str = cls.msgname
        self.msgid: int = cls.id
        self.extra = bytes((cls.crc_extra,))
        self.st = struct.Struct(cls.unpacker.format)
        self.size: int = self.st.size
        wire = list(cls.ordered_fieldnames)
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))  # array_lengths: wire order
        parts: list[str] = []
        flat: list[str] = []
        pos = 0
        for name in wire:
            n = lengths[name]
            if n:
                parts.append(f"{name!r}: list(f[{pos}:{pos + n}])")
                flat.extend(f"s.{name}[{k}]" for k in range(n))
                pos += n
            else:
                parts.append(f"{name!r}: f[{pos}]")
                flat.append(f"s.{name}")
                pos += 1
        # (wire-order flat tuple, header, msgbuf, payload, crc) -> the instance dict pymavlink's decode leaves
        # (arrays as lists), built in one go; constants bound through the eval namespace
        ns = {"FN": cls.fieldnames, "TYPE": cls.msgname, "IFIELD": cls.instance_field,
              "IOFF": cls.instance_offset}
        self.group = eval(  # generated from pymavlink's metadata
            "lambda f, h, buf, pl, crc: {'_header': h, '_payload': pl, '_msgbuf': buf, '_crc': crc, "
            "'_fieldnames': FN, '_type': TYPE, '_signed': False, '_link_id': None, '_instances': None, "
            f"'_instance_field': IFIELD, '_instance_offset': IOFF, {', '.join(parts)}}}", ns)
        # message object -> wire-order flat tuple (what the generated pack() passes to struct)
        self.flat = eval(f"lambda s: ({', '.join(flat)},)")
        # constructor arguments (declaration order, as the pymavlink class takes them) -> the same tuple
        self.args: Callable[..., tuple] | None = None
        names = list(cls.fieldnames)
        if not any(keyword.iskeyword(n) or not n.isidentifier() for n in names):
            self.args = eval(f"lambda {', '.join(names)}: ({', '.join(x[2:] for x in flat)},)")
        # the log record of a LazyMessage straight from the wire-order tuple (see :func:`lazy_record`)
        starts: dict[str, int] = {}
        pos = 0
        for name in wire:
            starts[name] = pos
            pos += lengths[name] or 1
        dict_parts = [f"{n!r}: list(f[{starts[n]}:{starts[n] + lengths[n]}])" if lengths[n]
                      else f"{n!r}: f[{starts[n]}]" for n in names]
        self.index: dict[str, int] = starts
        """Field name -> position of its (first) value in the wire-order tuple."""
        self.record_dict: Callable[[tuple, int], dict[str, Any]] = eval(
            f"lambda f, t: {{'t_us': t, {', '.join(dict_parts)}}}")
        stamp = "time_boot_ms" if "time_boot_ms" in names else "time_usec" if "time_usec" in names else None
        self.stamp: tuple[int, bool] | None = None if stamp is None else (starts[stamp], stamp == "time_boot_ms")
        """(index in the wire tuple, is milliseconds) of the boot-time stamp field."""

    def make(self, values: tuple, msgbuf: bytearray, payload: bytearray, crc: int, header: Any) -> MAVLinkMessage:
        """The pymavlink message object, as ``MAVLink.decode`` builds it (without calling ``__init__``),
        from the wire-order flat tuple ``values``."""
        m = _new(self.cls)
        m.__dict__ = self.group(values, header, msgbuf, payload, crc)
        return m


class LazyMessage:
    """A received message whose frame was checked (CRC, source) and its payload unpacked, but whose pymavlink
    object is only built when somebody reads it: any attribute a pymavlink message has is there (decoded on
    first access, then kept), so the session's cache, taps and predicates see a message; ``type()`` and
    ``isinstance`` do not (:meth:`decoded` gives the pymavlink object).

    The lockstep fast path delivers the telemetry the control step does not read this way
    (:meth:`MavCodec.scan_lazy`): during a flight only the log reads it, from the unpacked values
    (:func:`lazy_record`)."""

    __slots__ = ("_lean", "_msg", "_msgbuf", "_src", "_values")

    def __init__(self, lean: LeanSpec, values: tuple, msgbuf: bytes, src: int) -> None:
        self._lean = lean
        self._values = values
        self._msgbuf = msgbuf
        self._src = src
        self._msg: MAVLinkMessage | None = None

    def decoded(self) -> MAVLinkMessage:
        """The pymavlink message (what the plain decoder gives for the same frame)."""
        m = self._msg
        if m is None:
            global _DECODER
            if _DECODER is None:
                _DECODER = MavCodec()
            out: list[MAVLinkMessage] = []
            _DECODER._decode_frames(self._msgbuf, out, keep_tail=False)
            m = self._msg = out[0]
        return m

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self.decoded(), name)

    @property
    def _type(self) -> str:
        return self._lean.name

    def get_type(self) -> str:
        return self._lean.name

    def get_msgId(self) -> int:
        return self._lean.msgid

    def get_srcSystem(self) -> int:
        return self._src

    def get_msgbuf(self) -> bytes:
        return self._msgbuf

    def stamp_us(self) -> int | None:
        """Boot-time stamp in microseconds, as :func:`flightsvc.vehicle_messages.message_time_us` reads it."""
        st = self._lean.stamp
        if st is None:
            return None
        v = self._values[st[0]]
        if st[1]:
            return int(v) * 1000
        return int(v) if 0 < v < 10**15 else None

    def __repr__(self) -> str:
        return f"LazyMessage({self._lean.name})"


_DECODER: MavCodec | None = None  # LazyMessage.decoded's (its frame was checked already: never fails)


def lazy_record(msg: LazyMessage, t_us: int) -> dict[str, Any]:
    """:func:`message_record` of a :class:`LazyMessage`, from its unpacked values (no object built)."""
    return msg._lean.record_dict(msg._values, t_us)


def _leanable(cls: Any) -> bool:
    return "char" not in cls.fieldtypes and "s" not in cls.unpacker.format


LEAN: dict[int, LeanSpec] = {i: LeanSpec(c) for i, c in mavlink.mavlink_map.items() if _leanable(c)}
"""Message ids decoded (and encoded) by the fast path: every message of the dialect without char[] fields."""
LEAN_BY_CLASS: dict[type, LeanSpec] = {s.cls: s for s in LEAN.values()}


def message_fields(msg: MAVLinkMessage) -> dict[str, Any]:
    """``{field: value}`` of a decoded message in declaration order (what ``getattr`` per
    ``get_fieldnames()`` gives, in one dict comprehension; for logging)."""
    d = msg.__dict__
    return {f: d[f] for f in msg._fieldnames}


_RECORD_BUILDERS: dict[type, Callable[[dict[str, Any], int], dict[str, Any]]] = {}


def _record_builder(cls: type) -> Callable[[dict[str, Any], int], dict[str, Any]]:
    names = list(cls.fieldnames)  # type: ignore[attr-defined]
    if any(not n.isidentifier() for n in names):  # pragma: no cover - MAVLink field names are identifiers
        return lambda d, t: {"t_us": t, **{n: d[n] for n in names}}
    body = ", ".join(f"{n!r}: d[{n!r}]" for n in names)
    fn: Callable[[dict[str, Any], int], dict[str, Any]] = eval(f"lambda d, t: {{'t_us': t, {body}}}")
    _RECORD_BUILDERS[cls] = fn
    return fn


def message_record(msg: MAVLinkMessage, t_us: int) -> dict[str, Any]:
    """``{"t_us": t_us, field: value, ...}`` (declaration order): what the flight log stores for a telemetry
    message; one generated dict display per message class (~3x cheaper than merging ``message_fields``)."""
    fn = _RECORD_BUILDERS.get(type(msg))
    if fn is None:
        fn = _record_builder(type(msg))
    return fn(msg.__dict__, t_us)


class MavCodec:
    """Encoder (our system/component id, sequence numbers) and frame decoder.

    ``lean=False`` uses pymavlink for everything (the reference the fast path is tested against).

    ``signing`` (:class:`~firmware_profiles.mavlink_wire.signing.Signing`): every frame sent is signed, and
    every CRC-valid frame received is checked by it before it becomes a message (unsigned, badly signed and
    replayed frames are dropped and counted there: ``signing.unsigned``, ``.bad_signature``, ``.replayed``),
    by every decoder here (datagram, stream, the lockstep scanner)."""

    def __init__(self, src_system: int = 255, src_component: int = 190, *, lean: bool = True,
                 signing: Signing | None = None) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
        self.signing = signing
        self._lean = LEAN if lean else {}
        self._lean_enc = LEAN_BY_CLASS if lean else {}
        self._rows = np.zeros((64, 4), np.int64)  # scan_lazy's frame table (grows when a datagram holds more)
        self._counts = np.zeros(2, np.int64)  # scan_lazy's (errors, unknown) of one datagram
        self.rx_errors = 0
        """Frames dropped as corrupt or truncated (and false headers that looked like them)."""
        self.rx_unknown = 0
        """Frames of ids the dialect does not define (their CRC cannot be checked), never in ``rx_errors``."""
        self.rx_messages = 0
        self.tx_messages = 0

    @property
    def mav(self) -> mavlink.MAVLink:
        """The pymavlink object, for its ``*_encode`` message constructors."""
        return self._mav

    def encode(self, msg: MAVLinkMessage) -> bytes:
        """One MAVLink 2 frame (byte-identical to pymavlink's ``msg.pack``)."""
        mav = self._mav
        sp = self._lean_enc.get(type(msg))
        if sp is None or mav.signing.sign_outgoing:
            buf = bytes(msg.pack(mav))
        else:
            return self._frame(sp, sp.flat(msg))
        mav.seq = (mav.seq + 1) % 256
        self.tx_messages += 1
        if self.signing is not None and buf[0] == _V2:
            buf = self.signing.sign_frame(buf)
        return buf

    def _frame(self, sp: LeanSpec, wire_values: tuple) -> bytes:
        mav = self._mav
        payload = sp.st.pack(*wire_values).rstrip(b"\x00") or b"\x00"
        msgid = sp.msgid
        signing = self.signing
        body = _HDR_V2.pack(_V2, len(payload), 0 if signing is None else _SIGNED, 0, mav.seq, mav.srcSystem,
                            mav.srcComponent, msgid & 0xFFFF, msgid >> 16) + payload
        mav.seq = (mav.seq + 1) % 256
        self.tx_messages += 1
        crc = _crc(body[1:] + sp.extra, 0xFFFF)
        if signing is not None:
            return signing.sign(body + bytes((crc & 0xFF, crc >> 8)))
        return body + bytes((crc & 0xFF, crc >> 8))

    def encode_args(self, cls: type, *args: Any) -> bytes:
        """``encode(cls(*args))`` without building the message object (the setpoint hot path): ``args`` in
        the order the pymavlink class's constructor takes them; byte-identical to ``msg.pack``."""
        sp = self._lean_enc.get(cls)
        if sp is None or sp.args is None or self._mav.signing.sign_outgoing:
            return self.encode(cls(*args))
        return self._frame(sp, sp.args(*args))

    def _decode_frames(self, data: bytes | bytearray, out: list[MAVLinkMessage], *, keep_tail: bool,
                       verify: bool = True) -> int:
        """Decode every complete frame in ``data`` (the wire module's resynchronization rules); returns the
        index where an incomplete tail starts (``len(data)`` if none, or if ``keep_tail`` is false).  With
        ``signing``, a CRC-valid frame it refuses is skipped whole (``verify=False``: checked already)."""
        n = len(data)
        signing = self.signing if verify else None
        i = 0
        decode = self._mav.decode
        lean = self._lean
        mv: memoryview | None = None
        while i < n:
            b = data[i]
            if b != _V2 and b != _V1:
                j = data.find(b"\xfd", i)  # skip junk in C, not byte by byte
                k = data.find(b"\xfe", i)
                if j < 0 or 0 <= k < j:
                    j = k
                if j < 0:
                    return n
                i = j
                b = data[i]
            if b == _V2:  # frame length (inline framing.frame_length)
                length = 0 if i + 3 > n else _V2_HEADER + data[i + 1] + 2 + (_SIGNATURE if data[i + 2] & _SIGNED
                                                                              else 0)
            else:
                length = 0 if i + 2 > n else _V1_HEADER + data[i + 1] + 2
            if length == 0 or i + length > n:
                if keep_tail:
                    return i
                self.rx_errors += 1  # truncated, or a false header: not the end of the datagram
                i += 1
                continue
            if b == _V2:
                msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            else:
                msgid = data[i + 5]
            sp = lean.get(msgid)
            if sp is not None:
                if mv is None:
                    mv = memoryview(data)
                if b == _V2:
                    hl = _V2_HEADER
                    sig = _SIGNATURE if data[i + 2] & _SIGNED else 0
                else:
                    hl = _V1_HEADER
                    sig = 0
                end = i + length - sig  # end of the CRC
                crc = data[end - 2] | (data[end - 1] << 8)
                if _crc(sp.extra, _crc(mv[i + 1:end - 2], 0xFFFF)) != crc:
                    self.rx_errors += 1
                    i += 1
                    continue
                if signing is not None and signing.check(data, i, length) >= UNSIGNED:
                    i += length  # a valid frame, refused: skipped whole
                    continue
                msgbuf = bytearray(mv[i:i + length])
                plen = length - hl - 2 - sig
                if plen >= sp.size:
                    values = sp.st.unpack_from(msgbuf, hl)
                else:
                    values = sp.st.unpack(bytes(msgbuf[hl:hl + plen]) + bytes(sp.size - plen))
                h = _new(_Header)
                if hl == _V2_HEADER:
                    h.__dict__ = {"mlen": plen, "seq": msgbuf[4], "srcSystem": msgbuf[5],
                                  "srcComponent": msgbuf[6], "msgId": msgid, "incompat_flags": msgbuf[2],
                                  "compat_flags": msgbuf[3]}
                else:
                    h.__dict__ = {"mlen": plen, "seq": msgbuf[2], "srcSystem": msgbuf[3],
                                  "srcComponent": msgbuf[4], "msgId": msgid, "incompat_flags": 0,
                                  "compat_flags": 0}
                m = _new(sp.cls)
                m.__dict__ = sp.group(values, h, msgbuf, msgbuf[6:length - 2 - sig], crc)
                out.append(m)
                self.rx_messages += 1
                i += length
                continue
            if msgid not in _KNOWN:  # its CRC cannot be checked: skipped whole only where that is safe
                self.rx_unknown += 1
                i += length if unknown_frame_skippable(data, i, length, n, stream=keep_tail) else 1
                continue
            try:
                msg = decode(bytearray(data[i:i + length]))
            except Exception:  # bad CRC, bad payload: resync on the next byte
                self.rx_errors += 1
                i += 1
                continue
            if signing is not None and signing.check(data, i, length) >= UNSIGNED:
                i += length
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

    def scan_lazy(self, data: bytes, first: frozenset[int], full: frozenset[int] | None = None
                  ) -> tuple[list[Any], Callable[[], list[Any]]]:
        """The lockstep decoder: one compiled pass finds and CRC-checks every frame of the datagram (the
        plain decoder's rules); returns the messages whose id is in ``first``, in order, and a function that
        gives the others, in order (called after the first ones were handled: they are unpacked only then).
        MAVLink 2 frames of lean messages not in ``full`` become :class:`LazyMessage`, the rest is
        decoded as usual.  The same messages and drops as :meth:`decode_datagram`."""
        buf = np.frombuffer(data, np.uint8)
        rows = self._rows
        counts = self._counts
        n = _scan_frames(buf, _CRC_EXTRA, _KNOWN_ID, rows, counts)
        while n < 0:  # more frames than rows: a bigger table, scan again
            rows = self._rows = np.zeros((2 * len(rows), 4), np.int64)
            n = _scan_frames(buf, _CRC_EXTRA, _KNOWN_ID, rows, counts)
        self.rx_errors += int(counts[0])
        self.rx_unknown += int(counts[1])
        table = rows[:n].tolist()
        signing = self.signing
        if signing is not None:  # every frame checked here, before any is delivered
            check = signing.check
            table = [r for r in table if check(data, r[0], r[1]) < UNSIGNED]
        rest: list[list[int]] = []
        a = self._messages(data, table, first, full, rest)
        return a, lambda: self._messages(data, rest, None, full, None)

    def frame_ids(self, data: bytes) -> list[int]:
        """The message ids of the CRC-valid frames of one datagram, in order (no counters touched, nothing
        decoded): what a listening link checks before it takes a new sender as its peer."""
        buf = np.frombuffer(data, np.uint8)
        rows = np.zeros((max(4, len(data) // 12 + 1), 4), np.int64)
        counts = np.zeros(2, np.int64)
        n = _scan_frames(buf, _CRC_EXTRA, _KNOWN_ID, rows, counts)
        return [int(r[2]) for r in rows[:max(n, 0)]]

    def _messages(self, data: bytes, table: list[list[int]], first: frozenset[int] | None,
                  full: frozenset[int] | None, rest: list[list[int]] | None) -> list[Any]:
        """The messages of scanned frames (rows ``[start, length, msgid, flags]``); with ``first``, only those
        ids, the other rows going to ``rest``."""
        out: list[Any] = []
        lean = self._lean
        for row in table:
            i, length, msgid, flags = row
            if first is not None and msgid not in first:
                rest.append(row)  # type: ignore[union-attr]
                continue
            sp = lean.get(msgid)
            if sp is None or not flags & 1 or (full is not None and msgid in full):
                self._decode_frames(data[i:i + length], out, keep_tail=False, verify=False)
                continue
            plen = length - 12 - (13 if flags & 2 else 0)
            if plen >= sp.size:
                values = sp.st.unpack_from(data, i + 10)
            else:
                values = sp.st.unpack(data[i + 10:i + 10 + plen] + bytes(sp.size - plen))
            out.append(LazyMessage(sp, values, data[i:i + length], data[i + 5]))
            self.rx_messages += 1
        return out


_CRC_EXTRA = CRC_EXTRA_TABLE
_KNOWN_ID = KNOWN_ID_TABLE

_RO_U8 = _nb_types.Array(_nb_types.uint8, 1, "C", readonly=True)  # np.frombuffer of a bytes datagram, tables


@njit(_nb_types.int64(_RO_U8, _nb_types.int64, _nb_types.int64, _RO_U8), cache=True)
def _frame_crc_ok(buf: np.ndarray, i: int, length: int, crc_extra: np.ndarray) -> bool:
    """Whether the complete frame ``buf[i:i + length]`` of a known id passes its CRC."""
    if buf[i] == 0xFD:
        msgid = np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
        crc_end = i + length - 2 - (13 if (buf[i + 2] & 1) != 0 else 0)  # the CRC's two bytes start here
    else:
        msgid = np.int64(buf[i + 5])
        crc_end = i + length - 2
    crc = 0xFFFF
    for j in range(i + 1, crc_end):
        t = (np.int64(buf[j]) ^ (crc & 0xFF)) & 0xFF
        t = (t ^ (t << 4)) & 0xFF
        crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    t = (np.int64(crc_extra[msgid]) ^ (crc & 0xFF)) & 0xFF
    t = (t ^ (t << 4)) & 0xFF
    crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    return 1 if crc == (np.int64(buf[crc_end]) | (np.int64(buf[crc_end + 1]) << 8)) else 0


@njit(_nb_types.int64(_RO_U8, _nb_types.int64, _nb_types.int64, _RO_U8, _RO_U8), cache=True)
def _valid_length(buf: np.ndarray, i: int, n: int, crc_extra: np.ndarray, known: np.ndarray) -> int:
    """framing.valid_frame_length: the length of a complete, known, CRC-valid frame at ``buf[i]``, 0 if
    none, -1 if it runs past ``n``."""
    b = buf[i]
    if b == 0xFD:
        if i + 10 > n:
            return -1
        length = 12 + np.int64(buf[i + 1]) + (13 if (buf[i + 2] & 1) != 0 else 0)
        msgid = np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
    elif b == 0xFE:
        if i + 6 > n:
            return -1
        length = 8 + np.int64(buf[i + 1])
        msgid = np.int64(buf[i + 5])
    else:
        return 0
    if i + length > n:
        return -1
    if msgid >= 65536 or known[msgid] == 0:
        return 0
    return length if _frame_crc_ok(buf, i, length, crc_extra) else 0


@njit(_nb_types.int64(_RO_U8, _RO_U8, _RO_U8, _nb_types.int64[:, ::1], _nb_types.int64[::1]), cache=True)
def _scan_frames(buf: np.ndarray, crc_extra: np.ndarray, known: np.ndarray, rows: np.ndarray,
                 counts: np.ndarray) -> int:
    """Every complete, CRC-valid frame of a datagram as a row ``(start, length, msgid, flags)`` (flags: 1 =
    MAVLink 2, 2 = signed), found by the plain decoder's rules (the wire module's resynchronization: junk
    skipped to the next marker, a bad CRC or a truncated frame resyncs one byte on, an unknown id is skipped
    whole only where no valid frame starts inside it and a marker or the end follows).  Returns the number
    of rows, ``counts`` = (errors, unknown frames); -1 when ``rows`` is too short (scan again with more)."""
    n = buf.shape[0]
    i = 0
    k = 0
    errors = 0
    unknown = 0
    while i < n:
        b = buf[i]
        if b != 0xFD and b != 0xFE:
            i += 1
            continue
        if b == 0xFD:
            if i + 3 > n:
                errors += 1
                i += 1
                continue
            signed = (buf[i + 2] & 1) != 0
            length = 12 + np.int64(buf[i + 1]) + (13 if signed else 0)
        else:
            if i + 2 > n:
                errors += 1
                i += 1
                continue
            signed = False
            length = 8 + np.int64(buf[i + 1])
        if i + length > n:
            errors += 1
            i += 1
            continue
        if b == 0xFD:
            msgid = np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
        else:
            msgid = np.int64(buf[i + 5])
        if msgid >= 65536 or known[msgid] == 0:
            unknown += 1
            e = i + length
            skip = e == n or buf[e] == 0xFD or buf[e] == 0xFE
            j = i + 1
            while skip and j < e:
                if (buf[j] == 0xFD or buf[j] == 0xFE) and _valid_length(buf, j, n, crc_extra, known) > 0:
                    skip = False
                j += 1
            i = e if skip else i + 1
            continue
        if not _frame_crc_ok(buf, i, length, crc_extra):
            errors += 1
            i += 1
            continue
        if k == rows.shape[0]:
            return -1
        rows[k, 0] = i
        rows[k, 1] = length
        rows[k, 2] = msgid
        rows[k, 3] = (1 if b == 0xFD else 0) | (2 if signed else 0)
        k += 1
        i += length
    counts[0] = errors
    counts[1] = unknown
    return k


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
