"""Sliding-mode position and attitude control, the SSA-MPC-SMC seed's dynamics loop ("Quadcopter trajectory
tracking control based on SSA-MPC-SMC"), and the ``smc`` baseline (that loop alone, driven by the position
reference directly -- the seed's SMC comparison).

The seed's sliding surface and switching law (with e a tracking error, Lambda > 0 diagonal)::

    s = e_dot + 2 Lambda e + Lambda^2 int_0^t e dtau          (Slotine's (d/dt + Lambda)^2 int e)
    u = u_eq + u_sw,   u_sw = -k_sw F(s),   F(s) = sat(s / phi')  (the boundary layer phi')

``u_eq`` makes ``s_dot = 0`` on the nominal model; ``s = 0`` then gives ``e`` a double pole at ``-Lambda``,
and inside the boundary layer the switching term is the linear gain ``k_sw / phi'`` (a third pole at
``-k_sw / phi'``).  Outside it, ``s`` reaches the layer at the rate ``k_sw`` minus the unmodelled part.

Frames: the seed's T (body -> world) and R (Euler-rate) matrices are the ZYX aerospace DCM and Euler
kinematics, which hold unchanged in our NED world / FRD body (gravity +g along NED z); no frame conversion
is needed.  Translation (NED, per axis)::

    m a = -f R e3 + m g e3 + F_d  ->  a_cmd = a_d - 2 Lambda_p e_v - Lambda_p^2 e_p - k_p sat(s_p / phi_p)
    f R_d e3 = m (g e3 - a_cmd)   (thrust magnitude projected on the current body axis, Lee et al.), R_d from
                                    the thrust direction and the reference yaw -> phi_d, theta_d

Rotation (``smc``: on the Euler-angle error, ``e_dot = R(delta) omega - delta_dot_d``)::

    delta_ddot_cmd = delta_ddot_d - 2 Lambda_a e_dot - Lambda_a^2 e - k_a sat(s_a / phi_a)
    omega_dot_cmd = R(delta)^-1 delta_ddot_cmd   (the R_dot omega term is neglected: small at the rates
                                                  flown, and inside what the switching term absorbs)
    M = J omega_dot_cmd + omega x J omega        (the rigid body; the seed's N(delta), C(delta, delta_dot)
                                                  form is the same dynamics in Euler coordinates)

The tilt references phi_d, theta_d have no analytic derivative here (they come from the translational law
at each tick): delta_dot_d = (0, 0, psi_dot_d), delta_ddot_d = 0 -- the integral term removes the lag this
leaves.

Gains (the seed gives none; ``docs/ssa_mpc_smc.md`` derives them): Lambda_p = 1.5 rad/s, Lambda_a = 8 rad/s
(below the 20 rad/s of the 0.05 s motor lag of quad_1p44kg); k_sw bounds the disturbance the model does not
have: k_p = 1.5 m/s^2 (F_d's 0.5 N / 1.44 kg = 0.35 m/s^2 plus 20 % mass error on g), k_a = 25 rad/s^2
(F_d's 0.5 N m / 0.03 kg m^2 = 17 rad/s^2).  phi' from the chattering measured in flight
(``docs/ssa_mpc_smc.md``: RMS rate of the commanded torque and thrust over phi'): phi_a = 4.5 rad/s (the
earlier k_sw / (2 Lambda) = 1.5 rad/s chattered at 28 N m/s RMS torque rate, 4.5 at 11 N m/s, and tracked
better under the disturbance), phi_p = 1.5 m/s; the yaw layer stays 0.5 rad/s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, R_frd2ned, dcm_to_quat, quat_to_euler, wrap_pi
from firmware_profiles.specs import Param, PluginInfo

from ._util import jsonable
from .base import Reference, ThrustTorques, VehicleState
from .cascade import desired_rotation
from .model import nominal_vehicle

E3 = np.array([0.0, 0.0, 1.0])


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross costs tens of microseconds a call here)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def sat(x: np.ndarray) -> np.ndarray:
    """The seed's F(s) applied to s / phi': 1 above, s / phi' inside the layer, -1 below."""
    return np.clip(x, -1.0, 1.0)


def euler_rate_matrix(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """The seed's R: delta_dot = R omega (ZYX Euler angles, body rates)."""
    sp, cp = math.sin(roll_rad), math.cos(roll_rad)
    ct = math.cos(pitch_rad)
    ct = math.copysign(max(abs(ct), 1e-3), ct)  # away from the pitch singularity
    tt = math.sin(pitch_rad) / ct
    return np.array([[1.0, sp * tt, cp * tt], [0.0, cp, -sp], [0.0, sp / ct, cp / ct]])


def body_to_world(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """The seed's T: X_dot = T v (the ZYX DCM, body -> world)."""
    cf, sf = math.cos(roll_rad), math.sin(roll_rad)
    ct, st = math.cos(pitch_rad), math.sin(pitch_rad)
    cs, ss = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[cs * ct, cs * st * sf - ss * cf, cs * st * cf + ss * sf],
                     [ss * ct, ss * st * sf + cs * cf, ss * st * cf - cs * sf],
                     [-st, ct * sf, ct * cf]])


def thrust_and_tilt(a_cmd_ned_m_s2: np.ndarray, R: np.ndarray, yaw_d_rad: float, mass_kg: float,
                    max_tilt_rad: float) -> tuple[float, np.ndarray]:
    """(f (N), delta_d = (phi_d, theta_d, psi_d)) for a commanded acceleration: f R_d e3 = m (g e3 - a_cmd),
    the direction limited to ``max_tilt_rad`` from the vertical, f projected on the current body axis."""
    w = GRAVITY_M_S2 * E3 - a_cmd_ned_m_s2
    if w[2] < 1e-3:
        w = np.array([w[0], w[1], 1e-3])  # never command thrust downwards
    horiz = math.hypot(w[0], w[1])
    lim = math.tan(max_tilt_rad) * w[2]
    if horiz > lim:
        w = np.array([w[0] * lim / horiz, w[1] * lim / horiz, w[2]])
    b3d = w / np.linalg.norm(w)
    thrust_n = float(mass_kg * w @ (R @ E3))
    roll, pitch, _ = quat_to_euler(dcm_to_quat(desired_rotation(b3d, yaw_d_rad)))
    return thrust_n, np.array([roll, pitch, yaw_d_rad])


class SlidingSurface:
    """One vector sliding-mode channel: s = e_dot + 2 Lambda e + Lambda^2 int e, the integral clamped;
    ``law(e, e_dot, dt)`` -> the feedback part of the acceleration, -2 Lambda e_dot - Lambda^2 e -
    k_sw sat(s / phi')."""

    def __init__(self, lam: np.ndarray, k_sw: np.ndarray, phi: np.ndarray, integral_limit: float) -> None:
        self.lam, self.k_sw, self.phi = (np.asarray(lam, float), np.asarray(k_sw, float), np.asarray(phi, float))
        self.integral_limit = float(integral_limit)
        self.integ = np.zeros(self.lam.shape)
        self.s = np.zeros(self.lam.shape)

    def reset(self) -> None:
        self.integ = np.zeros(self.lam.shape)
        self.s = np.zeros(self.lam.shape)

    def law(self, e: np.ndarray, e_dot: np.ndarray, dt_s: float) -> np.ndarray:
        if math.isfinite(dt_s) and dt_s > 0.0 and np.all(np.isfinite(e)):
            lim = self.integral_limit
            self.integ = np.clip(self.integ + e * dt_s, -lim, lim)
        lam = self.lam
        self.s = e_dot + 2.0 * lam * e + lam ** 2 * self.integ
        return -2.0 * lam * e_dot - lam ** 2 * e - self.k_sw * sat(self.s / self.phi)


def finite_inputs(state: VehicleState, reference: Reference) -> bool:
    return bool(np.all(np.isfinite(state.pos_ned_m)) and np.all(np.isfinite(state.vel_ned_m_s))
                and np.all(np.isfinite(state.q_frd2ned)) and np.all(np.isfinite(state.rates_frd_rad_s))
                and np.all(np.isfinite(reference.pos_ned_m)) and np.all(np.isfinite(reference.vel_ned_m_s))
                and np.all(np.isfinite(reference.acc_ned_m_s2)) and math.isfinite(reference.yaw_rad)
                and math.isfinite(reference.yaw_rate_rad_s))


NAN_COMMAND = ThrustTorques(math.nan, np.full(3, math.nan))


class Smc:
    """Sliding-mode position + attitude control (the seed's SMC baseline), thrust + torques."""

    name = "smc"
    command_kind = ThrustTorques.kind
    PARAMS = (
        Param("lambda_pos_rad_s", float, 1.5, "rad/s", "position surface Lambda_p", low=0.0),
        Param("k_sw_pos_m_s2", float, 1.5, "m/s^2", "position switching gain k_p", low=0.0, low_inclusive=True),
        Param("phi_pos_m_s", float, 1.5, "m/s", "position boundary layer phi_p", low=0.0),
        Param("lambda_att_rad_s", float, 8.0, "rad/s", "attitude surface Lambda_a", low=0.0),
        Param("k_sw_att_rad_s2", float, 25.0, "rad/s^2", "attitude switching gain k_a", low=0.0,
              low_inclusive=True),
        Param("phi_att_rad_s", float, 4.5, "rad/s", "attitude boundary layer phi_a", low=0.0),
        Param("lambda_yaw_rad_s", float, 2.0, "rad/s", "yaw surface Lambda (the yaw torque authority is small)",
              low=0.0),
        Param("k_sw_yaw_rad_s2", float, 2.0, "rad/s^2", "yaw switching gain", low=0.0, low_inclusive=True),
        Param("phi_yaw_rad_s", float, 0.5, "rad/s", "yaw boundary layer", low=0.0),
        Param("max_tilt_rad", float, 0.6, "rad", "tilt limit of the thrust direction", low=0.0),
        Param("integral_limit", float, 5.0, "m s / rad s", "clamp of each integral", low=0.0),
    )

    def __init__(self, profile: Any = None, *, lambda_pos_rad_s: float = 1.5, k_sw_pos_m_s2: float = 1.5,
                 phi_pos_m_s: float = 1.5, lambda_att_rad_s: float = 8.0, k_sw_att_rad_s2: float = 25.0,
                 phi_att_rad_s: float = 4.5, lambda_yaw_rad_s: float = 2.0,
                 k_sw_yaw_rad_s2: float = 2.0, phi_yaw_rad_s: float = 0.5, max_tilt_rad: float = 0.6, integral_limit: float = 5.0) -> None:
        self.vehicle = nominal_vehicle(profile)
        self.J = np.asarray(self.vehicle.inertia_diag_kg_m2, float)
        self.max_tilt_rad = float(max_tilt_rad)
        self.pos = SlidingSurface(np.full(3, lambda_pos_rad_s), np.full(3, k_sw_pos_m_s2), np.full(3, phi_pos_m_s),
                                  integral_limit)
        self.att = SlidingSurface(np.array([lambda_att_rad_s] * 2 + [lambda_yaw_rad_s]),
                                  np.array([k_sw_att_rad_s2] * 2 + [k_sw_yaw_rad_s2]),
                                  np.array([phi_att_rad_s] * 2 + [phi_yaw_rad_s]), integral_limit)
        self._cfg = {"lambda_pos_rad_s": float(lambda_pos_rad_s), "k_sw_pos_m_s2": float(k_sw_pos_m_s2),
                     "phi_pos_m_s": float(phi_pos_m_s), "lambda_att_rad_s": float(lambda_att_rad_s),
                     "k_sw_att_rad_s2": float(k_sw_att_rad_s2), "phi_att_rad_s": float(phi_att_rad_s),
                     "lambda_yaw_rad_s": float(lambda_yaw_rad_s), "k_sw_yaw_rad_s2": float(k_sw_yaw_rad_s2),
                     "phi_yaw_rad_s": float(phi_yaw_rad_s),
                     "max_tilt_rad": self.max_tilt_rad, "integral_limit": float(integral_limit)}
        self._last: dict[str, Any] = {}

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.pos.reset()
        self.att.reset()
        self._last = {}

    def attitude_torque(self, state: VehicleState, euler: np.ndarray, delta_d: np.ndarray,
                        yaw_rate_d_rad_s: float, dt_s: float) -> np.ndarray:
        w = np.asarray(state.rates_frd_rad_s, float)
        Rm = euler_rate_matrix(euler[0], euler[1])
        e = np.array([euler[0] - delta_d[0], euler[1] - delta_d[1], wrap_pi(euler[2] - delta_d[2])])
        e_dot = Rm @ w - np.array([0.0, 0.0, yaw_rate_d_rad_s])
        dd_cmd = self.att.law(e, e_dot, dt_s)
        w_dot = np.linalg.solve(Rm, dd_cmd)
        M = self.J * w_dot + cross3(w, self.J * w)
        self._last.update({"att_err_rad": e, "s_att": self.att.s, "integ_att_err_rad_s": self.att.integ})
        return np.clip(M, -np.asarray(self.vehicle.max_torque_nm), np.asarray(self.vehicle.max_torque_nm))

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        if not finite_inputs(state, reference):
            return NAN_COMMAND
        e_p = np.asarray(state.pos_ned_m, float) - np.asarray(reference.pos_ned_m, float)
        e_v = np.asarray(state.vel_ned_m_s, float) - np.asarray(reference.vel_ned_m_s, float)
        a_cmd = np.asarray(reference.acc_ned_m_s2, float) + self.pos.law(e_p, e_v, dt_s)
        q = np.asarray(state.q_frd2ned, float)
        R = R_frd2ned(q)
        thrust_n, delta_d = thrust_and_tilt(a_cmd, R, float(reference.yaw_rad), self.vehicle.mass_kg,
                                            self.max_tilt_rad)
        thrust_n = min(max(thrust_n, 0.0), self.vehicle.max_total_thrust_n)
        self._last = {"pos_err_ned_m": e_p, "s_pos": self.pos.s, "integ_pos_err_ned_m_s": self.pos.integ,
                      "att_ref_rad": delta_d, "thrust_n": thrust_n}
        M = self.attitude_torque(state, quat_to_euler(q), delta_d, float(reference.yaw_rate_rad_s), dt_s)
        return ThrustTorques(thrust_n, M)

    def internals(self) -> Mapping[str, Any]:
        return jsonable({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self._last.items()})

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, **self._cfg, "mass_kg": self.vehicle.mass_kg}


PLUGINS = (PluginInfo("controller", Smc.name, Smc, Smc.PARAMS,
                      "sliding-mode position + attitude control (SSA-MPC-SMC paper's SMC baseline), "
                      "thrust + torques"),)
