"""The flight log written by a child process, so that encoding and writing never load the control loop.

:class:`ProcessLogWriter` has the interface the service uses of :class:`McapLogWriter` (``write``,
``write_many``, ``write_raw``, ``write_pose``, ``pose_records``, ``event``, ``add_metadata``, ``flush``,
``close``) plus ``write_telemetry`` for received MAVLink messages.  The parent opens the file (so a bad path
fails at once, in the caller) and starts ``python -m flightsvc.telemetry.log_process FILE_FD SOCK_FD``, which
owns a :class:`McapLogWriter` on that file.  Everything goes over an AF_UNIX ``SOCK_SEQPACKET`` socket pair
(one packet per call, in order; ``marshal`` for plain data, ``pickle`` when numpy values are inside), so the
parent pays one small send per call instead of the JSON encoding: a lockstep frame's telemetry is forwarded
as the raw MAVLink frames the session accepted, with their vehicle times, and the child decodes them again
and makes the same records (:class:`~flightsvc.telemetry.recorder.TelemetryRecorder`).

A full socket buffer blocks the sender (nothing is dropped); the child keeps its writer's 0.5 s flush, and
when the parent dies (even by SIGKILL) it reads end-of-file and finishes the file properly (summary and
footer).  On a 2-core machine the child runs on the core the vehicle and the service leave free in lockstep.
"""

from __future__ import annotations

import contextlib
import errno
import marshal
import os
import pickle
import signal
import socket
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .mcap_log import McapLogError, McapLogWriter
from .schemas import EVENT_KINDS

_MAX_PACKET = 1 << 22
_SNDBUF = 8 << 20

_OPEN, _RECORDS, _RECORDS_PICKLED, _TELEMETRY, _EVENT, _METADATA, _FLUSH, _CLOSE = (
    b"O", b"R", b"P", b"T", b"E", b"A", b"F", b"C")


class ProcessLogWriter:
    """A flight log written by a child process (see the module doc).  Make one with :meth:`open`."""

    pose_records = staticmethod(McapLogWriter.pose_records)

    def __init__(self, sock: socket.socket, proc: subprocess.Popen[bytes]) -> None:
        self._sock = sock
        self._proc = proc
        self._closed = False
        self.error: str | None = None
        self.message_count = 0  # records sent (telemetry frames count once each)

    @classmethod
    def open(cls, path: str | os.PathLike[str], metadata: Mapping[str, Any] | None = None,
             **kw: Any) -> ProcessLogWriter:
        """Create (truncate) ``path`` and start the writer process on it; ``kw`` go to its McapLogWriter."""
        p = Path(path)
        if p.parent and not p.parent.exists():
            raise FileNotFoundError(f"directory of log file does not exist: {p.parent}")
        f = open(p, "wb")  # noqa: SIM115 -- handed to the child, closed here once it has it
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            with contextlib.suppress(OSError):
                parent.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SNDBUF)
                child.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _SNDBUF)
            proc = subprocess.Popen(
                [sys.executable, "-m", "flightsvc.telemetry.log_process", str(f.fileno()), str(child.fileno())],
                pass_fds=(f.fileno(), child.fileno()), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                start_new_session=True)  # a Ctrl-C of the terminal reaches the service, which closes the log
        except BaseException:
            parent.close()
            raise
        finally:
            child.close()
            f.close()
        w = cls(parent, proc)
        w._send(_OPEN + pickle.dumps((dict(metadata) if metadata is not None else None, kw)))
        return w

    # -- sending -----------------------------------------------------------------------------------
    def _send(self, packet: bytes) -> None:
        """One packet to the child.  If the child is gone the flight must go on: the error is kept
        (``error``, raised by :meth:`close`), reported once on stderr, and later writes are dropped."""
        if self._closed:
            raise McapLogError("write on a closed log")
        if self.error is not None:
            return
        try:
            self._sock.sendall(packet)
        except OSError as e:
            if e.errno == errno.EMSGSIZE:
                raise McapLogError(f"log record of {len(packet)} bytes is larger than the log socket takes") from None
            code = self._proc.poll()
            self.error = f"the log writer process is gone (exit code {code}): {e}; the log ends there"
            with contextlib.suppress(OSError, ValueError):
                sys.stderr.write(f"flightsvc: {self.error}\n")

    @staticmethod
    def _pack(records: Sequence[Any]) -> bytes:
        try:
            return _RECORDS + marshal.dumps(records)
        except ValueError:  # numpy values or other objects inside: pickle handles them
            recs = [(str(t), int(u), p if isinstance(p, bytes) else dict(p)) for t, u, p in records]
            return _RECORDS_PICKLED + pickle.dumps(recs, protocol=pickle.HIGHEST_PROTOCOL)

    # -- the McapLogWriter interface ---------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def write(self, topic: str, t_us: int, payload: Mapping[str, Any]) -> None:
        self.write_many(((topic, t_us, payload),))

    def write_many(self, records: Sequence[tuple[str, int, Mapping[str, Any] | bytes]]) -> None:
        if not records:
            return
        self._send(self._pack(records))
        self.message_count += len(records)

    def write_raw(self, topic: str, t_us: int, data: bytes, sample: Mapping[str, Any] | None = None) -> None:
        self.write_many(((topic, t_us, bytes(data)),))

    def write_pose(self, t_us: int, pos_ned_m: Any, q_frd2ned: Any) -> None:
        self.write_many(self.pose_records(t_us, pos_ned_m, q_frd2ned))

    def write_telemetry(self, batch: Sequence[tuple[Any, int | None]], default_t_us: int) -> None:
        """Received MAVLink messages (pymavlink objects with their raw frame) and their vehicle times
        (``None`` -> ``default_t_us``): logged by the child as ``/mavlink/<TYPE>`` (+ ``/truth``)."""
        if not batch:
            return
        ts = [default_t_us if t is None else int(t) for _m, t in batch]
        blob = b"".join(m._msgbuf for m, _t in batch)
        self._send(_TELEMETRY + marshal.dumps((ts, blob)))
        self.message_count += len(ts)

    def event(self, t_us: int, kind: str, text: str = "") -> None:
        if kind not in EVENT_KINDS:
            raise McapLogError(f"unknown event kind {kind!r}; expected one of {', '.join(EVENT_KINDS)}")
        self._send(_EVENT + marshal.dumps((int(t_us), str(kind), str(text))))

    def add_metadata(self, name: str, metadata: Mapping[str, Any]) -> None:
        self._send(_METADATA + pickle.dumps((str(name), dict(metadata))))

    def flush(self) -> None:
        self._send(_FLUSH)

    def close(self, timeout_s: float = 30.0) -> None:
        """Let the child write what it has, the summary and the footer, and wait for it to exit."""
        if self._closed:
            return
        try:
            if self.error is None:
                with contextlib.suppress(OSError):
                    self._sock.sendall(_CLOSE)
        finally:
            self._closed = True
            with contextlib.suppress(OSError):
                self._sock.shutdown(socket.SHUT_WR)
            try:
                code = self._proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                code = self._proc.wait()
            self._sock.close()
        if code != 0 and self.error is None:
            self.error = f"the log writer process exited with code {code}"
        if self.error is not None:
            raise McapLogError(self.error)


# ------------------------------------------------------------------------------------------ the child
_NO_IDS: frozenset[int] = frozenset()


def _serve(sock: socket.socket, f: Any) -> None:
    from flightsvc.link.codec import MavCodec

    from .recorder import TelemetryRecorder

    first = sock.recv(_MAX_PACKET)
    if not first or first[:1] != _OPEN:
        return
    metadata, kw = pickle.loads(first[1:])
    w = McapLogWriter(f, metadata, **kw)
    w._owns_io = True
    codec = MavCodec()
    recorder = TelemetryRecorder()
    try:
        while True:
            pkt = sock.recv(_MAX_PACKET)
            if not pkt:
                break  # the parent is gone: finish the file
            op, body = pkt[:1], pkt[1:]
            if op == _RECORDS:
                w.write_many(marshal.loads(body))
            elif op == _TELEMETRY:
                ts, blob = marshal.loads(body)  # frames the parent decoded: they decode here the same
                _, rest = codec.scan_lazy(blob, _NO_IDS)  # as LazyMessages: the same records, cheaper
                w.write_many(recorder.records(zip(rest(), ts)))
            elif op == _RECORDS_PICKLED:
                w.write_many(pickle.loads(body))
            elif op == _EVENT:
                w.event(*marshal.loads(body))
            elif op == _METADATA:
                w.add_metadata(*pickle.loads(body))
            elif op == _FLUSH:
                w.flush()
            elif op == _CLOSE:
                break
    finally:
        w.close()


def _exit_on_sigterm(_signum: int, _frame: Any) -> None:
    raise SystemExit(143)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 2:
        sys.stderr.write("usage: python -m flightsvc.telemetry.log_process FILE_FD SOCK_FD (started by the service)\n")
        return 2
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when the log ends
    signal.signal(signal.SIGTERM, _exit_on_sigterm)  # SystemExit: _serve's finally still closes the file
    f = os.fdopen(int(args[0]), "wb")
    sock = socket.socket(fileno=int(args[1]))
    try:
        _serve(sock, f)
    except Exception as e:
        sys.stderr.write(f"flightsvc log writer: {type(e).__name__}: {e}\n")
        return 1
    finally:
        with contextlib.suppress(OSError):
            sock.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
