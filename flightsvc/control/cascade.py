"""Geometric position and attitude loops (Lee, Leok & McClamroch, "Geometric tracking control of a quadrotor
UAV on SE(3)", CDC 2010) and the ``cascade`` plug-in that runs an outer law and an inner one at their own
rates.

The paper's frames are ours: inertial z down (NED), body z down (FRD), thrust ``f`` along ``-b3``, so
``m a = m g e3 - f R e3`` (its eq. 3).

* ``geometric_position`` (outer, attitude + thrust): eqs. (11)-(15) -- the errors ``e_x``, ``e_v``, the
  desired thrust direction ``b3d = -A / |A|`` with ``A = -k_x e_x - k_v e_v - m g e3 + m xdd_d`` (plus an
  integral of ``e_x``, not in the paper, for model errors), ``b1d`` from the reference yaw, and the collective
  thrust ``f = -A . R e3`` (eq. 15).  Gains are accelerations per metre (``k_x = m kp_s2``), so one set flies
  any vehicle.
* the inner attitude law, eq. (16) with ``Omega_d = 0``: ``M = -k_R e_R - k_Omega Omega + Omega x J Omega``,
  ``e_R = 1/2 vee(R_d^T R - R^T R_d)`` (eq. 10), gains scaled by the inertia (``k_R = J k_att_s2``).
* ``cascade``: the outer law every ``rate_hz / outer_rate_hz`` ticks (its attitude + thrust held between),
  the inner law every tick -> thrust + torques.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned, dcm_to_quat
from firmware_profiles.specs import Param, PluginInfo

from ._util import jsonable
from .base import AttitudeThrust, Reference, ThrustTorques, VehicleState
from .model import nominal_vehicle

E3 = np.array([0.0, 0.0, 1.0])


def plain(d: Mapping[str, Any]) -> dict[str, Any]:
    """Internals as JSON-able values: arrays as lists, non-finite numbers as None."""
    return jsonable({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()})


def vee(S: np.ndarray) -> np.ndarray:
    """The vee map of a skew-symmetric matrix (the inverse of the hat map)."""
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def desired_rotation(b3d: np.ndarray, yaw_rad: float) -> np.ndarray:
    """R_d = [b1d, b2d, b3d]: b2d = b3d x b1c / |b3d x b1c|, b1d = b2d x b3d, b1c the yaw heading."""
    b1c = np.array([np.cos(yaw_rad), np.sin(yaw_rad), 0.0])
    b2d = np.cross(b3d, b1c)
    b2d = b2d / np.linalg.norm(b2d)
    return np.column_stack((np.cross(b2d, b3d), b2d, b3d))


def attitude_moment(R: np.ndarray, omega_frd_rad_s: np.ndarray, R_d: np.ndarray, k_R: np.ndarray,
                    k_omega: np.ndarray, J_diag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (16) with Omega_d = 0: (M (N m, FRD), e_R)."""
    e_R = 0.5 * vee(R_d.T @ R - R.T @ R_d)  # eq. (10)
    w = omega_frd_rad_s
    return -k_R * e_R - k_omega * w + np.cross(w, J_diag * w), e_R


class GeometricPosition:
    """Lee et al. 2010 position loop (eqs. 11-15): attitude + collective thrust."""

    name = "geometric_position"
    command_kind = AttitudeThrust.kind
    PARAMS = (
        Param("kp_s2", float, 6.0, "1/s^2", "position gain k_x / m", low=0.0),
        Param("kd_s", float, 5.0, "1/s", "velocity gain k_v / m", low=0.0),
        Param("ki_s3", float, 1.0, "1/s^3", "position-error integral gain / m", low=0.0, low_inclusive=True),
        Param("integral_limit_m_s", float, 0.5, "m s", "integrator clamp per axis", low=0.0, low_inclusive=True),
    )

    def __init__(self, profile: Any = None, *, kp_s2: float = 6.0, kd_s: float = 5.0, ki_s3: float = 1.0,
                 integral_limit_m_s: float = 0.5) -> None:
        self.vehicle = nominal_vehicle(profile)
        self.kp_s2, self.kd_s, self.ki_s3 = float(kp_s2), float(kd_s), float(ki_s3)
        self.integral_limit_m_s = float(integral_limit_m_s)
        self.integ_pos_err_ned_m_s = np.zeros(3)
        self._last: dict[str, Any] = {}

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.integ_pos_err_ned_m_s = np.zeros(3)
        self._last = {}

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> AttitudeThrust:
        m = self.vehicle.mass_kg
        e_x = np.asarray(state.pos_ned_m, float) - np.asarray(reference.pos_ned_m, float)  # eq. (11)
        e_v = np.asarray(state.vel_ned_m_s, float) - np.asarray(reference.vel_ned_m_s, float)
        if np.isfinite(dt_s) and dt_s > 0.0 and np.all(np.isfinite(e_x)):
            lim = self.integral_limit_m_s
            self.integ_pos_err_ned_m_s = np.clip(self.integ_pos_err_ned_m_s + e_x * dt_s, -lim, lim)
        acc_d = np.asarray(reference.acc_ned_m_s2, float)
        A = m * (-self.kp_s2 * e_x - self.kd_s * e_v - self.ki_s3 * self.integ_pos_err_ned_m_s
                 - GRAVITY_M_S2 * E3 + acc_d)  # eq. (12)'s bracket
        b3d = -A / np.linalg.norm(A)
        R = R_frd2ned(np.asarray(state.q_frd2ned, float))
        thrust_n = float(-A @ (R @ E3))  # eq. (15)
        if not np.all(np.isfinite(state.rates_frd_rad_s)):
            thrust_n = float("nan")  # not used here, but a broken estimate must not give a plausible command
        q_d = dcm_to_quat(desired_rotation(b3d, float(reference.yaw_rad)))
        self._last = {"pos_err_ned_m": e_x, "vel_err_ned_m_s": e_v,
                      "integ_pos_err_ned_m_s": self.integ_pos_err_ned_m_s, "thrust_n": thrust_n}
        return AttitudeThrust(q_d, thrust_n, float(reference.yaw_rate_rad_s))

    def internals(self) -> Mapping[str, Any]:
        return plain(self._last)

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "kp_s2": self.kp_s2, "kd_s": self.kd_s, "ki_s3": self.ki_s3,
                "integral_limit_m_s": self.integral_limit_m_s, "mass_kg": self.vehicle.mass_kg}


class Cascade:
    """Outer law (attitude + thrust) at outer_rate_hz over the geometric attitude loop at rate_hz."""

    name = "cascade"
    command_kind = ThrustTorques.kind
    PARAMS = (
        Param("outer", str, "geometric_position", "", "outer controller (its command kind: attitude)"),
        Param("outer_rate_hz", float, 50.0, "Hz", "outer loop rate (divides rate_hz)", low=0.0),
        Param("rate_hz", float, 100.0, "Hz", "inner loop rate = the control rate", low=0.0),
        Param("k_att_s2", float, 150.0, "1/s^2", "attitude gain k_R / J", low=0.0),
        Param("k_rate_s", float, 24.0, "1/s", "rate gain k_Omega / J", low=0.0),
    )

    def __init__(self, profile: Any = None, *, outer: str = "geometric_position", outer_rate_hz: float = 50.0,
                 rate_hz: float = 100.0, k_att_s2: float = 150.0, k_rate_s: float = 24.0) -> None:
        from .registry import make_controller

        self.outer = make_controller(outer, profile)
        if self.outer.command_kind != AttitudeThrust.kind:
            raise ValueError(f"cascade: outer controller {outer!r} commands {self.outer.command_kind!r}; "
                             "the inner attitude loop needs 'attitude'")
        ratio = float(rate_hz) / float(outer_rate_hz)
        if not (ratio >= 1.0 and abs(ratio - round(ratio)) < 1e-9):
            raise ValueError(f"cascade: rate_hz={rate_hz:g} must be a whole multiple of outer_rate_hz="
                             f"{outer_rate_hz:g}")
        self.rate_hz = float(rate_hz)
        self.outer_rate_hz = float(outer_rate_hz)
        self.every = round(ratio)
        self.vehicle = nominal_vehicle(profile)
        self.J_diag = np.asarray(self.vehicle.inertia_diag_kg_m2, float)
        self.k_att_s2, self.k_rate_s = float(k_att_s2), float(k_rate_s)
        self._k = 0
        self._held: AttitudeThrust | None = None
        self._last: dict[str, Any] = {}

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.outer.reset(state, reference)
        self._k = 0
        self._held = None
        self._last = {}

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        if self._k % self.every == 0 or self._held is None or not self._held.is_finite():
            self._held = self.outer.step(state, reference, dt_s * self.every)
        self._k += 1
        att = self._held
        R = R_frd2ned(np.asarray(state.q_frd2ned, float))
        R_d = R_frd2ned(np.asarray(att.q_frd2ned, float))
        M, e_R = attitude_moment(R, np.asarray(state.rates_frd_rad_s, float), R_d, self.J_diag * self.k_att_s2,
                                 self.J_diag * self.k_rate_s, self.J_diag)
        self._last = {"att_err_frd": e_R, "torque_frd_nm": M}
        return ThrustTorques(float(att.thrust_n), M)

    def internals(self) -> Mapping[str, Any]:
        return {**self.outer.internals(), **plain(self._last)}

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "outer": dict(self.outer.config()), "outer_rate_hz": self.outer_rate_hz,
                "rate_hz": self.rate_hz, "k_att_s2": self.k_att_s2, "k_rate_s": self.k_rate_s}


PLUGINS = (
    PluginInfo("controller", GeometricPosition.name, GeometricPosition, GeometricPosition.PARAMS,
               "geometric position loop (Lee et al. 2010), attitude + thrust"),
    PluginInfo("controller", Cascade.name, Cascade, Cascade.PARAMS,
               "outer law (default geometric_position) at outer_rate_hz over the geometric attitude loop, "
               "thrust + torques"),
)
