"""``pid``: the comparison paper's cascaded PID with desired angles (section "PID").

Outer loop (paper frame: ENU world, FLU body, see :mod:`.model`), errors ``e = r - X``:

    U1        = m / (cos phi cos theta) * (g + PID_z(e_z))                    (nonlinear tilt compensation)
    theta_des = (m xdd_des + PID_x(e_x)) / U1
    phi_des   = -(m ydd_des + PID_y(e_y)) / U1

Inner loop: ``U2 = PID_phi(phi_des - phi)``, ``U3 = PID_theta(theta_des - theta)``,
``U4 = PID_psi(psi_des - psi)``, then FLU torques -> FRD.

Deviations from the paper's text, all physical sign/robustness fixes:

* The paper writes ``m ydd = U1 sin(phi)``; with its own rotation matrix ``ydd = -U1/m sin(phi)``, so the
  desired roll carries a minus sign.
* Horizontal errors are taken in the heading frame (world rotated by the current yaw), so the desired
  pitch/roll are right at any heading (identical to the paper at yaw 0, its only case).
* ``d/dt e`` is computed analytically: ``v_ref - v`` for position, ``-body rate`` for roll/pitch (derivative
  on measurement; no finite-difference noise), ``yaw_rate_ref - r`` for yaw.
* ``cos phi cos theta`` is floored at ``min_cos_tilt``, the desired tilt clamped to ``max_tilt_rad``,
  integrators clamped (``integral_limit``) and frozen while the output saturates.

Gains: ``gains="paper"`` is the paper's GA-tuned table.  It does not fly on our plant: with a 100 Hz
zero-order-hold controller the attitude loops are pure P (Kd ~ 1e-4 N m s/rad, damping ratio ~ 0.001 at
Kp ~ 8.9 N m/rad, natural frequency ~ 28 rad/s for I = 0.0115 kg m^2) and x has no D term
(Kd,x = 0.00011); the vehicle diverges within seconds even at hover, with or without motor lag
(tests/test_controllers.py records it).  The default ``gains="retuned"`` keeps the paper's position P and I
gains and its z loop, adds the missing x/y damping (Kd = 4 N s/m, damping ratio ~ 0.8), and sets the
attitude loops to a 10 rad/s, damping-0.7 second-order response (5 rad/s in yaw), slow enough for a 100 Hz
command path behind a 50 ms motor lag; see :data:`RETUNED_PID_GAINS`.

Gains are specified for the paper's vehicle (:data:`.model.PAPER_VEHICLE`); with ``scale_to_vehicle``
(default) position gains scale with ``m / m_paper`` and attitude gains with ``I / I_paper`` per axis, so the
same closed loop flies a 30 g Crazyflie.

Implementation: :class:`ReferencePid` below is the law as written above, in plain NumPy (the reference);
the controller runs its compiled twin :class:`._kernels.pid.CompiledPid` by default (``impl="compiled"``;
``impl="reference"`` runs this one), tested bit-identical to it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, flu_to_frd

from ._kernels.pid import CompiledPid
from ._util import check_impl, clip_keep_nan, jsonable
from .base import Reference, ThrustTorques, VehicleState
from .model import (
    PAPER_VEHICLE,
    NominalVehicle,
    nominal_vehicle,
    paper_reference,
    paper_state,
    to_heading_frame,
    wrap_pi,
)


@dataclass(frozen=True)
class PidGains:
    kp_x: float
    ki_x: float
    kd_x: float
    kp_y: float
    ki_y: float
    kd_y: float
    kp_z: float
    ki_z: float
    kd_z: float
    kp_roll: float
    ki_roll: float
    kd_roll: float
    kp_pitch: float
    ki_pitch: float
    kd_pitch: float
    kp_yaw: float
    ki_yaw: float
    kd_yaw: float


PAPER_PID_GAINS = PidGains(
    kp_x=6.45, ki_x=0.089, kd_x=0.00011,
    kp_y=7.34, ki_y=0.00006, kd_y=0.51,
    kp_z=25.0, ki_z=0.97, kd_z=9.03,
    kp_roll=8.86, ki_roll=0.00004, kd_roll=0.0004,
    kp_pitch=8.43, ki_pitch=0.00062, kd_pitch=0.00011,
    kp_yaw=3.51, ki_yaw=0.008, kd_yaw=0.0053,
)
"""The paper's GA-tuned gains (its table; position gains act on force N/m, attitude on torque N m/rad)."""

def _att_gains(inertia_kg_m2: float, omega_rad_s: float, zeta: float) -> tuple[float, float]:
    return inertia_kg_m2 * omega_rad_s**2, 2.0 * zeta * inertia_kg_m2 * omega_rad_s


_I = PAPER_VEHICLE.inertia_diag_kg_m2
_KP_R, _KD_R = _att_gains(_I[0], 10.0, 0.7)
_KP_P, _KD_P = _att_gains(_I[1], 10.0, 0.7)
_KP_Y, _KD_Y = _att_gains(_I[2], 5.0, 0.7)
RETUNED_PID_GAINS = dataclasses.replace(
    PAPER_PID_GAINS,
    kd_x=4.0, kd_y=4.0,  # position: paper Kp/Ki kept, damping added (the paper's Kd,x is 0.00011)
    kp_roll=_KP_R, ki_roll=0.0, kd_roll=_KD_R,
    kp_pitch=_KP_P, ki_pitch=0.0, kd_pitch=_KD_P,
    kp_yaw=_KP_Y, ki_yaw=0.0, kd_yaw=_KD_Y,
)
"""Paper position gains + x/y damping; attitude at 10 rad/s / damping 0.7 (yaw 5 rad/s) for the paper's
vehicle (see the module doc for why)."""

GAIN_SETS: dict[str, PidGains] = {"paper": PAPER_PID_GAINS, "retuned": RETUNED_PID_GAINS}


class ReferencePid:
    """The cascaded PID law as the paper writes it, in plain NumPy: the reference implementation
    (``impl="reference"``), which :class:`._kernels.pid.CompiledPid` (the default) is tested equal to, bit
    for bit (``tests/test_control_step_identity.py``).

    The paper's equations (section "PID"; the paper does not number them), with ``e = r - X``:

    * (PID)       ``U = K_p e + K_i int e dt + K_d de/dt``
    * (altitude)  ``U1 = m / (cos phi cos theta) [g + K_p,z e_z + K_i,z int e_z + K_d,z de_z/dt]``
    * (x, y)      ``theta_des = [m xdd_des + PID_x(e_x)] / U1``,  ``phi_des = -[m ydd_des + PID_y(e_y)] / U1``
    * (attitude)  ``U2 = PID_phi(phi_des - phi)``, ``U3 = PID_theta(theta_des - theta)``,
      ``U4 = PID_psi(psi_des - psi)``

    with the module doc's deviations (heading frame, derivative on measurement, limits, anti-windup)."""

    def __init__(self, gains: PidGains, *, mass_kg: float, max_total_thrust_n: float,
                 max_torque_nm: Sequence[float], max_tilt_rad: float, min_cos_tilt: float,
                 integral_limit: float, z_acc_ff: bool) -> None:
        self.gains = gains
        self.m_kg = float(mass_kg)
        self.max_thrust_n = float(max_total_thrust_n)
        self.max_torque_nm = tuple(float(t) for t in max_torque_nm)
        self.max_tilt_rad = float(max_tilt_rad)
        self.min_cos_tilt = float(min_cos_tilt)
        self.integral_limit = float(integral_limit)
        self.z_acc_ff = bool(z_acc_ff)
        self.int_e_pos_enu_m_s = np.zeros(3)
        """``int e_x, e_y, e_z dt`` in the world ENU frame (rotated into the heading frame at use)."""
        self.int_e_att_rad_s = np.zeros(3)
        """``int e_phi, e_theta, e_psi dt``."""
        self._internals: dict[str, Any] = {}

    @property
    def integrators(self) -> np.ndarray:
        """[x, y, z (world ENU, m s), roll, pitch, yaw (rad s)] (a copy)."""
        return np.concatenate([self.int_e_pos_enu_m_s, self.int_e_att_rad_s])

    def reset(self) -> None:
        self.int_e_pos_enu_m_s[:] = 0.0
        self.int_e_att_rad_s[:] = 0.0
        self._internals = {}

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        k = self.gains
        m, g = self.m_kg, GRAVITY_M_S2
        X = paper_state(state)  # ENU world, FLU body, ZYX Euler angles (model.py)
        r = paper_reference(reference)
        phi, theta, psi = X.roll_rad, X.pitch_rad, X.yaw_rad
        p, q, r_rate = X.rates_flu_rad_s
        I_pos, I_att = self.int_e_pos_enu_m_s, self.int_e_att_rad_s
        dt_s = float(dt_s)

        # e(t) = r(t) - X(t); de/dt = v_r - v (analytic); horizontal parts in the heading frame
        e_w = r.pos_enu_m - X.pos_enu_m
        de_w = r.vel_enu_m_s - X.vel_enu_m_s
        c, s = math.cos(psi), math.sin(psi)
        e_x, e_y = to_heading_frame(c, s, e_w[0], e_w[1])
        de_x, de_y = to_heading_frame(c, s, de_w[0], de_w[1])
        xdd_des, ydd_des = to_heading_frame(c, s, r.acc_enu_m_s2[0], r.acc_enu_m_s2[1])
        int_e_x, int_e_y = to_heading_frame(c, s, I_pos[0], I_pos[1])
        e_z, de_z, int_e_z = e_w[2], de_w[2], I_pos[2]

        # altitude: U1 = m / (cos phi cos theta) [g + PID_z(e_z)]  (+ zdd_des with z_acc_ff)
        cos_tilt = max(math.cos(phi) * math.cos(theta), self.min_cos_tilt)
        pid_z = k.kp_z * e_z + k.ki_z * int_e_z + k.kd_z * de_z
        if self.z_acc_ff:
            pid_z += r.acc_enu_m_s2[2]
        U1_raw = m / cos_tilt * (g + pid_z)
        U1 = clip_keep_nan(U1_raw, 0.0, self.max_thrust_n)
        U1_div = U1 if U1 != U1 else max(U1, 0.1 * m * g)  # no division by ~0 thrust (NaN passes)

        # x, y: theta_des = [m xdd_des + PID_x(e_x)] / U1, phi_des = -[m ydd_des + PID_y(e_y)] / U1
        theta_des_raw = (m * xdd_des + k.kp_x * e_x + k.ki_x * int_e_x + k.kd_x * de_x) / U1_div
        phi_des_raw = -(m * ydd_des + k.kp_y * e_y + k.ki_y * int_e_y + k.kd_y * de_y) / U1_div
        theta_des = clip_keep_nan(theta_des_raw, -self.max_tilt_rad, self.max_tilt_rad)
        phi_des = clip_keep_nan(phi_des_raw, -self.max_tilt_rad, self.max_tilt_rad)

        # attitude: U2..U4 = PID of the angle errors; d/dt e = -rate for roll/pitch (derivative on measurement)
        psi_des, psid_des = r.yaw_rad, r.yaw_rate_rad_s
        e_phi = phi_des - phi
        e_theta = theta_des - theta
        e_psi = wrap_pi(psi_des - psi)
        U2_raw = k.kp_roll * e_phi + k.ki_roll * I_att[0] - k.kd_roll * p
        U3_raw = k.kp_pitch * e_theta + k.ki_pitch * I_att[1] - k.kd_pitch * q
        U4_raw = k.kp_yaw * e_psi + k.ki_yaw * I_att[2] + k.kd_yaw * (psid_des - r_rate)
        tau_max = self.max_torque_nm
        U2 = clip_keep_nan(U2_raw, -tau_max[0], tau_max[0])
        U3 = clip_keep_nan(U3_raw, -tau_max[1], tau_max[1])
        U4 = clip_keep_nan(U4_raw, -tau_max[2], tau_max[2])
        sat_thrust = U1_raw != U1
        sat_tilt = theta_des_raw != theta_des or phi_des_raw != phi_des
        sat_torque = [U2_raw != U2, U3_raw != U3, U4_raw != U4]

        # integrators (anti-windup): frozen while the output they drive saturates, or on non-finite input
        lim = self.integral_limit
        if dt_s > 0.0 and all(math.isfinite(v) for v in (dt_s, e_w[0], e_w[1], e_z, e_phi, e_theta, e_psi)):
            if not (sat_thrust or sat_tilt):
                I_pos[0] = clip_keep_nan(I_pos[0] + e_w[0] * dt_s, -lim, lim)
                I_pos[1] = clip_keep_nan(I_pos[1] + e_w[1] * dt_s, -lim, lim)
            if not sat_thrust:
                I_pos[2] = clip_keep_nan(I_pos[2] + e_z * dt_s, -lim, lim)
            for i, e_i in enumerate((e_phi, e_theta, e_psi)):
                if not sat_torque[i]:
                    I_att[i] = clip_keep_nan(I_att[i] + e_i * dt_s, -lim, lim)

        self._internals = jsonable({
            "err_pos_heading_m": [float(e_x), float(e_y), float(e_z)],
            "err_att_rad": [float(e_phi), float(e_theta), float(e_psi)],
            "att_des_paper_rad": [float(phi_des), float(theta_des), float(psi_des)],
            "integrators": self.integrators.tolist(),
            "u_paper": [float(U1), float(U2), float(U3), float(U4)],
            "sat_thrust": bool(sat_thrust), "sat_tilt": bool(sat_tilt), "sat_torque": [bool(b) for b in sat_torque],
        })
        return ThrustTorques(float(U1), flu_to_frd(np.array([U2, U3, U4], dtype=np.float64)))

    def internals(self) -> Mapping[str, Any]:
        return self._internals


class CascadedPid:
    name = "pid"
    command_kind = ThrustTorques.kind

    def __init__(self, profile: Any = None, *, gains: str | PidGains | Mapping[str, float] = "retuned",
                 z_acc_ff: bool = False, max_tilt_rad: float = math.radians(35.0),
                 min_cos_tilt: float = 0.5, integral_limit: float = 2.0, scale_to_vehicle: bool = True,
                 impl: str = "compiled", **overrides: Any) -> None:
        """``gains``: ``"paper"``, ``"retuned"`` (default), a :class:`PidGains`, or a mapping of gain names;
        further keyword gain names (``kp_x=...``) override single gains.  ``z_acc_ff`` adds the reference's
        vertical acceleration to U1 (the paper does not).  ``impl``: ``"compiled"`` (default,
        :class:`._kernels.pid.CompiledPid`) or ``"reference"`` (:class:`ReferencePid`, the readable law; the same
        numbers bit for bit, several times the cost).  Vehicle keywords (``mass_kg=...``) are accepted
        when no profile is given."""
        veh_keys = {"mass_kg", "inertia_diag_kg_m2", "max_total_thrust_n", "max_torque_nm"}
        self.vehicle: NominalVehicle = nominal_vehicle(profile, **{k: v for k, v in overrides.items()
                                                                     if k in veh_keys})
        gain_over = {k: v for k, v in overrides.items() if k not in veh_keys}
        if isinstance(gains, str):
            if gains not in GAIN_SETS:
                raise ValueError(f"pid: unknown gain set {gains!r} (known: {', '.join(GAIN_SETS)})")
            self.gain_set = gains
            g = GAIN_SETS[gains]
        elif isinstance(gains, PidGains):
            self.gain_set, g = "custom", gains
        else:
            self.gain_set, g = "custom", dataclasses.replace(RETUNED_PID_GAINS, **dict(gains))
        valid = {f.name for f in dataclasses.fields(PidGains)}
        bad = set(gain_over) - valid
        if bad:
            raise ValueError(f"pid: unknown parameter(s) {sorted(bad)}; gains are {sorted(valid)}")
        if gain_over:
            g = dataclasses.replace(g, **{k: float(v) for k, v in gain_over.items()})
            self.gain_set += "+overrides"
        self.gains_paper_vehicle = g
        self.scale_to_vehicle = bool(scale_to_vehicle)
        if self.scale_to_vehicle:
            g = _scale_gains(g, self.vehicle)
        self.gains = g
        self.z_acc_ff = bool(z_acc_ff)
        self.max_tilt_rad = float(max_tilt_rad)
        self.min_cos_tilt = float(min_cos_tilt)
        self.integral_limit = float(integral_limit)
        limits = {"mass_kg": self.vehicle.mass_kg, "max_total_thrust_n": self.vehicle.max_total_thrust_n,
                  "max_torque_nm": tuple(float(t) for t in self.vehicle.max_torque_nm),
                  "max_tilt_rad": self.max_tilt_rad, "min_cos_tilt": self.min_cos_tilt,
                  "integral_limit": self.integral_limit, "z_acc_ff": self.z_acc_ff}
        self.impl = check_impl("pid", impl)
        if self.impl == "compiled":
            self.law: CompiledPid | ReferencePid = CompiledPid(
                [getattr(g, f.name) for f in dataclasses.fields(PidGains)], **limits)
        else:
            self.law = ReferencePid(g, **limits)

    @property
    def integrators(self) -> np.ndarray:
        """[x, y, z (world ENU, m s), roll, pitch, yaw (rad s)] (a copy)."""
        return self.law.integrators

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.law.reset()

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        return self.law.step(state, reference, dt_s)

    def internals(self) -> Mapping[str, Any]:
        return self.law.internals()

    def config(self) -> Mapping[str, Any]:
        impl = {} if self.impl == "compiled" else {"impl": self.impl}  # the default's record as it was
        return {"controller": self.name, **impl, "gain_set": self.gain_set, "gains": dataclasses.asdict(self.gains),
                "scale_to_vehicle": self.scale_to_vehicle,
                "gains_paper_vehicle": dataclasses.asdict(self.gains_paper_vehicle),
                "z_acc_ff": self.z_acc_ff, "max_tilt_rad": self.max_tilt_rad,
                "min_cos_tilt": self.min_cos_tilt, "integral_limit": self.integral_limit,
                "vehicle": dataclasses.asdict(self.vehicle)}



def _scale_gains(g: PidGains, v: NominalVehicle) -> PidGains:
    """Rescale gains given for PAPER_VEHICLE to ``v``: force gains by mass, torque gains by inertia."""
    sm = v.mass_kg / PAPER_VEHICLE.mass_kg
    si = [v.inertia_diag_kg_m2[i] / PAPER_VEHICLE.inertia_diag_kg_m2[i] for i in range(3)]
    d = dataclasses.asdict(g)
    for axis in ("x", "y"):
        for k in ("kp", "ki", "kd"):
            d[f"{k}_{axis}"] *= sm
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        for k in ("kp", "ki", "kd"):
            d[f"{k}_{axis}"] *= si[i]
    return PidGains(**d)
