"""PlantSim: the Python API around the compiled rigid-body kernel (pure: no I/O, no wall clock)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from firmware_profiles import delta_arm

from . import arm as arm_mod
from . import rigid_body as rb
from .disturbances import Disturbance, Uncertainty, make_disturbance

if TYPE_CHECKING:
    from firmware_profiles.schema import Profile

__all__ = ["PlantSim", "arm_variant"]


def arm_variant(profile: Profile, arm: bool = True, arm_payload_kg: float | None = None) -> Profile:
    """``profile`` with its arm (``arm=True``, payload replaced if ``arm_payload_kg`` is given) or without
    (``arm=False``: the arm carried as fixed mass, the vehicle as before the arm was simulated)."""
    import dataclasses

    if profile.arm is None:
        if arm_payload_kg:
            raise ValueError(f"profile {profile.name} has no arm: it cannot carry an arm payload")
        return profile
    if not arm:
        return dataclasses.replace(profile, arm=None)
    if arm_payload_kg is not None:
        kg = float(arm_payload_kg)
        if not (kg >= 0.0 and np.isfinite(kg)):
            raise ValueError(f"arm_payload_kg must be a finite mass >= 0, got {arm_payload_kg!r}")
        return dataclasses.replace(profile, arm=dataclasses.replace(profile.arm, payload_kg=kg))
    return profile


_POS = rb.STATE["pos_ned_m"]
_VEL = rb.STATE["vel_ned_m_s"]
_Q = rb.STATE["q_frd2ned"]
_RATES = rb.STATE["rates_frd_rad_s"]
_ROTORS = rb.STATE["rotor_speed_rad_s"]  # to the end of the arm-less state; PlantSim bounds it by n_rotors

def _physics_dt_us(profile: Profile) -> int:
    rate = float(profile.sim.physics_rate_hz)
    if not rate > 0.0:
        raise ValueError(f"{profile.name}: sim.physics_rate_hz must be > 0, got {rate}")
    dt_us = round(1e6 / rate)
    if abs(dt_us - 1e6 / rate) > 1e-9 or dt_us < 1:
        raise ValueError(
            f"{profile.name}: sim.physics_rate_hz={rate} must divide 1 s into whole microseconds"
        )
    return dt_us


class PlantSim:
    """One simulated vehicle stepped at the profile's physics rate.

    Starts at rest on the ground at the origin (level, facing north), motors stopped, ``t_us = 0``.
    The true plant is ``profile`` with mass/inertia scaled by ``uncertainty``; ``disturbance`` is a
    :class:`~simplant.physics.disturbances.Disturbance`, a registry spec string (``"paper_wind:seed=3"``)
    or None.  ``seed`` seeds stochastic disturbances built from a spec without their own ``seed``.
    """

    def __init__(
        self,
        profile: Profile,
        disturbance: Disturbance | str | None = None,
        uncertainty: Uncertainty | None = None,
        seed: int = 0,
        arm: bool = True,
        arm_payload_kg: float | None = None,
    ) -> None:
        profile = arm_variant(profile, arm, arm_payload_kg)
        self.profile = profile
        self.uncertainty = uncertainty
        self.params = rb.pack_params(profile, uncertainty)
        self.n_rotors = profile.geometry.n_rotors
        self._rotors = slice(rb.IX_ROTOR, rb.IX_ROTOR + self.n_rotors)
        self.has_arm = profile.arm is not None
        self._q_ik = np.zeros(3)
        if self.has_arm:
            o = arm_mod.arm_param_offset(self.n_rotors) + arm_mod.A_CMD
            self._arm_cmd = slice(o, o + 3)
        self.dt_us = _physics_dt_us(profile)
        self.dt_s = self.dt_us * 1e-6
        self.mass_kg = float(self.params[rb.P_MASS])
        self.inertia_kg_m2 = self.params[rb.P_J : rb.P_J + 9].reshape(3, 3).copy()
        if isinstance(disturbance, str):
            disturbance = make_disturbance(
                disturbance, mass_kg=self.mass_kg, inertia_kg_m2=self.inertia_kg_m2, default_seed=seed
            )
        self.disturbance: Disturbance | None = disturbance
        self._x = rb.initial_state(self.n_rotors, self.params)
        self._u = np.zeros(self.n_rotors)
        self._hook_force_ned_n = np.zeros(3)
        self._hook_torque_frd_nm = np.zeros(3)
        self._last_force_ned_n = np.zeros(3)
        self._last_wind_ned_m_s = np.zeros(3)
        self._last_torque_frd_nm = np.zeros(3)
        self._landed = True
        self._steps = 0
        self._buf_k = 0
        self._zeros_k = np.zeros((0, 3))

    # ----------------------------------------------------------------------------------------- time/state
    @property
    def t_us(self) -> int:
        """Simulation time, exact integer microseconds since start."""
        return self._steps * self.dt_us

    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6

    @property
    def state(self) -> np.ndarray:
        """Read-only view of the full state vector (layout :data:`rigid_body.STATE`)."""
        v = self._x.view()
        v.flags.writeable = False
        return v

    def set_state(
        self,
        pos_ned_m=None,
        vel_ned_m_s=None,
        q_frd2ned=None,
        rates_frd_rad_s=None,
        rotor_speed_rad_s=None,
    ) -> None:
        """Overwrite parts of the true state (test set-ups, e.g. start airborne at hover)."""
        for sl, v in (
            (_POS, pos_ned_m),
            (_VEL, vel_ned_m_s),
            (_Q, q_frd2ned),
            (_RATES, rates_frd_rad_s),
            (self._rotors, rotor_speed_rad_s),
        ):
            if v is not None:
                a = np.asarray(v, dtype=float)
                if a.shape != self._x[sl].shape or not np.all(np.isfinite(a)):
                    raise ValueError(f"state part must be finite with shape {self._x[sl].shape}, got {a!r}")
                self._x[sl] = a
        qn = np.linalg.norm(self._x[_Q])
        if not qn > 0.0:
            raise ValueError("q_frd2ned must be non-zero")
        self._x[_Q] /= qn
        self._x[self._rotors] = np.maximum(self._x[self._rotors], 0.0)
        self._landed = self._x[rb.IX_POS + 2] >= 0.0 and bool(rb.ground_contact(self._x, self.params))

    @property
    def pos_ned_m(self) -> np.ndarray:
        return self._x[_POS].copy()

    @property
    def vel_ned_m_s(self) -> np.ndarray:
        return self._x[_VEL].copy()

    @property
    def q_frd2ned(self) -> np.ndarray:
        return self._x[_Q].copy()

    @property
    def rates_frd_rad_s(self) -> np.ndarray:
        return self._x[_RATES].copy()

    @property
    def rotor_speed_rad_s(self) -> np.ndarray:
        return self._x[self._rotors].copy()

    @property
    def landed(self) -> bool:
        """Resting on the ground (thrust not above weight) after the last step."""
        return self._landed

    # ----------------------------------------------------------------------------------------- inputs
    @property
    def motor_commands(self) -> np.ndarray:
        return self._u.copy()

    def set_motor_commands(self, u) -> None:
        """Normalized motor commands (n,), clipped to [0, 1]; NaN is rejected."""
        a = np.asarray(u, dtype=float)
        if a.shape != (self.n_rotors,):
            raise ValueError(f"expected {self.n_rotors} motor commands, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"motor commands must be finite, got {a}")
        np.clip(a, 0.0, 1.0, out=self._u)

    def set_external_wrench(self, force_ned_n=(0.0, 0.0, 0.0), torque_frd_nm=(0.0, 0.0, 0.0)) -> None:
        """External force (NED, N) and torque (FRD, N m) held until changed; adds to the disturbance."""
        f = np.asarray(force_ned_n, dtype=float)
        t = np.asarray(torque_frd_nm, dtype=float)
        if f.shape != (3,) or t.shape != (3,) or not (np.all(np.isfinite(f)) and np.all(np.isfinite(t))):
            raise ValueError("external wrench must be two finite 3-vectors")
        self._hook_force_ned_n[:] = f
        self._hook_torque_frd_nm[:] = t

    # ----------------------------------------------------------------------------------------- stepping
    def inputs(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """External inputs for the next ``k`` steps: ``(force_ned_n, torque_frd_nm, wind_ned_m_s)``, each
        (k, 3), disturbance + held wrench hook.  Advances the disturbance's random state: call once per
        batch of steps actually taken (``step`` does this itself)."""
        return self._inputs(k)

    @property
    def state_buffer(self) -> np.ndarray:
        """The writable state array itself, for a compiled loop that advances the plant with
        :func:`rigid_body.rk4_step_ws` / :func:`rigid_body.ground_contact` (e.g. the autopilot's
        lockstep loop).  After such a loop call :meth:`commit_external_steps`."""
        return self._x

    def commit_external_steps(
        self, n: int, landed: bool, inputs: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    ) -> None:
        """Account for ``n`` steps taken on :attr:`state_buffer` outside :meth:`step` (time, landed flag
        and, if given, the ``inputs`` used, for :attr:`specific_force_frd_m_s2` and the truth)."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        self._steps += int(n)
        self._landed = bool(landed)
        if inputs is not None and n > 0:
            f, t, w = inputs
            self._last_force_ned_n = np.asarray(f[n - 1], dtype=float)
            self._last_torque_frd_nm = np.asarray(t[n - 1], dtype=float)
            self._last_wind_ned_m_s = np.asarray(w[n - 1], dtype=float)

    def _inputs(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.disturbance is None:
            f = np.empty((k, 3))
            f[:] = self._hook_force_ned_n
            t = np.empty((k, 3))
            t[:] = self._hook_torque_frd_nm
            if self._buf_k != k:
                self._zeros_k = np.zeros((k, 3))
                self._buf_k = k
            return f, t, self._zeros_k
        f, t, w = self.disturbance.sample(self.t_us, self.dt_us, k, self.state)
        f = np.ascontiguousarray(f, dtype=float) + self._hook_force_ned_n
        t = np.ascontiguousarray(t, dtype=float) + self._hook_torque_frd_nm
        w = np.ascontiguousarray(w, dtype=float)
        if f.shape != (k, 3) or t.shape != (k, 3) or w.shape != (k, 3):
            raise ValueError(f"disturbance {self.disturbance.name!r} returned wrong shapes")
        return f, t, w

    def step(self, n: int = 1) -> None:
        """Advance ``n`` fixed physics steps (motor commands and wrench held)."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        if n == 0:
            return
        f, t, w = self._inputs(n)
        self._landed = bool(rb.advance(self._x, self._u, self.params, f, t, w, self.dt_s, n))
        self._last_force_ned_n = f[-1]
        self._last_torque_frd_nm = t[-1]
        self._last_wind_ned_m_s = w[-1]
        self._steps += n

    # ----------------------------------------------------------------------------------------- the arm
    def _need_arm(self) -> None:
        if not self.has_arm:
            raise ValueError(f"profile {self.profile.name} has no arm ([arm] section)")

    def set_arm_joint_target(self, q_rad) -> None:
        """The three servo setpoints (rad), clipped to the joint limits, held until changed."""
        self._need_arm()
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (3,) or not np.all(np.isfinite(q)):
            raise ValueError(f"arm joint target must be 3 finite angles in rad, got {q_rad!r}")
        arm_mod.set_joint_command(self.params, q)

    def set_arm_ee_target(self, p_arm_m) -> None:
        """End-effector setpoint in the arm frame (m): inverse kinematics to the servo setpoints
        (raises ArmWorkspaceError with the reason outside the workspace)."""
        self._need_arm()
        p = np.asarray(p_arm_m, dtype=float)
        q = self._q_ik
        arm = self.profile.arm
        if p.shape == (3,) and arm_mod.ik(self.params, p, q):  # the compiled IK (the fast path)
            q0, q1, q2 = q.tolist()
            if arm.joint_min_rad <= min(q0, q1, q2) and max(q0, q1, q2) <= arm.joint_max_rad:
                self.params[self._arm_cmd] = q
                return
        self.set_arm_joint_target(delta_arm.inverse_kinematics(arm, p))  # raises with the reason

    @property
    def arm_joint_rad(self) -> np.ndarray:
        self._need_arm()
        o = rb.IX_ROTOR + self.n_rotors
        return self._x[o : o + 3].copy()

    @property
    def arm_joint_rate_rad_s(self) -> np.ndarray:
        self._need_arm()
        o = rb.IX_ROTOR + self.n_rotors
        return self._x[o + 3 : o + 6].copy()

    def set_arm_state(self, q_rad, qd_rad_s=(0.0, 0.0, 0.0)) -> None:
        """Overwrite the arm's joint angles and rates (test set-ups); the setpoint follows ``q_rad``."""
        self._need_arm()
        o = rb.IX_ROTOR + self.n_rotors
        self._x[o : o + 3] = np.asarray(q_rad, dtype=float)
        self._x[o + 3 : o + 6] = np.asarray(qd_rad_s, dtype=float)
        self.set_arm_joint_target(q_rad)

    def arm_truth(self) -> dict[str, np.ndarray]:
        """The arm's true state and coupling terms now (simplant.physics.arm.TRUTH_LAYOUT: q, q', q'',
        p_E in the arm frame / FRD / NED, p_C^B and its rates, w', Delta_v (eq. 14), Delta_omega (eq. 29),
        f_c, tau_c, a_f, tau_s, M_M^B, the total mass), with the last step's external wrench."""
        self._need_arm()
        out = np.empty(arm_mod.TRUTH_N)
        arm_mod.truth_terms(self._x, self.params, self._last_force_ned_n, self._last_torque_frd_nm,
                            self._last_wind_ned_m_s, out)
        return {name: out[sl].copy() for name, sl in arm_mod.TRUTH_LAYOUT.slices().items()}

    # ----------------------------------------------------------------------------------------- outputs
    @property
    def specific_force_frd_m_s2(self) -> np.ndarray:
        """What an ideal accelerometer reads now (FRD, m/s^2), with the last step's external force."""
        out = np.empty(3)
        rb.specific_force_frd(
            self._x, self.params, self._last_force_ned_n, self._last_wind_ned_m_s, self._landed, out
        )
        return out

    @property
    def rotor_thrust_n(self) -> np.ndarray:
        """Per-rotor thrust (N) at the current rotor speeds."""
        out = np.empty(self.n_rotors)
        rb.rotor_thrusts(self._x, self.params, out)
        return out

    @property
    def last_external_force_ned_n(self) -> np.ndarray:
        """Total external force (disturbance + hook) applied during the last step (truth)."""
        return np.array(self._last_force_ned_n)

    @property
    def last_external_torque_frd_nm(self) -> np.ndarray:
        return np.array(self._last_torque_frd_nm)

    @property
    def last_wind_ned_m_s(self) -> np.ndarray:
        return np.array(self._last_wind_ned_m_s)

    def hover_command(self) -> float:
        """The equal per-rotor command that balances the *true* weight with vertical rotor axes."""
        per_rotor = self.mass_kg * self.params[rb.P_G] / self.n_rotors
        return float(rb.command_for_thrust(per_rotor, self.params))

    def truth(self) -> dict[str, np.ndarray | int | bool]:
        """Exact state for debugging/logging."""
        return {
            "t_us": self.t_us,
            "pos_ned_m": self.pos_ned_m,
            "vel_ned_m_s": self.vel_ned_m_s,
            "q_frd2ned": self.q_frd2ned,
            "rates_frd_rad_s": self.rates_frd_rad_s,
            "rotor_speed_rad_s": self.rotor_speed_rad_s,
            "rotor_thrust_n": self.rotor_thrust_n,
            "landed": self._landed,
            "ext_force_ned_n": self.last_external_force_ned_n,
            "ext_torque_frd_nm": self.last_external_torque_frd_nm,
            "wind_ned_m_s": self.last_wind_ned_m_s,
        }
