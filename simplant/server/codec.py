"""Lean MAVLink 2 codec for simplant (the dialect PX4 speaks, :mod:`firmware_profiles.mavlink_wire`):
pre-compiled encoders, per-datagram parsing.

Why not ``pymavlink``'s ``MAVLink.send``/``parse_char``: packing costs ~5-8 us and parsing ~10 us per
message in pymavlink, and its parser keeps state across datagrams (as PX4's does), so a frame truncated by
one byte is completed by the first byte of the next datagram.  Here:

* :class:`MessageSpec` is built once per message from pymavlink's generated metadata (id, CRC extra,
  wire-order ``struct`` format); :meth:`Encoder.encode` packs a payload, strips MAVLink 2 trailing zeros,
  adds the header and the CRC (``fastcrc``, a pymavlink dependency) in ~1.5 us.
* :func:`parse_datagram` parses **one datagram on its own**: a frame must start, end and pass its CRC
  inside the datagram; anything else is counted in :class:`RxStats` and skipped by the wire module's
  resynchronization rules (:mod:`firmware_profiles.mavlink_wire.framing`: a bad or truncated frame costs one
  byte, an unknown id is counted apart and skipped whole only where no valid frame starts inside it, so a
  good frame after junk or a false header in the same datagram is still found).  MAVLink 1 frames are
  accepted (pymavlink clients start in v1) only with their exact v1 payload length; MAVLink 2 frames with
  unknown incompatibility flags are dropped.  Without a key signed frames are accepted with the signature
  ignored (as a MAVLink library without a key does); with ``signing`` (``simplant serve --signing-key``:
  :class:`firmware_profiles.mavlink_wire.signing.Signing`) every CRC-valid frame is checked by it and an
  unsigned, badly signed or replayed one is refused (counted in :class:`RxStats`, skipped whole).

Decoded messages are :class:`Rx` records whose ``f`` is a per-message ``namedtuple`` (fields by name,
arrays as tuples, ``char[]`` fields as raw ``bytes``: use :func:`cstr`).
"""

from __future__ import annotations

import struct
from collections import namedtuple
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from pymavlink.dialects.v10 import common as _v10

from firmware_profiles.mavlink_wire import (
    HEADER_V1,
    HEADER_V2,
    IFLAG_SIGNED,
    MAGIC_V1,
    MAGIC_V2,
    SIGNATURE_LEN,
    crc_mcrf4xx,
    unknown_frame_skippable,
)
from firmware_profiles.mavlink_wire import crc_raw as _crc_raw
from firmware_profiles.mavlink_wire import dialect as mavlink2
from firmware_profiles.mavlink_wire.signing import (
    BAD_SIGNATURE,
    REPLAYED,
    UNSIGNED,
    UNSIGNED_ALLOWED,
    Signing,
)

__all__ = [
    "SPECS",
    "SPECS_BY_NAME",
    "Encoder",
    "FrameBatch",
    "MessageSpec",
    "Rx",
    "RxStats",
    "crc_mcrf4xx",
    "cstr",
    "mavlink2",
    "parse_datagram",
    "spec",
]

_HDR_V2 = struct.Struct("<BBBBBBBHB")
_CRC_LE = struct.Struct("<H")
_HDR_V2_IN = struct.Struct("<BBBBBBHB")  # after the magic: len, incompat, compat, seq, sysid, compid, msgid


class MessageSpec:
    """Wire layout of one MAVLink message (built from pymavlink's generated class)."""

    __slots__ = ("_groups", "_kinds", "extra", "fields", "msgid", "name", "nt", "size", "st", "unpack_at", "v1_size")

    def __init__(self, cls: Any, v1_size: int | None) -> None:
        self.name: str = cls.msgname
        self.msgid: int = cls.id
        self.extra: bytes = bytes((cls.crc_extra,))
        self.st: struct.Struct = struct.Struct(cls.unpacker.format)
        self.size: int = self.st.size
        self.v1_size = v1_size
        names = list(cls.ordered_fieldnames)
        types = dict(zip(cls.fieldnames, cls.fieldtypes))
        self.fields: tuple[str, ...] = tuple(names)
        groups: list[tuple[int, int]] = []  # (start, count) in the flat struct tuple, per wire field
        pos = 0
        has_arrays = False
        for name, n in zip(names, cls.array_lengths):
            if n and types[name] != "char":
                groups.append((pos, n))
                pos += n
                has_arrays = True
            else:
                groups.append((pos, 0))
                pos += 1
        self._groups = None
        if has_arrays:  # a compiled regrouping function: much faster than a generic loop
            parts = ", ".join(f"f[{s}]" if c == 0 else f"f[{s}:{s + c}]" for s, c in groups)
            self._groups = eval(f"lambda f: ({parts},)")
        self._kinds = tuple(
            ("c" if types[nm] == "char" else ("f" if types[nm] in ("float", "double") else "i"), c)
            for nm, (_, c) in zip(names, groups)
        )
        self.nt = namedtuple(self.name.title().replace("_", ""), names)
        make, unpack_from, regroup = self.nt._make, self.st.unpack_from, self._groups
        if regroup is None:
            self.unpack_at: Any = lambda data, off: make(unpack_from(data, off))
        else:
            self.unpack_at = lambda data, off: make(regroup(unpack_from(data, off)))
        """Named tuple from a full-length payload at ``data[off:]`` (no copy)."""

    def flat(self, **fields: Any) -> tuple:
        """Flat wire-order value tuple from fields by name (missing ones zero; arrays as sequences;
        ``char[]`` as ``str`` or ``bytes``).  Convenient and slower: for low-rate messages."""
        out: list[Any] = []
        for name, (kind, count) in zip(self.fields, self._kinds):
            v = fields.get(name)
            if kind == "c":
                out.append(v.encode() if isinstance(v, str) else (v or b""))
            elif count:
                seq = list(v) if v is not None else []
                seq += [0] * (count - len(seq))
                out.extend((float(x) if kind == "f" else int(x)) for x in seq[:count])
            elif v is None:
                out.append(0.0 if kind == "f" else 0)
            else:
                out.append(float(v) if kind == "f" else int(v))
        return tuple(out)

    def pack_payload(self, values: tuple) -> bytes:
        """Payload bytes from the flat wire-order value tuple (arrays expanded, char[] as bytes)."""
        return self.st.pack(*values)

    def unpack(self, payload: bytes) -> Any:
        """Named tuple from a (possibly MAVLink 2-truncated, or longer) payload."""
        n = len(payload)
        if n < self.size:
            payload = payload + bytes(self.size - n)
        elif n > self.size:
            payload = payload[: self.size]
        flat = self.st.unpack(payload)
        if self._groups is None:
            return self.nt._make(flat)
        return self.nt._make(self._groups(flat))


def _build_specs() -> dict[int, MessageSpec]:
    out: dict[int, MessageSpec] = {}
    for msgid, cls in mavlink2.mavlink_map.items():
        v1cls = _v10.mavlink_map.get(msgid)
        out[msgid] = MessageSpec(cls, v1cls.unpacker.size if v1cls is not None else None)
    return out


SPECS: dict[int, MessageSpec] = _build_specs()
SPECS_BY_NAME: dict[str, MessageSpec] = {s.name: s for s in SPECS.values()}


def spec(name: str) -> MessageSpec:
    """Spec of a message by its MAVLink name (``"ATTITUDE"``)."""
    return SPECS_BY_NAME[name]


def cstr(raw: bytes) -> str:
    """A MAVLink ``char[]`` field as text (NUL-terminated or full length)."""
    i = raw.find(b"\x00")
    if i >= 0:
        raw = raw[:i]
    return raw.decode("ascii", "replace")


class Encoder:
    """Packs MAVLink 2 frames for one (sysid, compid), with its own sequence counter.  ``iflags``: the
    incompatibility flags of every header (``IFLAG_SIGNED`` when the server signs: the flag is then covered
    by the CRC computed here, and the endpoint only appends the signature)."""

    __slots__ = ("compid", "iflags", "seq", "sysid")

    def __init__(self, sysid: int, compid: int) -> None:
        self.sysid = sysid
        self.compid = compid
        self.seq = 0
        self.iflags = 0

    def encode(self, sp: MessageSpec, values: tuple) -> bytes:
        """One MAVLink 2 frame; ``values`` is the flat wire-order tuple of ``sp``."""
        payload = sp.st.pack(*values).rstrip(b"\x00") or b"\x00"
        msgid = sp.msgid
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        body = _HDR_V2.pack(MAGIC_V2, len(payload), self.iflags, 0, seq, self.sysid, self.compid, msgid & 0xFFFF,
                            msgid >> 16) + payload
        return body + _CRC_LE.pack(_crc_raw(body[1:] + sp.extra, 0xFFFF))

    def encode_payload(self, sp: MessageSpec, payload: bytes) -> bytes:
        """One MAVLink 2 frame from an already packed payload of ``sp``'s layout (e.g. raw int32 bits in a
        float field, which a float round trip could alter)."""
        payload = payload.rstrip(b"\x00") or b"\x00"
        msgid = sp.msgid
        hdr = _HDR_V2.pack(MAGIC_V2, len(payload), self.iflags, 0, self.seq, self.sysid, self.compid, msgid & 0xFFFF,
                           msgid >> 16)
        self.seq = (self.seq + 1) & 0xFF
        body = hdr + payload
        crc = crc_mcrf4xx(body[1:] + sp.extra)
        return body + bytes((crc & 0xFF, crc >> 8))


@njit(cache=True)
def _finish_frames(src: bytes, sizes: np.ndarray, ids: np.ndarray, extras: np.ndarray, seq: int, sysid: int,
                   compid: int, dst: np.ndarray, ends: np.ndarray, iflags: int) -> int:
    """MAVLink 2 frames of the payloads laid end to end in ``src`` (full length, message i of ``sizes[i]``
    bytes, id ``ids[i]``, CRC extra ``extras[i]``) into ``dst``: trailing zeros stripped (one byte kept),
    header with sequence ``seq + i`` and incompatibility flags ``iflags``, CRC-16/MCRF4XX.  ``ends[i]`` = end of frame i; returns the length."""
    a = 0
    o = 0
    for i in range(sizes.shape[0]):
        size = sizes[i]
        msgid = ids[i]
        plen = size
        while plen > 1 and src[a + plen - 1] == 0:
            plen -= 1
        dst[o] = 0xFD
        dst[o + 1] = plen
        dst[o + 2] = iflags
        dst[o + 3] = 0
        dst[o + 4] = (seq + i) & 0xFF
        dst[o + 5] = sysid
        dst[o + 6] = compid
        dst[o + 7] = msgid & 0xFF
        dst[o + 8] = (msgid >> 8) & 0xFF
        dst[o + 9] = (msgid >> 16) & 0xFF
        for j in range(plen):
            dst[o + 10 + j] = src[a + j]
        end = o + 10 + plen
        crc = 0xFFFF
        for j in range(o + 1, end + 1):
            b = extras[i] if j == end else dst[j]
            t = (b ^ crc) & 0xFF
            t = (t ^ (t << 4)) & 0xFF
            crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
        dst[end] = crc & 0xFF
        dst[end + 1] = crc >> 8
        o = end + 2
        ends[i] = o
        a += size
    return o


class FrameBatch:
    """Encodes a list of messages for one :class:`Encoder` in one go: all payloads with one ``struct``
    call (a layout per combination of messages, cached), then one compiled call for every header and CRC.
    The bytes are exactly those of :meth:`Encoder.encode` called in the same order, and the encoder's
    sequence moves on the same."""

    __slots__ = ("_combos", "_dst", "_ends", "_last", "enc")

    MAX_COMBOS = 512

    def __init__(self, enc: Encoder) -> None:
        self.enc = enc
        self._combos: dict[tuple[MessageSpec, ...], tuple[Any, np.ndarray, np.ndarray, np.ndarray]] = {}
        self._dst = np.zeros(4096, dtype=np.uint8)
        self._ends = np.zeros(64, dtype=np.int64)
        self._last = 0

    def _combo(self, key: tuple[MessageSpec, ...]) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
        if len(self._combos) >= self.MAX_COMBOS:
            self._combos.clear()
        st = struct.Struct("<" + "".join(sp.st.format.lstrip("<") for sp in key))
        ent = (
            st,
            np.array([sp.size for sp in key], dtype=np.int64),
            np.array([sp.msgid for sp in key], dtype=np.int64),
            np.array([sp.extra[0] for sp in key], dtype=np.int64),
        )
        self._combos[key] = ent
        n = len(key)
        if self._ends.shape[0] < n:
            self._ends = np.zeros(2 * n, dtype=np.int64)
        cap = sum(sp.size for sp in key) + 12 * n
        if self._dst.shape[0] < cap:
            self._dst = np.zeros(2 * cap, dtype=np.uint8)
        return ent

    def encode(self, specs: Sequence[MessageSpec], values: Sequence[Any]) -> bytes:
        """The frames of ``specs[i]``, end to end; ``values`` = their flat wire-order value tuples
        concatenated.  :meth:`ends` then gives where each frame ends."""
        n = len(specs)
        self._last = n
        if n == 0:
            return b""
        key = tuple(specs)
        ent = self._combos.get(key)
        if ent is None:
            ent = self._combo(key)
        st, sizes, ids, extras = ent
        enc = self.enc
        seq = enc.seq
        total = _finish_frames(st.pack(*values), sizes, ids, extras, seq, enc.sysid, enc.compid, self._dst, self._ends,
                               enc.iflags)
        enc.seq = (seq + n) & 0xFF
        return self._dst[:total].tobytes()

    def ends(self) -> list[int]:
        """End offset of each frame of the last :meth:`encode`."""
        return self._ends[: self._last].tolist()


@dataclass(slots=True)
class Rx:
    """One decoded frame."""

    name: str
    msgid: int
    sysid: int
    compid: int
    seq: int
    f: Any
    """Named tuple of the fields."""
    v2: bool
    signed: bool = False
    """Its signature was checked and accepted (only with a signing key)."""


@dataclass(slots=True)
class RxStats:
    """Counters of what the parser dropped (cumulative).  ``unknown_id`` (frames of ids the dialect lacks,
    whose CRC cannot be checked) is apart from the errors that make up :attr:`dropped`."""

    datagrams: int = 0
    frames_ok: int = 0
    junk_bytes: int = 0
    truncated: int = 0
    bad_crc: int = 0
    unknown_id: int = 0
    bad_length: int = 0
    bad_flags: int = 0
    unsigned: int = 0
    """Signing on: valid frames refused for having no signature (and not in the unsigned allow list)."""
    bad_signature: int = 0
    replayed: int = 0
    """Signing on: good signature, but a timestamp not newer than the stream's (or over a minute old)."""

    @property
    def dropped(self) -> int:
        return self.truncated + self.bad_crc + self.bad_length + self.bad_flags

    @property
    def refused(self) -> int:
        """Valid frames the signing check refused (not in :attr:`dropped`: they are not malformed)."""
        return self.unsigned + self.bad_signature + self.replayed


def _next_magic(data: bytes, i: int) -> int:
    a = data.find(b"\xfd", i)
    b = data.find(b"\xfe", i)
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


def _refuse(verdict: int, stats: RxStats) -> None:
    if verdict == UNSIGNED:
        stats.unsigned += 1
    elif verdict == BAD_SIGNATURE:
        stats.bad_signature += 1
    elif verdict == REPLAYED:
        stats.replayed += 1


def parse_datagram(data: bytes, stats: RxStats, signing: Signing | None = None) -> list[Rx]:
    """Every valid frame contained in ``data`` (one UDP datagram); fresh parser state each call.  With
    ``signing`` only the frames it accepts (see the module doc)."""
    stats.datagrams += 1
    n = len(data)
    if signing is None and n >= HEADER_V2 + 3 and data[0] == MAGIC_V2 and not data[2] and n == data[1] + HEADER_V2 + 2:
        # the common datagram: exactly one unsigned MAVLink 2 frame (what the general scan finds in it)
        msgid = data[7] | (data[8] << 8) | (data[9] << 16)
        sp = SPECS.get(msgid)
        plen = data[1]
        if sp is not None and plen <= sp.size and _crc_raw(data[1 : n - 2] + sp.extra, 0xFFFF) == data[n - 2] | (
            data[n - 1] << 8
        ):
            f = sp.unpack_at(data, HEADER_V2) if plen == sp.size else sp.unpack(data[HEADER_V2 : n - 2])
            stats.frames_ok += 1
            return [Rx(sp.name, msgid, data[5], data[6], data[4], f, True)]
    out: list[Rx] = []
    i = 0
    ok = 0
    specs = SPECS
    hdr_from = _HDR_V2_IN.unpack_from
    crc = _crc_raw
    while i < n:
        c = data[i]
        if c != MAGIC_V2 and c != MAGIC_V1:
            j = _next_magic(data, i)
            if j < 0:
                stats.junk_bytes += n - i
                break
            stats.junk_bytes += j - i
            i = j
            c = data[i]
        if c == MAGIC_V2:
            if n - i < HEADER_V2 + 2:  # truncated or a false header: resume at the next byte
                stats.truncated += 1
                i += 1
                continue
            plen, iflags, _compat, seq, sysid, compid, mid_lo, mid_hi = hdr_from(data, i + 1)
            if iflags & ~IFLAG_SIGNED:
                stats.bad_flags += 1
                i += 1
                continue
            end = i + HEADER_V2 + plen + 2
            total_end = end + (SIGNATURE_LEN if iflags & IFLAG_SIGNED else 0)
            if total_end > n:
                stats.truncated += 1
                i += 1
                continue
            msgid = mid_lo | (mid_hi << 16)
            sp = specs.get(msgid)
            if sp is None:  # its CRC cannot be checked: skipped whole only where that is safe
                stats.unknown_id += 1
                i = total_end if unknown_frame_skippable(data, i, total_end - i, n) else i + 1
                continue
            if plen == 0 or plen > sp.size:
                stats.bad_length += 1
                i += 1
                continue
            if crc(data[i + 1 : end - 2] + sp.extra, 0xFFFF) != data[end - 2] | (data[end - 1] << 8):
                stats.bad_crc += 1
                i += 1
                continue
            signed = False
            if signing is not None:
                verdict = signing.check(data, i, total_end - i)
                if verdict > UNSIGNED_ALLOWED:
                    _refuse(verdict, stats)
                    i = total_end  # a valid frame, refused: skipped whole
                    continue
                signed = verdict != UNSIGNED_ALLOWED
            if plen == sp.size:
                f = sp.unpack_at(data, i + HEADER_V2)
            else:
                f = sp.unpack(data[i + HEADER_V2 : end - 2])
            out.append(Rx(sp.name, msgid, sysid, compid, seq, f, True, signed))
            ok += 1
            i = total_end
        else:  # MAVLink 1
            if n - i < HEADER_V1 + 2:
                stats.truncated += 1
                i += 1
                continue
            plen = data[i + 1]
            end = i + HEADER_V1 + plen + 2
            if end > n:
                stats.truncated += 1
                i += 1
                continue
            msgid = data[i + 5]
            sp = specs.get(msgid)
            if sp is None or sp.v1_size is None:
                stats.unknown_id += 1
                i = end if unknown_frame_skippable(data, i, end - i, n) else i + 1
                continue
            if plen != sp.v1_size:
                stats.bad_length += 1
                i += 1
                continue
            if crc(data[i + 1 : end - 2] + sp.extra, 0xFFFF) != data[end - 2] | (data[end - 1] << 8):
                stats.bad_crc += 1
                i += 1
                continue
            if signing is not None:  # MAVLink 1 cannot be signed: only the unsigned allow list passes
                verdict = signing.check(data, i, end - i)
                if verdict > UNSIGNED_ALLOWED:
                    _refuse(verdict, stats)
                    i = end
                    continue
            out.append(
                Rx(sp.name, msgid, data[i + 3], data[i + 4], data[i + 2], sp.unpack(data[i + HEADER_V1 : end - 2]), False)
            )
            ok += 1
            i = end
    stats.frames_ok += ok
    return out
