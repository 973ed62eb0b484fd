"""The ``flightsvc`` CLI: a real flight with a summary, user errors as one line, a killed run's log."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flightsvc.analysis import load

REPO = Path(__file__).resolve().parents[1]


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flightsvc", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def _one_line_error(p: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.parametrize(("args", "needles"), [
    (["--profile", "nosuchvehicle"], ["nosuchvehicle"]),
    (["--controller", "magic"], ["unknown controller", "magic", "lqi"]),
    (["--trajectory", "zigzag"], ["zigzag"]),
    (["--trajectory", "circle:radius_m=-1"], ["radius_m"]),
    (["--connect", "tcp://:5760"], ["unsupported scheme"]),
    (["--duration", "-3"], ["duration"]),
])
def test_user_errors_are_one_clear_line(args: list[str], needles: list[str],
                                        capsys: pytest.CaptureFixture[str]) -> None:
    from flightsvc.cli import main

    rc = main(["fly", *args])  # in-process: the same main() the console script runs
    err = capsys.readouterr().err
    _one_line_error(subprocess.CompletedProcess([], rc, "", err), *needles)


@pytest.mark.wallclock
def test_port_in_use_and_no_vehicle_are_one_clear_line() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        _one_line_error(_cli("fly", "--connect", f"udp://127.0.0.1:{port}", timeout=60), "already in use", str(port))
    t0 = time.monotonic()
    _one_line_error(_cli("fly", "--connect", f"udp://127.0.0.1:{port}", "--timeout", "1.5", timeout=60),
                    "no vehicle answered")
    assert time.monotonic() - t0 < 30


@pytest.mark.sitl
def test_fly_prints_a_summary_from_the_log(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    p = _cli("fly", "--profile", "crazyflie21", "--controller", "pid", "--trajectory", "hover",
             "--duration", "2", "--log", str(log))
    assert p.returncode == 0, p.stderr
    assert "result: completed" in p.stdout
    rmse = float(p.stdout.split("3d ")[1].split()[0])
    assert 0.0 < rmse < 0.04, p.stdout  # hover RMSE (see test_service_fly for the measured figures)
    assert "step_us: p50" in p.stdout
    a = _cli("analyze", str(log), "--json")
    assert a.returncode == 0 and '"completed": true' in a.stdout


@pytest.mark.wallclock
@pytest.mark.sitl
def test_sigkilled_service_leaves_a_readable_log(tmp_path: Path) -> None:
    log = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "flightsvc", "fly", "--profile", "crazyflie21",
                             "--controller", "lqi", "--trajectory", "circle", "--clock", "realtime",
                             "--log", str(log)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        # wait until the realtime flight is under way (the log grows past the takeoff)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if log.exists() and log.stat().st_size > 200_000:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        time.sleep(1.5)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    # inline writer: the file ends at its last flushed chunk; log process (4+ CPUs): it sees its parent die
    # and finishes the file (summary and footer) on its own
    fl = load(str(log))
    if (os.cpu_count() or 1) >= 4:
        deadline = time.monotonic() + 20
        while fl.truncated and time.monotonic() < deadline:
            time.sleep(0.2)
            fl = load(str(log))
        assert not fl.truncated
    else:
        assert fl.truncated
    assert fl.position is not None and len(fl.position) > 50
    assert fl.metadata.get("profile") == "crazyflie21"
    assert any(e.kind == "takeoff_start" for e in fl.events)
