"""MAVLink FTP (FILE_TRANSFER_PROTOCOL, 110) for what ground stations use, answered as PX4's ``MavlinkFTP``
(``src/modules/mavlink/mavlink_ftp.cpp``) answers, over a small read-only virtual file system.

Replies go to the requester's system and component (the FTP spec; MAVProxy drops replies addressed to
another component, and the PX4 source read sets target_component 0).  Payload (the 251 bytes of the message): ``seq_number u16, session u8, opcode u8, size u8, req_opcode u8,
burst_complete u8, padding u8, offset u32, data[239]``.  Every reply carries ``seq_number + 1``, the request's
opcode in ``req_opcode``, and is an ACK (128) or a NAK (129) whose ``data[0]`` is the error code (size 1;
``FailErrno`` adds the errno, size 2).  Sessions: the open's reply carries the session id, which is the
one the request asked for (ArduPilot's rule; PX4 always answers 0 and MAVProxy, which picks its own ids,
keeps using its id: with PX4's rule its reads fail); up to ``MAX_SESSIONS`` at once, then
``NoSessionsAvailable``; opening an id already open -> ``Fail`` (ArduPilot); a read or terminate on an id
not open -> ``InvalidSession``; a read at or past the end -> ``EOF``; ``size`` above 239 -> ``InvalidDataSize``; an unknown opcode -> ``UnknownCommand``.

Operations: TerminateSession, ResetSessions, ListDirectory (PX4's entries ``F<name>\\t<size>`` / ``D<name>``,
NUL-separated, from the entry index in ``offset``; past the last entry -> ``EOF``), OpenFileRO (ACK with the
file size, u32), ReadFile (up to 239 bytes at ``offset``), BurstReadFile (the chunks of ``size`` bytes from
``offset`` to the end sent at once, the last flagged ``burst_complete``; a burst ending on a full chunk is
followed by NAK ``EOF``, as PX4's stream ends).  The file system is read-only: the write operations
(CreateFile, WriteFile, OpenFileWO, TruncateFile, RemoveFile, Rename, Create/RemoveDirectory) are answered
``FileProtected``; an unknown path -> ``FileNotFound``.

Files::

    /                     D@PARAM  Detc
    /@PARAM/param.pck     the parameters, packed (below)
    /etc/                 (empty)

``@PARAM/param.pck`` is the packed parameter file ground stations fetch before falling back to
PARAM_REQUEST_LIST (MAVProxy, Mission Planner; ArduPilot's ``AP_Filesystem_Param`` format: the only one
these clients read): header ``magic u16 = 0x671b, num_params u16, total_params u16``, then per parameter in
PARAM_VALUE index order ``type|flags u8`` (3 = int32, 4 = float), ``name_len-1 << 4 | common_len u8`` (the
name's prefix shared with the previous name is not repeated), the rest of the name, the value (4 bytes LE).
A ``?withdefaults=1`` query gets the same file (simplant keeps no separate defaults; the 0x671b magic says
the file has none).  The file is a snapshot of the parameters when it is opened.  (The PX4 source read
for this serves its SD card over FTP and has no ``@PARAM`` file: against PX4 the clients' first request
fails and they fall back; here it succeeds, with the same values PARAM_VALUE gives.)
"""

from __future__ import annotations

import struct
from typing import Any

from .codec import Rx, spec

OP_NONE = 0
OP_TERMINATE_SESSION = 1
OP_RESET_SESSIONS = 2
OP_LIST_DIRECTORY = 3
OP_OPEN_FILE_RO = 4
OP_READ_FILE = 5
OP_CREATE_FILE = 6
OP_WRITE_FILE = 7
OP_REMOVE_FILE = 8
OP_CREATE_DIRECTORY = 9
OP_REMOVE_DIRECTORY = 10
OP_OPEN_FILE_WO = 11
OP_TRUNCATE_FILE = 12
OP_RENAME = 13
OP_CALC_FILE_CRC32 = 14
OP_BURST_READ_FILE = 15
OP_ACK = 128
OP_NAK = 129

ERR_NONE = 0
ERR_FAIL = 1
ERR_FAIL_ERRNO = 2
ERR_INVALID_DATA_SIZE = 3
ERR_INVALID_SESSION = 4
ERR_NO_SESSIONS_AVAILABLE = 5
ERR_EOF = 6
ERR_UNKNOWN_COMMAND = 7
ERR_FILE_EXISTS = 8
ERR_FILE_PROTECTED = 9
ERR_FILE_NOT_FOUND = 10

DATA_MAX = 239
HEADER = struct.Struct("<HBBBBBBI")
PARAM_PCK_MAGIC = 0x671B
MAX_BURST_CHUNKS = 256
MAX_SESSIONS = 4
_WRITE_OPS = frozenset((OP_CREATE_FILE, OP_WRITE_FILE, OP_OPEN_FILE_WO, OP_TRUNCATE_FILE, OP_REMOVE_FILE, OP_RENAME,
                        OP_CREATE_DIRECTORY, OP_REMOVE_DIRECTORY))


def pack_params(params: Any) -> bytes:
    """``@PARAM/param.pck`` of a :class:`~simplant.autopilot.params.ParamStore` (format in the module doc)."""
    names = params.names()
    out = bytearray(struct.pack("<HHH", PARAM_PCK_MAGIC, len(names), len(names)))
    last = b""
    for name in names:
        pv = params.get(name)
        raw = name.encode("ascii")[:16]
        common = 0
        for a, b in zip(raw[:15], last):
            if a != b:
                break
            common += 1
        common = min(common, len(raw) - 1)  # at least one byte of the name is sent
        rest = raw[common:]
        if getattr(pv, "type", "float") == "int32":
            ptype, val = 3, struct.pack("<i", int(pv.value))
        else:
            ptype, val = 4, struct.pack("<f", float(pv.value))
        out += bytes((ptype, ((len(rest) - 1) << 4) | common)) + rest + val
        last = raw
    return bytes(out)


class FtpServer:
    """MAVLink FTP of one :class:`~simplant.server.mavserver.MavServer` (see the module doc)."""

    def __init__(self, server: Any) -> None:
        self.srv = server
        self._sp = spec("FILE_TRANSFER_PROTOCOL")
        self._sessions: dict[int, bytes] = {}  # session id -> the open file's contents
        self.counters = {"requests": 0, "naks": 0}

    def handlers(self) -> dict:
        return {"FILE_TRANSFER_PROTOCOL": self._on_ftp}

    # ---------------------------------------------------------------- virtual file system
    def _file(self, path: str) -> bytes | None:
        p = path.split("?", 1)[0].strip("/")
        if p == "@PARAM/param.pck":
            return pack_params(self.srv.core.params)
        return None

    def _dir(self, path: str) -> list[str] | None:
        p = path.strip("/")
        if p == "":
            return ["D@PARAM", "Detc"]
        if p == "@PARAM":
            return [f"Fparam.pck\t{len(pack_params(self.srv.core.params))}"]
        if p == "etc":
            return []
        return None

    # ---------------------------------------------------------------- protocol
    def _reply(self, rx: Rx, seq: int, session: int, opcode: int, req_opcode: int, offset: int, data: bytes,
               burst_complete: int = 0) -> None:
        payload = HEADER.pack((seq + 1) & 0xFFFF, session, opcode, len(data), req_opcode, burst_complete, 0,
                              offset) + data
        payload += b"\0" * (251 - len(payload))
        self.srv._send(self.srv.enc.encode(self._sp, (0, rx.sysid, rx.compid, *payload)))

    def _nak(self, rx: Rx, seq: int, session: int, req_opcode: int, offset: int, err: int,
             burst_complete: int = 0) -> None:
        self.counters["naks"] += 1
        self._reply(rx, seq, session, OP_NAK, req_opcode, offset, bytes((err,)), burst_complete)

    def _on_ftp(self, rx: Rx, addr: tuple) -> bool:
        f = rx.f
        if f.target_system not in (self.srv.sysid, 0) or f.target_network != 0:
            self.srv.counters["foreign_target"] += 1
            return False
        self.counters["requests"] += 1
        raw = bytes(f.payload)
        seq, session, opcode, size, _req, _bc, _pad, offset = HEADER.unpack_from(raw, 0)
        if size > DATA_MAX:
            self._nak(rx, seq, session, opcode, offset, ERR_INVALID_DATA_SIZE)
            return False
        data = raw[12 : 12 + size]
        text = data.split(b"\0", 1)[0].decode("ascii", "replace")
        if opcode == OP_NONE:
            self._reply(rx, seq, session, OP_ACK, opcode, offset, b"")
        elif opcode == OP_TERMINATE_SESSION:
            if self._sessions.pop(session, None) is None:
                self._nak(rx, seq, session, opcode, offset, ERR_INVALID_SESSION)
            else:
                self._reply(rx, seq, session, OP_ACK, opcode, offset, b"")
        elif opcode == OP_RESET_SESSIONS:
            self._sessions.clear()
            self._reply(rx, seq, session, OP_ACK, opcode, offset, b"")
        elif opcode == OP_LIST_DIRECTORY:
            self._list(rx, seq, session, offset, text)
        elif opcode == OP_OPEN_FILE_RO:
            if session in self._sessions:
                self._nak(rx, seq, session, opcode, offset, ERR_FAIL)
                return False
            if len(self._sessions) >= MAX_SESSIONS:
                self._nak(rx, seq, session, opcode, offset, ERR_NO_SESSIONS_AVAILABLE)
                return False
            content = self._file(text)
            if content is None:
                self._nak(rx, seq, session, opcode, offset, ERR_FILE_NOT_FOUND)
                return False
            self._sessions[session] = content
            self._reply(rx, seq, session, OP_ACK, opcode, offset, struct.pack("<I", len(content)))
        elif opcode == OP_READ_FILE:
            content = self._sessions.get(session)
            if content is None:
                self._nak(rx, seq, session, opcode, offset, ERR_INVALID_SESSION)
            elif offset >= len(content):
                self._nak(rx, seq, session, opcode, offset, ERR_EOF)
            else:
                self._reply(rx, seq, session, OP_ACK, opcode, offset, content[offset : offset + DATA_MAX])
        elif opcode == OP_BURST_READ_FILE:
            self._burst(rx, seq, session, offset, size)
        elif opcode in _WRITE_OPS:
            self._nak(rx, seq, session, opcode, offset, ERR_FILE_PROTECTED)
        else:
            self._nak(rx, seq, session, opcode, offset, ERR_UNKNOWN_COMMAND)
        return False

    def _list(self, rx: Rx, seq: int, session: int, offset: int, path: str) -> None:
        entries = self._dir(path)
        if entries is None:
            self._nak(rx, seq, session, OP_LIST_DIRECTORY, offset, ERR_FILE_NOT_FOUND)
            return
        if offset > 0 and offset >= len(entries):
            self._nak(rx, seq, session, OP_LIST_DIRECTORY, offset, ERR_EOF)
            return
        out = bytearray()
        for e in entries[offset:]:
            b = e.encode("ascii") + b"\0"
            if len(out) + len(b) > DATA_MAX:
                break
            out += b
        self._reply(rx, seq, session, OP_ACK, OP_LIST_DIRECTORY, offset, bytes(out))

    def _burst(self, rx: Rx, seq: int, session: int, offset: int, size: int) -> None:
        content = self._sessions.get(session)
        if content is None:
            self._nak(rx, seq, session, OP_BURST_READ_FILE, offset, ERR_INVALID_SESSION)
            return
        if offset >= len(content):
            self._nak(rx, seq, session, OP_BURST_READ_FILE, offset, ERR_EOF, burst_complete=1)
            return
        chunk = size if 0 < size <= DATA_MAX else DATA_MAX
        n = 0
        s = seq
        while offset < len(content) and n < MAX_BURST_CHUNKS:
            part = content[offset : offset + chunk]
            last = offset + len(part) >= len(content) or n + 1 == MAX_BURST_CHUNKS
            self._reply(rx, s, session, OP_ACK, OP_BURST_READ_FILE, offset, part, 1 if last else 0)
            s += 1
            offset += len(part)
            n += 1
        if offset >= len(content) and len(content) % chunk == 0:
            self._nak(rx, s, session, OP_BURST_READ_FILE, offset, ERR_EOF, burst_complete=1)


__all__ = ["FtpServer", "pack_params"]
