"""A small stand-in for PX4's side of the simulator MAVLink API (tests and bench/hil_lockstep.py only).

It does what PX4 v1.17's simulator_mavlink does on the wire, decoding and encoding with pymavlink (not with
simplant's codec, so the bridge's messages are checked against the MAVLink definitions): connects to the
simulator's TCP port, sends a HEARTBEAT and COMMAND_LONG SET_MESSAGE_INTERVAL(HIL_STATE_QUATERNION, 5000 us),
and answers every HIL_SENSOR (id 0) with one HIL_ACTUATOR_CONTROLS stamped with that sensor's ``time_usec``
(mode = custom | armed, flags = lockstep), its controls in PX4's output order.

Its flight code is deliberately simple and knows only what PX4 would: the printed parameters
(``simplant.hil.params.px4_params``: CA_ROTOR geometry in output order, MPC_THR_HOVER, THR_MDL_FAC) and the
vehicle's mass and inertia.  Attitude: level and mag yaw from the first 0.2 s at rest, then gyro integration.
Altitude: baro (ISA) + accelerometer complementary filter.  Horizontal: HIL_GPS position and velocity.
Control: a geometric attitude law (Lee et al. 2010) under PD position loops; thrust + torques allocated with
the pseudo-inverse of the effectiveness from the CA_ROTOR parameters and mapped to the 0..1 outputs through
PX4's thrust model ``s = (1 - f) u + f u^2``.  Plain floats (no numpy in the loop) so the bench measures the
bridge rather than the stand-in.
"""

from __future__ import annotations

import math
import socket
import struct
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
from fastcrc import crc16

from firmware_profiles import load_profile
from firmware_profiles.frames import geodetic_to_ned
from firmware_profiles.mavlink_wire import dialect as mavlink
from firmware_profiles.schema import GRAVITY_M_S2
from simplant.hil.params import px4_params
from simplant.hil.sensors import Home, isa_altitude_m

G = GRAVITY_M_S2


@dataclass
class Received:
    sensors: list = field(default_factory=list)
    gps: list = field(default_factory=list)
    states: list = field(default_factory=list)
    other: list = field(default_factory=list)


def _quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _dcm(q):
    w, x, y, z = q
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


class Px4StandIn:
    """``altitude_m(t_s)`` is the altitude setpoint (m above the start); ``stop_answering_after_s``: stop
    sending actuator messages from that sensor time on (the connection stays open); ``answer_from_s``: send
    none before that sensor time (PX4 booting: the simulator's freewheeling period)."""

    def __init__(self, profile: str, altitude_m=lambda t: 1.0, *, stop_answering_after_s: float | None = None,
                 answer_from_s: float = 0.0, record: bool = True, home: Home | None = None) -> None:
        p = load_profile(profile)
        params = {pv.name: pv.value for pv in px4_params(p)}
        self.n = int(params["CA_ROTOR_COUNT"])
        self.mass = p.vehicle.mass_kg
        self.J = [float(p.vehicle.inertia[i, i]) for i in range(3)]
        hover = params["MPC_THR_HOVER"]
        self.fac = params.get("THR_MDL_FAC", 0.0)
        self.t_max_rotor = self.mass * G / (self.n * hover)
        B = np.zeros((4, self.n))
        for j in range(self.n):
            px, py, km = params[f"CA_ROTOR{j}_PX"], params[f"CA_ROTOR{j}_PY"], params[f"CA_ROTOR{j}_KM"]
            B[:, j] = (1.0, -py, px, km)
        self.pinv = [tuple(float(v) for v in row) for row in np.linalg.pinv(B)]
        self.home = home or Home()
        self.altitude_m = altitude_m
        self.stop_after_us = None if stop_answering_after_s is None else round(stop_answering_after_s * 1e6)
        self.answer_from_us = round(answer_from_s * 1e6)  # a PX4 still booting: no actuator messages before
        self.record = record
        self.rx = Received()
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.sent_actuators = 0
        self.sock: socket.socket | None = None
        # estimator / controller state
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.t_prev_us = None
        self.init_acc = [0.0, 0.0, 0.0]
        self.init_mag = [0.0, 0.0, 0.0]
        self.init_n = 0
        self.baro_alt0: float | None = None
        self.baro_sum = 0.0
        self.baro_n = 0
        self.baro_alt = 0.0
        self.h = 0.0
        self.vh = 0.0
        self.pos_ne = (0.0, 0.0)
        self.vel_ne = (0.0, 0.0)
        self.gains = dict(kr=36.0, kw=9.0, kz=4.0, kvz=2.8, kxy=1.5, kvxy=2.0)

    # ---------------------------------------------------------------------------------------------- wire
    def connect(self, host: str, port: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.sock = socket.create_connection((host, port), timeout=5.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self.sock.settimeout(None)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        hb = self.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
        cmd = self.mav.command_long_encode(0, 0, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                           mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 5000, 0, 0, 0, 0, 0)
        self.sock.sendall(hb.pack(self.mav) + cmd.pack(self.mav))

    def run(self, timeout_s: float = 120.0) -> None:
        """Answer until the simulator closes the connection.  With ``record`` every frame is decoded by
        pymavlink's parser; without (the bench) a lean splitter checks the CRC and unpacks HIL_SENSOR and
        HIL_GPS with pymavlink's generated formats (PX4's own C parser costs next to nothing either)."""
        assert self.sock is not None
        self.sock.settimeout(timeout_s)
        buf = bytearray()
        try:
            while True:
                try:
                    data = self.sock.recv(65536)
                except (ConnectionResetError, TimeoutError):
                    break
                if not data:
                    break
                out = []
                msgs = self.mav.parse_buffer(data) or () if self.record else _fast_frames(buf, data)
                for m in msgs:
                    reply = self.on_message(m)
                    if reply is not None:
                        out.append(reply)
                if out:
                    try:
                        self.sock.sendall(b"".join(out))
                    except OSError:
                        break
        finally:
            self.sock.close()

    def on_message(self, m) -> bytes | None:
        mid = m.get_msgId() if self.record else m.msgid
        if mid == mavlink.MAVLINK_MSG_ID_HIL_SENSOR:
            if self.record:
                self.rx.sensors.append(m)
            u = self.step(m)
            if self.stop_after_us is not None and m.time_usec >= self.stop_after_us:
                return None
            if m.time_usec < self.answer_from_us:
                return None
            controls = list(u) + [0.0] * (16 - self.n)
            self.sent_actuators += 1
            mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            flags = mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
            if not self.record:
                return _fast_actuators(self.sent_actuators & 0xFF, m.time_usec, controls, mode, flags)
            msg = self.mav.hil_actuator_controls_encode(m.time_usec, controls, mode, flags)
            return msg.pack(self.mav)
        if mid == mavlink.MAVLINK_MSG_ID_HIL_GPS:
            if self.record:
                self.rx.gps.append(m)
            n, e, _ = geodetic_to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, self.home.lat_deg, self.home.lon_deg,
                                      self.home.alt_amsl_m)
            self.pos_ne = (n, e)
            self.vel_ne = (m.vn * 0.01, m.ve * 0.01)
        elif mid == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
            if self.record:
                self.rx.states.append(m)
        elif self.record:
            self.rx.other.append(m)
        return None

    # ---------------------------------------------------------------------------------------------- flight code
    def step(self, s) -> tuple[float, ...]:
        t = s.time_usec
        dt = 0.0 if self.t_prev_us is None else (t - self.t_prev_us) * 1e-6
        self.t_prev_us = t
        baro = s.fields_updated & 0x1A00 == 0x1A00
        if baro:
            alt = isa_altitude_m(s.abs_pressure * 100.0)
            self.baro_alt = alt - (self.baro_alt0 or 0.0)
        if self.init_n < 50:  # 0.2 s at rest: level, heading and the baro's zero
            self.init_n += 1
            if baro:
                self.baro_sum += alt
                self.baro_n += 1
                self.baro_alt0 = self.baro_sum / self.baro_n
            for i, v in enumerate((s.xacc, s.yacc, s.zacc)):
                self.init_acc[i] += v
            for i, v in enumerate((s.xmag, s.ymag, s.zmag)):
                self.init_mag[i] += v
            ax, ay, az = self.init_acc
            roll = math.atan2(-ay, -az)
            pitch = math.atan2(ax, math.hypot(ay, az))
            mx, my, _ = self.init_mag
            dec = math.atan2(self.home.mag_ned_gauss[1], self.home.mag_ned_gauss[0])
            yaw = math.atan2(-my, mx) + dec
            cr, sr, cp, sp, cy, sy = (math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2),
                                      math.sin(pitch / 2), math.cos(yaw / 2), math.sin(yaw / 2))
            self.q = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                      cr * cp * sy - sr * sp * cy)
            return (0.0,) * self.n
        wx, wy, wz = s.xgyro, s.ygyro, s.zgyro
        ang = math.sqrt(wx * wx + wy * wy + wz * wz) * dt
        if ang > 0.0:
            k = math.sin(ang / 2) / (ang / dt)
            self.q = _quat_mul(self.q, (math.cos(ang / 2), wx * k, wy * k, wz * k))
        qw, qx, qy, qz = self.q
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        self.q = (qw / qn, qx / qn, qy / qn, qz / qn)
        R = _dcm(self.q)
        a_up = -(R[2][0] * s.xacc + R[2][1] * s.yacc + R[2][2] * s.zacc) - G
        err = self.baro_alt - self.h
        self.vh += (a_up + 1.0 * err) * dt
        self.h += (self.vh + 2.0 * err) * dt
        g = self.gains
        t_s = t * 1e-6
        h_sp = self.altitude_m(t_s)
        acc = (g["kxy"] * -self.pos_ne[0] - g["kvxy"] * self.vel_ne[0],
               g["kxy"] * -self.pos_ne[1] - g["kvxy"] * self.vel_ne[1],
               -(g["kz"] * (h_sp - self.h) - g["kvz"] * self.vh))
        lim = 3.0
        acc = (max(-lim, min(lim, acc[0])), max(-lim, min(lim, acc[1])), max(-lim, min(lim, acc[2])))
        F = (self.mass * acc[0], self.mass * acc[1], self.mass * (acc[2] - G))  # desired force, NED
        fn = math.sqrt(F[0] ** 2 + F[1] ** 2 + F[2] ** 2)
        b3 = (-F[0] / fn, -F[1] / fn, -F[2] / fn)  # desired body z (down) axis in NED
        c1 = (1.0, 0.0, 0.0)  # yaw 0
        b2 = (b3[1] * c1[2] - b3[2] * c1[1], b3[2] * c1[0] - b3[0] * c1[2], b3[0] * c1[1] - b3[1] * c1[0])
        n2 = math.sqrt(sum(v * v for v in b2))
        b2 = tuple(v / n2 for v in b2)
        b1 = (b2[1] * b3[2] - b2[2] * b3[1], b2[2] * b3[0] - b2[0] * b3[2], b2[0] * b3[1] - b2[1] * b3[0])
        Rd = ((b1[0], b2[0], b3[0]), (b1[1], b2[1], b3[1]), (b1[2], b2[2], b3[2]))
        # e_R = 1/2 vee(Rd^T R - R^T Rd)
        def m(i, j):  # (Rd^T R)[i][j]
            return Rd[0][i] * R[0][j] + Rd[1][i] * R[1][j] + Rd[2][i] * R[2][j]

        e = (0.5 * (m(2, 1) - m(1, 2)), 0.5 * (m(0, 2) - m(2, 0)), 0.5 * (m(1, 0) - m(0, 1)))
        tau = tuple(self.J[i] * (-g["kr"] * e[i] - g["kw"] * w) for i, w in enumerate((wx, wy, wz)))
        thrust = -(F[0] * R[0][2] + F[1] * R[1][2] + F[2] * R[2][2])
        wrench = (thrust, tau[0], tau[1], tau[2])
        u = []
        fac = self.fac
        w0, w1, w2, w3 = wrench
        for r0, r1, r2, r3 in self.pinv:
            f = r0 * w0 + r1 * w1 + r2 * w2 + r3 * w3
            sn = max(0.0, min(1.0, f / self.t_max_rotor))
            ui = sn if fac <= 0.0 else (-(1 - fac) + math.sqrt((1 - fac) ** 2 + 4 * fac * sn)) / (2 * fac)
            u.append(max(0.0, min(1.0, ui)))
        return tuple(u)


_FAST = {c.id: (c, struct.Struct(c.unpacker.format)) for c in (mavlink.MAVLink_hil_sensor_message,
                                                               mavlink.MAVLink_hil_gps_message)}
_ACT = mavlink.MAVLink_hil_actuator_controls_message
_ACT_ST = struct.Struct(_ACT.unpacker.format)


def _fast_frames(buf: bytearray, data: bytes) -> list:
    """MAVLink 2 frames of ``buf + data`` (the tail kept): HIL_SENSOR and HIL_GPS unpacked, others skipped."""
    buf += data
    out = []
    i, n = 0, len(buf)
    while i + 12 <= n:
        if buf[i] != 0xFD:
            i += 1
            continue
        plen = buf[i + 1]
        end = i + 12 + plen
        if end > n:
            break
        msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
        cls = _FAST.get(msgid)
        if cls is not None:
            c, st = cls
            crc = crc16.mcrf4xx(bytes(buf[i + 1:end - 2]) + bytes((c.crc_extra,)), 0xFFFF)
            if crc == buf[end - 2] | (buf[end - 1] << 8):
                payload = bytes(buf[i + 10:end - 2]).ljust(st.size, b"\0")
                out.append(SimpleNamespace(msgid=msgid, **dict(zip(c.ordered_fieldnames, st.unpack(payload)))))
        i = end
    del buf[:i]
    return out


def _fast_actuators(seq: int, time_usec: int, controls: list, mode: int, flags: int) -> bytes:
    payload = _ACT_ST.pack(time_usec, flags, *controls, mode)
    body = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, 1, 1, _ACT.id & 0xFFFF, _ACT.id >> 16) + payload
    return body + struct.pack("<H", crc16.mcrf4xx(body[1:] + bytes((_ACT.crc_extra,)), 0xFFFF))


@dataclass
class Flight:
    bridge: object
    standin: Px4StandIn
    result: object
    truth: list  # per step: (t_us, state bytes)
    log: str


def fly(profile: str, duration_s: float, altitude_m=lambda t: 1.0, *, seed: int = 0, lockstep: bool = True,
        stop_answering_after_s: float | None = None, freewheel_wait_s: float = 30.0, record: bool = True,
        keep_truth: bool = True) -> Flight:
    """The bridge (in a thread, listening on a free port) flown by the stand-in (this thread)."""
    import io
    import queue
    import threading

    from simplant.hil import HilBridge, HilConfig
    from simplant.hil.io import LinkSpec, open_link, run

    bridge = HilBridge(HilConfig(profile=profile, seed=seed, lockstep=lockstep))
    port_q: queue.Queue = queue.Queue()
    out: dict = {}
    truth: list = []
    log = io.StringIO()

    def on_step(b) -> None:
        if keep_truth:
            truth.append((b.t_us, b.truth_bytes()))

    def serve() -> None:
        try:
            link = open_link(LinkSpec("listen", "127.0.0.1", 0), on_listening=lambda h, p: port_q.put(p),
                             timeout_s=60.0)
            try:
                out["result"] = run(bridge, link, duration_s=duration_s, freewheel_wait_s=freewheel_wait_s, log=log,
                                    on_step=on_step)
            finally:
                link.close()
        except BaseException as e:  # reported by the caller
            out["error"] = e
            port_q.put(None)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    port = port_q.get(timeout=60.0)
    if port is None:
        raise out["error"]
    standin = Px4StandIn(profile, altitude_m, stop_answering_after_s=stop_answering_after_s, record=record)
    standin.connect("127.0.0.1", port)
    standin.run()
    th.join(timeout=60.0)
    if "error" in out:
        raise out["error"]
    return Flight(bridge, standin, out.get("result"), truth, log.getvalue())
