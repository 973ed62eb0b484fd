"""Compiled per-step encoding of the HIL bridge's sensor frame (a fenced speed-up).

:func:`sensor_frame_kernel` does in one compiled call what :meth:`HilBridge.sensor_frame_reference` (the
readable Python path) does per IMU step: the HIL_SENSOR values (true specific force and body rates plus the
drawn IMU noise, the held mag and baro samples), HIL_GPS's integer fields from a GPS sample and the
HIL_STATE_QUATERNION truth, each payload written into a packed numpy record of the message's wire layout
(``record_dtype``: the dialect's own layout, float64 -> float32 rounded to nearest as ``struct``), then
MAVLink 2 framing (trailing-zero truncation, header, CRC-16/MCRF4XX with the CRC extra).  Byte-equal to the
reference path and to pymavlink (tests/test_hil_wire.py).  Rounding: Python's ``round`` (half to even) is
``np.rint`` (the same in the default floating-point mode).
"""

from __future__ import annotations

import math
import re

import numpy as np
from numba import njit

from firmware_profiles.frames import ned_to_geodetic
from firmware_profiles.schema import GRAVITY_M_S2

from ..physics.rigid_body import IX_RATES
from ..server.codec import MessageSpec

__all__ = ["GPS_FIELDS", "record_dtype", "sensor_frame_kernel"]

_NP = {"Q": "<u8", "q": "<i8", "I": "<u4", "i": "<i4", "H": "<u2", "h": "<i2", "B": "u1", "b": "i1", "f": "<f4",
       "d": "<f8", "s": "S"}
_MG_PER_M_S2 = 1000.0 / GRAVITY_M_S2


GPS_FIELDS = ("lat_deg", "lon_deg", "alt_amsl_m", "vn_m_s", "ve_m_s", "vd_m_s", "eph_m", "epv_m", "fix_type",
              "satellites")
"""Layout of the GPS sample array :func:`sensor_frame_kernel` reads."""


def record_dtype(sp: MessageSpec) -> np.dtype:
    """A packed numpy record of ``sp``'s payload (wire order, little endian): its bytes are the payload."""
    tokens = re.findall(r"(\d*)([a-zA-Z])", sp.st.format)
    if len(tokens) != len(sp.fields):
        raise ValueError(f"{sp.name}: cannot map the layout {sp.st.format!r} onto its fields")
    out = []
    for name, (count, code) in zip(sp.fields, tokens):
        if code == "s":
            out.append((name, f"S{count or 1}"))
        elif count:
            out.append((name, _NP[code], (int(count),)))
        else:
            out.append((name, _NP[code]))
    dt = np.dtype(out, align=False)
    if dt.itemsize != sp.size:
        raise ValueError(f"{sp.name}: record of {dt.itemsize} bytes for a {sp.size}-byte payload")
    return dt


@njit(cache=True)
def _rint(v):
    return np.int64(np.rint(v))


@njit(cache=True)
def _i16(v):
    r = np.rint(v)
    return np.int16(-32768 if r < -32768.0 else (32767 if r > 32767.0 else np.int64(r)))


@njit(cache=True)
def _u16(v):
    r = np.rint(v)
    return np.uint16(0 if r < 0.0 else (65535 if r > 65535.0 else np.int64(r)))


@njit(cache=True)
def put_frame(payload, msgid, extra, seq, sysid, compid, iflags, dst, o):
    """One MAVLink 2 frame of ``payload`` (uint8, full length) at ``dst[o:]``; returns its end."""
    plen = payload.shape[0]
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    dst[o] = 0xFD
    dst[o + 1] = plen
    dst[o + 2] = iflags
    dst[o + 3] = 0
    dst[o + 4] = seq & 0xFF
    dst[o + 5] = sysid
    dst[o + 6] = compid
    dst[o + 7] = msgid & 0xFF
    dst[o + 8] = (msgid >> 8) & 0xFF
    dst[o + 9] = (msgid >> 16) & 0xFF
    for j in range(plen):
        dst[o + 10 + j] = payload[j]
    end = o + 10 + plen
    crc = 0xFFFF
    for j in range(o + 1, end + 1):
        b = extra if j == end else dst[j]
        t = (b ^ crc) & 0xFF
        t = (t ^ (t << 4)) & 0xFF
        crc = ((crc >> 8) ^ (t << 8) ^ (t << 3) ^ (t >> 4)) & 0xFFFF
    dst[end] = crc & 0xFF
    dst[end + 1] = crc >> 8
    return end + 2


@njit(cache=True)
def sensor_frame_kernel(x, sf, noise, ni, held, fields, t_us, gps, gps_due, state_due, home, wind,
                        rec_sensor, u8_sensor, rec_gps, u8_gps, rec_state, u8_state, ids, extras, seq, sysid, compid,
                        iflags, dst):
    """The frames of one step into ``dst``; returns their length.  ``x`` the plant state, ``sf`` the true
    specific force (FRD, m/s^2), ``noise[ni]`` the IMU noise row, ``held`` = [mag FRD gauss x3, abs pressure
    hPa, pressure altitude m, temperature degC], ``gps`` a sample (layout :data:`GPS_FIELDS`), ``home`` =
    [lat deg, lon deg, alt m AMSL], ``wind`` NED m/s; ``rec_*`` / ``u8_*`` the record and its bytes per
    message, ``ids`` / ``extras`` their message ids and CRC extras (sensor, gps, state)."""
    r = rec_sensor[0]
    r.time_usec = t_us
    r.xacc = sf[0] + noise[ni, 0]
    r.yacc = sf[1] + noise[ni, 1]
    r.zacc = sf[2] + noise[ni, 2]
    r.xgyro = x[IX_RATES] + noise[ni, 3]
    r.ygyro = x[IX_RATES + 1] + noise[ni, 4]
    r.zgyro = x[IX_RATES + 2] + noise[ni, 5]
    r.xmag = held[0]
    r.ymag = held[1]
    r.zmag = held[2]
    r.abs_pressure = held[3]
    r.diff_pressure = 0.0
    r.pressure_alt = held[4]
    r.temperature = held[5]
    r.fields_updated = fields
    r.id = 0
    o = put_frame(u8_sensor, ids[0], extras[0], seq, sysid, compid, iflags, dst, 0)
    seq += 1
    if gps_due:
        g = rec_gps[0]
        vn, ve, vd = gps[3], gps[4], gps[5]
        gs = math.hypot(vn, ve)
        g.time_usec = t_us
        g.lat = _rint(gps[0] * 1e7)
        g.lon = _rint(gps[1] * 1e7)
        g.alt = _rint(gps[2] * 1000.0)
        g.eph = _u16(gps[6] * 100.0)
        g.epv = _u16(gps[7] * 100.0)
        g.vel = _u16(gs * 100.0)
        g.vn = _i16(vn * 100.0)
        g.ve = _i16(ve * 100.0)
        g.vd = _i16(vd * 100.0)
        g.cog = (_u16(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0) % 36000) if gs > 0.05 else 65535
        g.fix_type = np.int64(gps[8])
        g.satellites_visible = np.int64(gps[9])
        g.id = 0
        g.yaw = 0
        o = put_frame(u8_gps, ids[1], extras[1], seq, sysid, compid, iflags, dst, o)
        seq += 1
    if state_due:
        s = rec_state[0]
        lat, lon, alt = ned_to_geodetic(x[0], x[1], x[2], home[0], home[1], home[2])
        vn, ve, vd = x[3], x[4], x[5]
        air = math.sqrt((vn - wind[0]) ** 2 + (ve - wind[1]) ** 2 + (vd - wind[2]) ** 2)
        s.time_usec = t_us
        q = s.attitude_quaternion
        for i in range(4):
            q[i] = x[6 + i]
        s.rollspeed = x[10]
        s.pitchspeed = x[11]
        s.yawspeed = x[12]
        s.lat = _rint(lat * 1e7)
        s.lon = _rint(lon * 1e7)
        s.alt = _rint(alt * 1000.0)
        s.vx = _i16(vn * 100.0)
        s.vy = _i16(ve * 100.0)
        s.vz = _i16(vd * 100.0)
        s.ind_airspeed = _u16(air * 100.0)
        s.true_airspeed = _u16(air * 100.0)
        s.xacc = _i16(sf[0] * _MG_PER_M_S2)
        s.yacc = _i16(sf[1] * _MG_PER_M_S2)
        s.zacc = _i16(sf[2] * _MG_PER_M_S2)
        o = put_frame(u8_state, ids[2], extras[2], seq, sysid, compid, iflags, dst, o)
    return o
