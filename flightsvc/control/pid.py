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
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from firmware_profiles.frames import GRAVITY_M_S2

from ._util import clip, finite, jsonable, wrap_pi
from .base import Reference, ThrustTorques, VehicleState
from .model import (
    PAPER_VEHICLE,
    NominalVehicle,
    nominal_vehicle,
    paper_inputs_list,
    torque_flu_to_frd_fast,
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


class CascadedPid:
    name = "pid"
    command_kind = ThrustTorques.kind

    def __init__(self, profile: Any = None, *, gains: str | PidGains | Mapping[str, float] = "retuned",
                 z_acc_ff: bool = False, max_tilt_rad: float = math.radians(35.0),
                 min_cos_tilt: float = 0.5, integral_limit: float = 2.0, scale_to_vehicle: bool = True,
                 **overrides: Any) -> None:
        """``gains``: ``"paper"``, ``"retuned"`` (default), a :class:`PidGains`, or a mapping of gain names;
        further keyword gain names (``kp_x=...``) override single gains.  ``z_acc_ff`` adds the reference's
        vertical acceleration to U1 (the paper does not).  Vehicle keywords (``mass_kg=...``) are accepted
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
        self._m = self.vehicle.mass_kg
        self._tmax = self.vehicle.max_total_thrust_n
        self._taumax = tuple(float(t) for t in self.vehicle.max_torque_nm)
        self._u1_floor = 0.1 * self._m * GRAVITY_M_S2
        self._i = [0.0] * 6  # x, y, z (world ENU), roll, pitch, yaw
        self._last: tuple[Any, ...] | None = None

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self._i = [0.0] * 6
        self._last = None

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        g = self.gains
        m = self._m
        (x, y, z, vx, vy, vz, roll, pitch, psi, p, q, r,
         rx, ry, rz, rvx, rvy, rvz, ax_w, ay_w, az, psi_des, psi_rate_des) = paper_inputs_list(state, reference)
        c, s = math.cos(psi), math.sin(psi)
        ex_w, ey_w, ez = rx - x, ry - y, rz - z  # e = r - X (paper)
        evx_w, evy_w, evz = rvx - vx, rvy - vy, rvz - vz
        # heading frame
        ex, ey = c * ex_w + s * ey_w, -s * ex_w + c * ey_w
        evx, evy = c * evx_w + s * evy_w, -s * evx_w + c * evy_w
        ax, ay = c * ax_w + s * ay_w, -s * ax_w + c * ay_w
        ix_w, iy_w, iz, iphi, itheta, ipsi = self._i
        ix, iy = c * ix_w + s * iy_w, -s * ix_w + c * iy_w

        # altitude -> U1 (paper: m/(cos phi cos theta) (g + PID_z))
        cc = max(math.cos(roll) * math.cos(pitch), self.min_cos_tilt)
        acc_z = g.kp_z * ez + g.ki_z * iz + g.kd_z * evz + (az if self.z_acc_ff else 0.0)
        u1_raw = m / cc * (GRAVITY_M_S2 + acc_z)
        u1 = clip(u1_raw, 0.0, self._tmax)
        u1_div = max(u1, self._u1_floor) if u1 == u1 else u1
        # x, y -> desired pitch / roll
        fx = m * ax + g.kp_x * ex + g.ki_x * ix + g.kd_x * evx
        fy = m * ay + g.kp_y * ey + g.ki_y * iy + g.kd_y * evy
        theta_des_raw = fx / u1_div
        phi_des_raw = -fy / u1_div
        tilt = self.max_tilt_rad
        theta_des = clip(theta_des_raw, -tilt, tilt)
        phi_des = clip(phi_des_raw, -tilt, tilt)
        # attitude -> torques (FLU)
        ephi = phi_des - roll
        etheta = theta_des - pitch
        epsi = wrap_pi(psi_des - psi)
        u2_raw = g.kp_roll * ephi + g.ki_roll * iphi - g.kd_roll * p
        u3_raw = g.kp_pitch * etheta + g.ki_pitch * itheta - g.kd_pitch * q
        u4_raw = g.kp_yaw * epsi + g.ki_yaw * ipsi + g.kd_yaw * (psi_rate_des - r)
        tm = self._taumax
        u2 = clip(u2_raw, -tm[0], tm[0])
        u3 = clip(u3_raw, -tm[1], tm[1])
        u4 = clip(u4_raw, -tm[2], tm[2])
        sat_thrust = u1 != u1_raw
        sat_tilt = theta_des != theta_des_raw or phi_des != phi_des_raw
        sat_torque = (u2 != u2_raw, u3 != u3_raw, u4 != u4_raw)

        # integrators (frozen when the output they drive saturates, or on non-finite input)
        if dt_s > 0.0 and finite(ex_w, ey_w, ez, ephi, etheta, epsi, dt_s):
            lim = self.integral_limit
            i = self._i
            if not (sat_thrust or sat_tilt):
                i[0] = clip(ix_w + ex_w * dt_s, -lim, lim)
                i[1] = clip(iy_w + ey_w * dt_s, -lim, lim)
            if not sat_thrust:
                i[2] = clip(iz + ez * dt_s, -lim, lim)
            if not sat_torque[0]:
                i[3] = clip(iphi + ephi * dt_s, -lim, lim)
            if not sat_torque[1]:
                i[4] = clip(itheta + etheta * dt_s, -lim, lim)
            if not sat_torque[2]:
                i[5] = clip(ipsi + epsi * dt_s, -lim, lim)
        self._last = (ex, ey, ez, ephi, etheta, epsi, phi_des, theta_des, psi_des, u1, u2, u3, u4, sat_thrust,
                      sat_tilt, sat_torque)
        return ThrustTorques(u1, torque_flu_to_frd_fast(u2, u3, u4))

    def internals(self) -> Mapping[str, Any]:
        if self._last is None:
            return {}
        (ex, ey, ez, ephi, etheta, epsi, phi_des, theta_des, psi_des, u1, u2, u3, u4, sat_thrust, sat_tilt,
         sat_torque) = self._last
        return jsonable({
            "err_pos_heading_m": [ex, ey, ez],
            "err_att_rad": [ephi, etheta, epsi],
            "att_des_paper_rad": [phi_des, theta_des, psi_des],
            "integrators": list(self._i),
            "u_paper": [u1, u2, u3, u4],
            "sat_thrust": bool(sat_thrust), "sat_tilt": bool(sat_tilt),
            "sat_torque": [bool(x) for x in sat_torque],
        })

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "gain_set": self.gain_set, "gains": dataclasses.asdict(self.gains),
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
