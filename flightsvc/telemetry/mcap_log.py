"""MCAP flight-log writer (docs/architecture.md, "MCAP log").

* JSON-encoded messages (orjson, numpy arrays serialized as lists) with JSON Schemas, a channel per topic,
  registered on first use.
* ``log_time = t_us * 1000`` ns (vehicle time), ``publish_time = time.monotonic_ns()`` (service clock).
* Run metadata as the MCAP Metadata record ``run`` (string values; nested values JSON-encoded).
* Chunked (zstd); the open chunk is closed, written to the IO and ``os.fsync``'d (when the IO is a real
  file) at least once per ``flush_interval_s`` of wall time (monotonic), checked on every write and, when
  ``background_flush`` is on, by a small watchdog thread for idle periods -- so a run killed mid-flight
  leaves a file that :func:`flightsvc.analysis.mcap.read_log` opens with everything up to the last
  flushed chunk.  ``close()`` writes the summary and footer.

Usage::

    with McapLogWriter.open("run.mcap", {"profile": "crazyflie21", "gains": {...}}) as log:
        log.write("/reference", t_us, {"pos_ned_m": p, "vel_ned_m_s": v, "acc_ned_m_s2": a, "yaw_rad": 0.0})
        log.write_pose(t_us, pos_ned_m, q_frd2ned)
        log.event(t_us, "trajectory_start", "spiral")
"""

from __future__ import annotations

import contextlib
import os
import struct
import sys
import threading
import time
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson

from firmware_profiles.frames import pose_ned_frd_to_enu_flu as _pose_enu_flu

from .schemas import EVENT_KINDS, schema_for_topic

__all__ = ["BODY_FRAME", "WORLD_FRAME", "McapLogError", "McapLogWriter", "encode_metadata", "write_synthetic_log"]

WORLD_FRAME = "world_enu"
"""Foxglove frame id of the world (ENU, origin at home)."""
BODY_FRAME = "body_flu"
"""Foxglove frame id of the vehicle body (FLU)."""
_WORLD = WORLD_FRAME.encode()
_BODY = BODY_FRAME.encode()

_OPTS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS
_dumps = orjson.dumps
_monotonic_ns = time.monotonic_ns


class McapLogError(RuntimeError):
    """Misuse of the log writer (write after close, bad event kind, ...)."""


def _default(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return dict(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    if isinstance(obj, bytes | bytearray):
        return obj.decode("utf-8", "replace")
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"cannot JSON-encode {type(obj).__name__}")


def encode_metadata(metadata: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata values must be strings: keep strings, JSON-encode everything else."""
    out: dict[str, str] = {}
    for k, v in metadata.items():
        out[str(k)] = v if isinstance(v, str) else orjson.dumps(v, default=_default, option=_OPTS).decode()
    return out


# -- a minimal, fast MCAP writer (spec: https://mcap.dev/spec) ------------------------------------------
MCAP_MAGIC = b"\x89MCAP0\r\n"
_REC = struct.Struct("<BQ")
_MSG_HDR = struct.Struct("<BQHIQQ")  # record header + channel_id, sequence, log_time, publish_time
_pack_msg_hdr = _MSG_HDR.pack
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_STATISTICS, _OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
_OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = 0x0D, 0x0E, 0x0F


def _s(text: str) -> bytes:
    b = text.encode()
    return _U32.pack(len(b)) + b


def _rec(op: int, body: bytes) -> bytes:
    return _REC.pack(op, len(body)) + body


class _McapStream:
    """Chunked MCAP writer: schemas and channels go to the data section directly (so a truncated file
    still names every channel), messages into chunks with message indexes; summary with schemas,
    channels, statistics, chunk and metadata indexes and summary offsets.  Not thread-safe."""

    def __init__(self, io: IO[bytes], chunk_size: int, compression: str) -> None:
        self._io = io
        self._pos = 0
        self._chunk_size = chunk_size
        self._compression = compression
        if compression == "zstd":
            import zstandard

            # level 1: faster than the default 3 on flight-log JSON and about as small (bench/mcap_write.py)
            self._compress = zstandard.ZstdCompressor(level=1).compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        else:
            self._compress = bytes
        self._chunk = bytearray()
        self.inline_overflow = True
        """Finalize a chunk grown beyond ``chunk_size`` as soon as a write makes it so (off: the owner does it)."""
        self._index: dict[int, list[int]] = {}  # channel -> flat [log_time, offset, ...] of the open chunk
        self._t0 = 0
        self._t1 = 0
        self.pending = 0
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time: int | None = None
        self._end_time = 0
        self._chunk_count = 0
        self._metadata_count = 0
        self._out(MCAP_MAGIC + _rec(_OP_HEADER, _s("") + _s("flightsvc")))

    def _out(self, b: bytes) -> None:
        self._io.write(b)
        self._pos += len(b)

    def add_schema(self, sid: int, name: str, encoding: str, data: bytes) -> None:
        r = _rec(_OP_SCHEMA, _U16.pack(sid) + _s(name) + _s(encoding) + _U32.pack(len(data)) + data)
        self._schemas.append(r)
        self._out(r)

    def add_channel(self, cid: int, sid: int, topic: str, encoding: str) -> None:
        r = _rec(_OP_CHANNEL, _U16.pack(cid) + _U16.pack(sid) + _s(topic) + _s(encoding) + _U32.pack(0))
        self._channels.append(r)
        self._counts[cid] = 0
        self._out(r)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        m = b"".join(_s(k) + _s(v) for k, v in data.items())
        start = self._pos
        r = _rec(_OP_METADATA, _s(name) + _U32.pack(len(m)) + m)
        self._out(r)
        self._metadata_indexes.append(_rec(_OP_METADATA_INDEX, _U64.pack(start) + _U64.pack(len(r)) + _s(name)))
        self._metadata_count += 1

    def finalize_chunk(self) -> bool:
        """Write the open chunk and its message indexes; False when there was nothing to write."""
        taken = self.take_chunk()
        if taken is None:
            return False
        self.write_chunk(taken, self._compress(taken[0]))
        return True

    def take_chunk(self) -> tuple[bytes, dict[int, list[int]], int, int, int] | None:
        """Detach the open chunk (records, index, t0, t1, count) and start a new one; None when empty.
        The caller compresses the records (no lock needed) and hands them to :meth:`write_chunk`; chunks
        must be written in the order they were taken."""
        if self.pending == 0:
            return None
        taken = (bytes(self._chunk), self._index, self._t0, self._t1, self.pending)
        self._chunk = bytearray()
        self._index = {}
        self.pending = 0
        return taken

    def write_chunk(self, taken: tuple[bytes, dict[int, list[int]], int, int, int], comp: bytes) -> None:
        """Write a chunk detached by :meth:`take_chunk` (``comp``: its records compressed)."""
        records, index, t0, t1, count = taken
        start = self._pos
        body = struct.pack("<QQQI", t0, t1, len(records), zlib.crc32(records)) + _s(self._compression)
        self._out(_REC.pack(_OP_CHUNK, len(body) + 8 + len(comp)) + body + _U64.pack(len(comp)))
        self._out(comp)
        chunk_len = self._pos - start
        index_start = self._pos
        offsets = []
        for cid, flat in index.items():
            offsets.append(_U16.pack(cid) + _U64.pack(self._pos))
            entries = struct.pack(f"<{len(flat)}Q", *flat)
            self._out(_rec(_OP_MESSAGE_INDEX, _U16.pack(cid) + _U32.pack(len(entries)) + entries))
            self._counts[cid] += len(flat) // 2
        offs = b"".join(offsets)
        self._chunk_indexes.append(
            _rec(
                _OP_CHUNK_INDEX,
                struct.pack("<QQQQ", t0, t1, start, chunk_len)
                + _U32.pack(len(offs))
                + offs
                + _U64.pack(self._pos - index_start)
                + _s(self._compression)
                + _U64.pack(len(comp))
                + _U64.pack(len(records)),
            )
        )
        self._message_count += count
        self._start_time = t0 if self._start_time is None else min(self._start_time, t0)
        self._end_time = max(self._end_time, t1)
        self._chunk_count += 1

    def finish(self) -> None:
        self.finalize_chunk()
        self._out(_rec(_OP_DATA_END, _U32.pack(0)))
        summary_start = self._pos
        groups: list[tuple[int, bytes]] = []
        groups.append((_OP_SCHEMA, b"".join(self._schemas)))
        groups.append((_OP_CHANNEL, b"".join(self._channels)))
        counts = b"".join(_U16.pack(c) + _U64.pack(n) for c, n in self._counts.items())
        stats = struct.pack(
            "<QHIIIIQQ",
            self._message_count,
            len(self._schemas),
            len(self._channels),
            0,
            self._metadata_count,
            self._chunk_count,
            self._start_time or 0,
            self._end_time,
        )
        groups.append((_OP_STATISTICS, _rec(_OP_STATISTICS, stats + _U32.pack(len(counts)) + counts)))
        groups.append((_OP_CHUNK_INDEX, b"".join(self._chunk_indexes)))
        groups.append((_OP_METADATA_INDEX, b"".join(self._metadata_indexes)))
        summary = bytearray()
        offsets = bytearray()
        for op, data in groups:
            if not data:
                continue
            offsets += _rec(_OP_SUMMARY_OFFSET, struct.pack("<BQQ", op, summary_start + len(summary), len(data)))
            summary += data
        offset_start = summary_start + len(summary)
        summary += offsets
        footer_head = struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(bytes(summary)))
        self._out(bytes(summary) + footer_head + _U32.pack(crc) + MCAP_MAGIC)


class McapLogWriter:
    """Writes a flight log to any binary IO (a file, ``io.BytesIO``, ...).

    :param io: binary stream opened for writing; not closed by :meth:`close` unless opened via
        :meth:`open`.
    :param metadata: run metadata, written at once as the MCAP Metadata record ``run``.
    :param flush_interval_s: maximum wall time an unflushed message may wait (default 0.5 s, so a kill
        loses well under the 1 s of the contract).
    :param chunk_size_bytes: a chunk is also closed when it grows beyond this size.
    :param background_flush: start a daemon watchdog thread that flushes a chunk left open while no
        message arrives; with it off, flushing happens only inside :meth:`write` / :meth:`flush`.
    :param fsync: ``os.fsync`` after each chunk when the IO has a file descriptor.
    """

    def __init__(
        self,
        io: IO[bytes],
        metadata: Mapping[str, Any] | None = None,
        *,
        flush_interval_s: float = 0.5,
        chunk_size_bytes: int = 1 << 20,
        compression: str = "zstd",
        background_flush: bool = True,
        fsync: bool = True,
    ) -> None:
        if flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self._io = io
        self._owns_io = False
        self._fd: int | None = None
        if fsync:
            try:
                self._fd = io.fileno()
            except (AttributeError, OSError, ValueError):
                self._fd = None
        self._writer = _McapStream(io, chunk_size_bytes, "" if compression == "none" else compression)
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._lock = threading.Lock()
        self._flush_lock = threading.Lock()  # one flush at a time: chunks are written in the order taken
        self._flush_requested = False
        self._chunk_size = chunk_size_bytes
        self._interval_ns = int(flush_interval_s * 1e9)
        self._pending = 0  # messages in the open chunk
        self._first_pending_ns = 0  # monotonic time of the oldest unflushed message
        self._closed = False
        self._sinks: list[Any] = []
        self._schemas: dict[str, tuple[str, bytes]] = {}
        self.message_count = 0
        self.flush_count = 0
        if metadata is not None:
            self._writer.add_metadata("run", encode_metadata(metadata))
            self._sync_io()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        if background_flush:
            self._writer.inline_overflow = False  # the watchdog closes full chunks too
            self._thread = threading.Thread(target=self._watchdog, name="mcap-flush", daemon=True)
            self._thread.start()

    @classmethod
    def open(cls, path: str | os.PathLike[str], metadata: Mapping[str, Any] | None = None, **kw: Any) -> McapLogWriter:
        """Create (truncate) ``path`` and write a log there; :meth:`close` closes the file."""
        p = Path(path)
        if p.parent and not p.parent.exists():
            raise FileNotFoundError(f"directory of log file does not exist: {p.parent}")
        f = open(p, "wb")  # noqa: SIM115 -- owned by the writer, closed in close()
        try:
            w = cls(f, metadata, **kw)
        except BaseException:
            f.close()
            raise
        w._owns_io = True
        return w

    # -- context manager -------------------------------------------------------------------------
    def __enter__(self) -> McapLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- writing ---------------------------------------------------------------------------------
    def _channel(self, topic: str, payload: Mapping[str, Any]) -> int:
        name, schema = schema_for_topic(topic, payload)
        cid = len(self._channels) + 1
        self._schemas[topic] = (name, orjson.dumps(schema))
        self._writer.add_schema(cid, name, "jsonschema", self._schemas[topic][1])
        self._writer.add_channel(cid, cid, topic, "json")
        self._channels[topic] = cid
        self._seq[cid] = 0
        return cid

    def write(self, topic: str, t_us: int, payload: Mapping[str, Any]) -> None:
        """Write one message; ``t_us`` (vehicle time) is added to the JSON body unless present."""
        self.write_many(((topic, t_us, payload),))

    def write_many(self, records: Sequence[tuple[str, int, Mapping[str, Any] | bytes]]) -> None:
        """Write ``(topic, t_us, payload)`` messages in order (the one writing path: :meth:`write` and
        :meth:`write_raw` come here).  A mapping payload is JSON-encoded with ``t_us`` added unless
        present; a ``bytes`` payload is already JSON.  One lock acquisition and one flush check per call
        (the service logs a control tick's records and a lockstep frame's telemetry this way)."""
        if not records:
            return
        dumps, default, opts = _dumps, _default, _OPTS
        now = _monotonic_ns()
        mirror: list[tuple[str, bytes, int]] | None = [] if self._sinks else None
        with self._lock:
            if self._closed:
                raise McapLogError("write on a closed McapLogWriter")
            chans, seqs = self._channels, self._seq
            w = self._writer
            # message records and their index entries straight into the open chunk (one loop: every record)
            ch, index, pack = w._chunk, w._index, _pack_msg_hdr
            t0, t1 = (int(records[0][1]) * 1000,) * 2 if w.pending == 0 else (w._t0, w._t1)
            for topic, t_us, payload in records:
                if type(payload) is bytes:
                    data = payload
                else:
                    data = dumps(payload, default=default, option=opts)
                    if "t_us" not in payload:
                        head = b'{"t_us":%d' % int(t_us)
                        data = head + b"}" if len(data) == 2 else head + b"," + data[1:]
                cid = chans.get(topic)
                if cid is None:
                    cid = self._channel(topic, orjson.loads(data) if isinstance(payload, bytes) else payload)
                seq = seqs[cid] = seqs[cid] + 1
                log_time = int(t_us) * 1000
                if mirror is not None:
                    mirror.append((topic, data, log_time))
                off = len(ch)
                ch += pack(_OP_MESSAGE, 22 + len(data), cid, seq, log_time, now)
                ch += data
                idx = index.get(cid)
                if idx is None:
                    idx = index[cid] = []
                idx += (log_time, off)
                if log_time < t0:
                    t0 = log_time
                elif log_time > t1:
                    t1 = log_time
            w._t0, w._t1 = t0, t1
            w.pending += len(records)
            if len(ch) >= w._chunk_size and w.inline_overflow:
                w.finalize_chunk()
            self.message_count += len(records)
            if self._pending == 0:
                self._first_pending_ns = now
            self._pending += len(records)
            flush = not (now - self._first_pending_ns < self._interval_ns
                         and len(self._writer._chunk) < self._chunk_size)
            if flush and self._thread is not None:  # the watchdog closes the chunk, compressing off this thread
                if not self._flush_requested:
                    self._flush_requested = True
                    self._wake.set()
                flush = False
        if mirror:
            self._to_sinks(mirror)
        if flush:
            self.flush()

    def add_sink(self, sink: Any) -> None:
        """Also hand every message written from now on to ``sink(topic, schema_name, schema_json, data,
        log_time_ns)`` (the same JSON bytes and schema as the file: the live view,
        :mod:`flightsvc.telemetry.live`).  A sink that raises is removed (reported once on stderr)."""
        self._sinks.append(sink)

    def _to_sinks(self, mirror: list[tuple[str, bytes, int]]) -> None:
        for sink in list(self._sinks):
            try:
                for topic, data, log_time in mirror:
                    name, schema = self._schemas[topic]
                    sink(topic, name, schema, data, log_time)
            except Exception as e:  # a viewer must never stop the flight or the log
                self._sinks.remove(sink)
                print(f"flightsvc: live view sink failed and was removed: {type(e).__name__}: {e}", file=sys.stderr)

    def write_raw(self, topic: str, t_us: int, data: bytes, sample: Mapping[str, Any] | None = None) -> None:
        """Write an already JSON-encoded message (``sample`` builds the schema of a new topic; without it
        the schema comes from ``data`` itself)."""
        if sample is not None and topic not in self._channels:
            with self._lock:
                if self._closed:
                    raise McapLogError("write on a closed McapLogWriter")
                if topic not in self._channels:
                    self._channel(topic, sample)
        self.write_many(((topic, t_us, bytes(data)),))

    def write_pose(self, t_us: int, pos_ned_m: Any, q_frd2ned: Any) -> None:
        """Vehicle pose as ``foxglove.PoseInFrame`` on ``/pose`` and ``foxglove.FrameTransform`` on
        ``/tf`` (world ENU ``world_enu`` -> body FLU ``body_flu``), converted with frames.py."""
        self.write_many(self.pose_records(t_us, pos_ned_m, q_frd2ned))

    @staticmethod
    def pose_records(t_us: int, pos_ned_m: Any, q_frd2ned: Any) -> tuple[tuple[str, int, bytes], tuple[str, int, bytes]]:
        """The ``/pose`` and ``/tf`` records of :meth:`write_pose`, encoded, for :meth:`write_many`."""
        n, e, d = (pos_ned_m.tolist() if type(pos_ned_m) is np.ndarray else pos_ned_m)
        qw, qx, qy, qz = (q_frd2ned.tolist() if type(q_frd2ned) is np.ndarray else q_frd2ned)
        x, y, z, w, i, j, k = _pose_enu_flu(float(n), float(e), float(d), float(qw), float(qx), float(qy),
                                            float(qz))
        p = (x, y, z)
        q = (w, i, j, k)
        sec, usec = divmod(int(t_us), 1_000_000)
        # Foxglove messages exactly as the well-known schemas (no extra t_us: log_time carries it); the
        # shared parts are encoded once: the bytes equal orjson.dumps of the nested dicts
        stamp = b'{"sec":%d,"nsec":%d}' % (sec, usec * 1000)
        pos = _dumps({"x": p[0], "y": p[1], "z": p[2]})
        rot = _dumps({"x": q[1], "y": q[2], "z": q[3], "w": q[0]})
        return (("/pose", t_us, b'{"timestamp":' + stamp + b',"frame_id":"' + _WORLD + b'","pose":{"position":'
                 + pos + b',"orientation":' + rot + b"}}"),
                ("/tf", t_us, b'{"timestamp":' + stamp + b',"parent_frame_id":"' + _WORLD
                 + b'","child_frame_id":"' + _BODY + b'","translation":' + pos + b',"rotation":' + rot + b"}"))

    def event(self, t_us: int, kind: str, text: str = "") -> None:
        """An ``/events`` message; ``kind`` must be one of :data:`~flightsvc.telemetry.schemas.EVENT_KINDS`."""
        if kind not in EVENT_KINDS:
            raise McapLogError(f"unknown event kind {kind!r}; expected one of {', '.join(EVENT_KINDS)}")
        self.write("/events", t_us, {"t_us": int(t_us), "kind": kind, "text": str(text)})

    def add_metadata(self, name: str, metadata: Mapping[str, Any]) -> None:
        """An extra MCAP Metadata record (e.g. results at the end of a run)."""
        with self._lock:
            if self._closed:
                raise McapLogError("add_metadata on a closed McapLogWriter")
            self._writer.add_metadata(name, encode_metadata(metadata))
        self.flush()

    # -- flushing --------------------------------------------------------------------------------
    def _flush_io(self) -> None:
        with contextlib.suppress(AttributeError, ValueError):
            self._io.flush()

    def _fsync(self) -> None:
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            except OSError:
                self._fd = None  # not a real file (pipe, socket): stop trying

    def _sync_io(self) -> None:
        self._flush_io()
        self._fsync()

    def flush(self) -> None:
        """Close the open chunk and write it to the IO (a killed process loses nothing written so far);
        then fsync it -- in the watchdog thread when there is one, so the caller never waits on the disk.
        The chunk is compressed outside the writer lock, so writers are held up only while it is detached
        and while its bytes are written."""
        with self._flush_lock:
            with self._lock:
                if self._closed:
                    return
                taken = self._writer.take_chunk()
                self._pending = 0
                self._flush_requested = False
            comp = self._writer._compress(taken[0]) if taken is not None else b""
            with self._lock:
                if taken is not None:
                    self._writer.write_chunk(taken, comp)
                self.flush_count += 1
                self._flush_io()
        if self._fd is None:
            return
        if self._thread is not None and threading.current_thread() is not self._thread:
            self._wake.set()
        else:
            self._fsync()

    def _watchdog(self) -> None:
        period = self._interval_ns / 4e9
        while not self._stop.is_set():
            woke = self._wake.wait(period)
            if woke:
                self._wake.clear()
            with self._lock:
                due = self._flush_requested or (
                    self._pending > 0 and time.monotonic_ns() - self._first_pending_ns >= self._interval_ns)
            if due:
                self.flush()  # fsyncs here (this thread)
            elif woke:
                self._fsync()  # a flush by the writer thread asked for the disk sync

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; close the file if :meth:`open` made it."""
        if self._closed:
            return
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        with self._flush_lock, self._lock:
            self._writer.finish()
            self._closed = True
        self._sync_io()
        if self._owns_io:
            self._io.close()


def write_synthetic_log(
    io: IO[bytes],
    *,
    duration_s: float = 10.0,
    rate_hz: float = 100.0,
    radius_m: float = 1.0,
    period_s: float = 10.0,
    altitude_m: float = 1.0,
    offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    osc_amp_m: float = 0.0,
    osc_hz: float = 2.0,
    noise_m: float = 0.0,
    hover_s: float = 1.0,
    controller: str = "synthetic",
    step_us: float = 20.0,
    completed: bool = True,
    seed: int = 0,
    **writer_kw: Any,
) -> dict[str, Any]:
    """Write a synthetic flight (for tests and demos): hover ``hover_s``, a circle of ``radius_m`` at
    ``altitude_m`` for ``duration_s`` (the reference), hover again; the flown path (/truth and
    /mavlink/LOCAL_POSITION_NED) is the reference + ``offset_ned_m`` + a radial oscillation of
    ``osc_amp_m`` at ``osc_hz`` (during the trajectory) + white noise ``noise_m``.
    Returns what was written (segment times, counts)."""
    rng = np.random.default_rng(seed)
    dt_us = round(1e6 / rate_hz)
    t_start = int(hover_s * 1e6)
    t_end = t_start + int(duration_s * 1e6)
    t_stop = t_end + int(hover_s * 1e6)
    off = np.asarray(offset_ned_m, dtype=np.float64)
    w = 2.0 * np.pi / period_s
    meta = {"profile": "synthetic", "controller": controller, "trajectory": f"circle:radius_m={radius_m}", "seed": seed}
    n = 0
    with McapLogWriter(io, meta, **writer_kw) as log:
        log.event(0, "takeoff_start", "synthetic")
        for t in range(0, t_stop + 1, dt_us):
            s = min(max(t - t_start, 0), t_end - t_start) * 1e-6
            moving = t_start <= t <= t_end
            c, sn = np.cos(w * s), np.sin(w * s)
            ref = np.array([radius_m * c, radius_m * sn, -altitude_m])
            vel = np.array([-radius_m * w * sn, radius_m * w * c, 0.0]) if moving else np.zeros(3)
            acc = np.array([-radius_m * w * w * c, -radius_m * w * w * sn, 0.0]) if moving else np.zeros(3)
            if t == t_start:
                log.event(t, "trajectory_start", "circle")
            osc = osc_amp_m * np.sin(2 * np.pi * osc_hz * s) if moving else 0.0
            flown = ref + off + osc * np.array([c, sn, 0.0]) + rng.normal(0.0, noise_m, 3) * (noise_m > 0)
            q = np.array([np.cos(0.5 * w * s), 0.0, 0.0, np.sin(0.5 * w * s)])
            log.write("/reference", t, {"pos_ned_m": ref, "vel_ned_m_s": vel, "acc_ned_m_s2": acc, "yaw_rad": 0.0})
            log.write("/truth", t, {"pos_ned_m": flown, "vel_ned_m_s": vel, "q_frd2ned": q, "rates_frd_rad_s": np.zeros(3)})
            log.write(
                "/mavlink/LOCAL_POSITION_NED",
                t,
                {"time_boot_ms": t // 1000, "x": flown[0], "y": flown[1], "z": flown[2], "vx": vel[0], "vy": vel[1], "vz": vel[2]},
            )
            log.write("/estimate", t, {"pos_ned_m": flown, "vel_ned_m_s": vel, "q_frd2ned": q, "rates_frd_rad_s": np.zeros(3)})
            st = step_us + abs(rng.normal(0.0, 0.1 * step_us))
            log.write("/controller", t, {"step_us": st})
            log.write("/loop", t, {"period_us": dt_us, "jitter_us": float(rng.normal(0.0, 5.0)), "step_us": st, "fallback": False})
            thrust = 0.5 + 0.05 * np.sin(2 * np.pi * osc_hz * s)
            log.write("/setpoint", t, {"kind": "attitude", "q_frd2ned": q, "thrust_norm": thrust, "rates_frd_rad_s": np.zeros(3)})
            log.write("/mavlink/ACTUATOR_OUTPUT_STATUS", t, {"time_usec": t, "active": 4, "actuator": [thrust] * 4 + [0.0] * 12})
            log.write_pose(t, flown, q)
            n += 1
            if t == t_end:
                log.event(t, "trajectory_end", "circle")
        log.event(t_stop, "land_start", "")
        log.event(t_stop, "landed", "")
        if completed:
            log.event(t_stop, "completed", "synthetic")
    return {"t_start_us": t_start, "t_end_us": t_end, "t_stop_us": t_stop, "steps": n}
