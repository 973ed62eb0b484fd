"""Compiled per-step encoding of the HIL bridge's sensor frame (a fenced speed-up).

:func:`sensor_frame_kernel` does in one compiled call what :meth:`HilBridge.sensor_frame_reference` (the
readable Python path) does per IMU step: the HIL_SENSOR values (true specific force and body rates plus the
drawn IMU noise, the held mag and baro samples), HIL_GPS's integer fields from a GPS sample and the
HIL_STATE_QUATERNION truth, each payload written field by field in the message's wire order (float64 ->
float32 rounded to nearest, as ``struct``; integers little endian), then MAVLink 2 framing (trailing-zero
truncation, header, CRC-16/MCRF4XX with the CRC extra).  Byte-equal to the reference path and to pymavlink
(tests/test_hil_wire.py).  Rounding: Python's ``round`` (half to even) is
``np.rint`` (the same in the default floating-point mode).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_profiles.frames import ned_to_geodetic
from firmware_profiles.schema import GRAVITY_M_S2

from ..physics.rigid_body import IX_RATES
from ..server.codec import spec

__all__ = ["AUX_LAYOUT", "FRAMES_MAX", "actuator_kernel", "sensor_frame_kernel"]

_MG_PER_M_S2 = 1000.0 / GRAVITY_M_S2


AUX_LAYOUT = ("mag_x_gauss", "mag_y_gauss", "mag_z_gauss", "abs_pressure_hpa", "pressure_alt_m", "temperature_degc",
              "gps_lat_deg", "gps_lon_deg", "gps_alt_amsl_m", "gps_vn_m_s", "gps_ve_m_s", "gps_vd_m_s", "gps_eph_m",
              "gps_epv_m", "gps_fix_type", "gps_satellites", "home_lat_deg", "home_lon_deg", "home_alt_amsl_m",
              "wind_n_m_s", "wind_e_m_s", "wind_d_m_s")
"""The float64 input array of :func:`sensor_frame_kernel`: held mag (FRD) and baro samples, the last GPS
sample, home, the wind (NED)."""
_A_MAG, _A_BARO, _A_GPS, _A_HOME, _A_WIND = 0, 3, 6, 16, 19
_ID_SENSOR, _ID_GPS, _ID_STATE = (spec(n).msgid for n in ("HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"))
_X_SENSOR, _X_GPS, _X_STATE = (spec(n).extra[0] for n in ("HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"))
FRAMES_MAX = 3 * (10 + 255 + 2)


@njit(cache=True)
def _rint(v):
    return np.int64(np.rint(v))


@njit(cache=True)
def _i16(v):
    r = np.rint(v)
    return -32768 if r < -32768.0 else (32767 if r > 32767.0 else np.int64(r))


@njit(cache=True)
def _u16(v):
    r = np.rint(v)
    return 0 if r < 0.0 else (65535 if r > 65535.0 else np.int64(r))


@njit(cache=True)
def _u(buf, o, v, n):
    """``v`` as an ``n``-byte little-endian integer at ``buf[o:]`` (two's complement); returns the end."""
    for j in range(n):
        buf[o + j] = (v >> (8 * j)) & 0xFF
    return o + n


@njit(cache=True)
def _finish(buf, o, end, msgid, extra, seq, sysid, compid, iflags):
    """The payload is at ``buf[o + 10:end]``: truncate its trailing zeros (one byte kept), write the MAVLink 2
    header at ``buf[o:]`` and the CRC-16/MCRF4XX (with the CRC extra) after it; returns the frame's end."""
    plen = end - (o + 10)
    while plen > 1 and buf[o + 10 + plen - 1] == 0:
        plen -= 1
    buf[o] = 0xFD
    buf[o + 1] = plen
    buf[o + 2] = iflags
    buf[o + 3] = 0
    buf[o + 4] = seq & 0xFF
    buf[o + 5] = sysid
    buf[o + 6] = compid
    buf[o + 7] = msgid & 0xFF
    buf[o + 8] = (msgid >> 8) & 0xFF
    buf[o + 9] = (msgid >> 16) & 0xFF
    end = o + 10 + plen
    crc = 0xFFFF
    for j in range(o + 1, end + 1):
        b = extra if j == end else buf[j]
        t = (b ^ crc) & 0xFF
        t = (t ^ (t << 4)) & 0xFF
        crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    buf[end] = crc & 0xFF
    buf[end + 1] = crc >> 8
    return end + 2


@njit(cache=True)
def _put(dst, o, floats, nf, ints, sizes, ni):
    """``floats[:nf]`` as float32 then ``ints[:ni]`` as ``sizes[i]``-byte little-endian integers, from
    ``dst[o]``; returns the end."""
    f32 = np.empty(nf, np.float32)
    u32 = f32.view(np.uint32)
    for i in range(nf):
        f32[i] = floats[i]
    for i in range(nf):
        o = _u(dst, o, np.int64(u32[i]), 4)
    for i in range(ni):
        o = _u(dst, o, ints[i], sizes[i])
    return o


_SZ_GPS = (4, 4, 4, 2, 2, 2, 2, 2, 2, 2, 1, 1, 1, 2)
_SZ_STATE = (4, 4, 4, 2, 2, 2, 2, 2, 2, 2, 2)


@njit(cache=True)
def sensor_frame_kernel(x, sf, noise, ni, aux, fields, t_us, gps_due, state_due, seq, sysid, compid, iflags, dst):
    """The frames of one step into ``dst``; returns their length.  ``x`` the plant state, ``sf`` the true
    specific force (FRD, m/s^2), ``noise[ni]`` the IMU noise row, ``aux`` = :data:`AUX_LAYOUT` (held mag and
    baro, the GPS sample, home, wind).  Each payload is written in the message's wire order (the dialect's
    sorted layout: time_usec, then the fields as listed), as ``struct`` packs it."""
    fl = np.empty(13)
    iv = np.empty(14, np.int64)
    # HIL_SENSOR: time_usec u64; xacc yacc zacc xgyro ygyro zgyro xmag ymag zmag abs_pressure diff_pressure
    # pressure_alt temperature float; fields_updated u32; id u8
    for i in range(3):
        fl[i] = sf[i] + noise[ni, i]
        fl[3 + i] = x[IX_RATES + i] + noise[ni, 3 + i]
        fl[6 + i] = aux[_A_MAG + i]
    fl[9] = aux[_A_BARO]  # abs_pressure hPa
    fl[10] = 0.0  # diff_pressure
    fl[11] = aux[_A_BARO + 1]  # pressure_alt m
    fl[12] = aux[_A_BARO + 2]  # temperature degC
    iv[0] = fields
    iv[1] = 0  # id
    o = _put(dst, _u(dst, 10, t_us, 8), fl, 13, iv, (4, 1), 2)
    end = _finish(dst, 0, o, _ID_SENSOR, _X_SENSOR, seq, sysid, compid, iflags)
    seq += 1
    if gps_due:
        # HIL_GPS: time_usec u64; lat lon alt i32; eph epv vel u16; vn ve vd i16; cog u16; fix_type
        # satellites_visible id u8; yaw u16
        vn, ve, vd = aux[_A_GPS + 3], aux[_A_GPS + 4], aux[_A_GPS + 5]
        gs = math.hypot(vn, ve)
        iv[0] = _rint(aux[_A_GPS] * 1e7)
        iv[1] = _rint(aux[_A_GPS + 1] * 1e7)
        iv[2] = _rint(aux[_A_GPS + 2] * 1000.0)
        iv[3] = _u16(aux[_A_GPS + 6] * 100.0)
        iv[4] = _u16(aux[_A_GPS + 7] * 100.0)
        iv[5] = _u16(gs * 100.0)
        iv[6] = _i16(vn * 100.0)
        iv[7] = _i16(ve * 100.0)
        iv[8] = _i16(vd * 100.0)
        iv[9] = (_u16(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0) % 36000) if gs > 0.05 else 65535
        iv[10] = np.int64(aux[_A_GPS + 8])
        iv[11] = np.int64(aux[_A_GPS + 9])
        iv[12] = 0  # id
        iv[13] = 0  # yaw (0: unknown)
        start = end
        o = _put(dst, _u(dst, start + 10, t_us, 8), fl, 0, iv, _SZ_GPS, 14)
        end = _finish(dst, start, o, _ID_GPS, _X_GPS, seq, sysid, compid, iflags)
        seq += 1
    if state_due:
        # HIL_STATE_QUATERNION: time_usec u64; attitude_quaternion 4 x float; rollspeed pitchspeed yawspeed
        # float; lat lon alt i32; vx vy vz i16; ind_airspeed true_airspeed u16; xacc yacc zacc i16
        lat, lon, alt = ned_to_geodetic(x[0], x[1], x[2], aux[_A_HOME], aux[_A_HOME + 1], aux[_A_HOME + 2])
        vn, ve, vd = x[3], x[4], x[5]
        air = math.sqrt((vn - aux[_A_WIND]) ** 2 + (ve - aux[_A_WIND + 1]) ** 2 + (vd - aux[_A_WIND + 2]) ** 2)
        for i in range(7):  # q_frd2ned [w, x, y, z], body rates FRD
            fl[i] = x[6 + i]
        iv[0] = _rint(lat * 1e7)
        iv[1] = _rint(lon * 1e7)
        iv[2] = _rint(alt * 1000.0)
        iv[3] = _i16(vn * 100.0)
        iv[4] = _i16(ve * 100.0)
        iv[5] = _i16(vd * 100.0)
        iv[6] = _u16(air * 100.0)
        iv[7] = iv[6]
        for i in range(3):
            iv[8 + i] = _i16(sf[i] * _MG_PER_M_S2)
        start = end
        o = _put(dst, _u(dst, start + 10, t_us, 8), fl, 7, iv, _SZ_STATE, 11)
        end = _finish(dst, start, o, _ID_STATE, _X_STATE, seq, sysid, compid, iflags)
    return end


_ID_ACT = spec("HIL_ACTUATOR_CONTROLS").msgid
_X_ACT = spec("HIL_ACTUATOR_CONTROLS").extra[0]
_ACT_PLEN = spec("HIL_ACTUATOR_CONTROLS").size
_ACT_LEN = 10 + _ACT_PLEN + 2


@njit(cache=True)
def _le(data, o, n):
    v = 0
    for j in range(n - 1, -1, -1):
        v = (v << 8) | data[o + j]
    return v


@njit(cache=True)
def actuator_kernel(data, outputs, u, controls):
    """``data`` exactly one unsigned, full-length MAVLink 2 HIL_ACTUATOR_CONTROLS frame with a valid CRC (PX4's
    answer for a lockstep step, one read): its ``controls[0..15]`` into ``controls``, the outputs
    ``outputs[i]`` (0-based) clipped to [0, 1] into ``u[i]`` when all are finite; returns ``(status,
    time_usec, flags, mode)``, status 1 applied, 0 a non-finite motor output (nothing applied), -1 not such a
    frame (nothing read: the caller's stream decoder handles it)."""
    n = len(data)
    if (n != _ACT_LEN or data[0] != 0xFD or data[1] != _ACT_PLEN or data[2] != 0 or data[7] != (_ID_ACT & 0xFF)
            or data[8] != 0 or data[9] != 0):
        return -1, 0, 0, 0
    crc = 0xFFFF
    for j in range(1, n - 1):
        b = _X_ACT if j == n - 2 else data[j]
        t = (b ^ crc) & 0xFF
        t = (t ^ (t << 4)) & 0xFF
        crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    if crc != (data[n - 2] | (data[n - 1] << 8)):
        return -1, 0, 0, 0
    # payload: time_usec u64, flags u64, controls 16 x float, mode u8
    u32 = np.empty(16, np.uint32)
    f32 = u32.view(np.float32)
    for i in range(16):
        u32[i] = _le(data, 26 + 4 * i, 4)
    time_usec = _le(data, 10, 8)
    flags = _le(data, 18, 8)
    mode = data[90]
    for i in range(outputs.shape[0]):
        if not math.isfinite(f32[outputs[i]]):
            return 0, time_usec, flags, mode
    for i in range(16):
        controls[i] = f32[i]
    for i in range(outputs.shape[0]):  # PX4's motor range is [0, 1]; clipped like PlantSim.set_motor_commands
        v = controls[outputs[i]]
        u[i] = 0.0 if v < 0.0 else (1.0 if v > 1.0 else v)
    return 1, time_usec, flags, mode
