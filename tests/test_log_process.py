"""The flight log written by a child process (flightsvc.telemetry.log_process): the same log as the in-process
writer, and a flight that survives the writer's death (real simplant, real UDP, lockstep)."""

from __future__ import annotations

import asyncio
import collections
from pathlib import Path

import orjson
import pytest

from flightsvc.analysis import FlightLog
from flightsvc.analysis.mcap import read_log
from flightsvc.api import FlightService
from flightsvc.errors import LogFormatError
from flightsvc.telemetry.log_process import ProcessLogWriter
from flightsvc.telemetry.mcap_log import McapLogError
from flightsvc.telemetry.reader import read_raw

pytestmark = pytest.mark.sitl

_TIMING_TOPICS = {"/loop", "/controller"}  # wall-clock step and jitter times differ between any two runs


async def _fly(path: Path, writer: str) -> None:
    async with FlightService.simulate(profile="crazyflie21", seed=2, log=path, log_writer=writer) as svc:
        await svc.takeoff(1.0)
        result = await svc.follow("circle", controller="lqi", duration_s=2.0)
        assert result.reason == "completed", result.text
        await svc.land()


def _by_topic(path: Path) -> tuple[dict[str, list[tuple[int, bytes]]], int, int]:
    raw = read_raw(str(path))
    by: dict[str, list[tuple[int, bytes]]] = collections.defaultdict(list)
    for m in raw.messages:
        by[m.topic].append((m.log_time_ns, m.data))
    ev = [(t, orjson.loads(d)["kind"]) for t, d in by["/events"]]
    t0 = next(t for t, k in ev if k == "trajectory_start")
    t1 = next(t for t, k in ev if k == "trajectory_end")
    return by, t0, t1


def test_log_process_writes_the_same_log_as_the_inline_writer(tmp_path: Path) -> None:
    paths = {w: tmp_path / f"{w}.mcap" for w in ("process", "inline")}
    for w, p in paths.items():
        asyncio.run(_fly(p, w))
    (a, t0, t1), (b, u0, u1) = _by_topic(paths["process"]), _by_topic(paths["inline"])
    assert (t0, t1) == (u0, u1)  # lockstep: the same vehicle times
    assert set(a) == set(b) and {"/truth", "/mavlink/LOCAL_POSITION_NED", "/setpoint", "/pose"} <= set(a)
    for topic in a:
        seg_a = [(t, d) for t, d in a[topic] if t0 <= t <= t1]
        seg_b = [(t, d) for t, d in b[topic] if t0 <= t <= t1]
        if topic in _TIMING_TOPICS:
            assert len(seg_a) == len(seg_b), topic
        else:
            assert seg_a == seg_b, topic  # byte-identical records over the trajectory
    log = read_log(str(paths["process"]))
    assert not log.truncated and log.metadata["profile"] == "crazyflie21"


def test_flight_goes_on_when_the_log_writer_dies(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"

    async def main() -> None:
        async with FlightService.simulate(profile="crazyflie21", seed=2, log=path, log_writer="process") as svc:
            assert isinstance(svc.log, ProcessLogWriter)
            await svc.takeoff(1.0)
            svc.log._proc.kill()  # the writer process dies mid-mission
            svc.log._proc.wait(5)
            result = await svc.follow("hover:time_s=1", controller="lqi")
            assert result.reason == "completed", result.text  # the flight does not depend on the log
            assert svc.log.error is not None and "log writer process is gone" in svc.log.error
            await svc.land()

    asyncio.run(main())
    log = read_log(str(path))  # what was flushed before the kill is still readable
    assert log.metadata["profile"] == "crazyflie21"


def test_log_writer_close_reports_a_dead_child_and_writes_after_close_are_refused(tmp_path: Path) -> None:
    w = ProcessLogWriter.open(tmp_path / "x.mcap", {"profile": "t"})
    w.write("/reference", 1000, {"pos_ned_m": [0.0, 0.0, -1.0]})
    w._proc.kill()
    w._proc.wait(5)
    for k in range(200):  # the socket notices at once or after its buffer: never raises, never blocks
        w.write("/reference", 2000 + k, {"pos_ned_m": [0.0, 0.0, -1.0]})
    with pytest.raises(McapLogError):
        w.close()
    with pytest.raises(McapLogError, match="closed"):
        w.write("/reference", 3000, {"pos_ned_m": [0.0, 0.0, -1.0]})


def test_log_writer_finishes_a_complete_file(tmp_path: Path) -> None:
    import numpy as np

    path = tmp_path / "ok.mcap"
    w = ProcessLogWriter.open(path, {"profile": "t", "gains": {"K": [[1.0, 2.0]]}})
    for k in range(100):  # plain data (marshal) and numpy values (pickle)
        w.write_many([("/reference", k * 10_000, {"pos_ned_m": [0.0, 0.0, -1.0 - k * 1e-3]}),
                      ("/estimate", k * 10_000, {"pos_ned_m": np.array([0.0, 0.0, -1.0])})])
    w.write_pose(0, np.array([1.0, 2.0, -3.0]), np.array([1.0, 0.0, 0.0, 0.0]))
    w.event(0, "takeoff_start", "1.00 m")
    with pytest.raises(McapLogError):
        w.event(0, "no_such_kind")
    w.add_metadata("results", {"rmse_3d_m": 0.01})
    w.close()
    log = read_log(str(path))
    assert not log.truncated and log.metadata["profile"] == "t"
    assert len(log.reference) == 100 and float(log.reference["pos_ned_m"][-1][2]) == pytest.approx(-1.099)
    assert [e.kind for e in log.events] == ["takeoff_start"]


_KILLED_PARENT = """
import sys, time
from flightsvc.telemetry.log_process import ProcessLogWriter
w = ProcessLogWriter.open(sys.argv[1], {"profile": "kill-test"})
t0 = time.monotonic()
i = 0
while True:
    w.write("/reference", int((time.monotonic() - t0) * 1e6), {"pos_ned_m": [float(i), 0.0, -1.0]})
    i += 1
    if i == 1:
        print("started", flush=True)
    time.sleep(0.001)
"""


def test_log_process_finishes_the_file_when_its_parent_is_sigkilled(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    path = tmp_path / "orphan.mcap"
    repo = Path(__file__).resolve().parents[1]
    p = subprocess.Popen([sys.executable, "-c", _KILLED_PARENT, str(path)], stdout=subprocess.PIPE,
                         env={**os.environ, "PYTHONPATH": str(repo)})
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == b"started"
        time.sleep(1.5)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    deadline = time.monotonic() + 20

    def read() -> FlightLog | None:
        try:
            return read_log(str(path))
        except LogFormatError:  # a loaded machine: the child has not written the header yet
            return None

    log = read()
    while (log is None or log.truncated) and time.monotonic() < deadline:  # the orphan finishes on its own
        time.sleep(0.2)
        log = read()
    assert log is not None
    assert not log.truncated and log.metadata["profile"] == "kill-test"
    assert len(log.reference) > 300  # ~1.5 s of writes at up to 1 kHz, all sent before the kill
