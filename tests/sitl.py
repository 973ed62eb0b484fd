"""Reusable helper: run the real ``simplant serve`` process on free loopback ports (pytest or scripts).

Usage::

    from tests.sitl import SimplantProcess, pymavlink_connection, LockstepDriver

    with SimplantProcess(profile="crazyflie21", clock="lockstep", extra_args=["--seed", "3"]) as sp:
        sp.client_url        # "udpin:127.0.0.1:<port>"   for pymavlink (the vehicle sends there)
        sp.mavsdk_url        # "udpin://127.0.0.1:<port>" for MAVSDK 4.x (see mavsdk_autopilot)
        sp.service_url       # "udp://127.0.0.1:<port>"   the same port, as a listen URL for flightsvc
        sp.client_port       # the port the vehicle sends telemetry to (our side listens on it)
        sp.vehicle_port      # the vehicle's own bound port (from its ready line)
        sp.ready             # the ready line parsed: {"bind": "...", "target": "...", "clock": ...}
        conn = pymavlink_connection(sp.client_url)

* The vehicle binds a free port (reported on its ready line) and sends to a client port picked free
  here (both below the kernel's ephemeral range, so a stale client of an earlier run is unlikely to
  find them); the client should talk first (``wait_heartbeat`` sends a GCS heartbeat) so the vehicle
  latches onto it.
* ``start()`` waits for the ready line (default 90 s: the first run compiles numba kernels) and raises
  :class:`SimplantError` with the process's stderr if it exits or times out.
* ``stop()`` sends SIGTERM, waits, kills after ``stop_timeout_s``; leaving the ``with`` block because of an
  exception prints the vehicle's stderr (so pytest shows it with the failure).
* ``command`` overrides the launcher (default ``[sys.executable, "-m", "simplant"]``).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

REPO = Path(__file__).resolve().parents[1]


class SimplantError(RuntimeError):
    """The vehicle process did not start or died; the message carries its stderr."""


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free now, chosen below the kernel's ephemeral range (32768-60999), so that no later
    ``bind(port 0)`` of another process (a vehicle's own port, say) can be handed the same number before
    our client binds it."""
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randrange(20000, 32000)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    raise OSError("no free UDP port found in 20000-32000")


def _parse_ready(line: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for tok in line.split()[2:]:
        k, sep, v = tok.partition("=")
        if sep:
            out[k] = v
    return out


class SimplantProcess:
    def __init__(
        self,
        profile: str = "crazyflie21",
        clock: str = "lockstep",
        *,
        speed: float | None = None,
        seed: int | None = None,
        sysid: int | None = None,
        extra_args: Sequence[str] = (),
        client_port: int | None = None,
        ready_timeout_s: float = 90.0,
        stop_timeout_s: float = 10.0,
        command: Sequence[str] | None = None,
        env: dict[str, str] | None = None,
    ) -> None:
        self.profile = profile
        self.clock = clock
        self.speed = speed
        self.seed = seed
        self.sysid = sysid
        self.extra_args = list(extra_args)
        self.client_port = client_port or free_udp_port()
        self._bind_port = free_udp_port()
        self.ready_timeout_s = ready_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.command = list(command) if command is not None else [sys.executable, "-m", "simplant"]
        self.env = env
        self.proc: subprocess.Popen[bytes] | None = None
        self.ready: dict[str, str] = {}
        self.ready_line = ""
        self.vehicle_port = 0
        self.returncode: int | None = None
        self._stderr_file: Any = None

    # ------------------------------------------------------------------ URLs
    @property
    def client_url(self) -> str:
        return f"udpin:127.0.0.1:{self.client_port}"

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self.client_port}"

    @property
    def service_url(self) -> str:
        return f"udp://127.0.0.1:{self.client_port}"

    @property
    def vehicle_addr(self) -> tuple[str, int]:
        return ("127.0.0.1", self.vehicle_port)

    @property
    def args(self) -> list[str]:
        a = [*self.command, "serve", "--profile", self.profile, "--clock", self.clock,
             "--bind", f"127.0.0.1:{self._bind_port}", "--mavlink", f"udp://127.0.0.1:{self.client_port}"]
        if self.speed is not None:
            a += ["--speed", str(self.speed)]
        if self.seed is not None:
            a += ["--seed", str(self.seed)]
        if self.sysid is not None:
            a += ["--sysid", str(self.sysid)]
        return a + self.extra_args

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> SimplantProcess:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        if self.env:
            env.update(self.env)
        self._stderr_file = tempfile.TemporaryFile()  # noqa: SIM115 - lives as long as the process
        self.proc = subprocess.Popen(
            self.args, stdout=subprocess.PIPE, stderr=self._stderr_file, stdin=subprocess.DEVNULL, env=env,
            cwd=str(REPO),
        )
        assert self.proc.stdout is not None
        os.set_blocking(self.proc.stdout.fileno(), False)
        deadline = time.monotonic() + self.ready_timeout_s
        buf = b""
        while True:
            try:
                chunk = self.proc.stdout.read()
            except BlockingIOError:  # pragma: no cover
                chunk = None
            if chunk:
                buf += chunk
            if b"\n" in buf:
                line = buf.split(b"\n", 1)[0].decode(errors="replace").strip()
                if line.startswith("simplant ready"):
                    self.ready_line = line
                    self.ready = _parse_ready(line)
                    self.vehicle_port = int(self.ready["bind"].rpartition(":")[2])
                    return self
                self._fail(f"unexpected first stdout line {line!r}")
            if self.proc.poll() is not None:
                self._fail(f"simplant exited with {self.proc.returncode} before it was ready")
            if time.monotonic() > deadline:
                self._fail(f"simplant not ready after {self.ready_timeout_s:.0f} s")
            time.sleep(0.02)

    def _fail(self, why: str) -> None:
        self.stop()
        raise SimplantError(f"{why}\n--- simplant stderr ---\n{self.stderr_text()}")

    def stderr_text(self) -> str:
        f = self._stderr_file
        if f is None:
            return ""
        try:
            f.flush()
            f.seek(0)
            return f.read().decode(errors="replace")
        except (OSError, ValueError):
            return ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> int | None:
        """SIGTERM, wait (kill after ``stop_timeout_s``); returns the exit code."""
        p = self.proc
        if p is None:
            return self.returncode
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.returncode = p.returncode
        if p.stdout is not None:
            p.stdout.close()
        return self.returncode

    def __enter__(self) -> SimplantProcess:
        return self.start()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.stop()
        if exc_type is not None:
            sys.stderr.write(f"--- simplant stderr ({' '.join(self.args)}) ---\n{self.stderr_text()}\n")
        if self._stderr_file is not None:
            self._stderr_file.close()
            self._stderr_file = None


# ---------------------------------------------------------------------- pymavlink helpers
def pymavlink_connection(url: str, source_system: int = 255, source_component: int = 190) -> Any:
    """A pymavlink connection speaking MAVLink 2 (common dialect)."""
    from pymavlink import mavutil

    mavutil.set_dialect("common")
    conn = mavutil.mavlink_connection(url, source_system=source_system, source_component=source_component,
                                      dialect="common")
    return conn


def wait_heartbeat(conn: Any, timeout_s: float = 10.0) -> Any:
    """Wait for the autopilot's first HEARTBEAT (sets the connection's target system/component), then
    answer with a GCS HEARTBEAT so that the vehicle latches onto this client as its peer."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if m is not None and m.get_srcComponent() == 1:
            conn.target_system = m.get_srcSystem()
            conn.target_component = m.get_srcComponent()
            conn.mav.heartbeat_send(6, 8, 0, 0, 0)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
            return m
    raise TimeoutError("no HEARTBEAT from the vehicle")


class LockstepDriver:
    """Drives a lockstep vehicle through a pymavlink connection.

    The vehicle waits at each frame ``t_k`` (after its SYSTEM_TIME marker) until it is granted.
    ``step(send)`` answers the current frame -- ``send(t_k)`` (for example a setpoint stamped ``t_k``,
    itself a grant) or a SYSTEM_TIME grant when ``send`` is None -- then waits for the next frame and
    returns ``(t_us, messages)``; that frame stays unanswered until the next ``step``, so commands sent
    in between are handled while the vehicle waits (their COMMAND_ACKs come back at once).
    """

    def __init__(self, conn: Any) -> None:
        self.conn = conn
        self.t_us = -1
        self._answered = True

    def _next_frame(self, timeout_s: float) -> tuple[int, list[Any]]:
        msgs: list[Any] = []
        deadline = time.monotonic() + timeout_s
        while True:
            m = self.conn.recv_match(blocking=True, timeout=max(0.01, deadline - time.monotonic()))
            if m is None:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no lockstep frame marker after t={self.t_us} us")
                continue
            if m.get_type() == "SYSTEM_TIME" and m.time_unix_usec == 0:
                t = m.time_boot_ms * 1000
                if t <= self.t_us:  # a marker re-sent while the vehicle waits (once per wall second)
                    if t == self.t_us and self._answered:  # our answer got lost: grant again
                        self.conn.mav.system_time_send(0, t // 1000)
                    continue
                self.t_us = t
                self._answered = False
                return t, msgs
            msgs.append(m)

    def grant(self) -> None:
        self.conn.mav.system_time_send(0, self.t_us // 1000)
        self._answered = True

    def step(self, send: Callable[[int], Any] | None = None, timeout_s: float = 10.0) -> tuple[int, list[Any]]:
        if self.t_us >= 0 and not self._answered:
            if send is None:
                self.grant()
            else:
                send(self.t_us)
                self._answered = True
        return self._next_frame(timeout_s)

    def run(self, duration_s: float, send: Callable[[int], Any] | None = None,
            on_frame: Callable[[int, list[Any]], Any] | None = None) -> int:
        """Step for ``duration_s`` of simulation time; returns the time of the last frame (unanswered)."""
        t0 = None
        while True:
            t, msgs = self.step(send)
            if on_frame is not None:
                on_frame(t, msgs)
            if t0 is None:
                t0 = t
            elif t - t0 >= duration_s * 1e6 - 1:
                return t


def command_long(conn: Any, command: int, *params: float, timeout_s: float = 5.0, n_acks: int = 1,
                 pump: Callable[[], Any] | None = None) -> list[Any]:
    """Send COMMAND_LONG and return its ``n_acks`` COMMAND_ACKs (other messages are dropped)."""
    p = [*params, *([0.0] * (7 - len(params)))]
    conn.mav.command_long_send(conn.target_system, conn.target_component, command, 0, *p[:7])
    acks: list[Any] = []
    deadline = time.monotonic() + timeout_s
    while len(acks) < n_acks and time.monotonic() < deadline:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == command:
            acks.append(m)
        elif pump is not None:
            pump()
    if len(acks) < n_acks:
        raise TimeoutError(f"{len(acks)}/{n_acks} COMMAND_ACK for command {command}")
    return acks


__all__ = [
    "POS_ONLY_MASK",
    "LockstepDriver",
    "SimplantError",
    "SimplantProcess",
    "command_long",
    "free_udp_port",
    "lockstep_takeoff_offboard",
    "position_sender",
    "pymavlink_connection",
    "wait_heartbeat",
]


# ---------------------------------------------------------------------- lockstep flight helpers
POS_ONLY_MASK = 0b110111111000
"""SET_POSITION_TARGET_LOCAL_NED type_mask: position + yaw (velocity, acceleration, yaw rate ignored)."""


def position_sender(conn: Any, target: Callable[[], tuple[float, float, float]], yaw_rad: float = 0.0
                    ) -> Callable[[int], None]:
    """A ``send(t_us)`` for :class:`LockstepDriver` streaming ``target()`` as a position setpoint stamped
    ``t_us`` (the grant of that frame)."""

    def send(t_us: int) -> None:
        x, y, z = target()
        conn.mav.set_position_target_local_ned_send(
            t_us // 1000, conn.target_system, conn.target_component, 1, POS_ONLY_MASK,
            x, y, z, 0, 0, 0, 0, 0, 0, yaw_rad, 0,
        )

    return send


def lockstep_takeoff_offboard(conn: Any, drv: LockstepDriver, z_m: float = -1.0, settle_s: float = 6.0,
                              ) -> Callable[[int], None]:
    """From boot: stream a position setpoint, switch to OFFBOARD, arm after the preflight delay, climb to
    ``z_m`` and settle.  Returns the sender (keep calling ``drv.step(sender)`` to hold)."""
    conn.target_system = conn.target_system or 1
    conn.target_component = conn.target_component or 1
    send = position_sender(conn, lambda: (0.0, 0.0, z_m))
    if drv.t_us < 0:
        drv.step()
    drv.run(2.5, send)
    acks = command_long(conn, 176, 1, 6, 0, n_acks=2)
    assert [a.result for a in acks] == [0, 0], acks
    acks = command_long(conn, 400, 1.0)
    assert acks[0].result == 0, acks
    drv.run(settle_s, send)
    return send


# ---------------------------------------------------------------- the real MAVSDK as the client


@contextlib.asynccontextmanager
async def mavsdk_autopilot(sp: SimplantProcess, timeout_s: float = 20.0) -> AsyncIterator[Any]:
    """The real MAVSDK (4.x) as a ground station on ``sp.mavsdk_url``: yields the first autopilot it finds
    (a ``mavsdk.asyncio`` System; AssertionError when none answers within ``timeout_s``)."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(sp.mavsdk_url)
        system = await sdk.first_autopilot(timeout_s=timeout_s)
        assert system is not None, "MAVSDK found no autopilot"
        yield system


async def first(gen: AsyncIterator[Any], pred: Callable[[Any], bool] = lambda x: True,
                timeout_s: float = 10.0) -> Any:
    """The first item of a MAVSDK subscription that satisfies ``pred`` (None if it ends first);
    asyncio.TimeoutError after ``timeout_s``; the subscription is closed either way."""
    async def run() -> Any:
        async for x in gen:
            if pred(x):
                return x
        return None

    try:
        return await asyncio.wait_for(run(), timeout_s)
    finally:
        await gen.aclose()  # type: ignore[attr-defined]
