"""MAVProxy (the ground station on PyPI, run as its own process with commands on stdin) against
`simplant serve --profile px4_sih_quadx`: it detects the vehicle, fetches the parameters by MAVLink FTP
(@PARAM/param.pck, no timeout, no fallback), reads and sets one, arms, changes mode (Hold -> Mission ->
Return), and never says "fence breach"."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time

import pytest

from tests.sitl import SimplantProcess

pytest.importorskip("MAVProxy")
pytestmark = [pytest.mark.sitl, pytest.mark.wallclock]


class MavProxy:
    def __init__(self, port: int, cwd: str) -> None:
        env = dict(os.environ, MAVPROXY_NO_WX="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}", "--nodtr",
             "--state-basedir", cwd, "--default-modules", "log,wp,rally,fence,ftp,param,arm,mode,cmdlong,misc"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=cwd, text=True, bufsize=1,
            env=env)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for ln in self.proc.stdout:
            self.lines.append(ln.rstrip())

    def text(self) -> str:
        return "\n".join(self.lines)

    def send(self, cmd: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def wait_for(self, pattern: str, timeout_s: float = 20.0) -> re.Match | None:
        deadline = time.monotonic() + timeout_s
        rx = re.compile(pattern)
        while time.monotonic() < deadline:
            for ln in list(self.lines):
                m = rx.search(ln)
                if m:
                    return m
            time.sleep(0.1)
        return None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)


def test_mavproxy_params_arm_mode(tmp_path):
    with SimplantProcess(profile="px4_sih_quadx", clock="realtime", speed=2.0) as sp:
        t0 = time.monotonic()
        mp = MavProxy(sp.client_port, str(tmp_path))
        try:
            assert mp.wait_for(r"Detected vehicle 1:1", 30.0), mp.text()
            got = mp.wait_for(r"Received (\d+) parameters \(ftp\)", 30.0)
            assert got, mp.text()
            assert int(got.group(1)) == 72  # every parameter, from the packed file
            mp.send("param show MPC_XY_CRUISE")
            assert mp.wait_for(r"MPC_XY_CRUISE\s+5\.0\b"), mp.text()
            mp.send("param set MIS_TAKEOFF_ALT 3.5")  # queued by MAVProxy, echoed by the vehicle
            deadline = time.monotonic() + 10.0
            while not mp.wait_for(r"MIS_TAKEOFF_ALT\s+3\.5\b", 0.5):
                assert time.monotonic() < deadline, mp.text()
                mp.send("param show MIS_TAKEOFF_ALT")
            deadline = time.monotonic() + 20.0
            while not mp.wait_for(r"^ARMED", 1.0):  # (refused for 2 s after boot, as PX4 SITL)
                assert time.monotonic() < deadline, mp.text()
                mp.send("arm throttle")
                time.sleep(1.0)
            # MAVProxy 1.8.75's `mode NAME` is broken for PX4 (it hands pymavlink's (base, main, sub) tuple
            # to set_mode as the base mode: "required argument is not a float"), so DO_SET_MODE goes by
            # its generic command sender: base CUSTOM_MODE_ENABLED, main AUTO (4), sub MISSION (4)
            mp.send("long DO_SET_MODE 1 4 4")
            assert mp.wait_for(r"Mode MISSION"), mp.text()
            mp.send("long NAV_RETURN_TO_LAUNCH")  # armed on the ground: Return lands at once
            assert mp.wait_for(r"Mode RTL"), mp.text()
            mp.send("disarm")
            assert mp.wait_for(r"^DISARMED"), mp.text()
            print(f"mavproxy session {time.monotonic() - t0:.1f} s")
            out = mp.text()
        finally:
            mp.close()
        assert sp.alive(), sp.stderr_text()
    assert "fence breach" not in out and "request timed out" not in out, out
    assert "Failed" not in out and "Unknown mode" not in out, out
