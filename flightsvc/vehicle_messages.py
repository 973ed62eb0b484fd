"""The vehicle's telemetry messages as the session reads them: boot-time stamps, pose plausibility and poses.

:class:`Sample` (a cached message with its times) and :class:`Position` are what
:class:`flightsvc.vehicle.VehicleSession` hands out; :func:`fast_message_time_us` and :func:`plausible_pose` run
on its receive path for every message (no message object is built for a lockstep ``LazyMessage``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from flightsvc.link import MAVLinkMessage, mavlink
from flightsvc.link.codec import LazyMessage


class Sample(NamedTuple):
    """A cached telemetry message with its times (immutable; a tuple: one is made per message)."""

    msg: MAVLinkMessage
    t_us: int | None
    """Vehicle time (microseconds since boot) of the message, if it carries one."""
    rx_monotonic_s: float
    """``time.monotonic()`` when it arrived."""


@dataclass(frozen=True)
class Position:
    """Pose from ODOMETRY / LOCAL_POSITION_NED (+ ATTITUDE_QUATERNION)."""

    t_us: int
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    q_frd2ned: np.ndarray | None
    rates_frd_rad_s: np.ndarray | None


def message_time_us(msg: MAVLinkMessage) -> int | None:
    """Boot-time stamp of a message in microseconds, if it has one."""
    ms = getattr(msg, "time_boot_ms", None)
    if ms is not None:
        return int(ms) * 1000
    us = getattr(msg, "time_usec", None)
    if us is not None and 0 < us < 10**15:  # larger: a UNIX time, not time since boot
        return int(us)
    return None


def _stamp_field(cls: type) -> str | None:
    names = getattr(cls, "fieldnames", None)
    if names is None:
        return "?"  # not a generated message class: look at the instance
    if "time_boot_ms" in names:
        return "time_boot_ms"
    if "time_usec" in names:
        return "time_usec"
    return None


_STAMP: dict[type, str | None] = {}


def fast_message_time_us(msg: MAVLinkMessage) -> int | None:
    """:func:`message_time_us` with the stamp field looked up once per message class."""
    cls = type(msg)
    if cls is LazyMessage:
        return msg.stamp_us()
    try:
        field = _STAMP[cls]
    except KeyError:
        field = _STAMP[cls] = _stamp_field(cls)
    if field is None:
        return None
    if field == "time_boot_ms":
        return int(msg.time_boot_ms) * 1000
    if field == "time_usec":
        us = msg.time_usec
        return int(us) if 0 < us < 10**15 else None  # larger: a UNIX time, not time since boot
    return message_time_us(msg)


POSE_LIMIT = 1e5
"""|position| (m), |velocity| (m/s) and |rates| (rad/s) above this are not a vehicle's telemetry."""
POSE_FIELDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "LOCAL_POSITION_NED": (("x", "y", "z", "vx", "vy", "vz"), ()),
    "ATTITUDE_QUATERNION": (("rollspeed", "pitchspeed", "yawspeed"), ("q1", "q2", "q3", "q4")),
}


def plausible_pose(msg: Any, name: str) -> bool:
    """Finite values within :data:`POSE_LIMIT` and, for a quaternion, a norm within 10 % of 1 (the
    vehicle's own setpoint check)."""
    fields, quat = POSE_FIELDS[name]
    if type(msg) is LazyMessage:  # the unpacked wire values (no message object built)
        vals, idx = msg._values, msg._lean.index
        v = [vals[idx[f]] for f in fields]
        q = [vals[idx[f]] for f in quat]
    else:
        v = [getattr(msg, f) for f in fields]
        q = [getattr(msg, f) for f in quat]
    for x in v:
        if not (-POSE_LIMIT <= x <= POSE_LIMIT):  # NaN fails too
            return False
    if q:
        n = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
        if not (0.81 <= n <= 1.21):
            return False
    return True


def odometry_to_position(msg: MAVLinkMessage) -> Position | None:
    """ODOMETRY (frame LOCAL_NED / child BODY_FRD as PX4 sends it) -> NED pose and velocity."""
    from firmware_profiles.frames import rotate_frd2ned

    q = np.array(msg.q, dtype=float)
    pos = np.array((msg.x, msg.y, msg.z), dtype=float)
    vel = np.array((msg.vx, msg.vy, msg.vz), dtype=float)
    rates = np.array((msg.rollspeed, msg.pitchspeed, msg.yawspeed), dtype=float)
    if not np.all(np.isfinite(pos)):
        return None
    q_ok = bool(np.all(np.isfinite(q))) and abs(float(q @ q) - 1.0) < 0.1
    if msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD and q_ok and np.all(np.isfinite(vel)):
        # PX4 sends the twist in the child frame (body FRD)
        vel = rotate_frd2ned(q, vel)
    return Position(message_time_us(msg) or 0, pos, vel, q if q_ok else None,
                    rates if np.all(np.isfinite(rates)) else None)
