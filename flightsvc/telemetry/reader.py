"""MCAP reader (the file format; :mod:`flightsvc.analysis.mcap` turns our logs into a FlightLog), robust
to a truncated file.

The data section is scanned record by record with our own small scanner (no seeking, no need for the
summary or footer): a finished log and one whose writer was killed mid-flight are read the same way.
The scan stops at the first incomplete record (or a chunk that fails to decompress / its CRC), so a
killed run yields everything up to its last complete chunk; ``RawLog.complete`` tells which case it was.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import orjson

from flightsvc.errors import LogFormatError

__all__ = ["McapMessage", "RawLog", "iter_messages", "read_raw", "source_name"]

MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_METADATA, _OP_DATA_END = 0x0C, 0x0F
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK = struct.Struct("<QQQI")


@dataclass(frozen=True)
class McapMessage:
    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes | memoryview


@dataclass
class RawLog:
    messages: list[McapMessage]
    metadata: dict[str, dict[str, str]]
    complete: bool  # DataEnd seen (the writer closed the file)


def _string(buf: memoryview, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    return bytes(buf[pos : pos + n]).decode("utf-8", "replace"), pos + n


def _decompress(compression: str, data: memoryview, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    raise ValueError(f"unsupported chunk compression {compression!r}")


class _Scanner:
    def __init__(self, topics: frozenset[str] | None = None) -> None:
        self.wanted = topics
        self.channels: dict[int, tuple[str, str]] = {}  # id -> (topic, message_encoding)
        self.messages: list[McapMessage] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self.complete = False

    def records(self, buf: memoryview, pos: int, end: int, in_chunk: bool) -> bool:
        """Handle records in buf[pos:end]; False when an incomplete / corrupt record stopped the scan."""
        while pos < end:
            if end - pos < 9:
                return False
            op, length = _REC.unpack_from(buf, pos)
            body = pos + 9
            nxt = body + length
            if nxt > end:
                return False
            if op == _OP_MESSAGE:
                cid, _seq, log_t, pub_t = _MSG.unpack_from(buf, body)
                ch = self.channels.get(cid)
                if ch is not None:
                    self.messages.append(McapMessage(ch[0], log_t, pub_t, buf[body + 22 : nxt]))
            elif op == _OP_CHANNEL:
                (cid,) = _U16.unpack_from(buf, body)
                topic, p = _string(buf, body + 4)
                enc, _ = _string(buf, p)
                if self.wanted is None or topic in self.wanted:
                    self.channels[cid] = (topic, enc)
            elif op == _OP_CHUNK and not in_chunk:
                try:
                    _t0, _t1, usize, crc = _CHUNK.unpack_from(buf, body)
                    comp, p = _string(buf, body + 28)
                    (n,) = _U64.unpack_from(buf, p)
                    data = _decompress(comp, buf[p + 8 : p + 8 + n], usize)
                except Exception:
                    return False
                if len(data) != usize or (crc != 0 and zlib.crc32(data) != crc):
                    return False
                inner = memoryview(data)
                if not self.records(inner, 0, len(data), in_chunk=True):
                    return False
            elif op == _OP_METADATA and not in_chunk:
                name, p = _string(buf, body)
                (n,) = _U32.unpack_from(buf, p)
                p += 4
                stop = p + n
                md: dict[str, str] = {}
                while p < stop:
                    k, p = _string(buf, p)
                    v, p = _string(buf, p)
                    md[k] = v
                self.metadata.setdefault(name, {}).update(md)  # a later record of the same name adds/overrides
            elif (op == _OP_DATA_END and not in_chunk) or op == _OP_FOOTER:
                self.complete = True
                return True
            pos = nxt
        return True


def _load_bytes(src: str | os.PathLike[str] | IO[bytes] | bytes) -> bytes:
    if isinstance(src, bytes | bytearray | memoryview):
        return bytes(src)
    if isinstance(src, str | os.PathLike):
        p = Path(src)
        if not p.exists():
            raise LogFormatError(f"{p}: no such file")
        if p.is_dir():
            raise LogFormatError(f"{p}: is a directory, not a log file")
        return p.read_bytes()
    pos = src.tell()
    try:
        src.seek(0)
        return src.read()
    finally:
        src.seek(pos)


def read_raw(src: str | os.PathLike[str] | IO[bytes] | bytes, topics: frozenset[str] | None = None) -> RawLog:
    """All messages (in file order; only ``topics`` when given) and metadata records of an MCAP file,
    complete or truncated."""
    data = _load_bytes(src)
    if not data.startswith(MAGIC):
        raise LogFormatError(f"{source_name(src)}: not an MCAP file (bad magic)")
    sc = _Scanner(topics)
    buf = memoryview(data)
    sc.records(buf, len(MAGIC), len(buf), in_chunk=False)
    return RawLog(sc.messages, sc.metadata, sc.complete)


def iter_messages(src: str | os.PathLike[str] | IO[bytes] | bytes) -> Iterator[tuple[str, int, int, Any]]:
    """(topic, log_time_ns, publish_time_ns, decoded JSON payload) for every readable message."""
    for m in read_raw(src).messages:
        yield m.topic, m.log_time_ns, m.publish_time_ns, orjson.loads(m.data)


def source_name(src: object) -> str:
    """A file name for messages (the path, or the kind of object read from)."""
    return str(src) if isinstance(src, str | os.PathLike) else type(src).__name__
