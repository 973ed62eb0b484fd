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

Implementation: :class:`ReferenceLq` below is the law in plain NumPy (the reference); the controllers run
its compiled twin :class:`._kernels.lqr.CompiledLq` by default (``impl="compiled"``; ``impl="reference"``
runs this one), tested equal to it within 1e-12 of the command's scale.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, flu_to_frd

from ._kernels.lqr import CompiledLq
from ._util import check_impl, clip_keep_nan, jsonable
from .base import Reference, ThrustTorques, VehicleState
from .model import (
    PAPER_VEHICLE,
    NominalVehicle,
    augment_integral,
    hover_linear_model,
    lqr_gain,
    nominal_vehicle,
    paper_reference,
    paper_state,
    to_heading_frame,
    wrap_pi,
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


class ReferenceLq:
    """The LQR / LQI law as the paper writes it, in plain NumPy: the reference implementation
    (``impl="reference"``), which :class:`._kernels.lqr.CompiledLq` (the default) is tested equal to (within
    1e-12 of the command's scale: ``K @ X`` is summed in BLAS's order here, left to right there).

    The paper's equations (sections "LQR", "LQI"; the paper does not number them):

    * ``X~ = X - X_des``,  ``U = U_des - K X~``                           (LQR)
    * ``X_I = int X~_{x,y,z} dt`` with ``X_I' = -C X~`` (the sign of ``A_bar = [[A, 0], [-C, 0]]``),
      ``X_bar = [X~; X_I]``,  ``U = U_des - K X~ - K_I X_I = U_des - K_bar X_bar``   (LQI)

    with the module doc's heading frame, feed-forward, saturation and anti-windup."""

    def __init__(self, K: np.ndarray, *, integral: bool, mass_kg: float, max_total_thrust_n: float,
                 max_torque_nm: Sequence[float], integral_limit: float, acc_ff: bool) -> None:
        self.K = np.array(K, dtype=np.float64)
        n = 15 if integral else 12
        if self.K.shape != (4, n):
            raise ValueError(f"ReferenceLq: K must be 4 x {n}, got {self.K.shape}")
        self.integral = bool(integral)
        self.m_kg = float(mass_kg)
        self.U_min = np.array([0.0, *(-float(t) for t in max_torque_nm)])
        self.U_max = np.array([float(max_total_thrust_n), *(float(t) for t in max_torque_nm)])
        self.integral_limit = float(integral_limit)
        self.acc_ff = bool(acc_ff)
        self.X_I_enu_m_s = np.zeros(3)
        """``X_I``: the integral of (reference - position) on x, y, z, kept in the world ENU frame."""
        self._internals: dict[str, Any] = {}

    @property
    def integral_enu_m_s(self) -> np.ndarray:
        """The world-ENU integral X_I of (reference - position), m s (a copy; zeros for LQR)."""
        return self.X_I_enu_m_s.copy()

    def reset(self) -> None:
        self.X_I_enu_m_s[:] = 0.0
        self._internals = {}

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        g, m = GRAVITY_M_S2, self.m_kg
        X = paper_state(state)  # ENU world, FLU body, ZYX Euler angles (model.py)
        r = paper_reference(reference)
        dt_s = float(dt_s)
        psi = X.yaw_rad
        c, s = math.cos(psi), math.sin(psi)

        # the equilibrium along the reference: U_des, and the desired angles (acc_ff; else hover, zero angles)
        U_des = np.array([m * g, 0.0, 0.0, 0.0])
        phi_des = theta_des = 0.0
        if self.acc_ff:
            a_x, a_y = to_heading_frame(c, s, r.acc_enu_m_s2[0], r.acc_enu_m_s2[1])
            U_des[0] = m * (g + r.acc_enu_m_s2[2])
            theta_des, phi_des = a_x / g, -a_y / g  # xdd = g theta, ydd = -g phi (hover model)

        # X~ = X - X_des in the paper's order [x, xd, y, yd, z, zd, phi, phid, theta, thetad, psi, psid],
        # horizontal parts in the heading frame
        dp = X.pos_enu_m - r.pos_enu_m
        dv = X.vel_enu_m_s - r.vel_enu_m_s
        x_h, y_h = to_heading_frame(c, s, dp[0], dp[1])
        xd_h, yd_h = to_heading_frame(c, s, dv[0], dv[1])
        p, q, r_rate = X.rates_flu_rad_s
        X_tilde = np.array([x_h, xd_h, y_h, yd_h, dp[2], dv[2], X.roll_rad - phi_des, p,
                            X.pitch_rad - theta_des, q, wrap_pi(psi - r.yaw_rad), r_rate - r.yaw_rate_rad_s])
        X_bar = X_tilde
        if self.integral:
            X_I_x, X_I_y = to_heading_frame(c, s, self.X_I_enu_m_s[0], self.X_I_enu_m_s[1])
            X_bar = np.concatenate([X_tilde, [X_I_x, X_I_y, self.X_I_enu_m_s[2]]])

        # U = U_des - K_bar X_bar, saturated (NaN passes: the runner sees a non-finite command)
        with np.errstate(invalid="ignore"):  # NaN in X: NaN in U (no warning)
            U_raw = U_des - self.K @ X_bar
        U = np.array([clip_keep_nan(U_raw[i], self.U_min[i], self.U_max[i]) for i in range(4)])
        sat = U_raw != U  # (a NaN counts as saturated: the integral stops)

        # X_I' = -C X~ (world frame), frozen while anything saturates (anti-windup) or on non-finite input
        if (self.integral and dt_s > 0.0 and not sat.any() and np.all(np.isfinite(dp))
                and math.isfinite(dt_s)):
            lim = self.integral_limit
            self.X_I_enu_m_s[:] = np.clip(self.X_I_enu_m_s - dp * dt_s, -lim, lim)

        d: dict[str, Any] = {"err_state_paper": X_tilde.tolist(), "u_paper": U.tolist(),
                             "sat_thrust": bool(sat[0]), "sat_torque": [bool(b) for b in sat[1:]]}
        if self.integral:
            d["integral_enu_m_s"] = self.X_I_enu_m_s.tolist()
        self._internals = jsonable(d)
        return ThrustTorques(float(U[0]), flu_to_frd(U[1:4].copy()))

    def internals(self) -> Mapping[str, Any]:
        return self._internals

class _LqBase:
    name = ""
    command_kind = ThrustTorques.kind
    _integral = False

    def __init__(self, profile: Any = None, *, weights: str = "retuned", q_diag: Sequence[float] | None = None,
                 r_diag: Sequence[float] | None = None, acc_ff: bool = True, integral_limit: float = 5.0,
                 scale_to_vehicle: bool = True, impl: str = "compiled", **vehicle: Any) -> None:
        """``weights``: ``"retuned"`` (default) or ``"paper"``; ``q_diag`` / ``r_diag`` override them.
        Weights are specified for :data:`.model.PAPER_VEHICLE`; with ``scale_to_vehicle`` R is rescaled
        by ``(m_paper/m)^2`` (thrust) and ``(I_paper/I)^2`` (torques), which leaves the closed loop in
        accelerations unchanged on another vehicle (identity on the paper's vehicle).  ``impl``:
        ``"compiled"`` (default, :class:`._kernels.lqr.CompiledLq`) or ``"reference"`` (:class:`ReferenceLq`,
        the readable law, tested equal)."""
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
        self.impl = check_impl(self.name, impl)
        law = CompiledLq if self.impl == "compiled" else ReferenceLq
        self.law: CompiledLq | ReferenceLq = law(
            self.K, integral=self._integral, mass_kg=self.vehicle.mass_kg,
            max_total_thrust_n=self.vehicle.max_total_thrust_n,
            max_torque_nm=tuple(float(t) for t in self.vehicle.max_torque_nm),
            integral_limit=self.integral_limit, acc_ff=self.acc_ff)

    def closed_loop_eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A_design - self.B_design @ self.K)

    @property
    def integral_enu_m_s(self) -> np.ndarray:
        """The world-ENU integral X_I of (reference - position), m s (a copy; zeros for LQR)."""
        return self.law.integral_enu_m_s

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self.law.reset()

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        return self.law.step(state, reference, dt_s)

    def internals(self) -> Mapping[str, Any]:
        return self.law.internals()

    def config(self) -> Mapping[str, Any]:
        impl = {} if self.impl == "compiled" else {"impl": self.impl}  # the default's record as it was
        return {"controller": self.name, **impl, "weight_set": self.weight_set,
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
