"""The Delta arm's inputs and readouts on :class:`~simplant.core.vehicle.VehicleCore` (a part of the class; issue 15,
docs/architecture.md "Delta arm"): joint and end-effector targets, checked against the joint limits and the
workspace, and the ARM / ARM_TRUTH telemetry from :mod:`simplant.physics.arm`'s compiled terms.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from firmware_profiles import delta_arm
from simplant.physics import arm as arm_mod

if TYPE_CHECKING:
    from firmware_profiles.schema import Profile


class ArmIO:
    """The arm part of VehicleCore (which provides the state below)."""

    # provided by VehicleCore
    profile: Profile
    t_us: int
    n_rotors: int
    has_arm: bool
    rejected_setpoints: int
    last_setpoint_error: str
    _x: np.ndarray
    _pp: np.ndarray
    _arm_out: np.ndarray | None
    _arm_t_us: int
    _last_force: np.ndarray
    _last_torque: np.ndarray
    _last_wind: np.ndarray


    def _arm_reject(self, why: str) -> bool:
        self.rejected_setpoints += 1
        self.last_setpoint_error = why
        return False

    def set_arm_joint_target(self, q_rad: object) -> bool:
        """The Delta arm's three servo setpoints (rad), held until changed; False (reason in
        ``last_setpoint_error``) when there is no arm, a value is not finite or outside the joint limits."""
        if not self.has_arm:
            return self._arm_reject(f"profile {self.profile.name} has no arm")
        try:
            q = np.asarray(q_rad, dtype=float).reshape(3)
        except (TypeError, ValueError):
            return self._arm_reject(f"arm joint target must be 3 angles in rad, got {q_rad!r}")
        arm = self.profile.arm
        if not np.all(np.isfinite(q)):
            return self._arm_reject(f"arm joint target not finite: {q.tolist()}")
        if np.any(q < arm.joint_min_rad) or np.any(q > arm.joint_max_rad):
            return self._arm_reject(f"arm joint target {np.round(q, 4).tolist()} rad outside the joint limits "
                                    f"[{arm.joint_min_rad:g}, {arm.joint_max_rad:g}]")
        arm_mod.set_joint_command(self._pp, q)
        self._arm_t_us = -1
        return True

    def set_arm_ee_target(self, p_arm_m: object) -> bool:
        """End-effector setpoint in the arm frame (m), through the arm's inverse kinematics; False (reason
        in ``last_setpoint_error``) outside the workspace."""
        if not self.has_arm:
            return self._arm_reject(f"profile {self.profile.name} has no arm")
        try:
            p = np.asarray(p_arm_m, dtype=float)
            q = np.zeros(3)
            if not (p.shape == (3,) and np.all(np.isfinite(p)) and arm_mod.ik(self._pp, p, q)):
                q = delta_arm.inverse_kinematics(self.profile.arm, p)  # raises with the reason
        except (delta_arm.ArmError, TypeError, ValueError) as e:
            return self._arm_reject(str(e))
        return self.set_arm_joint_target(q)

    def arm_joint_target_rad(self) -> np.ndarray:
        ab = arm_mod.arm_param_offset(self.n_rotors)
        return self._pp[ab + arm_mod.A_CMD : ab + arm_mod.A_CMD + 3].copy()

    def _arm_terms(self) -> np.ndarray:
        """The arm's TRUTH_LAYOUT vector at ``t_us`` (one compiled call per frame, cached)."""
        out = self._arm_out
        if out is None:
            raise ValueError(f"profile {self.profile.name} has no arm")
        if self._arm_t_us != self.t_us:
            arm_mod.truth_terms(self._x, self._pp, self._last_force, self._last_torque, self._last_wind, out)
            self._arm_t_us = self.t_us
        return out

    def arm_flat(self) -> list[float]:
        """The ARM telemetry (docs/architecture.md "Delta arm"): q (3), q' (3), p_E^D (3), p_E^D' (3), the
        servo setpoints (3), payload_kg, p_C^B (3), M_M^B (9, row-major) -- what the arm's encoders and
        its kinematics give (no sensor noise)."""
        o = self._arm_terms()
        return [*o[arm_mod.T_Q : arm_mod.T_QD + 3].tolist(), *o[arm_mod.T_PE : arm_mod.T_VE + 3].tolist(),
                *self.arm_joint_target_rad().tolist(), float(self.profile.arm.payload_kg),
                *o[arm_mod.T_PC : arm_mod.T_PC + 3].tolist(), *o[arm_mod.T_MM : arm_mod.T_MM + 9].tolist()]

    def arm_truth(self) -> dict[str, np.ndarray]:
        """The arm's true state and coupling terms (simplant.physics.arm.TRUTH_LAYOUT)."""
        o = self._arm_terms()
        return {name: o[sl].copy() for name, sl in arm_mod.TRUTH_LAYOUT.slices().items()}

    def arm_truth_flat(self) -> list[float]:
        """ARM_TRUTH (truth channel): Delta_v NED (3, eq. 14), Delta_omega FRD (3, eq. 29), f_c NED (3),
        tau_c FRD (3), p_C^B (3), p_C^B' (3), p_C^B'' (3), omega' (3), p_E NED (3), a_f NED (3), tau_s FRD (3)."""
        o = self._arm_terms()
        out: list[float] = []
        for off in (arm_mod.T_DV, arm_mod.T_DW, arm_mod.T_FC, arm_mod.T_TC, arm_mod.T_PC, arm_mod.T_PCD,
                    arm_mod.T_PCDD, arm_mod.T_WD, arm_mod.T_PEN, arm_mod.T_AF, arm_mod.T_TS):
            out += o[off : off + 3].tolist()
        return out
