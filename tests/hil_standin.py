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

import numpy as np
from fastcrc import crc16
from numba import njit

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


# flight-code state vector of the kernel (float64): attitude, estimator and the last GPS fix
_Q, _T_PREV, _INIT_ACC, _INIT_MAG, _INIT_N = 0, 4, 5, 8, 11
_BARO_ALT0, _BARO_SUM, _BARO_N, _BARO_ALT, _H, _VH, _POS_NE, _VEL_NE = 12, 13, 14, 15, 16, 17, 18, 20
_N_STATE = 22
# constants: mass, inertia diagonal, thrust model factor, max rotor thrust, gains, declination
_MASS, _J, _FAC, _TMAX, _KR, _KW, _KZ, _KVZ, _KXY, _KVXY, _DEC = 0, 1, 4, 5, 6, 7, 8, 9, 10, 11, 12
_N_CONST = 13

_isa_altitude_m = njit(cache=True)(isa_altitude_m)


@njit(cache=True)
def flight_step(S, C, pinv, t_us, fields, xacc, yacc, zacc, xgyro, ygyro, zgyro, xmag, ymag, zmag,
                abs_pressure_hpa, h_sp, u_out):
    """One HIL_SENSOR of the stand-in's flight code: estimator and controller, motor outputs into ``u_out``.

    ``S`` is the state (layout ``_Q`` .. ``_VEL_NE``), ``C`` the constants, ``pinv`` the pseudo-inverse of
    the effectiveness (rotor x [thrust, roll, pitch, yaw]).  Plain scalar Python (``flight_step.py_func`` is
    the readable version, tested equal); compiled so the bench measures the bridge rather than the stand-in."""
    n = u_out.shape[0]
    dt = 0.0 if S[_T_PREV] < 0.0 else (t_us - S[_T_PREV]) * 1e-6
    S[_T_PREV] = t_us
    baro = (fields & 0x1A00) == 0x1A00
    alt = 0.0
    if baro:
        alt = _isa_altitude_m(abs_pressure_hpa * 100.0)
        alt0 = S[_BARO_ALT0]
        S[_BARO_ALT] = alt - (0.0 if math.isnan(alt0) else alt0)
    if S[_INIT_N] < 50:  # 0.2 s at rest: level, heading and the baro's zero
        S[_INIT_N] += 1
        if baro:
            S[_BARO_SUM] += alt
            S[_BARO_N] += 1
            S[_BARO_ALT0] = S[_BARO_SUM] / S[_BARO_N]
        S[_INIT_ACC] += xacc
        S[_INIT_ACC + 1] += yacc
        S[_INIT_ACC + 2] += zacc
        S[_INIT_MAG] += xmag
        S[_INIT_MAG + 1] += ymag
        S[_INIT_MAG + 2] += zmag
        ax, ay, az = S[_INIT_ACC], S[_INIT_ACC + 1], S[_INIT_ACC + 2]
        roll = math.atan2(-ay, -az)
        pitch = math.atan2(ax, math.sqrt(ay * ay + az * az))
        yaw = math.atan2(-S[_INIT_MAG + 1], S[_INIT_MAG]) + C[_DEC]
        cr, sr = math.cos(roll / 2), math.sin(roll / 2)
        cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        S[_Q] = cr * cp * cy + sr * sp * sy
        S[_Q + 1] = sr * cp * cy - cr * sp * sy
        S[_Q + 2] = cr * sp * cy + sr * cp * sy
        S[_Q + 3] = cr * cp * sy - sr * sp * cy
        for i in range(n):
            u_out[i] = 0.0
        return
    wx, wy, wz = xgyro, ygyro, zgyro
    qw, qx, qy, qz = S[_Q], S[_Q + 1], S[_Q + 2], S[_Q + 3]
    ang = math.sqrt(wx * wx + wy * wy + wz * wz) * dt
    if ang > 0.0:  # q <- q * exp(w dt / 2)
        k = math.sin(ang / 2) / (ang / dt)
        bw, bx, by, bz = math.cos(ang / 2), wx * k, wy * k, wz * k
        qw, qx, qy, qz = (qw * bw - qx * bx - qy * by - qz * bz, qw * bx + qx * bw + qy * bz - qz * by,
                          qw * by - qx * bz + qy * bw + qz * bx, qw * bz + qx * by - qy * bx + qz * bw)
    qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
    S[_Q], S[_Q + 1], S[_Q + 2], S[_Q + 3] = qw, qx, qy, qz
    # R = R_frd2ned(q)
    r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
    r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
    r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
    a_up = -(r20 * xacc + r21 * yacc + r22 * zacc) - G
    err = S[_BARO_ALT] - S[_H]
    S[_VH] += (a_up + 1.0 * err) * dt
    S[_H] += (S[_VH] + 2.0 * err) * dt
    lim = 3.0
    acc0 = max(-lim, min(lim, C[_KXY] * -S[_POS_NE] - C[_KVXY] * S[_VEL_NE]))
    acc1 = max(-lim, min(lim, C[_KXY] * -S[_POS_NE + 1] - C[_KVXY] * S[_VEL_NE + 1]))
    acc2 = max(-lim, min(lim, -(C[_KZ] * (h_sp - S[_H]) - C[_KVZ] * S[_VH])))
    m = C[_MASS]
    f0, f1, f2 = m * acc0, m * acc1, m * (acc2 - G)  # desired force, NED
    fn = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    b30, b31, b32 = -f0 / fn, -f1 / fn, -f2 / fn  # desired body z (down) axis in NED
    # b2 = b3 x c1 with c1 = (1, 0, 0) (yaw 0), normalized; b1 = b2 x b3
    b20, b21, b22 = 0.0, b32, -b31
    n2 = math.sqrt(b20 * b20 + b21 * b21 + b22 * b22)
    b20, b21, b22 = b20 / n2, b21 / n2, b22 / n2
    b10, b11, b12 = b21 * b32 - b22 * b31, b22 * b30 - b20 * b32, b20 * b31 - b21 * b30
    # Lee et al. (2010): e_R = 1/2 vee(Rd^T R - R^T Rd), Rd = [b1 b2 b3]; M_ij = (Rd^T R)_ij
    m01 = b10 * r01 + b11 * r11 + b12 * r21
    m02 = b10 * r02 + b11 * r12 + b12 * r22
    m10 = b20 * r00 + b21 * r10 + b22 * r20
    m12 = b20 * r02 + b21 * r12 + b22 * r22
    m20 = b30 * r00 + b31 * r10 + b32 * r20
    m21 = b30 * r01 + b31 * r11 + b32 * r21
    e0, e1, e2 = 0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01)
    tau0 = C[_J] * (-C[_KR] * e0 - C[_KW] * wx)
    tau1 = C[_J + 1] * (-C[_KR] * e1 - C[_KW] * wy)
    tau2 = C[_J + 2] * (-C[_KR] * e2 - C[_KW] * wz)
    thrust = -(f0 * r02 + f1 * r12 + f2 * r22)
    fac, t_max = C[_FAC], C[_TMAX]
    for i in range(n):  # allocation, then PX4's thrust model s = (1 - f) u + f u^2 inverted
        f = pinv[i, 0] * thrust + pinv[i, 1] * tau0 + pinv[i, 2] * tau1 + pinv[i, 3] * tau2
        sn = max(0.0, min(1.0, f / t_max))
        ui = sn if fac <= 0.0 else (-(1 - fac) + math.sqrt((1 - fac) * (1 - fac) + 4 * fac * sn)) / (2 * fac)
        u_out[i] = max(0.0, min(1.0, ui))


_ACT_ID = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_ACT_EXTRA_B = mavlink.MAVLink_hil_actuator_controls_message.crc_extra


@njit(cache=True)
def answer_frame(u, n_out, time_usec, flags, mode, seq, out):
    """HIL_ACTUATOR_CONTROLS from (sysid 1, compid 1): ``controls[i] = u[i]`` for the first outputs, 0 after,
    into ``out``; returns its length (the bytes pymavlink packs, tested)."""
    u32 = np.empty(16, np.uint32)
    f32 = u32.view(np.float32)
    for i in range(16):
        f32[i] = u[i] if i < n_out else 0.0
    o = 10
    for j in range(8):
        out[o + j] = (time_usec >> (8 * j)) & 0xFF
    o += 8
    for j in range(8):
        out[o + j] = (flags >> (8 * j)) & 0xFF
    o += 8
    for i in range(16):
        for j in range(4):
            out[o + j] = (u32[i] >> (8 * j)) & 0xFF
        o += 4
    out[o] = mode
    plen = o + 1 - 10
    while plen > 1 and out[10 + plen - 1] == 0:  # MAVLink 2 truncation
        plen -= 1
    out[0], out[1], out[2], out[3], out[4], out[5], out[6] = 0xFD, plen, 0, 0, seq & 0xFF, 1, 1
    out[7], out[8], out[9] = _ACT_ID & 0xFF, (_ACT_ID >> 8) & 0xFF, _ACT_ID >> 16
    end = 10 + plen
    crc = 0xFFFF
    for j in range(1, end + 1):
        b = _ACT_EXTRA_B if j == end else out[j]
        t = (b ^ crc) & 0xFF
        t = (t ^ (t << 4)) & 0xFF
        crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    out[end] = crc & 0xFF
    out[end + 1] = crc >> 8
    return end + 2


class Px4StandIn:
    """``altitude_m(t_s)`` is the altitude setpoint (m above the start); ``stop_answering_after_s``: stop
    sending actuator messages from that sensor time on (the connection stays open); ``answer_from_s``: send
    none before that sensor time (PX4 booting: the simulator's freewheeling period)."""

    def __init__(self, profile: str, altitude_m=lambda t: 1.0, *, stop_answering_after_s: float | None = None,
                 answer_from_s: float = 0.0, record: bool = True, home: Home | None = None) -> None:
        p = load_profile(profile)
        params = {pv.name: pv.value for pv in px4_params(p)}
        self.n = int(params["CA_ROTOR_COUNT"])
        hover = params["MPC_THR_HOVER"]
        mass = p.vehicle.mass_kg
        B = np.zeros((4, self.n))
        for j in range(self.n):
            px, py, km = params[f"CA_ROTOR{j}_PX"], params[f"CA_ROTOR{j}_PY"], params[f"CA_ROTOR{j}_KM"]
            B[:, j] = (1.0, -py, px, km)
        self.pinv = np.ascontiguousarray(np.linalg.pinv(B))
        self.home = home or Home()
        C = np.zeros(_N_CONST)
        C[_MASS] = mass
        C[_J:_J + 3] = [float(p.vehicle.inertia[i, i]) for i in range(3)]
        C[_FAC] = params.get("THR_MDL_FAC", 0.0)
        C[_TMAX] = mass * G / (self.n * hover)
        C[_KR], C[_KW], C[_KZ], C[_KVZ], C[_KXY], C[_KVXY] = 36.0, 9.0, 4.0, 2.8, 1.5, 2.0
        C[_DEC] = math.atan2(self.home.mag_ned_gauss[1], self.home.mag_ned_gauss[0])
        self.C = C
        self.S = np.zeros(_N_STATE)
        self.S[_Q] = 1.0
        self.S[_T_PREV] = -1.0
        self.S[_BARO_ALT0] = math.nan
        self.u = np.zeros(self.n)
        self._controls = [0.0] * 16
        self._out = np.zeros(10 + 81 + 2, dtype=np.uint8)
        self.altitude_m = altitude_m
        self.stop_after_us = None if stop_answering_after_s is None else round(stop_answering_after_s * 1e6)
        self.answer_from_us = round(answer_from_s * 1e6)  # a PX4 still booting: no actuator messages before
        self.record = record
        self.rx = Received()
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.sent_actuators = 0
        self.sock: socket.socket | None = None
        # load (or compile) the compiled flight code now, not in the first lockstep step: scratch state
        flight_step(self.S.copy(), C, self.pinv, 1, 0, 0.0, 0.0, -G, 0.0, 0.0, 0.0, 0.2, 0.0, 0.4, 1000.0, 0.0,
                    self.u.copy())
        answer_frame(self.u, self.n, 1, _FLAGS, _MODE, 0, self._out.copy())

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
        pymavlink's parser and the answer encoded by pymavlink; without (the bench) :func:`answer_frames`
        checks the CRC, unpacks HIL_SENSOR and HIL_GPS with pymavlink's generated formats and packs the
        answer with one precompiled struct (PX4's own C parser costs next to nothing either)."""
        assert self.sock is not None
        us = round(timeout_s * 1e6)  # the kernel's receive timeout: a blocking socket, one system call per read
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("@ll", us // 1_000_000, us % 1_000_000))
        recv, sendall = self.sock.recv, self.sock.sendall
        buf = bytearray()
        try:
            while True:
                try:
                    data = recv(65536)
                except (ConnectionResetError, TimeoutError, BlockingIOError):  # BlockingIOError: timed out
                    break
                if not data:
                    break
                if self.record:
                    out = [r for m in self.mav.parse_buffer(data) or () if (r := self.on_message(m)) is not None]
                    reply = b"".join(out)
                else:
                    if buf:
                        buf += data
                        data = bytes(buf)
                        buf.clear()
                    reply, used = self.answer_frames(data)
                    if used < len(data):
                        buf += data[used:]
                if reply:
                    try:
                        sendall(reply)
                    except OSError:
                        break
        finally:
            self.sock.close()

    def answer_frames(self, data: bytes) -> tuple[bytes, int]:
        """The lean wire path: the MAVLink 2 frames of ``data`` (HIL_SENSOR and HIL_GPS with a valid CRC used,
        others skipped) -> (the encoded answers, the bytes consumed; an incomplete last frame is left)."""
        out = b""
        i, n = 0, len(data)
        while i + 12 <= n:
            if data[i] != 0xFD:
                i += 1
                continue
            plen = data[i + 1]
            end = i + 12 + plen
            if end > n:
                break
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            if msgid in (_ID_SENSOR, _ID_GPS):
                st, extra, size = _SENSOR_ST if msgid == _ID_SENSOR else _GPS_ST
                if crc16.mcrf4xx(extra, crc16.mcrf4xx(data[i + 1:end - 2], 0xFFFF)) == data[end - 2] | (
                        data[end - 1] << 8):
                    payload = data[i + 10:end - 2]
                    if plen < size:  # MAVLink 2 trailing-zero truncation
                        payload += _ZEROS[:size - plen]
                    v = st.unpack(payload)
                    if msgid == _ID_SENSOR:
                        r = self.on_sensor(v[0], v[14], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10])
                        if r is not None:
                            out += r
                    else:
                        self.on_gps(v[1], v[2], v[3], v[7], v[8])
            i = end
        return out, i

    def on_sensor(self, t_us, fields, xacc, yacc, zacc, xgyro, ygyro, zgyro, xmag, ymag, zmag, abs_pressure_hpa):
        """HIL_SENSOR: one step of the flight code; the encoded HIL_ACTUATOR_CONTROLS (None: not answering)."""
        u = self.u
        flight_step(self.S, self.C, self.pinv, t_us, fields, xacc, yacc, zacc, xgyro, ygyro, zgyro, xmag, ymag,
                    zmag, abs_pressure_hpa, self.altitude_m(t_us * 1e-6), u)
        if (self.stop_after_us is not None and t_us >= self.stop_after_us) or t_us < self.answer_from_us:
            return None
        self.sent_actuators += 1
        if self.record:
            c = self._controls
            c[:self.n] = u.tolist()
            return self.mav.hil_actuator_controls_encode(t_us, c, _MODE, _FLAGS).pack(self.mav)
        out = self._out
        return out[:answer_frame(u, self.n, t_us, _FLAGS, _MODE, self.sent_actuators, out)].tobytes()

    def on_gps(self, lat_e7, lon_e7, alt_mm, vn_cm_s, ve_cm_s) -> None:
        n, e, _ = geodetic_to_ned(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3, self.home.lat_deg, self.home.lon_deg,
                                  self.home.alt_amsl_m)
        S = self.S
        S[_POS_NE], S[_POS_NE + 1] = n, e
        S[_VEL_NE], S[_VEL_NE + 1] = vn_cm_s * 0.01, ve_cm_s * 0.01

    def on_message(self, m) -> bytes | None:
        """A pymavlink message (the recording path)."""
        mid = m.get_msgId()
        if mid == _ID_SENSOR:
            self.rx.sensors.append(m)
            return self.on_sensor(m.time_usec, m.fields_updated, m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro,
                                  m.xmag, m.ymag, m.zmag, m.abs_pressure)
        if mid == _ID_GPS:
            self.rx.gps.append(m)
            self.on_gps(m.lat, m.lon, m.alt, m.vn, m.ve)
        elif mid == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
            self.rx.states.append(m)
        else:
            self.rx.other.append(m)
        return None


_ID_SENSOR = mavlink.MAVLINK_MSG_ID_HIL_SENSOR
_ID_GPS = mavlink.MAVLINK_MSG_ID_HIL_GPS
_MODE = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_FLAGS = mavlink.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP


def _layout(cls) -> tuple[struct.Struct, bytes, int]:
    st = struct.Struct(cls.unpacker.format)
    return st, bytes((cls.crc_extra,)), st.size


_SENSOR_ST = _layout(mavlink.MAVLink_hil_sensor_message)
_GPS_ST = _layout(mavlink.MAVLink_hil_gps_message)
_ZEROS = bytes(255)
_ACT = mavlink.MAVLink_hil_actuator_controls_message
_ACT_ST = struct.Struct(_ACT.unpacker.format)
_ACT_FRAME = struct.Struct("<BBBBBBBHB" + _ACT.unpacker.format.lstrip("<"))
"""Header (magic, len, incompat, compat, seq, sysid, compid, msgid) and the full payload in one pack."""
_ACT_EXTRA = bytes((_ACT.crc_extra,))
_CRC = struct.Struct("<H")


def _fast_actuators(seq: int, time_usec: int, controls: list, mode: int, flags: int) -> bytes:
    """HIL_ACTUATOR_CONTROLS from (sysid 1, compid 1) as pymavlink packs it (tested byte-equal)."""
    if mode == 0:  # the last payload byte is zero: MAVLink 2 truncates (never the stand-in's case)
        payload = _ACT_ST.pack(time_usec, flags, *controls, mode).rstrip(b"\0") or b"\0"
        body = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, 1, 1, _ACT.id & 0xFFFF, _ACT.id >> 16) + payload
    else:
        body = _ACT_FRAME.pack(0xFD, _ACT_ST.size, 0, 0, seq, 1, 1, _ACT.id & 0xFFFF, _ACT.id >> 16, time_usec, flags,
                               *controls, mode)
    return body + _CRC.pack(crc16.mcrf4xx(_ACT_EXTRA, crc16.mcrf4xx(body[1:], 0xFFFF)))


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
