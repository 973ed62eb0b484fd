"""Every frame convention and conversion of the project, in one tested module.

Conventions (the same as PX4 and MAVLink):

* World frame **NED** (north, east, down), origin at the home point on the ground; ``z`` grows downwards,
  so an altitude of 1 m is ``pos_ned_m[2] == -1.0``.
* Body frame **FRD** (forward, right, down).  Positive roll lifts the left side (right wing down), positive
  pitch lifts the nose, positive yaw turns the nose to the right, i.e. clockwise seen from above.
* Attitude quaternion ``q_frd2ned = [w, x, y, z]`` (Hamilton, scalar first) rotates a vector from FRD to
  NED: ``v_ned = R_frd2ned(q) @ v_frd``.  Euler angles are ZYX (yaw, then pitch, then roll), in radians.
* The papers (and ROS/Foxglove) use **ENU**/**FLU**; ``ned_to_enu``/``frd_to_flu`` and the quaternion
  conversions here are the only place where these flips happen.

All functions take and return ``float64`` numpy arrays and are compiled with numba (``njit``), so the
physics and autopilot kernels can call them in their inner loops; they are equally callable from Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .schema import GRAVITY_M_S2  # defined with the profiles (which load without numba)

__all__ = [
    "EARTH_RADIUS_M",
    "GRAVITY_M_S2",
    "R_enu2ned",
    "R_flu2frd",
    "R_frd2ned",
    "dcm_to_quat",
    "enu_rows_to_ned",
    "enu_to_ned",
    "euler_enu_to_ned",
    "euler_flu_nwu_to_frd_ned",
    "euler_frd_ned_to_flu_nwu",
    "euler_to_quat",
    "flu_to_frd",
    "frd_to_flu",
    "geodetic_to_ned",
    "ned_rows_to_enu",
    "ned_rows_to_nwu",
    "ned_to_enu",
    "ned_to_geodetic",
    "nwu_rows_to_ned",
    "point_child_to_parent",
    "point_parent_to_child",
    "q_flu2enu_to_q_frd2ned",
    "q_frd2ned_to_q_flu2enu",
    "quat_conj",
    "quat_error_frd",
    "quat_mul",
    "quat_normalize",
    "quat_rotate",
    "quat_to_dcm",
    "quat_to_dcm_into",
    "quat_to_euler",
    "rotate_frd2ned",
    "rotate_ned2frd",
    "wrap_pi",
    "yaw_enu_to_ned",
    "yaw_from_quat",
]

# Constant permutation matrices (self-inverse).
R_enu2ned = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_flu2frd = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


@njit(cache=True)
def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    # math.fmod is not supported by numba; floor-based wrap (also maps +pi to -pi).
    two_pi = 2.0 * math.pi
    a = angle_rad - two_pi * math.floor((angle_rad + math.pi) / two_pi)
    if a >= math.pi:  # rounding at the upper edge
        a -= two_pi
    elif a < -math.pi:
        a += two_pi
    return a


@njit(cache=True)
def quat_normalize(q: np.ndarray) -> np.ndarray:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    out = np.empty(4)
    if n == 0.0:
        out[0] = 1.0
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
        return out
    s = 1.0 if q[0] >= 0.0 else -1.0  # canonical form with w >= 0
    for i in range(4):
        out[i] = s * q[i] / n
    return out


@njit(cache=True)
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (apply b first, then a, when used as rotations)."""
    out = np.empty(4)
    out[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3]
    out[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2]
    out[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1]
    out[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]
    return out


@njit(cache=True)
def quat_conj(q: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    out[0] = q[0]
    out[1] = -q[1]
    out[2] = -q[2]
    out[3] = -q[3]
    return out


@njit(cache=True)
def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion [w, x, y, z] (any frame pair)."""
    R = np.empty((3, 3))
    quat_to_dcm_into(q[0], q[1], q[2], q[3], R)
    return R


@njit(cache=True)
def quat_to_dcm_into(w: float, x: float, y: float, z: float, R: np.ndarray) -> None:
    """:func:`quat_to_dcm` of the quaternion (w, x, y, z) written into the (3, 3) ``R`` (no allocation: the
    physics step's form)."""
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@njit(cache=True)
def R_frd2ned(q_frd2ned: np.ndarray) -> np.ndarray:
    """Rotation matrix from FRD to NED: v_ned = R_frd2ned(q) @ v_frd."""
    return quat_to_dcm(q_frd2ned)


@njit(cache=True)
def dcm_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] (w >= 0) of a rotation matrix (Shepperd's method)."""
    q = np.empty(4)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q[0] = 0.25 * s
        q[1] = (R[2, 1] - R[1, 2]) / s
        q[2] = (R[0, 2] - R[2, 0]) / s
        q[3] = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        q[0] = (R[2, 1] - R[1, 2]) / s
        q[1] = 0.25 * s
        q[2] = (R[0, 1] + R[1, 0]) / s
        q[3] = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        q[0] = (R[0, 2] - R[2, 0]) / s
        q[1] = (R[0, 1] + R[1, 0]) / s
        q[2] = 0.25 * s
        q[3] = (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        q[0] = (R[1, 0] - R[0, 1]) / s
        q[1] = (R[0, 2] + R[2, 0]) / s
        q[2] = (R[1, 2] + R[2, 1]) / s
        q[3] = 0.25 * s
    return quat_normalize(q)


@njit(cache=True)
def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vector v by unit quaternion q (v' = q v q*)."""
    return R_frd2ned(q) @ v


@njit(cache=True)
def rotate_frd2ned(q_frd2ned: np.ndarray, v_frd: np.ndarray) -> np.ndarray:
    return R_frd2ned(q_frd2ned) @ v_frd


@njit(cache=True)
def rotate_ned2frd(q_frd2ned: np.ndarray, v_ned: np.ndarray) -> np.ndarray:
    return R_frd2ned(q_frd2ned).T @ v_ned


@njit(cache=True)
def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """q_frd2ned from ZYX Euler angles (yaw about down, then pitch, then roll)."""
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    q = np.empty(4)
    q[0] = cr * cp * cy + sr * sp * sy
    q[1] = sr * cp * cy - cr * sp * sy
    q[2] = cr * sp * cy + sr * cp * sy
    q[3] = cr * cp * sy - sr * sp * cy
    return quat_normalize(q)


@njit(cache=True)
def quat_to_euler(q_frd2ned: np.ndarray) -> np.ndarray:
    """[roll, pitch, yaw] in radians (ZYX) of q_frd2ned; pitch clamped to +-pi/2 at gimbal lock."""
    w, x, y, z = q_frd2ned[0], q_frd2ned[1], q_frd2ned[2], q_frd2ned[3]
    out = np.empty(3)
    out[0] = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    s = min(1.0, max(-1.0, s))
    out[1] = math.asin(s)
    out[2] = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return out


@njit(cache=True)
def yaw_from_quat(q_frd2ned: np.ndarray) -> float:
    w, x, y, z = q_frd2ned[0], q_frd2ned[1], q_frd2ned[2], q_frd2ned[3]
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@njit(cache=True)
def quat_error_frd(q_frd2ned: np.ndarray, q_sp_frd2ned: np.ndarray) -> np.ndarray:
    """Attitude error as a rotation vector in FRD (radians): the rotation taking the current
    attitude to the setpoint, expressed in the current body frame (shortest way)."""
    qe = quat_mul(quat_conj(q_frd2ned), q_sp_frd2ned)
    if qe[0] < 0.0:
        qe = -qe
    n = math.sqrt(qe[1] * qe[1] + qe[2] * qe[2] + qe[3] * qe[3])
    out = np.zeros(3)
    if n < 1e-12:
        return out
    ang = 2.0 * math.atan2(n, qe[0])
    for i in range(3):
        out[i] = qe[i + 1] / n * ang
    return out


@njit(cache=True)
def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    out[0] = v_ned[1]
    out[1] = v_ned[0]
    out[2] = -v_ned[2]
    return out


@njit(cache=True)
def ned_to_enu_tuple(v_ned: np.ndarray) -> tuple[float, float, float]:
    """:func:`ned_to_enu` as a tuple (east, north, up): no array allocated, for compiled inner loops."""
    return v_ned[1], v_ned[0], -v_ned[2]


@njit(cache=True)
def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    out[0] = v_enu[1]
    out[1] = v_enu[0]
    out[2] = -v_enu[2]
    return out


def ned_rows_to_enu(p_ned: np.ndarray) -> np.ndarray:
    """(n, 3) NED rows -> (n, 3) ENU rows (east, north, up), for arrays of samples (plots, logs)."""
    return np.asarray(p_ned, dtype=float) @ R_enu2ned.T


def enu_rows_to_ned(p_enu: np.ndarray) -> np.ndarray:
    """(n, 3) ENU rows -> (n, 3) NED rows (north, east, down): the inverse of :func:`ned_rows_to_enu`."""
    return np.asarray(p_enu, dtype=float) @ R_enu2ned


@njit(cache=True)
def frd_to_flu(v_frd: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    out[0] = v_frd[0]
    out[1] = -v_frd[1]
    out[2] = -v_frd[2]
    return out


@njit(cache=True)
def flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    return frd_to_flu(v_flu)


@njit(cache=True)
def q_frd2ned_to_q_flu2enu(q_frd2ned: np.ndarray) -> np.ndarray:
    """Same physical attitude, expressed as FLU -> ENU (ROS / Foxglove convention)."""
    R = R_enu2ned.T @ R_frd2ned(q_frd2ned) @ R_flu2frd
    return dcm_to_quat(R)


@njit("UniTuple(float64, 7)(float64, float64, float64, float64, float64, float64, float64)", cache=True)
def pose_ned_frd_to_enu_flu(north_m: float, east_m: float, down_m: float, qw: float, qx: float, qy: float,
                            qz: float) -> tuple[float, float, float, float, float, float, float]:
    """A NED position and ``q_frd2ned`` -> (east, north, up, w, x, y, z of ``q_flu2enu``) in one call from
    scalars: :func:`ned_to_enu` and :func:`q_frd2ned_to_q_flu2enu`, the same numbers (the log's per-tick
    Foxglove pose; array arguments cost more than the conversion)."""
    q = q_frd2ned_to_q_flu2enu(np.array((qw, qx, qy, qz)))
    return east_m, north_m, -down_m, q[0], q[1], q[2], q[3]


@njit(cache=True)
def q_flu2enu_to_q_frd2ned(q_flu2enu: np.ndarray) -> np.ndarray:
    R = R_enu2ned @ quat_to_dcm(q_flu2enu) @ R_flu2frd.T
    return dcm_to_quat(R)


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading counter-clockwise from east (ENU, FLU body) -> clockwise from north (NED, FRD body)."""
    return wrap_pi(0.5 * math.pi - float(yaw_enu_rad))


def euler_enu_to_ned(euler_rad: tuple[float, float, float]) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) of an FLU body in ENU (the papers' z-up world as trajectories.py
    reads it: x east, y north, z up) -> the same attitude's ZYX angles of the FRD body in NED.
    ``R_enu2ned = Rz(pi/2) Rx(pi)`` and ``R_flu2frd = Rx(pi)``, so ``R_frd2ned = Rz(pi/2 - yaw) Ry(-pitch)
    Rx(roll)``: (roll, -pitch, pi/2 - yaw) (tested against the quaternion conversion)."""
    r, p, y = (float(a) for a in euler_rad)
    return r, -p, yaw_enu_to_ned(y)


# The papers' z-up worlds read as north-west-up (x north, y west, z up) with an FLU body: the same flip
# S = diag(1, -1, -1) maps NWU <-> NED and FLU <-> FRD (flu_to_frd), and for ZYX Euler angles
# S Rz(psi) Ry(theta) Rx(phi) S = Rz(-psi) Ry(-theta) Rx(phi): roll stays, pitch and yaw change sign.

def ned_rows_to_nwu(p_ned: np.ndarray) -> np.ndarray:
    """(n, 3) NED rows -> (n, 3) NWU rows (north, west, up): ``flu_to_frd`` on every row."""
    return np.asarray(p_ned, dtype=float) * np.array([1.0, -1.0, -1.0])


def nwu_rows_to_ned(p_nwu: np.ndarray) -> np.ndarray:
    """(n, 3) NWU rows -> (n, 3) NED rows (the flip is its own inverse)."""
    return ned_rows_to_nwu(p_nwu)


def euler_frd_ned_to_flu_nwu(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """ZYX Euler angles of FRD -> NED as the ZYX angles of the same attitude FLU -> NWU:
    ``(roll, -pitch, -yaw)``."""
    return float(roll_rad), -float(pitch_rad), -float(yaw_rad)


def euler_flu_nwu_to_frd_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """The inverse of :func:`euler_frd_ned_to_flu_nwu` (the same flip)."""
    return euler_frd_ned_to_flu_nwu(roll_rad, pitch_rad, yaw_rad)


EARTH_RADIUS_M = 6371000.0
"""PX4's ``CONSTANTS_RADIUS_OF_EARTH`` (src/lib/geo/geo.h), the sphere of its map projection."""


@njit(cache=True)
def ned_to_geodetic(
    north_m: float, east_m: float, down_m: float, ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float
) -> tuple[float, float, float]:
    """Local NED position (m, origin at the reference point) -> ``(lat_deg, lon_deg, alt_m)``.

    PX4's azimuthal equidistant map projection on a sphere of :data:`EARTH_RADIUS_M`
    (``MapProjection::reproject``, src/lib/geo/geo.cpp), so PX4, projecting the result back with
    ``MapProjection::project`` around the same reference, recovers ``north_m, east_m``; altitude is
    ``ref_alt_m - down_m`` (AMSL, up positive)."""
    x_rad = north_m / EARTH_RADIUS_M
    y_rad = east_m / EARTH_RADIUS_M
    c = math.sqrt(x_rad * x_rad + y_rad * y_rad)
    ref_lat = math.radians(ref_lat_deg)
    ref_lon = math.radians(ref_lon_deg)
    sin_lat0 = math.sin(ref_lat)
    cos_lat0 = math.cos(ref_lat)
    if c > 0.0:
        sin_c = math.sin(c)
        cos_c = math.cos(c)
        lat = math.asin(cos_c * sin_lat0 + (x_rad * sin_c * cos_lat0) / c)
        lon = ref_lon + math.atan2(y_rad * sin_c, c * cos_lat0 * cos_c - x_rad * sin_lat0 * sin_c)
    else:
        lat = ref_lat
        lon = ref_lon
    return math.degrees(lat), math.degrees(lon), ref_alt_m - down_m


@njit(cache=True)
def geodetic_to_ned(
    lat_deg: float, lon_deg: float, alt_m: float, ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float
) -> tuple[float, float, float]:
    """``(lat_deg, lon_deg, alt_m)`` -> local NED (m) around the reference: PX4's ``MapProjection::project``
    (the inverse of :func:`ned_to_geodetic`)."""
    lat = math.radians(lat_deg)
    lon = math.radians(lon_deg)
    ref_lat = math.radians(ref_lat_deg)
    ref_lon = math.radians(ref_lon_deg)
    sin_lat0 = math.sin(ref_lat)
    cos_lat0 = math.cos(ref_lat)
    sin_lat = math.sin(lat)
    cos_lat = math.cos(lat)
    cos_d_lon = math.cos(lon - ref_lon)
    arg = min(1.0, max(-1.0, sin_lat0 * sin_lat + cos_lat0 * cos_lat * cos_d_lon))
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 0.0 else 1.0
    north = k * (cos_lat0 * sin_lat - sin_lat0 * cos_lat * cos_d_lon) * EARTH_RADIUS_M
    east = k * cos_lat * math.sin(lon - ref_lon) * EARTH_RADIUS_M
    return north, east, ref_alt_m - alt_m
@njit(cache=True)
def point_child_to_parent(R_child2parent: np.ndarray, origin_parent_m: np.ndarray, p_child_m: np.ndarray) -> np.ndarray:
    """A point of a child frame in its parent: ``R p + origin`` (e.g. the Delta arm frame Sigma_D into body
    FRD, the ESO paper's eq. 1 ``p^B = R_D^B p^D + p_F^B``)."""
    out = np.empty(3)
    for i in range(3):
        out[i] = (R_child2parent[i, 0] * p_child_m[0] + R_child2parent[i, 1] * p_child_m[1]
                  + R_child2parent[i, 2] * p_child_m[2] + origin_parent_m[i])
    return out


@njit(cache=True)
def point_parent_to_child(R_child2parent: np.ndarray, origin_parent_m: np.ndarray, p_parent_m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`point_child_to_parent`: ``R^T (p - origin)``."""
    out = np.empty(3)
    d0 = p_parent_m[0] - origin_parent_m[0]
    d1 = p_parent_m[1] - origin_parent_m[1]
    d2 = p_parent_m[2] - origin_parent_m[2]
    for i in range(3):
        out[i] = R_child2parent[0, i] * d0 + R_child2parent[1, i] * d1 + R_child2parent[2, i] * d2
    return out
