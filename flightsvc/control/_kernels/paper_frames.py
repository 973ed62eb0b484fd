"""The paper's frames in one compiled call (the fast path of :func:`flightsvc.control.model.paper_state` /
``paper_reference``, used by the step kernels): packed vectors whose layout is this module's.  The
conversions themselves are :mod:`firmware_profiles.frames`'."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_profiles.frames import frd_to_flu, ned_to_enu, q_frd2ned_to_q_flu2enu, quat_to_euler

from .._util import f64
from ..base import Reference, VehicleState


@njit(cache=True)
def _paper_state_kernel(pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, q_frd2ned: np.ndarray,
                        rates_frd_rad_s: np.ndarray) -> np.ndarray:
    """[pos_enu(3), vel_enu(3), roll, pitch, yaw (FLU -> ENU ZYX), rates_flu(3)] in one compiled call
    (the conversions themselves are frames.py's)."""
    out = np.empty(12)
    out[0:3] = ned_to_enu(pos_ned_m)
    out[3:6] = ned_to_enu(vel_ned_m_s)
    out[6:9] = quat_to_euler(q_frd2ned_to_q_flu2enu(q_frd2ned))
    out[9:12] = frd_to_flu(rates_frd_rad_s)
    return out


@njit(cache=True)
def _paper_reference_kernel(pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, acc_ned_m_s2: np.ndarray
                            ) -> np.ndarray:
    out = np.empty(9)
    out[0:3] = ned_to_enu(pos_ned_m)
    out[3:6] = ned_to_enu(vel_ned_m_s)
    out[6:9] = ned_to_enu(acc_ned_m_s2)
    return out


@njit(cache=True)
def paper_inputs_kernel(pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray, q_frd2ned: np.ndarray,
                         rates_frd_rad_s: np.ndarray, ref_pos_ned_m: np.ndarray, ref_vel_ned_m_s: np.ndarray,
                         ref_acc_ned_m_s2: np.ndarray) -> np.ndarray:
    out = np.empty(21)
    out[0:12] = _paper_state_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s)
    out[12:21] = _paper_reference_kernel(ref_pos_ned_m, ref_vel_ned_m_s, ref_acc_ned_m_s2)
    return out


def paper_state_list(state: VehicleState) -> list[float]:
    """Fast path of ``model.paper_state``: ``[x, y, z, vx, vy, vz (ENU), roll, pitch, yaw, p, q, r (FLU)]``."""
    return _paper_state_kernel(f64(state.pos_ned_m), f64(state.vel_ned_m_s), f64(state.q_frd2ned),
                               f64(state.rates_frd_rad_s)).tolist()


def paper_reference_list(ref: Reference) -> list[float]:
    """Fast path of ``model.paper_reference``: ``[pos, vel, acc (ENU, 9), yaw_enu, yaw_rate_enu]``."""
    out = _paper_reference_kernel(f64(ref.pos_ned_m), f64(ref.vel_ned_m_s), f64(ref.acc_ned_m_s2)).tolist()
    out.append(0.5 * math.pi - float(ref.yaw_rad))
    out.append(-float(ref.yaw_rate_rad_s))
    return out


def paper_inputs_list(state: VehicleState, ref: Reference) -> list[float]:
    """:func:`paper_state_list` + :func:`paper_reference_list` in one compiled call (23 floats)."""
    out = paper_inputs_kernel(f64(state.pos_ned_m), f64(state.vel_ned_m_s), f64(state.q_frd2ned),
                               f64(state.rates_frd_rad_s), f64(ref.pos_ned_m), f64(ref.vel_ned_m_s),
                               f64(ref.acc_ned_m_s2)).tolist()
    out.append(0.5 * math.pi - float(ref.yaw_rad))
    out.append(-float(ref.yaw_rate_rad_s))
    return out
