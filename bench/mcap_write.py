"""Throughput of the MCAP flight-log writer (flightsvc.telemetry.McapLogWriter).

Writes a realistic mix of a 100 Hz control loop (per step: /reference, /estimate, /setpoint,
/controller, /loop, /mavlink/LOCAL_POSITION_NED, /mavlink/ATTITUDE_QUATERNION, /mavlink/HEARTBEAT every
100th step, and the Foxglove /pose + /tf pair) to a real temporary file (chunks flushed and fsync'd
every 0.5 s) and reports messages per second of wall time.  Headline last: ``mcap_write_msgs_per_s``.

    python bench/mcap_write.py [--steps N]
"""

from __future__ import annotations

import argparse
import io
import os
import tempfile
import time

import numpy as np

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20_000, help="control steps (about 9 messages each)")
    args = ap.parse_args()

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
