"""MCAP flight-log writer (docs/architecture.md, "MCAP log").

* JSON-encoded messages (orjson, numpy arrays serialized as lists) with JSON Schemas, a channel per topic,
  registered on first use.
* ``log_time = t_us * 1000`` ns (vehicle time), ``publish_time = time.monotonic_ns()`` (service clock).
* Run metadata as the MCAP Metadata record ``run`` (string values; nested values JSON-encoded).
* Chunked (zstd); the open chunk is closed, written to the IO and ``os.fsync``'d (when the IO is a real
  file) at least once per ``flush_interval_s`` of wall time (monotonic), checked on every write and, when
  ``background_flush`` is on, by a small watchdog thread for idle periods -- so a run killed mid-flight
  leaves a file that :func:`flightsvc.telemetry.reader.read_log` opens with everything up to the last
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
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from firmware_profiles.frames import ned_to_enu, q_frd2ned_to_q_flu2enu

from .schemas import EVENT_KINDS, schema_for_topic

__all__ = ["BODY_FRAME", "WORLD_FRAME", "McapLogError", "McapLogWriter", "encode_metadata", "write_synthetic_log"]

WORLD_FRAME = "world_enu"
"""Foxglove frame id of the world (ENU, origin at home)."""
BODY_FRAME = "body_flu"
"""Foxglove frame id of the vehicle body (FLU)."""

_OPTS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


class McapLogError(RuntimeError):
    """Misuse of the log writer (write after close, bad event kind, ...)."""


def _default(obj: Any) -> Any:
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
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression must be one of {sorted(comp)}, got {compression!r}")
        self._io = io
        self._owns_io = False
        self._fd: int | None = None
        if fsync:
            try:
                self._fd = io.fileno()
            except (AttributeError, OSError, ValueError):
                self._fd = None
        self._writer = Writer(io, chunk_size=chunk_size_bytes, compression=comp[compression])
        self._writer.start(profile="", library="flightsvc")
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._lock = threading.Lock()
        self._interval_ns = int(flush_interval_s * 1e9)
        self._pending = 0  # messages in the open chunk
        self._first_pending_ns = 0  # monotonic time of the oldest unflushed message
        self._closed = False
        self.message_count = 0
        self.flush_count = 0
        if metadata is not None:
            self._writer.add_metadata("run", encode_metadata(metadata))
            self._sync_io()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if background_flush:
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
        sid = self._writer.register_schema(name, "jsonschema", orjson.dumps(schema))
        cid = self._writer.register_channel(topic, "json", sid)
        self._channels[topic] = cid
        self._seq[cid] = 0
        return cid

    def write(self, topic: str, t_us: int, payload: Mapping[str, Any]) -> None:
        """Write one message; ``t_us`` (vehicle time) is added to the JSON body unless present."""
        if "t_us" not in payload:
            payload = {"t_us": int(t_us), **payload}
        data = orjson.dumps(payload, default=_default, option=_OPTS)
        self.write_raw(topic, t_us, data, payload)

    def write_raw(self, topic: str, t_us: int, data: bytes, sample: Mapping[str, Any] | None = None) -> None:
        """Write an already JSON-encoded message (``sample`` builds the schema of a new topic)."""
        now = time.monotonic_ns()
        with self._lock:
            if self._closed:
                raise McapLogError("write on a closed McapLogWriter")
            cid = self._channels.get(topic)
            if cid is None:
                cid = self._channel(topic, sample if sample is not None else orjson.loads(data))
            seq = self._seq[cid] = self._seq[cid] + 1
            self._writer.add_message(cid, int(t_us) * 1000, data, now, seq)
            self.message_count += 1
            if self._pending == 0:
                self._first_pending_ns = now
            self._pending += 1
            due = now - self._first_pending_ns >= self._interval_ns
        if due:
            self.flush()

    def write_pose(self, t_us: int, pos_ned_m: Any, q_frd2ned: Any) -> None:
        """Vehicle pose as ``foxglove.PoseInFrame`` on ``/pose`` and ``foxglove.FrameTransform`` on
        ``/tf`` (world ENU ``world_enu`` -> body FLU ``body_flu``), converted with frames.py."""
        p = ned_to_enu(np.asarray(pos_ned_m, dtype=np.float64))
        q = q_frd2ned_to_q_flu2enu(np.asarray(q_frd2ned, dtype=np.float64))
        sec, usec = divmod(int(t_us), 1_000_000)
        stamp = {"sec": sec, "nsec": usec * 1000}
        pos = {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
        rot = {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])}
        pose = {"timestamp": stamp, "frame_id": WORLD_FRAME, "pose": {"position": pos, "orientation": rot}}
        tf = {
            "timestamp": stamp,
            "parent_frame_id": WORLD_FRAME,
            "child_frame_id": BODY_FRAME,
            "translation": pos,
            "rotation": rot,
        }
        # Foxglove messages exactly as the well-known schemas (no extra t_us: log_time carries it)
        self.write_raw("/pose", t_us, orjson.dumps(pose), pose)
        self.write_raw("/tf", t_us, orjson.dumps(tf), tf)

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
    def _sync_io(self) -> None:
        with contextlib.suppress(AttributeError, ValueError):
            self._io.flush()
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            except OSError:
                self._fd = None  # not a real file (pipe, socket): stop trying

    def flush(self) -> None:
        """Close the open chunk, write it to the IO and fsync it."""
        with self._lock:
            if self._closed:
                return
            self._writer.flush()
            self._pending = 0
            self.flush_count += 1
        # fsync outside the lock: it may take milliseconds and needs no writer state
        self._sync_io()

    def _watchdog(self) -> None:
        period = self._interval_ns / 4e9
        while not self._stop.wait(period):
            with self._lock:
                due = self._pending > 0 and time.monotonic_ns() - self._first_pending_ns >= self._interval_ns
            if due:
                self.flush()

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; close the file if :meth:`open` made it."""
        if self._closed:
            return
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        with self._lock:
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
