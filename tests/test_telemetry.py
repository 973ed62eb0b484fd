"""MCAP writer/reader: valid MCAP for the mcap package, schemas, Foxglove frames, truncation, SIGKILL."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from firmware_profiles.frames import euler_to_quat
from flightsvc.analysis.flightlog import LogFormatError
from flightsvc.analysis.mcap import read_log
from flightsvc.telemetry import McapLogError, McapLogWriter
from flightsvc.telemetry.mcap_log import write_synthetic_log
from flightsvc.telemetry.reader import read_raw

REPO = Path(__file__).resolve().parents[1]


def _small_log(flush_interval_s: float = 10.0, n: int = 200) -> bytes:
    buf = io.BytesIO()
    with McapLogWriter(buf, {"profile": "crazyflie21", "gains": {"kp": [1.0, 2.0]}, "seed": 7}, flush_interval_s=flush_interval_s, background_flush=False) as w:
        for i in range(n):
            t = 1_000_000 + i * 10_000
            w.write("/reference", t, {"pos_ned_m": np.array([i * 0.01, 0.0, -1.0]), "vel_ned_m_s": np.zeros(3), "acc_ned_m_s2": np.zeros(3), "yaw_rad": 0.0})
            w.write("/mavlink/HEARTBEAT", t, {"type": 2, "custom_mode": 393216, "base_mode": 157})
            if i % 50 == 49:
                w.flush()
        w.event(t, "completed", "done")
    return buf.getvalue()


def test_mcap_package_reads_our_file_with_schemas_and_metadata() -> None:
    data = _small_log()
    r = make_reader(io.BytesIO(data))
    summary = r.get_summary()
    assert summary is not None and summary.statistics.message_count == 401
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {"/reference", "/mavlink/HEARTBEAT", "/events"}
    for c in topics.values():
        assert c.message_encoding == "json"
        assert summary.schemas[c.schema_id].encoding == "jsonschema"
    hb_schema = orjson.loads(summary.schemas[topics["/mavlink/HEARTBEAT"].schema_id].data)
    assert {"type", "custom_mode", "base_mode", "t_us"} <= set(hb_schema["properties"])
    assert hb_schema["required"] == [] and hb_schema["additionalProperties"] is True
    (md,) = list(r.iter_metadata())
    assert md.name == "run" and md.metadata["profile"] == "crazyflie21"
    assert orjson.loads(md.metadata["gains"]) == {"kp": [1.0, 2.0]} and md.metadata["seed"] == "7"
    # log time = vehicle time in ns; publish time = monotonic ns (close to now)
    msgs = list(r.iter_messages(topics=["/reference"]))
    assert msgs[0][2].log_time == 1_000_000 * 1000
    assert abs(msgs[0][2].publish_time - time.monotonic_ns()) < 60e9
    assert orjson.loads(msgs[3][2].data)["t_us"] == 1_030_000


def test_stream_reader_validates_crcs_of_our_file() -> None:
    from mcap.records import Chunk, DataEnd, Footer, MessageIndex, Statistics
    from mcap.stream_reader import StreamReader

    data = _small_log()
    kinds = [type(r) for r in StreamReader(io.BytesIO(data), validate_crcs=True, emit_chunks=True).records]
    assert kinds.count(Chunk) == 5 and MessageIndex in kinds and DataEnd in kinds and Statistics in kinds
    assert kinds[-1] is Footer


def test_pose_is_enu_flu_for_foxglove() -> None:
    buf = io.BytesIO()
    q = euler_to_quat(0.0, 0.0, np.pi / 2)  # nose east
    with McapLogWriter(buf, {}, background_flush=False) as w:
        w.write_pose(2_500_000, np.array([1.0, 2.0, -3.0]), q)  # 1 m north, 2 m east, 3 m up
    r = make_reader(io.BytesIO(buf.getvalue()))
    got = {ch.topic: (s.name, orjson.loads(m.data)) for s, ch, m in r.iter_messages()}
    name, pose = got["/pose"]
    assert name == "foxglove.PoseInFrame"
    assert pose["timestamp"] == {"sec": 2, "nsec": 500_000_000}
    assert pose["pose"]["position"] == {"x": 2.0, "y": 1.0, "z": 3.0}  # ENU: east, north, up
    o = pose["pose"]["orientation"]
    # nose east = FLU x along ENU x: identity rotation
    assert np.allclose([o["w"], o["x"], o["y"], o["z"]], [1.0, 0.0, 0.0, 0.0], atol=1e-12)
    name, tf = got["/tf"]
    assert name == "foxglove.FrameTransform"
    assert tf["parent_frame_id"] == "world_enu" and tf["child_frame_id"] == "body_flu"
    assert tf["translation"] == pose["pose"]["position"]


def test_writer_rejects_bad_use() -> None:
    buf = io.BytesIO()
    w = McapLogWriter(buf, {}, background_flush=False)
    with pytest.raises(McapLogError, match="unknown event kind"):
        w.event(0, "exploded")
    w.close()
    with pytest.raises(McapLogError, match="closed"):
        w.write("/reference", 0, {"pos_ned_m": [0, 0, 0]})
    with pytest.raises(LogFormatError, match="not an MCAP"):
        read_log(b"hello world, not a log")


def test_truncated_file_reads_up_to_last_complete_chunk() -> None:
    data = _small_log()
    full = read_log(data)
    assert not full.truncated and len(full.reference) == 200 and full.completed
    # chunk boundaries: every 50 messages per topic (flush), the reader sees 4 chunks
    counts = []
    for frac in (0.05, 0.2, 0.35, 0.5, 0.63, 0.8, 0.95):
        cut = int(len(data) * frac)
        log = read_log(data[:cut])
        n = 0 if log.reference is None else len(log.reference)
        assert n % 50 == 0, f"cut at {cut}: partial chunk must be dropped entirely, got {n}"
        # every message present is intact and in order
        if n:
            assert np.allclose(log.reference["pos_ned_m"][:, 0], np.arange(n) * 0.01)
        counts.append(n)
    assert counts == sorted(counts) and counts[-1] >= 150 and counts[0] == 0
    # cutting at every byte of a region never raises
    for cut in range(8, 400, 7):
        read_raw(data[:cut])


def test_timed_flush_closes_chunks() -> None:
    buf = io.BytesIO()
    with McapLogWriter(buf, {}, flush_interval_s=0.02, background_flush=False) as w:
        for i in range(30):
            w.write("/loop", i * 10_000, {"period_us": 10_000, "jitter_us": 1.0})
            time.sleep(0.005)
        flushed_before_close = w.flush_count
    assert flushed_before_close >= 3


def test_background_flush_when_idle() -> None:
    buf = io.BytesIO()
    w = McapLogWriter(buf, {}, flush_interval_s=0.05)
    w.write("/loop", 0, {"period_us": 10_000})
    time.sleep(0.3)
    snapshot = buf.getvalue()  # no close: like a killed process
    w.close()
    log = read_log(snapshot)
    assert log.truncated and len(log.loop) == 1


_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from flightsvc.telemetry import McapLogWriter
    w = McapLogWriter.open(sys.argv[1], {"profile": "kill-test"})
    t0 = time.monotonic()
    i = 0
    while True:
        now = time.monotonic() - t0
        w.write("/reference", int(now * 1e6), {"pos_ned_m": np.array([now, 0.0, -1.0])})
        i += 1
        if i == 1:
            print("started", flush=True)
        time.sleep(0.001)
    """
)


def test_sigkilled_writer_leaves_readable_log(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, env=env)
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == b"started"
        t_start = time.monotonic()
        time.sleep(2.5)
        p.send_signal(signal.SIGKILL)
        killed_at_s = time.monotonic() - t_start  # child time ~= this (it started just before)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    log = read_log(path)
    assert log.truncated
    assert log.metadata["profile"] == "kill-test"
    last_s = float(log.reference.t_us[-1]) * 1e-6
    assert killed_at_s - last_s <= 1.0, f"lost {killed_at_s - last_s:.2f} s of messages"
    assert len(log.reference) > 500


def test_synthetic_log_roundtrip() -> None:
    buf = io.BytesIO()
    info = write_synthetic_log(buf, duration_s=2.0, offset_ned_m=(0.1, 0.0, 0.0))
    log = read_log(buf.getvalue())
    assert log.position_source == "truth"
    assert log.segment() == (info["t_start_us"], info["t_end_us"])
    assert log.actuators is not None and log.actuators["u_norm"].shape[1] == 4
    assert log.setpoints is not None and set(log.setpoints["kind"]) == {"attitude"}
    assert log.completed and not log.truncated


def test_committed_fixture_still_reads() -> None:
    from flightsvc.analysis import analyze

    path = REPO / "tests" / "data" / "synthetic_circle.mcap"
    log = read_log(path)
    assert not log.truncated and log.metadata["controller"] == "fixture"
    assert log.segment() == (500_000, 2_500_000)
    m = analyze(path)
    assert m["rmse_x_m"] == pytest.approx(0.1, abs=1e-9) and m["rmse_3d_m"] == pytest.approx(0.1, abs=1e-9)
