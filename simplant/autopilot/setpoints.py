"""Offboard setpoint validation: one set of limits and one set of checks for every way a setpoint reaches the
vehicle (the MAVLink server decodes the message and its type_mask, then hands the values to the core, which
checks them here).

Each check returns the values as the commander takes them (floats, NaN where not given, new arrays) or
raises :class:`SetpointError` with a one-line reason.  Comparisons are written ``not lo <= v <= hi`` so NaN
fails them too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "LIMITS",
    "SetpointError",
    "SetpointLimits",
    "check_actuator",
    "check_actuator_values",
    "check_attitude",
    "check_position",
    "check_position_local",
    "check_rates",
    "check_vec",
    "wire_quaternion",
]


class SetpointError(ValueError):
    """A setpoint refused (the core's set_* methods catch it, count it and return False)."""


@dataclass(frozen=True)
class SetpointLimits:
    pos_m: float = 1.0e4
    vel_m_s: float = 100.0
    acc_m_s2: float = 100.0
    rate_rad_s: float = 50.0
    yaw_rad: float = 4 * math.pi
    quat_norm_tol: float = 0.1
    """|norm(q) - 1| allowed before the quaternion is normalized."""


LIMITS = SetpointLimits()


def check_vec(v: object, n: int, limit: float, what: str) -> np.ndarray:
    """A finite vector of length n with |components| <= limit, as a new float array."""
    if isinstance(v, np.ndarray):
        if v.size != n:
            raise SetpointError(f"{what}: expected {n} values, got {v.size}")
        vals = [float(c) for c in v.reshape(-1)]
    else:
        try:
            vals = [float(c) for c in v]  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise SetpointError(f"{what}: expected {n} numbers, got {v!r}") from None
        if len(vals) != n:
            raise SetpointError(f"{what}: expected {n} values, got {len(vals)}")
    for c in vals:
        if not (-limit <= c <= limit):
            raise SetpointError(f"{what} {vals} not finite within +-{limit:g}")
    return np.array(vals)


def _scalar(v: object, limit: float, what: str) -> float:
    try:
        x = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SetpointError(f"{what}: expected a number, got {v!r}") from None
    if not abs(x) <= limit:  # also True for NaN / Inf
        raise SetpointError(f"{what} {x} not finite within +-{limit:g}")
    return x


def _yaw_pair(yaw_rad: object, yaw_rate_rad_s: object, lim: SetpointLimits) -> tuple[float, float]:
    yaw = math.nan if yaw_rad is None else _scalar(yaw_rad, lim.yaw_rad, "yaw_rad")
    yr = math.nan if yaw_rate_rad_s is None else _scalar(yaw_rate_rad_s, lim.rate_rad_s, "yaw_rate_rad_s")
    return yaw, yr


def check_position(
    pos_ned_m: object, vel_ned_m_s: object, acc_ned_m_s2: object, yaw_rad: object, yaw_rate_rad_s: object,
    lim: SetpointLimits = LIMITS,
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None, float, float]:
    """(pos, vel, acc, yaw, yaw rate): each vector None (not given) or a new array; yaw NaN if not given."""
    pos = None if pos_ned_m is None else check_vec(pos_ned_m, 3, lim.pos_m, "pos_ned_m")
    vel = None if vel_ned_m_s is None else check_vec(vel_ned_m_s, 3, lim.vel_m_s, "vel_ned_m_s")
    acc = None if acc_ned_m_s2 is None else check_vec(acc_ned_m_s2, 3, lim.acc_m_s2, "acc_ned_m_s2")
    if pos is None and vel is None and acc is None:
        raise SetpointError("position setpoint with no position, velocity or acceleration")
    return (pos, vel, acc, *_yaw_pair(yaw_rad, yaw_rate_rad_s, lim))


def check_position_local(
    pos_ned_m: tuple[float, float, float] | None,
    vel_ned_m_s: tuple[float, float, float] | None,
    acc_ned_m_s2: tuple[float, float, float] | None,
    yaw_rad: float | None,
    yaw_rate_rad_s: float | None,
    lim: SetpointLimits = LIMITS,
) -> tuple[float, float]:
    """:func:`check_position` for 3-tuples of Python floats (or None), as the MAVLink server has them: the
    same checks without conversions (written out: it runs for every new LOCAL_NED setpoint); returns
    (yaw, yaw rate), NaN where not given."""
    if pos_ned_m is not None:
        b = lim.pos_m
        x, y, z = pos_ned_m
        if not (-b <= x <= b and -b <= y <= b and -b <= z <= b):
            raise SetpointError(f"pos_ned_m {tuple(pos_ned_m)} not finite within +-{b:g}")
    if vel_ned_m_s is not None:
        b = lim.vel_m_s
        x, y, z = vel_ned_m_s
        if not (-b <= x <= b and -b <= y <= b and -b <= z <= b):
            raise SetpointError(f"vel_ned_m_s {tuple(vel_ned_m_s)} not finite within +-{b:g}")
    if acc_ned_m_s2 is not None:
        b = lim.acc_m_s2
        x, y, z = acc_ned_m_s2
        if not (-b <= x <= b and -b <= y <= b and -b <= z <= b):
            raise SetpointError(f"acc_ned_m_s2 {tuple(acc_ned_m_s2)} not finite within +-{b:g}")
    elif pos_ned_m is None and vel_ned_m_s is None:
        raise SetpointError("position setpoint with no position, velocity or acceleration")
    yaw = yr = math.nan
    if yaw_rad is not None:
        yaw = float(yaw_rad)
        if not abs(yaw) <= lim.yaw_rad:  # also True for NaN / Inf
            raise SetpointError(f"yaw_rad {yaw} not finite within +-{lim.yaw_rad:g}")
    if yaw_rate_rad_s is not None:
        yr = float(yaw_rate_rad_s)
        if not abs(yr) <= lim.rate_rad_s:
            raise SetpointError(f"yaw_rate_rad_s {yr} not finite within +-{lim.rate_rad_s:g}")
    return yaw, yr


def check_attitude(
    q_frd2ned: object, thrust_norm: object, body_rates: object = None, lim: SetpointLimits = LIMITS
) -> tuple[np.ndarray, float, float]:
    """(q normalized, thrust in [0, 1], yaw-rate feed-forward or NaN) of an attitude setpoint."""
    try:
        q = np.asarray(q_frd2ned, dtype=float).reshape(-1)
        t = float(thrust_norm)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SetpointError(f"attitude setpoint: q {q_frd2ned!r}, thrust {thrust_norm!r} are not numbers") from None
    if q.shape != (4,):
        raise SetpointError(f"q_frd2ned: expected 4 values, got {q.size}")
    if not 0.0 <= t <= 1.0:
        raise SetpointError(f"thrust_norm {t} outside 0..1")
    a, b, c, d = q.tolist()
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c) and math.isfinite(d)):
        raise SetpointError(f"q_frd2ned {[a, b, c, d]} not finite")
    nq = math.sqrt(q.dot(q))  # np.linalg.norm of a 1-D float vector: this dot, this square root
    if abs(nq - 1.0) > lim.quat_norm_tol:
        raise SetpointError(f"q_frd2ned norm {nq:.3f} not within {lim.quat_norm_tol:g} of 1")
    yr = math.nan
    if body_rates is not None:
        r = check_vec(body_rates, 3, lim.rate_rad_s, "body_rates_frd_rad_s")
        yr = float(r[2])
    return q / nq, t, yr


def check_rates(rates_frd_rad_s: object, thrust_norm: object, lim: SetpointLimits = LIMITS) -> tuple[np.ndarray, float]:
    """(rates, thrust in [0, 1]) of a body-rates setpoint."""
    r = check_vec(rates_frd_rad_s, 3, lim.rate_rad_s, "rates_frd_rad_s")
    try:
        t = float(thrust_norm)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise SetpointError(f"thrust_norm: expected a number, got {thrust_norm!r}") from None
    if not 0.0 <= t <= 1.0:
        raise SetpointError(f"thrust_norm {t} outside 0..1")
    return r, t


def check_actuator_values(u_norm: tuple | list, n: int) -> np.ndarray | None:
    """The fast path of :func:`check_actuator` for a sequence of numbers (the server's controls): a new
    array, or None if these are not n plain numbers (then :func:`check_actuator` decides)."""
    if len(u_norm) != n:
        return None
    try:
        for c in u_norm:
            if not 0.0 <= c <= 1.0:  # also False for NaN
                raise SetpointError(f"u_norm {list(u_norm)} outside 0..1")
        u = np.array(u_norm, dtype=float)
    except (TypeError, ValueError) as e:
        if isinstance(e, SetpointError):
            raise
        return None
    return u if u.shape == (n,) else None


def check_actuator(u_norm: object, n: int) -> np.ndarray:
    """Direct normalized motor commands: n values, each in [0, 1], as a new array."""
    if type(u_norm) is tuple or type(u_norm) is list:
        u = check_actuator_values(u_norm, n)
        if u is not None:
            return u
    try:
        u = np.asarray(u_norm, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise SetpointError(f"u_norm: expected {n} numbers, got {u_norm!r}") from None
    if u.shape != (n,):
        raise SetpointError(f"u_norm: expected {n} values (one per motor), got {u.size}")
    if not np.all(np.isfinite(u)) or np.any(u < 0.0) or np.any(u > 1.0):
        raise SetpointError(f"u_norm {u.tolist()} outside 0..1")
    return u.copy()


def wire_quaternion(q: tuple[float, float, float, float], lim: SetpointLimits = LIMITS) -> np.ndarray:
    """A MAVLink quaternion (float32 values) normalized to float64, after the same finiteness and norm
    check as :func:`check_attitude` (which the core then applies to the result)."""
    a, b, c, d = q
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c) and math.isfinite(d)):
        raise SetpointError(f"q_frd2ned {[a, b, c, d]} not finite")
    n = math.sqrt(a * a + b * b + c * c + d * d)
    if abs(n - 1.0) > lim.quat_norm_tol:
        raise SetpointError(f"q_frd2ned norm {n:.3f} not within {lim.quat_norm_tol:g} of 1")
    return np.array(q, dtype=np.float64) / n
