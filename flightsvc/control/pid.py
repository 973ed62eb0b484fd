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

import numpy as np
from numba import njit

from firmware_profiles.frames import GRAVITY_M_S2, flu_to_frd

from ._util import F64, call_thrust_torque_entry, clip_keep_nan, jsonable
from .base import Reference, ThrustTorques, VehicleState
from .model import (
    PAPER_VEHICLE,
    NominalVehicle,
    nominal_vehicle,
    paper_inputs_kernel,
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


@njit(cache=True)
def _pid_step_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                     ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, gains, integ, params):
    """One cascaded-PID step, compiled.  ``gains`` in :class:`PidGains` field order; ``integ`` [x, y, z
    (world ENU), roll, pitch, yaw] updated in place; ``params`` [m, max thrust, max torque (3), max tilt,
    min cos tilt, integral limit, z_acc_ff].  Returns [u1..u4 (paper, FLU), sat thrust, sat tilt,
    sat torque (3), pos error heading frame (3), attitude error (3), desired attitude (3), torque FRD (3)]."""
    st = paper_inputs_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m,
                             ref_vel_ned_m_s, ref_acc_ned_m_s2)
    (kp_x, ki_x, kd_x, kp_y, ki_y, kd_y, kp_z, ki_z, kd_z, kp_r, ki_r, kd_r, kp_p, ki_p, kd_p, kp_w, ki_w,
     kd_w) = (gains[0], gains[1], gains[2], gains[3], gains[4], gains[5], gains[6], gains[7], gains[8],
              gains[9], gains[10], gains[11], gains[12], gains[13], gains[14], gains[15], gains[16], gains[17])
    m, tmax = params[0], params[1]
    tilt, min_cos, lim = params[5], params[6], params[7]
    roll, pitch, psi = st[6], st[7], st[8]
    p, q, r = st[9], st[10], st[11]
    c, s = math.cos(psi), math.sin(psi)
    ex_w, ey_w, ez = st[12] - st[0], st[13] - st[1], st[14] - st[2]  # e = r - X (paper)
    evx_w, evy_w, evz = st[15] - st[3], st[16] - st[4], st[17] - st[5]
    ax_w, ay_w, az = st[18], st[19], st[20]
    ex, ey = c * ex_w + s * ey_w, -s * ex_w + c * ey_w  # heading frame
    evx, evy = c * evx_w + s * evy_w, -s * evx_w + c * evy_w
    ax, ay = c * ax_w + s * ay_w, -s * ax_w + c * ay_w
    ix, iy = c * integ[0] + s * integ[1], -s * integ[0] + c * integ[1]
    # altitude -> U1 (paper: m / (cos phi cos theta) (g + PID_z))
    cc = math.cos(roll) * math.cos(pitch)
    if cc < min_cos:
        cc = min_cos
    acc_z = kp_z * ez + ki_z * integ[2] + kd_z * evz
    if params[8] > 0.5:
        acc_z += az
    u1_raw = m / cc * (GRAVITY_M_S2 + acc_z)
    u1 = clip_keep_nan(u1_raw, 0.0, tmax)
    floor = 0.1 * m * GRAVITY_M_S2
    u1_div = u1 if (u1 != u1 or u1 > floor) else floor
    # x, y -> desired pitch / roll (paper; physical sign on roll: ydd = -U1/m sin(phi))
    fx = m * ax + kp_x * ex + ki_x * ix + kd_x * evx
    fy = m * ay + kp_y * ey + ki_y * iy + kd_y * evy
    theta_des_raw = fx / u1_div
    phi_des_raw = -fy / u1_div
    theta_des = clip_keep_nan(theta_des_raw, -tilt, tilt)
    phi_des = clip_keep_nan(phi_des_raw, -tilt, tilt)
    psi_des = 0.5 * math.pi - ref_yaw_ned_rad  # ENU yaw of the reference
    psi_rate_des = -ref_yaw_rate_ned_rad_s
    # attitude -> torques (FLU); derivative on measurement for roll/pitch
    ephi = phi_des - roll
    etheta = theta_des - pitch
    epsi = psi_des - psi
    epsi = epsi - 2.0 * math.pi * math.floor((epsi + math.pi) / (2.0 * math.pi))
    u2_raw = kp_r * ephi + ki_r * integ[3] - kd_r * p
    u3_raw = kp_p * etheta + ki_p * integ[4] - kd_p * q
    u4_raw = kp_w * epsi + ki_w * integ[5] + kd_w * (psi_rate_des - r)
    u2 = clip_keep_nan(u2_raw, -params[2], params[2])
    u3 = clip_keep_nan(u3_raw, -params[3], params[3])
    u4 = clip_keep_nan(u4_raw, -params[4], params[4])
    sat_thrust = u1 != u1_raw
    sat_tilt = theta_des != theta_des_raw or phi_des != phi_des_raw
    sat2, sat3, sat4 = u2 != u2_raw, u3 != u3_raw, u4 != u4_raw
    # integrators: frozen while the output they drive saturates, or on non-finite input
    if (dt_s > 0.0 and math.isfinite(dt_s) and math.isfinite(ex_w) and math.isfinite(ey_w)
            and math.isfinite(ez) and math.isfinite(ephi) and math.isfinite(etheta) and math.isfinite(epsi)):
        if not (sat_thrust or sat_tilt):
            integ[0] = clip_keep_nan(integ[0] + ex_w * dt_s, -lim, lim)
            integ[1] = clip_keep_nan(integ[1] + ey_w * dt_s, -lim, lim)
        if not sat_thrust:
            integ[2] = clip_keep_nan(integ[2] + ez * dt_s, -lim, lim)
        if not sat2:
            integ[3] = clip_keep_nan(integ[3] + ephi * dt_s, -lim, lim)
        if not sat3:
            integ[4] = clip_keep_nan(integ[4] + etheta * dt_s, -lim, lim)
        if not sat4:
            integ[5] = clip_keep_nan(integ[5] + epsi * dt_s, -lim, lim)
    out = np.empty(21)
    out[0], out[1], out[2], out[3] = u1, u2, u3, u4
    out[4] = 1.0 if sat_thrust else 0.0
    out[5] = 1.0 if sat_tilt else 0.0
    out[6] = 1.0 if sat2 else 0.0
    out[7] = 1.0 if sat3 else 0.0
    out[8] = 1.0 if sat4 else 0.0
    out[9], out[10], out[11] = ex, ey, ez
    out[12], out[13], out[14] = ephi, etheta, epsi
    out[15], out[16], out[17] = phi_des, theta_des, psi_des
    out[18:21] = flu_to_frd(out[1:4].copy())
    return out


# The entry point: one fixed-signature call per step (compiled or loaded from numba's cache at import, nothing
# compiles during a flight).  What persists lives in one float64 vector ``mem`` (fewer arguments to dispatch):
# [gains (18), integrators (6), params (9), last step: _pid_step_kernel's 21 outputs, all-finite flag
# (internals), integrators after the step (6)].  The numbers are _pid_step_kernel's own.
_PID_I = 18
_PID_P = 24
_PID_OUT = 33
_PID_MEM_LEN = _PID_OUT + 28


@njit(f"float64({F64}, {F64}, {F64}, {F64}, {F64}, {F64}, {F64}, float64, float64, float64, {F64}, {F64})",
      cache=True)
def _pid_step_entry(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                    ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, mem, torque_frd_out):
    """:func:`_pid_step_kernel` on ``mem``'s gains, integrators and params; its outputs stored in ``mem``, the
    FRD torque in ``torque_frd_out``; returns the thrust (N)."""
    gains = mem[0:_PID_I]
    integ = mem[_PID_I:_PID_P]
    params = mem[_PID_P:_PID_OUT]
    out = _pid_step_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                           ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, gains, integ,
                           params)
    o = _PID_OUT
    finite = True
    for i in range(21):
        mem[o + i] = out[i]
        if (i < 4 or 9 <= i < 18) and not math.isfinite(out[i]):
            finite = False
    for i in range(6):
        mem[o + 22 + i] = integ[i]
        if not math.isfinite(integ[i]):
            finite = False
    mem[o + 21] = 1.0 if finite else 0.0
    torque_frd_out[0] = out[18]
    torque_frd_out[1] = out[19]
    torque_frd_out[2] = out[20]
    return out[0]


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
        self._mem = np.zeros(_PID_MEM_LEN)  # see _pid_step_entry; the arrays below are views into it
        self._g = self._mem[0:_PID_I]
        self._g[:] = [getattr(g, f.name) for f in dataclasses.fields(PidGains)]
        self._i = self._mem[_PID_I:_PID_P]  # x, y, z (world ENU), roll, pitch, yaw; updated in place
        self._params = self._mem[_PID_P:_PID_OUT]
        self._params[:] = [self._m, self._tmax, *self._taumax, self.max_tilt_rad, self.min_cos_tilt,
                           self.integral_limit, 1.0 if self.z_acc_ff else 0.0]
        self._out = self._mem[_PID_OUT:]  # the last step's outputs (valid while _stepped)
        self._stepped = False

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self._i[:] = 0.0
        self._stepped = False

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        torque = np.empty(3)
        thrust = call_thrust_torque_entry(_pid_step_entry, state, reference, dt_s, self._mem, torque)
        self._stepped = True
        return ThrustTorques(thrust, torque)

    def internals(self) -> Mapping[str, Any]:
        if not self._stepped:
            return {}
        v = self._out.tolist()
        d = {
            "err_pos_heading_m": v[9:12],
            "err_att_rad": v[12:15],
            "att_des_paper_rad": v[15:18],
            "integrators": v[22:28],
            "u_paper": v[0:4],
            "sat_thrust": v[4] != 0.0, "sat_tilt": v[5] != 0.0,
            "sat_torque": [v[6] != 0.0, v[7] != 0.0, v[8] != 0.0],
        }
        if v[21] != 0.0:
            return d  # all finite (the usual case, flagged by the kernel): nothing to map to None
        return jsonable(d)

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
