"""The service's arm link (issue 15): the Delta arm's MAVLink telemetry in, the cooperative planner's joint
targets out, once per control step.

Wire (simplant, docs/architecture.md "Delta arm"): DEBUG_FLOAT_ARRAY name ``ARM_CMD`` array_id 1 carries the
joint targets (rad) in data[0:3]; the vehicle streams DEBUG_FLOAT_ARRAY ``ARM`` (100 Hz): q (3), q' (3),
p_E^D (3), p_E^D' (3), the servo setpoints (3), payload_kg, p_C^B (3), M_M^B (9 row-major) and, on the truth
channel, ``ARM_TRUTH``: Delta_v NED (3), Delta_omega FRD (3), f_c, tau_c, p_C^B, p_C^B', p_C^B'', omega',
p_E NED (3), a_f, tau_s.

Per control tick (:meth:`ArmLink.on_tick`, called by the runner before the controller):

* the controller gets the arm state (``set_arm_state(p_C^B, M_M^B)``: eso_so3's a_f and tau_s);
* the planner (:class:`flightsvc.planning.CooperativePlanner`) steps with the desired end-effector (the
  end-effector trajectory in E-P mode, or a fixed point in P-P mode), the measured base pose and the
  measured end-effector ``p_E^D``;
* ``mode="path"``: no planner, the arm follows ``arm_path(t_s)`` (arm frame; the paper's experiment 1
  swing), the base its trajectory;
* the joint targets q_d go out (ARM_CMD), and in E-P mode the planned base ``p_d`` replaces the reference
  the controller follows (P-P: the base flies its own trajectory);
* ``/arm`` is logged: desired and measured end-effector (NED), planned base, q_d; ``/arm_truth`` records the
  truth channel's p_E and coupling terms as they arrive (for the analysis, analysis/manipulator.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_profiles.frames import R_frd2ned
from flightsvc.control.base import Reference, VehicleState

ARM_CMD_JOINTS = 1


@dataclass(frozen=True)
class ArmTelemetry:
    """One ``ARM`` message (units and frames in the names)."""

    t_us: int
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    p_ee_arm_m: np.ndarray
    v_ee_arm_m_s: np.ndarray
    q_sp_rad: np.ndarray
    payload_kg: float
    p_c_frd_m: np.ndarray
    inertia_arm_frd_kg_m2: np.ndarray

    @staticmethod
    def from_data(t_us: int, d: Any) -> ArmTelemetry:
        a = np.asarray(d[:28], dtype=float)
        return ArmTelemetry(int(t_us), a[0:3], a[3:6], a[6:9], a[9:12], a[12:15], float(a[15]), a[16:19],
                            a[19:28].reshape(3, 3))


class ArmLink:
    """Joint targets out and arm telemetry in, per control step; see the module."""

    def __init__(self, vehicle: Any, profile: Any, controller: Any, *, mode: str = "ep",
                 ee_trajectory: Any = None, ee_target_ned_m: Any = None, log: Any = None,
                 arm_path: Any = None) -> None:
        from flightsvc.planning import CooperativePlanner

        if getattr(profile, "arm", None) is None:
            raise ValueError(f"arm link: profile {profile.name} has no arm")
        if mode not in ("ep", "pp", "path"):
            raise ValueError(f"arm link: mode must be 'ep', 'pp' or 'path', not {mode!r}")
        if mode == "path" and arm_path is None:
            raise ValueError("arm link: mode 'path' needs arm_path (t_s -> p_E^D, arm frame)")
        self.arm_path = arm_path
        if mode == "ep" and ee_trajectory is None:
            raise ValueError("arm link: E-P mode needs an end-effector trajectory")
        self.vehicle = vehicle
        self.profile = profile
        self.arm = profile.arm
        self.controller = controller
        self.mode = mode
        self.ee_trajectory = ee_trajectory
        self.ee_target_ned_m = None if ee_target_ned_m is None else np.asarray(ee_target_ned_m, float)
        self.log = log
        self.planner = CooperativePlanner(self.arm, "pp" if mode == "path" else mode)
        self.telemetry: ArmTelemetry | None = None
        self._t_prev_us: int | None = None
        self.sent = 0
        self._ff_arm: Any = None
        self._ff_hist: list[tuple[int, np.ndarray, np.ndarray]] = []
        self._ff_prev: tuple[np.ndarray, np.ndarray] | None = None
        vehicle.add_tap(self._on_message, names=("DEBUG_FLOAT_ARRAY",))

    def close(self) -> None:
        self.vehicle.remove_tap(self._on_message)

    def _on_message(self, msg: Any, t_us: int | None) -> None:
        name = msg.name if isinstance(msg.name, str) else bytes(msg.name).rstrip(b"\0").decode()
        if name == "ARM":
            self.telemetry = ArmTelemetry.from_data(int(msg.time_usec), msg.data)
        elif name == "ARM_TRUTH" and self.log is not None:
            d = [float(x) for x in msg.data[:33]]
            self.log.write("/arm_truth", int(msg.time_usec), {
                "delta_v_ned_m_s2": d[0:3], "delta_omega_frd_rad_s2": d[3:6], "f_c_ned_n": d[6:9],
                "tau_c_frd_nm": d[9:12], "p_c_frd_m": d[12:15], "p_ee_ned_m": d[24:27],
                "a_f_ned_m_s2": d[27:30], "tau_s_frd_nm": d[30:33]})

    def ee_world(self, state: VehicleState, p_ee_arm_m: np.ndarray) -> np.ndarray:
        return self.planner.p_ee_world(state.pos_ned_m, R_frd2ned(np.asarray(state.q_frd2ned, float)),
                                       p_ee_arm_m)

    def start(self, state: VehicleState) -> None:
        """At the trajectory start: the end-effector trajectory starts where the end-effector is."""
        tel = self.telemetry
        p_ee = np.asarray(self.arm.home_pos_arm_m, float) if tel is None else tel.p_ee_arm_m
        pe0 = self.ee_world(state, p_ee)
        if self.ee_trajectory is not None and hasattr(self.ee_trajectory, "start_at"):
            self.ee_trajectory.start_at(pe0)
        if self.ee_target_ned_m is None:
            self.ee_target_ned_m = pe0
        self.planner.reset(state.pos_ned_m, p_ee)

    def desired_ee(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        if self.ee_trajectory is not None:
            r = self.ee_trajectory.sample(t_s)
            return np.asarray(r.pos_ned_m, float), np.asarray(r.vel_ned_m_s, float)
        assert self.ee_target_ned_m is not None
        return self.ee_target_ned_m, np.zeros(3)

    def on_tick(self, t_us: int, t_s: float, state: VehicleState, ref: Reference) -> Reference:
        """One control step: the arm state to the controller, the planner stepped, q_d out; the base
        reference the controller follows is returned (the planned one in E-P mode)."""
        tel = self.telemetry
        if tel is None:
            return ref
        if self._t_prev_us is None:
            self.start(state)
        dt = 0.0 if self._t_prev_us is None else (t_us - self._t_prev_us) * 1e-6
        self._t_prev_us = t_us
        setter = getattr(self.controller, "set_arm_state", None)
        if setter is not None:
            setter(tel.p_c_frd_m, tel.inertia_arm_frd_kg_m2)
        if getattr(self.controller, "arm_feedforward", False):
            self._feedforward(tel, state)
        pe_d, ve_d = self.desired_ee(t_s)
        R = R_frd2ned(np.asarray(state.q_frd2ned, float))
        base_ref = (np.asarray(ref.pos_ned_m, float), np.asarray(ref.vel_ned_m_s, float))
        if self.mode == "path":  # the arm follows its own path (arm frame), the base its trajectory
            from firmware_profiles.delta_arm import inverse_kinematics

            p_ee_d_arm = np.asarray(self.arm_path(t_s), float)
            pe_d = self.ee_world(state, p_ee_d_arm)
            p_d, v_d, q_d = base_ref[0], base_ref[1], inverse_kinematics(self.arm, p_ee_d_arm)
        elif dt > 0.0:
            st = self.planner.step(dt, pe_d, ve_d, state.pos_ned_m, R, state.rates_frd_rad_s, tel.p_ee_arm_m,
                                   v_ned_m_s=state.vel_ned_m_s, base_ref=base_ref)
            p_d, v_d, q_d = st.p_d_ned_m, st.v_d_ned_m_s, st.q_d_rad
        else:
            p_d, v_d, q_d = base_ref[0], base_ref[1], self.planner.q_d
        self._send_joints(q_d)
        if self.log is not None:
            self.log.write("/arm", t_us, {
                "t_us": t_us, "p_ee_d_ned_m": pe_d.tolist(), "p_ee_ned_m": self.ee_world(state, tel.p_ee_arm_m).tolist(),
                "p_base_d_ned_m": list(map(float, p_d)), "q_d_rad": list(map(float, q_d)),
                "q_rad": tel.q_rad.tolist(), "mode": self.mode})
        if self.mode == "ep":
            return Reference(ref.t_us, np.asarray(p_d, float), np.asarray(v_d, float), np.zeros(3), ref.yaw_rad,
                             0.0)
        return ref

    def _feedforward(self, tel: ArmTelemetry, state: VehicleState) -> None:
        """eso_so3's ``arm_feedforward``: the arm's point masses (encoders' q) at the last three telemetry
        samples, differentiated twice (centred: one sample late) into the coupling acceleration
        ``-R c'' / m`` (NED) and torque ``-sum m r x r'' + c x c'' / m`` (FRD) about the base's centre."""
        import dataclasses

        from firmware_profiles.delta_arm import mass_points_frd

        if self._ff_arm is None or self._ff_arm.payload_kg != tel.payload_kg:
            self._ff_arm = dataclasses.replace(self.arm, payload_kg=float(tel.payload_kg))
        if self._ff_hist and self._ff_hist[-1][0] == tel.t_us:
            return
        pos, m = mass_points_frd(self._ff_arm, tel.q_rad)
        self._ff_hist.append((tel.t_us, pos, m))
        if len(self._ff_hist) > 3:
            self._ff_hist.pop(0)
        if len(self._ff_hist) < 3:
            return
        (t0, r0, _), (t1, r1, _), (t2, r2, _) = self._ff_hist
        h0, h1 = (t1 - t0) * 1e-6, (t2 - t1) * 1e-6
        if not (h0 > 0.0 and h1 > 0.0):
            return
        r_dd = 2.0 * ((r2 - r1) / h1 - (r1 - r0) / h0) / (h0 + h1)
        c = m @ r1
        c_dd = m @ r_dd
        m_total = float(self.controller.m)
        K = np.einsum("i,ij->j", m, np.cross(r1, r_dd))
        R = R_frd2ned(np.asarray(state.q_frd2ned, float))
        acc, tau = -R @ c_dd / m_total, -K + np.cross(c, c_dd) / m_total
        # a first-order lead over the rotors' lag and the centred difference's one sample (the
        # feed-forward reaches the base through both): x + (lag + h) x'
        if self._ff_prev is not None:
            lead = (float(getattr(self.controller, "actuator_lag_s", 0.0)) + h1) / h1
            acc_l, tau_l = acc + lead * (acc - self._ff_prev[0]), tau + lead * (tau - self._ff_prev[1])
        else:
            acc_l, tau_l = acc, tau
        self._ff_prev = (acc, tau)
        self.controller.set_arm_feedforward(acc_l, tau_l)

    def _send_joints(self, q_d: np.ndarray) -> None:
        from flightsvc.link import mavlink

        data = [float(x) for x in q_d] + [0.0] * 55
        self.vehicle.send_args(mavlink.MAVLink_debug_float_array_message, 0, b"ARM_CMD", ARM_CMD_JOINTS, data)
        self.sent += 1


class EndEffectorTrajectory:
    """A trajectory spec flown by the end-effector: made at the end-effector's start point (NED) when the
    flight starts (``start_at``), sampled like any trajectory."""

    def __init__(self, spec: str, duration_s: float | None = None) -> None:
        self.spec = spec
        self.duration_s_arg = duration_s
        self._traj: Any = None
        from flightsvc.trajectories import make_trajectory

        self._traj = make_trajectory(spec, np.zeros(3), 0.0, duration_s=duration_s)  # checks the spec now
        self.duration_s = float(self._traj.duration_s)

    def start_at(self, p_ned_m: np.ndarray) -> None:
        from flightsvc.trajectories import make_trajectory

        self._traj = make_trajectory(self.spec, np.asarray(p_ned_m, float), 0.0, duration_s=self.duration_s_arg)

    def sample(self, t_s: float) -> Reference:
        return self._traj.sample(t_s)
