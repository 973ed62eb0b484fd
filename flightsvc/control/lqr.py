"""``lqr`` and ``lqi``: the comparison paper's LQR and LQR-with-integral-action (sections "LQR", "LQI").

Model: :func:`.model.hover_linear_model` (the paper's 12-state hover model, with the A-matrix typo fixed:
``xdd = g theta``, ``ydd = -g phi``).  ``K`` from the continuous algebraic Riccati equation
(``scipy.linalg.solve_continuous_are``), computed once in the constructor.

Control law (paper): ``U = U_des - K (X - X_des)``, ``U_des = [m g, 0, 0, 0]``,
``X_des = [x_r, vx_r, y_r, vy_r, z_r, vz_r, 0, 0, 0, 0, psi_r, psid_r]``; LQI adds
``- K_I X_I`` with ``X_I' = X_des - X`` on x, y, z (the paper's ``A_bar = [[A, 0], [-C, 0]]``).

Frames: the paper's ENU world / FLU body (see :mod:`.model`); horizontal errors in the heading frame so the
psi = 0 linearization holds at any yaw (LQI integrates in the world frame and rotates the integral into the
heading frame at use).  Torques go back to FRD.

Feed-forward (``acc_ff=True``, the default): ``U_des`` and ``X_des`` are the equilibrium along the
reference, not only at hover -- ``U1_des = m (g + a_z)`` and desired angles ``theta_des = a_x/g``,
``phi_des = -a_y/g`` (heading frame).  The paper writes ``U = U_des - K (X - X_des)`` with the hover
``U_des = [m g, 0, 0, 0]`` and zero desired angles, which is this with ``acc_ff=False``; without the
feed-forward the feedback alone must produce every trajectory acceleration, which lags (stack, rose:
LQI 0.044 m without, ~0.01 m with).  Saturation: ``0 <= U1 <= max thrust``, ``|U2..4| <= max torque``; the LQI
integral is clamped to ``integral_limit`` and frozen while the thrust or torques saturate (anti-windup).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numba import njit

from firmware_profiles.frames import GRAVITY_M_S2, flu_to_frd

from ._util import F64, call_thrust_torque_entry, clip_keep_nan, jsonable
from .base import Reference, ThrustTorques, VehicleState
from .model import (
    PAPER_VEHICLE,
    NominalVehicle,
    augment_integral,
    hover_linear_model,
    lqr_gain,
    nominal_vehicle,
    paper_inputs_kernel,
)

PAPER_LQR_Q_DIAG: tuple[float, ...] = (449.0, 161.0, 392.0, 94.6, 486.0, 58.2, 13.1, 1.91, 310.0, 2.2, 297.0,
                                       135.0)
PAPER_LQR_R_DIAG: tuple[float, ...] = (0.104, 0.139, 0.033, 8.86)
PAPER_LQI_Q_DIAG: tuple[float, ...] = (500.0, 0.196, 378.0, 75.4, 500.0, 238.0, 169.0, 1.7, 94.6, 0.015, 125.0,
                                       234.0, 500.0, 443.0, 0.002)
"""The paper's Q_bar diagonal (12 states + integrals of x, y, z).  The printed matrix has a spurious all-zero
8th row; dropping it leaves exactly these 15 diagonal entries in order."""
PAPER_LQI_R_DIAG: tuple[float, ...] = (0.313, 0.143, 0.04, 9.4)

LQR_ROLL_PITCH_R_RETUNE_FACTOR = 1.0e5
LQI_ROLL_PITCH_R_RETUNE_FACTOR = 3.0e4
YAW_R_RETUNE_FACTOR = 1.0e3
"""Retuned weights = the paper's Q and thrust R; roll/pitch torque R x 1e5 (LQR) / x 3e4 (LQI), yaw torque
R x 1e3.

Why.  The 12-state model has no motor dynamics.  With the paper's R the attitude poles sit at 170-660
rad/s (LQR) / 90-280 rad/s (LQI): unstable behind the profiles' 50 ms rotor lag.  A first retune (x1000
on all torques, fastest design pole ~19-22 rad/s) flew the noise-free test plants but not the real stack:
the discrete (100 Hz ZOH) closed loop *with the 50 ms lag* keeps a roll/pitch mode at 25 rad/s with damping
0.011 (LQR) / 18 rad/s with damping 0.056 (LQI) (``tests/test_controllers.py::
test_retuned_lq_is_damped_behind_the_motor_lag``).  The vehicle's 1 cm / 0.0175 rad estimate noise excites
that mode into +-0.3 rad pitch oscillations, the rotors hit 0 and full thrust, the allocation sacrifices
thrust and yaw and the vehicle falls (stack, rose on quad_1p25kg: LQI 0.56-1.19 m RMSE, LQR 2.0 m).
The new factors give damping >= 0.35 for every mode behind the lag (attitude crossover ~12 rad/s); with
``acc_ff`` the stack then flies the rose at ~1-2 cm (truth), also with the pose at 30 Hz (held between
updates), where LQR at x3e4 (damping 0.235) still diverged.  Yaw keeps x1000: its mode is well damped, and
more R would leave it at ~1 rad/s."""
RETUNED_LQR_R_DIAG: tuple[float, ...] = (PAPER_LQR_R_DIAG[0], PAPER_LQR_R_DIAG[1] * LQR_ROLL_PITCH_R_RETUNE_FACTOR,
                                         PAPER_LQR_R_DIAG[2] * LQR_ROLL_PITCH_R_RETUNE_FACTOR,
                                         PAPER_LQR_R_DIAG[3] * YAW_R_RETUNE_FACTOR)
RETUNED_LQI_R_DIAG: tuple[float, ...] = (PAPER_LQI_R_DIAG[0], PAPER_LQI_R_DIAG[1] * LQI_ROLL_PITCH_R_RETUNE_FACTOR,
                                         PAPER_LQI_R_DIAG[2] * LQI_ROLL_PITCH_R_RETUNE_FACTOR,
                                         PAPER_LQI_R_DIAG[3] * YAW_R_RETUNE_FACTOR)
WEIGHT_SETS: dict[str, dict[str, tuple[tuple[float, ...], tuple[float, ...]]]] = {
    "lqr": {"paper": (PAPER_LQR_Q_DIAG, PAPER_LQR_R_DIAG), "retuned": (PAPER_LQR_Q_DIAG, RETUNED_LQR_R_DIAG)},
    "lqi": {"paper": (PAPER_LQI_Q_DIAG, PAPER_LQI_R_DIAG), "retuned": (PAPER_LQI_Q_DIAG, RETUNED_LQI_R_DIAG)},
}

_VEH_KEYS = {"mass_kg", "inertia_diag_kg_m2", "max_total_thrust_n", "max_torque_nm"}


def _diag(values: Sequence[float], n: int, what: str) -> np.ndarray:
    v = np.asarray(values, dtype=float).ravel()
    if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < 0.0):
        raise ValueError(f"{what}: need {n} finite non-negative diagonal entries, got {list(v)}")
    return np.diag(v)


@njit(cache=True)
def _lq_step_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                    ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, K, xi, params):
    """One LQR/LQI step, compiled.  ``xi`` (world-ENU integral) is updated in place.  ``params``:
    [m, max thrust, max torque x/y/z (3), integral limit, integral on, acc_ff on].  Returns
    [u1..u4 (paper, FLU), sat flags (4), error state (12), torque FRD (3)]."""
    st = paper_inputs_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m,
                             ref_vel_ned_m_s, ref_acc_ned_m_s2)
    m, tmax = params[0], params[1]
    lim = params[5]
    integral = params[6] > 0.5
    psi = st[8]
    c, s = math.cos(psi), math.sin(psi)
    ex_w, ey_w, ez = st[0] - st[12], st[1] - st[13], st[2] - st[14]
    evx_w, evy_w, evz = st[3] - st[15], st[4] - st[16], st[5] - st[17]
    u1_des = m * GRAVITY_M_S2
    phi_des = 0.0
    theta_des = 0.0
    if params[7] > 0.5:
        rax, ray, raz = st[18], st[19], st[20]
        u1_des = m * (GRAVITY_M_S2 + raz)
        theta_des = (c * rax + s * ray) / GRAVITY_M_S2
        phi_des = -(-s * rax + c * ray) / GRAVITY_M_S2
    ryaw = 0.5 * math.pi - ref_yaw_ned_rad  # ENU yaw of the reference
    dpsi = psi - ryaw
    dpsi = dpsi - 2.0 * math.pi * math.floor((dpsi + math.pi) / (2.0 * math.pi))
    n = K.shape[1]
    e = np.zeros(n)
    e[0] = c * ex_w + s * ey_w
    e[1] = c * evx_w + s * evy_w
    e[2] = -s * ex_w + c * ey_w
    e[3] = -s * evx_w + c * evy_w
    e[4] = ez
    e[5] = evz
    e[6] = st[6] - phi_des
    e[7] = st[9]
    e[8] = st[7] - theta_des
    e[9] = st[10]
    e[10] = dpsi
    e[11] = st[11] + ref_yaw_rate_ned_rad_s  # ENU yaw rate of the reference is minus the NED one
    if integral:
        e[12] = c * xi[0] + s * xi[1]
        e[13] = -s * xi[0] + c * xi[1]
        e[14] = xi[2]
    out = np.empty(23)
    sat_any = False
    for i in range(4):
        du = 0.0
        for j in range(n):
            du += K[i, j] * e[j]
        raw = (u1_des - du) if i == 0 else -du
        lo = 0.0 if i == 0 else -params[1 + i]
        hi = tmax if i == 0 else params[1 + i]
        u = clip_keep_nan(raw, lo, hi)
        out[i] = u
        sat = u != raw
        out[4 + i] = 1.0 if sat else 0.0
        sat_any = sat_any or sat
    for j in range(12):
        out[8 + j] = e[j]
    out[20:23] = flu_to_frd(out[1:4].copy())
    if (integral and dt_s > 0.0 and not sat_any and math.isfinite(ex_w) and math.isfinite(ey_w)
            and math.isfinite(ez) and math.isfinite(dt_s)):
        xi[0] = clip_keep_nan(xi[0] - ex_w * dt_s, -lim, lim)
        xi[1] = clip_keep_nan(xi[1] - ey_w * dt_s, -lim, lim)
        xi[2] = clip_keep_nan(xi[2] - ez * dt_s, -lim, lim)
    return out


# The entry point: one fixed-signature call per step (compiled or loaded from numba's cache at import, nothing
# compiles during a flight).  Everything that persists lives in one float64 vector ``mem`` (fewer arguments to
# dispatch): [params (8), xi (3), n = K's columns, K (4 x n, C order), last step: _lq_step_kernel's 23
# outputs, all-finite flag (internals), xi after the step (3)].  The numbers are _lq_step_kernel's own.
_LQ_XI = 8
_LQ_N = 11
_LQ_K = 12
_LQ_OUT_LEN = 27


@njit(f"float64({F64}, {F64}, {F64}, {F64}, {F64}, {F64}, {F64}, float64, float64, float64, {F64}, {F64})",
      cache=True)
def _lq_step_entry(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                   ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, mem, torque_frd_out):
    """:func:`_lq_step_kernel` on ``mem``'s K, xi and params; its outputs stored in ``mem``, the FRD torque
    in ``torque_frd_out``; returns the thrust (N)."""
    n = int(mem[_LQ_N])
    params = mem[0:_LQ_XI]
    xi = mem[_LQ_XI:_LQ_XI + 3]
    K = mem[_LQ_K:_LQ_K + 4 * n].reshape((4, n))
    out = _lq_step_kernel(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s, ref_pos_ned_m, ref_vel_ned_m_s,
                          ref_acc_ned_m_s2, ref_yaw_ned_rad, ref_yaw_rate_ned_rad_s, dt_s, K, xi, params)
    o = _LQ_K + 4 * n
    finite = True
    for i in range(23):
        mem[o + i] = out[i]
        if i < 20 and not math.isfinite(out[i]):
            finite = False
    for i in range(3):
        mem[o + 24 + i] = xi[i]
        if params[6] > 0.5 and not math.isfinite(xi[i]):
            finite = False
    mem[o + 23] = 1.0 if finite else 0.0
    torque_frd_out[0] = out[20]
    torque_frd_out[1] = out[21]
    torque_frd_out[2] = out[22]
    return out[0]


class _LqBase:
    name = ""
    command_kind = ThrustTorques.kind
    _integral = False

    def __init__(self, profile: Any = None, *, weights: str = "retuned", q_diag: Sequence[float] | None = None,
                 r_diag: Sequence[float] | None = None, acc_ff: bool = True, integral_limit: float = 5.0,
                 scale_to_vehicle: bool = True, **vehicle: Any) -> None:
        """``weights``: ``"retuned"`` (default) or ``"paper"``; ``q_diag`` / ``r_diag`` override them.
        Weights are specified for :data:`.model.PAPER_VEHICLE`; with ``scale_to_vehicle`` R is rescaled
        by ``(m_paper/m)^2`` (thrust) and ``(I_paper/I)^2`` (torques), which leaves the closed loop in
        accelerations unchanged on another vehicle (identity on the paper's vehicle)."""
        bad = set(vehicle) - _VEH_KEYS
        if bad:
            raise ValueError(f"{self.name}: unknown parameter(s) {sorted(bad)}")
        sets = WEIGHT_SETS[self.name]
        if weights not in sets:
            raise ValueError(f"{self.name}: unknown weight set {weights!r} (known: {', '.join(sets)})")
        self.weight_set = weights
        q0, r0 = sets[weights]
        if q_diag is not None or r_diag is not None:
            self.weight_set += "+overrides"
        self.vehicle: NominalVehicle = nominal_vehicle(profile, **vehicle)
        n = 15 if self._integral else 12
        self.Q = _diag(q0 if q_diag is None else q_diag, n, f"{self.name} q_diag")
        self.R_paper_vehicle = _diag(r0 if r_diag is None else r_diag, 4, f"{self.name} r_diag")
        if np.any(np.diag(self.R_paper_vehicle) <= 0.0):
            raise ValueError(f"{self.name}: R must be positive definite")
        self.scale_to_vehicle = bool(scale_to_vehicle)
        self.R = self.R_paper_vehicle.copy()
        if self.scale_to_vehicle:
            ref = PAPER_VEHICLE
            self.R[0, 0] *= (ref.mass_kg / self.vehicle.mass_kg) ** 2
            for i in range(3):
                self.R[i + 1, i + 1] *= (ref.inertia_diag_kg_m2[i] / self.vehicle.inertia_diag_kg_m2[i]) ** 2
        self.A, self.B = hover_linear_model(self.vehicle.mass_kg, self.vehicle.inertia_diag_kg_m2)
        if self._integral:
            self.A_design, self.B_design = augment_integral(self.A, self.B)
        else:
            self.A_design, self.B_design = self.A, self.B
        self.K, self.P = lqr_gain(self.A_design, self.B_design, self.Q, self.R)
        self.acc_ff = bool(acc_ff)
        self.integral_limit = float(integral_limit)
        self._K = np.ascontiguousarray(self.K)
        self._m = self.vehicle.mass_kg
        self._tmax = self.vehicle.max_total_thrust_n
        self._taumax = tuple(float(t) for t in self.vehicle.max_torque_nm)
        nk = self._K.shape[1]
        o = _LQ_K + 4 * nk
        self._mem = np.zeros(o + _LQ_OUT_LEN)  # see _lq_step_entry
        self._mem[_LQ_N] = nk
        self._mem[_LQ_K:o] = self._K.ravel()
        self._params = self._mem[0:_LQ_XI]  # views into _mem: the kernel reads and updates them there
        self._params[:] = [self._m, self._tmax, *self._taumax, self.integral_limit,
                           1.0 if self._integral else 0.0, 1.0 if self.acc_ff else 0.0]
        self._xi = self._mem[_LQ_XI:_LQ_XI + 3]  # world ENU integral of (ref - x), m s (updated in place)
        self._out = self._mem[o:]  # the last step's outputs (valid while _stepped)
        self._stepped = False

    def closed_loop_eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A_design - self.B_design @ self.K)

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self._xi[:] = 0.0
        self._stepped = False

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        torque = np.empty(3)
        thrust = call_thrust_torque_entry(_lq_step_entry, state, reference, dt_s, self._mem, torque)
        self._stepped = True
        return ThrustTorques(thrust, torque)

    def internals(self) -> Mapping[str, Any]:
        if not self._stepped:
            return {}
        v = self._out.tolist()
        d: dict[str, Any] = {"err_state_paper": v[8:20], "u_paper": v[0:4], "sat_thrust": v[4] != 0.0,
                             "sat_torque": [v[5] != 0.0, v[6] != 0.0, v[7] != 0.0]}
        if self._integral:
            d["integral_enu_m_s"] = v[24:27]
        if v[23] != 0.0:
            return d  # all finite (the usual case, flagged by the kernel): nothing to map to None
        return jsonable(d)

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "weight_set": self.weight_set,
                "scale_to_vehicle": self.scale_to_vehicle,
                "r_diag_paper_vehicle": [float(x) for x in np.diag(self.R_paper_vehicle)],
                "q_diag": [float(x) for x in np.diag(self.Q)],
                "r_diag": [float(x) for x in np.diag(self.R)], "acc_ff": self.acc_ff,
                "integral_limit": self.integral_limit if self._integral else None,
                "K": [[float(x) for x in row] for row in self.K],
                "vehicle": dataclasses.asdict(self.vehicle)}


class Lqr(_LqBase):
    """LQR on the 12-state hover model (paper's Q, R; see the module doc)."""

    name = "lqr"
    _integral = False


class Lqi(_LqBase):
    """LQR with integral action on x, y, z (paper's Q_bar (15), R; see the module doc)."""

    name = "lqi"
    _integral = True
