"""Attitude and body-rate tracking (pure numpy): what a flight without position setpoints can be judged on.

A manual (stabilized, acro) PX4 flight has no position reference, but PX4 logs the inner loops' setpoints and
what they achieved: ``vehicle_attitude_setpoint`` against ``vehicle_attitude`` and ``vehicle_rates_setpoint``
against ``vehicle_angular_velocity``.  Definitions (on the *setpoint's* time base, like the position errors):

* attitude error: the achieved attitude is the sample at or before each setpoint time (the attitude topic is
  faster than the setpoint); ``q_e = conj(q_sp) * q`` (FRD body), its rotation angle ``2 acos(|w_e|)`` gives
  ``att_err_rms_deg`` and ``att_err_max_deg``; the ZYX Euler differences (wrapped) give
  ``roll_err_rms_deg``, ``pitch_err_rms_deg``, ``yaw_err_rms_deg``;
* rate error: the angular velocity interpolated linearly onto each rates-setpoint time, per FRD axis:
  ``roll_rate_err_rms_deg_s``, ``pitch_rate_err_rms_deg_s``, ``yaw_rate_err_rms_deg_s``.

Samples with a non-finite setpoint are left out.  None when the log lacks either series in the segment.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .flightlog import FlightLog, Series

__all__ = ["ATTITUDE_KEYS", "attitude_metrics"]

ATTITUDE_KEYS = ("att_err_rms_deg", "att_err_max_deg", "roll_err_rms_deg", "pitch_err_rms_deg", "yaw_err_rms_deg",
                 "roll_rate_err_rms_deg_s", "pitch_rate_err_rms_deg_s", "yaw_rate_err_rms_deg_s")


def _held(t_src: np.ndarray, v: np.ndarray, t_dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``v`` at or before each ``t_dst`` (mask of the destinations that have one)."""
    idx = np.searchsorted(t_src, t_dst, side="right") - 1
    ok = idx >= 0
    return v[np.maximum(idx, 0)], ok


def _euler_zyx(q: np.ndarray) -> np.ndarray:
    """(N, 4) [w, x, y, z] -> (N, 3) roll, pitch, yaw (vectorized frames.quat_to_euler)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def _rms_deg(x: np.ndarray) -> float:
    return float(math.degrees(math.sqrt(float(np.mean(x * x)))))


def attitude_errors(att: Series, sp: Series) -> dict[str, Any]:
    q_sp = np.asarray(sp["q_frd2ned"], dtype=np.float64)
    good = np.all(np.isfinite(q_sp), axis=1)
    t, q_sp = sp.t_us[good], q_sp[good]
    q, ok = _held(att.t_us, np.asarray(att["q_frd2ned"], dtype=np.float64), t)
    q, q_sp = q[ok], q_sp[ok]
    if len(q) == 0:
        return {}
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    q_sp = q_sp / np.linalg.norm(q_sp, axis=1, keepdims=True)
    w_e = np.abs(np.sum(q * q_sp, axis=1))  # |scalar part of conj(q_sp) * q|
    angle = 2.0 * np.arccos(np.clip(w_e, 0.0, 1.0))
    d = _euler_zyx(q) - _euler_zyx(q_sp)
    d = (d + np.pi) % (2.0 * np.pi) - np.pi
    return {"att_err_rms_deg": _rms_deg(angle), "att_err_max_deg": float(math.degrees(float(angle.max()))),
            "roll_err_rms_deg": _rms_deg(d[:, 0]), "pitch_err_rms_deg": _rms_deg(d[:, 1]),
            "yaw_err_rms_deg": _rms_deg(d[:, 2]), "attitude_samples": len(angle)}


def rate_errors(rates: Series, sp: Series) -> dict[str, Any]:
    r_sp = np.asarray(sp["rates_frd_rad_s"], dtype=np.float64)
    good = np.all(np.isfinite(r_sp), axis=1) & (sp.t_us >= rates.t_us[0]) & (sp.t_us <= rates.t_us[-1])
    t, r_sp = sp.t_us[good], r_sp[good]
    if len(t) == 0:
        return {}
    w = np.asarray(rates["rates_frd_rad_s"], dtype=np.float64)
    r = np.column_stack([np.interp(t, rates.t_us, w[:, k]) for k in range(3)])
    e = r - r_sp
    return {"roll_rate_err_rms_deg_s": _rms_deg(e[:, 0]), "pitch_rate_err_rms_deg_s": _rms_deg(e[:, 1]),
            "yaw_rate_err_rms_deg_s": _rms_deg(e[:, 2]), "rate_samples": len(t)}


def attitude_metrics(log: FlightLog, t0: int, t1: int) -> dict[str, Any]:
    """:data:`ATTITUDE_KEYS` over [t0, t1] (None where the log has no such pair)."""
    out: dict[str, Any] = dict.fromkeys(ATTITUDE_KEYS)
    att, asp = log.attitude, log.attitude_setpoint
    if att is not None and asp is not None and len(att) and "q_frd2ned" in asp:
        w = asp.window(t0, t1)
        if len(w):
            out.update(attitude_errors(att, w))
    rates, rsp = log.rates, log.rates_setpoint
    if rates is not None and rsp is not None and len(rates) > 1 and "rates_frd_rad_s" in rsp:
        w = rsp.window(t0, t1)
        if len(w):
            out.update(rate_errors(rates, w))
    return out
