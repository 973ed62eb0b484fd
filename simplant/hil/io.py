"""The HIL bridge's I/O: the link to PX4 (TCP listen / connect, serial) and the lockstep and realtime loops.

PX4 SITL's simulator_mavlink *connects* to the simulator's TCP port 4560 (+ instance), so a PX4 SITL is
served with ``--listen tcp://:4560`` (the default); ``--connect`` is for a peer that listens (a relay, a
test).  A Pixhawk in HITL (SYS_HITL 1) talks over its USB serial port: ``--serial /dev/ttyACM0:921600``,
realtime.  The wall clock (``time.monotonic``) only paces: it never enters the simulation, whose one clock is
the plant's ``t_us``.
"""

from __future__ import annotations

import select
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TextIO

from ..server.clock import SPIN_BACKOFF_FRAMES, default_spin_s
from .bridge import HilBridge, HilConfig, HilError

__all__ = ["HilLink", "LinkSpec", "PeerClosed", "RunResult", "open_link", "parse_link", "run"]

STALL_WARN_S = 5.0
"""Lockstep: print that the simulation waits after this long without PX4's answer (then every time as long)."""
HOLD_WARN_S = 0.5
"""Realtime: print that the last actuator values are held after this long without a new message."""


class PeerClosed(ConnectionError):
    """PX4 closed the link."""


@dataclass(frozen=True)
class LinkSpec:
    kind: str  # "listen" | "connect" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial {self.device}:{self.baud}"
        return f"{self.kind} tcp://{self.host}:{self.port}"


def parse_link(listen: str | None = None, connect: str | None = None, serial: str | None = None) -> LinkSpec:
    """``--listen tcp://[HOST]:PORT`` | ``--connect tcp://HOST:PORT`` | ``--serial DEV:BAUD`` (one of them;
    none = listen on tcp://127.0.0.1:4560).  Errors are one-line :class:`HilError`."""
    given = [(k, v) for k, v in (("listen", listen), ("connect", connect), ("serial", serial)) if v]
    if len(given) > 1:
        raise HilError("give one of --listen, --connect, --serial")
    if not given:
        return LinkSpec("listen", "127.0.0.1", 4560)
    kind, v = given[0]
    if kind == "serial":
        dev, sep, baud = v.rpartition(":")
        if not sep or not dev or not baud.isdigit() or int(baud) <= 0:
            raise HilError(f"--serial expects DEVICE:BAUD (e.g. /dev/ttyACM0:921600), got {v!r}")
        return LinkSpec("serial", device=dev, baud=int(baud))
    if not v.startswith("tcp://"):
        raise HilError(f"--{kind} expects tcp://HOST:PORT (PX4's simulator link is TCP), got {v!r}")
    host, sep, port = v[6:].rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) < 65536 or (kind == "connect" and not host):
        raise HilError(f"--{kind} expects tcp://HOST:PORT with a port 0..65535, got {v!r}")
    return LinkSpec(kind, host or ("0.0.0.0" if kind == "listen" else ""), int(port))


class HilLink:
    """A byte stream to PX4 (a connected TCP socket or a serial port).  A socket stays in blocking mode and
    its receive timeout is the kernel's (``SO_RCVTIMEO``): one system call per receive, none to poll first."""

    def __init__(self, spec: LinkSpec, sock: socket.socket | None = None, port: Any = None) -> None:
        self.spec = spec
        self.sock = sock
        self.port = port
        self.fd = sock.fileno() if sock is not None else port.fileno()
        self._rcvtimeo_s = -1.0

    def send(self, data: bytes) -> None:
        if self.sock is not None:
            try:
                self.sock.sendall(data)
            except OSError as e:
                raise PeerClosed(f"sending to PX4 failed: {e}") from None
        else:
            self.port.write(data)

    def recv(self, timeout_s: float) -> bytes:
        """What arrived within ``timeout_s`` (b"" if nothing); :class:`PeerClosed` at end of stream."""
        if self.sock is None:
            r, _, _ = select.select([self.fd], [], [], max(0.0, timeout_s))
            return self.port.read(self.port.in_waiting or 1) if r else b""
        if timeout_s <= 0.0:
            return self.recv_nowait()
        if timeout_s != self._rcvtimeo_s:
            us = max(1, round(timeout_s * 1e6))
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _TIMEVAL.pack(us // 1_000_000, us % 1_000_000))
            self._rcvtimeo_s = timeout_s
        return self._recv(0)  # b"" when the receive timeout expired

    def recv_nowait(self) -> bytes:
        """What has arrived (b"" if nothing), without waiting."""
        if self.sock is None:
            n = self.port.in_waiting
            return self.port.read(n) if n else b""
        return self._recv(socket.MSG_DONTWAIT)

    def _recv(self, flags: int) -> bytes:
        """One recv on the socket: b"" if nothing came (timeout or would block); PeerClosed when PX4 closed the
        connection or the socket failed."""
        assert self.sock is not None
        try:
            data = self.sock.recv(65536, flags)
        except BlockingIOError:
            return b""
        except OSError as e:
            raise PeerClosed(f"PX4 link failed: {e}") from None
        if not data:
            raise PeerClosed("PX4 closed the connection")
        return data

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        if self.port is not None:
            self.port.close()


_TIMEVAL = struct.Struct("@ll")
"""``struct timeval`` (seconds, microseconds) for ``SO_RCVTIMEO``."""


def open_link(spec: LinkSpec, *, on_listening: Callable[[str, int], None] | None = None,
              timeout_s: float | None = None) -> HilLink:
    """Open the link: listen and accept one PX4, connect (retrying until ``timeout_s``), or open the serial
    port.  ``on_listening(host, port)`` is called once the listening socket is bound (port 0 -> the real one)."""
    if spec.kind == "serial":
        try:
            import serial  # pyserial
        except ImportError:
            raise HilError("--serial needs pyserial (pip install pyserial)") from None
        try:
            port = serial.Serial(spec.device, spec.baud, timeout=0)
        except (serial.SerialException, OSError, ValueError) as e:
            raise HilError(f"cannot open serial port {spec.device}: {str(e).splitlines()[0]}") from None
        return HilLink(spec, port=port)
    if spec.kind == "listen":
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            srv.bind((spec.host, spec.port))
        except OSError as e:
            srv.close()
            raise HilError(f"cannot listen on tcp://{spec.host}:{spec.port}: {e.strerror or e}") from None
        srv.listen(1)
        if on_listening is not None:
            on_listening(*srv.getsockname()[:2])
        if timeout_s is not None:
            srv.settimeout(timeout_s)
        try:
            sock, _ = srv.accept()
        except TimeoutError:
            host, port = srv.getsockname()[:2]
            raise HilError(f"no PX4 connected to tcp://{host}:{port} within {timeout_s:g} s") from None
        finally:
            srv.close()
    else:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            try:
                sock = socket.create_connection((spec.host, spec.port), timeout=5.0)
                break
            except OSError as e:
                if deadline is not None and time.monotonic() > deadline:
                    raise HilError(f"cannot connect to tcp://{spec.host}:{spec.port}: {e.strerror or e}") from None
                time.sleep(0.2)
    sock.settimeout(None)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return HilLink(spec, sock=sock)


@dataclass
class RunResult:
    sim_time_s: float
    wall_time_s: float
    steps: int
    freewheel_steps: int
    stalls: int
    reason: str

    @property
    def rtf(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else float("inf")


def run(bridge: HilBridge, link: HilLink, *, duration_s: float | None = None, speed: float = 1.0,
        freewheel_wait_s: float | None = None, log: TextIO | None = None,
        on_step: Callable[[HilBridge], None] | None = None) -> RunResult:
    """Fly until ``duration_s`` of simulation time (None: until PX4 closes the link).

    Lockstep (``bridge.lockstep``): each step's sensors go out, then the loop waits for PX4's
    HIL_ACTUATOR_CONTROLS for them and only then advances; while PX4 has not answered yet (its boot,
    the freewheeling period) a step that gets no answer within ``freewheel_wait_s`` (default: one IMU
    period of real time over ``speed``) is simulated anyway.  A PX4 that stops answering later is waited
    for, with a message every :data:`STALL_WARN_S`, and time never advances on its own.  Realtime: one
    step per IMU period of wall time over ``speed``; the last actuator values are held when none come."""
    log = log if log is not None else sys.stderr
    dt_wall = bridge.imu_dt_us * 1e-6 / speed
    fw_wait = dt_wall if freewheel_wait_s is None else freewheel_wait_s
    end_us = None if duration_s is None else round(duration_s * 1e6)
    t0_us = bridge.t_us
    wall0 = time.monotonic()
    steps = freewheel = stalls = 0
    reason = "duration"
    next_wall = wall0
    last_act_wall = wall0
    holding = False
    spin_s = default_spin_s()  # poll before blocking, as simplant's own lockstep loop (server.clock)
    backoff = 0
    try:
        while end_us is None or bridge.t_us - t0_us < end_us:
            link.send(bridge.sensor_frame())
            if bridge.lockstep:
                if not bridge.peer_answered:
                    deadline = time.monotonic() + fw_wait
                    while not bridge.granted:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            break
                        bridge.receive(link.recv(left))
                    if not bridge.granted:
                        freewheel += 1
                        bridge.advance()  # freewheeling: PX4 has not answered its first sensors yet
                        steps += 1
                        continue
                if spin_s > 0.0 and backoff == 0 and not bridge.granted:
                    spin_end = time.perf_counter() + spin_s
                    while not bridge.granted and time.perf_counter() < spin_end:
                        data = link.recv_nowait()
                        if data:
                            bridge.receive(data)
                    if not bridge.granted:
                        backoff = SPIN_BACKOFF_FRAMES
                elif backoff:
                    backoff -= 1
                waited = time.monotonic()
                warned_at = waited
                while not bridge.granted:
                    bridge.receive(link.recv(1.0))
                    now = time.monotonic()
                    if not bridge.granted and now - warned_at >= STALL_WARN_S:
                        stalls += 1
                        warned_at = now
                        log.write(f"simplant hil: lockstep: waiting {now - waited:.0f} s for PX4's "
                                  f"HIL_ACTUATOR_CONTROLS for the sensors at t={bridge.sensor_t_us / 1e6:.3f} s; "
                                  "simulation time holds (PX4 stopped answering?)\n")
                        log.flush()
            else:
                next_wall += dt_wall
                n_before = bridge.counters.actuator_msgs
                while True:
                    left = next_wall - time.monotonic()
                    data = link.recv(max(0.0, left))
                    if data:
                        bridge.receive(data)
                    if left <= 0:
                        break
                now = time.monotonic()
                if bridge.counters.actuator_msgs != n_before:
                    last_act_wall = now
                    if holding:
                        log.write(f"simplant hil: realtime: PX4's actuator messages are back at t={bridge.t_us / 1e6:.3f} s\n")
                        holding = False
                elif not holding and now - last_act_wall >= HOLD_WARN_S:
                    holding = True
                    stalls += 1
                    log.write(f"simplant hil: realtime: no HIL_ACTUATOR_CONTROLS for {now - last_act_wall:.1f} s; "
                              f"holding the last actuator values {[round(float(u), 3) for u in bridge.u]} "
                              f"from t={bridge.t_us / 1e6:.3f} s\n")
                    log.flush()
                if now - next_wall > 1.0:  # far behind (a pause): do not try to catch up
                    next_wall = now
            bridge.advance()
            steps += 1
            if on_step is not None:
                on_step(bridge)
    except PeerClosed as e:
        reason = f"{e} at t={bridge.t_us / 1e6:.3f} s"
        if duration_s is not None:
            log.write(f"simplant hil: {reason}\n")
    return RunResult((bridge.t_us - t0_us) * 1e-6, time.monotonic() - wall0, steps, freewheel, stalls, reason)


def serve_hil(config: HilConfig, spec: LinkSpec, *, duration_s: float | None = None, speed: float = 1.0,
              freewheel_wait_s: float | None = None, accept_timeout_s: float | None = None,
              out: TextIO | None = None) -> RunResult:
    """``simplant hil``: build the bridge, open the link (prints a ready line when listening), fly."""
    out = out if out is not None else sys.stdout
    bridge = HilBridge(config)

    def ready(host: str, port: int) -> None:
        out.write(f"simplant hil ready listen=tcp://{host}:{port} profile={bridge.profile.name} "
                  f"clock={'lockstep' if bridge.lockstep else 'realtime'} imu_hz={bridge.hil.imu_rate_hz:g}\n")
        out.flush()

    link = open_link(spec, on_listening=ready, timeout_s=accept_timeout_s)
    if spec.kind != "listen":
        out.write(f"simplant hil ready {spec} profile={bridge.profile.name} "
                  f"clock={'lockstep' if bridge.lockstep else 'realtime'}\n")
        out.flush()
    cpu0 = time.process_time()
    try:
        res = run(bridge, link, duration_s=duration_s, speed=speed, freewheel_wait_s=freewheel_wait_s)
    finally:
        link.close()
    cpu_s = time.process_time() - cpu0
    out.write(f"simplant hil done sim_s={res.sim_time_s:.3f} wall_s={res.wall_time_s:.3f} rtf={res.rtf:.2f} "
              f"cpu_s={cpu_s:.3f} "
              f"steps={res.steps} freewheel={res.freewheel_steps} actuator_msgs={bridge.counters.actuator_msgs} "
              f"reason={res.reason.replace(' ', '_')}\n")
    out.flush()
    return res
