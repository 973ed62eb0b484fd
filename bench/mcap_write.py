"""Throughput of the MCAP flight-log writer (flightsvc.telemetry.McapLogWriter), against the foxglove-sdk
MCAP writer (``foxglove.open_mcap``) on the same records.

Writes a realistic mix of a 100 Hz control loop (per step: /reference, /estimate, /setpoint,
/controller, /loop, /mavlink/LOCAL_POSITION_NED, /mavlink/ATTITUDE_QUATERNION, /mavlink/HEARTBEAT every
100th step, and the Foxglove /pose + /tf pair) to a real temporary file (chunks flushed and fsync'd
every 0.5 s) and reports messages per second of wall time.  Headline last: ``mcap_write_msgs_per_s``.

The foxglove-sdk writer gets the same records as the same orjson bytes (its JSON channels take bytes; a
dict would make it serialize in Rust, but numpy arrays are not JSON for it), zstd chunks, and the same
durability rule driven from outside: ``MCAPWriter.flush()`` (closes the open chunk) plus an ``os.fsync``
of the file every 0.5 s of wall time -- the SDK has no time-based flush of its own (it closes a chunk
when it reaches ``chunk_size``, 1 MiB by default).  ``--kill`` also measures what a SIGKILL loses: a child
process writes each writer's records paced at 100 steps/s with the wall time (monotonic) as the time stamp,
is killed with SIGKILL at a random moment after 2-3 s, and the file is read back as it is (the project's
reader reads truncated files): the loss is the kill time minus the newest message that survived (median
and max over ``--kills`` runs per writer).

    python bench/mcap_write.py [--steps N] [--kill] [--kills K]
"""

from __future__ import annotations

import argparse
import io
import os
import tempfile
import time

import numpy as np
import orjson

from flightsvc.telemetry import McapLogWriter
from flightsvc.telemetry.reader import read_raw


def _run(w: McapLogWriter, steps: int) -> int:
    pos = np.array([0.1, 0.2, -1.0])
    vel = np.array([0.5, 0.0, 0.0])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    n0 = w.message_count
    for k in range(steps):
        t = k * 10_000
        pos[0] = 0.001 * k
        w.write("/reference", t, {"pos_ned_m": pos, "vel_ned_m_s": vel, "acc_ned_m_s2": vel, "yaw_rad": 0.0})
        w.write("/estimate", t, {"pos_ned_m": pos, "vel_ned_m_s": vel, "q_frd2ned": q, "rates_frd_rad_s": vel})
        w.write("/setpoint", t, {"kind": "attitude", "q_frd2ned": q, "thrust_norm": 0.52})
        w.write("/controller", t, {"step_us": 12.5, "integral": [0.0, 0.01, 0.02]})
        w.write("/loop", t, {"period_us": 10_000, "jitter_us": 3.0, "step_us": 12.5, "fallback": False})
        w.write("/mavlink/LOCAL_POSITION_NED", t, {"time_boot_ms": t // 1000, "x": pos[0], "y": 0.2, "z": -1.0, "vx": 0.5, "vy": 0.0, "vz": 0.0})
        w.write("/mavlink/ATTITUDE_QUATERNION", t, {"time_boot_ms": t // 1000, "q1": 1.0, "q2": 0.0, "q3": 0.0, "q4": 0.0, "rollspeed": 0.0, "pitchspeed": 0.0, "yawspeed": 0.0})
        if k % 100 == 0:
            w.write("/mavlink/HEARTBEAT", t, {"type": 2, "autopilot": 12, "base_mode": 157, "custom_mode": 393216, "system_status": 4})
        w.write_pose(t, pos, q)
    return w.message_count - n0


class _FoxgloveLog:
    """The same ``write``/``write_pose`` calls, into foxglove-sdk's MCAP writer (see the module doc)."""

    def __init__(self, path: str, flush_interval_s: float = 0.5, chunk_size: int = 1 << 20) -> None:
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        self._fox = foxglove
        self.ctx = foxglove.Context()
        self.writer = foxglove.open_mcap(path, allow_overwrite=True, context=self.ctx,
                                         writer_options=MCAPWriteOptions(chunk_size=chunk_size))
        self._fd = os.open(path, os.O_RDONLY)
        self._channels: dict[str, object] = {}
        self._interval_ns = int(flush_interval_s * 1e9)
        self._next_ns = time.monotonic_ns() + self._interval_ns
        self.message_count = 0
        self.flush_count = 0

    def _ch(self, topic: str):
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._fox.Channel(topic, message_encoding="json", context=self.ctx)
        return ch

    def write(self, topic: str, t_us: int, payload: dict, t_ns: int | None = None) -> None:
        self._ch(topic).log(orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY),
                            log_time=t_us * 1000 if t_ns is None else t_ns)
        self.message_count += 1
        now = time.monotonic_ns()
        if now >= self._next_ns:
            self.writer.flush()
            os.fsync(self._fd)
            self.flush_count += 1
            self._next_ns = now + self._interval_ns

    def write_pose(self, t_us: int, pos, q) -> None:
        for topic, t, data in McapLogWriter.pose_records(t_us, pos, q):
            self._ch(topic).log(data, log_time=t * 1000)
            self.message_count += 1

    def close(self) -> None:
        self.writer.close()
        os.close(self._fd)

    def __enter__(self) -> _FoxgloveLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _child(kind: str, path: str) -> None:
    """Write paced records (100 steps/s, stamped with the monotonic clock) until killed."""
    w = McapLogWriter.open(path, {"bench": "kill"}) if kind == "ours" else _FoxgloveLog(path)
    pos = np.array([0.1, 0.2, -1.0])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    print("ready", flush=True)
    k = 0
    t_next = time.monotonic()
    while True:
        now_ns = time.monotonic_ns()
        t_us = now_ns // 1000
        for topic in ("/reference", "/estimate", "/setpoint", "/controller", "/loop", "/mavlink/LOCAL_POSITION_NED",
                      "/mavlink/ATTITUDE_QUATERNION", "/pose"):
            payload = {"pos_ned_m": pos, "q_frd2ned": q, "k": k}
            if kind == "ours":
                w.write(topic, t_us, payload)
            else:
                w.write(topic, t_us, payload, t_ns=now_ns)
        k += 1
        t_next += 0.01
        time.sleep(max(0.0, t_next - time.monotonic()))


def _kill_loss_s(kind: str, rng: np.random.Generator) -> float:
    import signal
    import subprocess
    import sys

    fd, path = tempfile.mkstemp(suffix=".mcap")
    os.close(fd)
    try:
        p = subprocess.Popen([sys.executable, __file__, "--child", kind, "--path", path], stdout=subprocess.PIPE,
                             text=True)
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        time.sleep(2.0 + float(rng.random()))
        t_kill = time.monotonic_ns()
        p.send_signal(signal.SIGKILL)
        p.wait()
        raw = read_raw(path)
        if not raw.messages:
            return float("inf")
        newest = max((m.publish_time_ns if kind == "ours" else m.log_time_ns) for m in raw.messages)
        return (t_kill - newest) / 1e9
    finally:
        os.unlink(path)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20_000, help="control steps (about 9 messages each)")
    ap.add_argument("--kill", action="store_true", help="also measure what a SIGKILL loses (child processes)")
    ap.add_argument("--kills", type=int, default=5, help="SIGKILL runs per writer (with --kill)")
    ap.add_argument("--child", choices=("ours", "foxglove"), help=argparse.SUPPRESS)
    ap.add_argument("--path", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child, args.path)
        return

    try:
        import foxglove
    except ImportError:
        foxglove = None
    if foxglove is not None:
        fd, fpath = tempfile.mkstemp(suffix=".mcap")
        os.close(fd)
        try:
            with _FoxgloveLog(fpath) as fw:
                t0 = time.perf_counter()
                nf = _run(fw, args.steps)  # type: ignore[arg-type]
                dtf = time.perf_counter() - t0
            fsize = os.path.getsize(fpath)
            rawf = read_raw(fpath)
            assert len(rawf.messages) == nf
        finally:
            os.unlink(fpath)
        print(f"foxglove_file_size_bytes_per_msg: {fsize / nf:.1f} B")
        print(f"foxglove_mcap_write_msgs_per_s: {nf / dtf:.0f} msg/s")
    if args.kill:
        rng = np.random.default_rng(1)
        for kind in ("ours", "foxglove") if foxglove is not None else ("ours",):
            losses = sorted(_kill_loss_s(kind, rng) for _ in range(args.kills))
            print(f"{kind}_sigkill_loss_median_s: {float(np.median(losses)):.3f} s")
            print(f"{kind}_sigkill_loss_max_s: {losses[-1]:.3f} s")

    buf = io.BytesIO()
    with McapLogWriter(buf, {"bench": "bytesio"}) as w:
        t0 = time.perf_counter()
        n = _run(w, args.steps)
        dt_mem = time.perf_counter() - t0
    print(f"bytesio_msgs_per_s: {n / dt_mem:.0f} msg/s")

    fd, path = tempfile.mkstemp(suffix=".mcap")
    os.close(fd)
    try:
        with McapLogWriter.open(path, {"bench": "file"}) as w:
            t0 = time.perf_counter()
            n = _run(w, args.steps)
            dt = time.perf_counter() - t0
            flushes = w.flush_count
        size = os.path.getsize(path)
        t1 = time.perf_counter()
        raw = read_raw(path)
        dt_read = time.perf_counter() - t1
        assert len(raw.messages) == n and raw.complete
    finally:
        os.unlink(path)
    print(f"file_size_bytes_per_msg: {size / n:.1f} B")
    print(f"chunk_flushes: {flushes}")
    print(f"read_msgs_per_s: {n / dt_read:.0f} msg/s")
    print(f"step_equivalent_rtf_100hz: {args.steps / 100.0 / dt:.0f} x")
    print(f"mcap_write_msgs_per_s: {n / dt:.0f} msg/s")


if __name__ == "__main__":
    main()
