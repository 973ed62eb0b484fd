"""ControlRunner: one control step at a time, the part of an offboard flight between the vehicle's telemetry and
its setpoint (pure parts around a controller; :class:`flightsvc.offboard.OffboardSession` drives it).

One step: the estimator's state at ``t_us`` (:meth:`ControlRunner.state`, fed by the session tap
:meth:`ControlRunner.on_message`) and the trajectory's reference -> ``controller.step``
(:meth:`ControlRunner.step`) -> the command's MAVLink setpoint (:meth:`ControlRunner.send`: position/velocity/
acceleration target, attitude + thrust, body rates + thrust, or -- simplant's extension -- per-motor commands
from thrust + torques), stamped ``t_us``.  It measures the step's compute time; a step that raises or returns
non-finite numbers is replaced by a position-hold setpoint at the current position (event ``fallback``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware_profiles.frames import GRAVITY_M_S2, rotate_frd2ned, yaw_from_quat
from flightsvc.actuation import ThrustMapping
from flightsvc.control.base import (
    AttitudeThrust,
    Command,
    Controller,
    PositionTarget,
    PreviewRequest,
    RatesThrust,
    Reference,
    ThrustTorques,
    VehicleState,
    sample_preview,
)
from flightsvc.errors import UnsupportedCommandKind
from flightsvc.link import mavlink
from flightsvc.link.codec import LEAN, LazyMessage
from flightsvc.telemetry.mcap_log import prediction_record
from flightsvc.vehicle import VehicleSession
from flightsvc.vehicle_messages import odometry_to_position


def _getter(msg_id: int, *names: str) -> Any:
    """Wire-tuple positions of ``names`` in a lean message -> one ``itemgetter`` over a LazyMessage's values."""
    from operator import itemgetter

    return itemgetter(*(LEAN[msg_id].index[n] for n in names))


_lp_values = _getter(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "time_boot_ms", "x", "y", "z", "vx", "vy", "vz")
_aq_values = _getter(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, "q1", "q2", "q3", "q4", "rollspeed", "pitchspeed",
                     "yawspeed")

_POS_IGNORE = 1 | 2 | 4
_VEL_IGNORE = 8 | 16 | 32
_ACC_IGNORE = 64 | 128 | 256
_YAW_IGNORE = 1024
_YAW_RATE_IGNORE = 2048
_ATT_WITH_RATES_FF = 0
"""SET_ATTITUDE_TARGET with a quaternion and the body rates given: body_yaw_rate = the command's yaw-rate
feed-forward (PX4 takes it as the attitude loop's yaw_sp_move_rate and ignores the roll/pitch rates, which are
sent as 0; simplant does the same)."""
_ATT_IGNORE = 128



def _vec(a: Any) -> list[float]:
    if isinstance(a, np.ndarray) and a.dtype.kind == "f":
        return a.tolist()  # the same Python floats as float(x) per element, without the per-element calls
    return [float(x) for x in a]


_isfinite = math.isfinite


def _command_finite(cmd: Command) -> bool:
    """``cmd.is_finite()`` without a numpy reduction per array (the commands are a few small vectors)."""
    for a in cmd.arrays():
        if isinstance(a, float | int):
            if not _isfinite(a):
                return False
        elif isinstance(a, np.ndarray) and a.dtype.kind == "f":
            if not all(map(_isfinite, a.ravel().tolist())):
                return False
        elif not bool(np.all(np.isfinite(np.asarray(a, dtype=float)))):
            return False
    return True


MAX_RATE_HZ = 1000.0
"""Above PX4's rate loop an offboard setpoint stream means nothing."""


def check_rate_hz(controller: Any, rate_hz: float) -> None:
    """A control rate the runner can keep: finite, in (0, MAX_RATE_HZ], a whole number of microseconds per
    period; and the controller's declared ``rate_hz`` if it has one."""
    name = getattr(controller, "name", "?")
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and 0.0 < rate_hz <= MAX_RATE_HZ):
        raise ValueError(f"controller {name!r}: control rate {rate_hz!r} Hz must be in (0, {MAX_RATE_HZ:g}]")
    period_us = 1e6 / rate_hz
    if abs(period_us - round(period_us)) > 1e-6 * period_us:
        raise ValueError(f"controller {name!r}: control rate {rate_hz:g} Hz is not a whole number of "
                         f"microseconds per period ({period_us:.3f} us)")
    declared = getattr(controller, "rate_hz", None)
    if declared is not None and float(declared) != float(rate_hz):
        raise ValueError(f"controller {name!r} declares rate_hz={float(declared):g}; the runner was asked "
                         f"for {rate_hz:g} Hz")


class ControlRunner:
    """One control step at a time; owns the estimator feed, the controller call and the setpoint."""

    def __init__(self, vehicle: VehicleSession, controller: Controller, mapping: ThrustMapping,
                 estimator: Any, log: Any = None, rate_hz: float = 100.0,
                 pose_source: str = "local_position") -> None:
        if pose_source not in ("local_position", "odometry"):
            raise ValueError(f"pose_source must be 'local_position' or 'odometry', got {pose_source!r}")
        self.vehicle = vehicle
        self.controller = controller
        self.mapping = mapping
        self.estimator = estimator
        self.log = log
        check_rate_hz(controller, rate_hz)
        self.dt_s = 1.0 / rate_hz
        self.profile = mapping.profile
        self.mass_kg = float(self.profile.vehicle.mass_kg)
        self.step_us: list[float] = []
        self.tick_us: list[float] = []
        self.jitter_us: list[float] = []
        self.missed_deadlines = 0
        self.longest_gap_us = float("nan")
        self.setpoints = 0
        self.last_setpoint_t_us: int | None = None
        self.fallbacks = 0
        self.pose_source = pose_source
        self._pose_dirty = True
        self._wants_imu = getattr(estimator, "name", "") != "vehicle"
        self._wants_command = self._wants_imu  # the pass-through ignores the control input
        self._last_ctrl_log: Mapping[str, Any] = {}
        self._records: list[tuple[str, int, Any]] = []  # this tick's log records (see flush_log)
        self._ctrl_log: tuple[int, float] | None = None
        self._on_pose_values = getattr(estimator, "on_pose_values", None)  # the pass-through's float entry
        self.trajectory: Any = None  # set by the OffboardSession flying it (the source of the preview)
        self.arm: Any = None  # a flightsvc.arm.ArmLink on a vehicle with a Delta arm (issue 15), or None
        self._preview = getattr(controller, "preview", None)
        if self._preview is not None and not isinstance(self._preview, PreviewRequest):
            raise ValueError(f"controller {controller.name!r}: preview must be a PreviewRequest, got "
                             f"{self._preview!r}")
        if controller.command_kind == ThrustTorques.kind and not vehicle.is_simplant:
            raise UnsupportedCommandKind(
                f"controller {controller.name!r} commands thrust + torques (direct motor commands), which "
                "only simplant accepts (SET_ACTUATOR_CONTROL_TARGET); PX4 takes no actuator setpoints over "
                "MAVLink -- use a position, attitude or rate controller (e.g. px4) against this vehicle")

    @property
    def needed_msg_ids(self) -> frozenset[int]:
        """The telemetry the control step reads (the lockstep priority set, see
        :meth:`VehicleSession.set_priority`)."""
        ids = {mavlink.MAVLINK_MSG_ID_ODOMETRY} if self.pose_source == "odometry" else {
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}
        if self._wants_imu:
            ids.add(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU)
        return frozenset(ids)

    @property
    def needed_msg_names(self) -> frozenset[str]:
        """:attr:`needed_msg_ids` by name (the types :meth:`on_message` reacts to)."""
        return frozenset(mavlink.mavlink_map[i].msgname for i in self.needed_msg_ids)

    # -- estimator feed (a session tap: runs synchronously for every message) ---------------------
    def on_message(self, msg: Any, t_us: int | None) -> None:
        """Feed the estimator.  Pose source ``local_position``: LOCAL_POSITION_NED + ATTITUDE_QUATERNION
        (small messages, both asked at the control rate); they are paired at the next tick, so the order
        in which a frame's messages arrive does not matter.  ``odometry``: ODOMETRY as it arrives."""
        name = msg.get_type()
        if name == "LOCAL_POSITION_NED" or name == "ATTITUDE_QUATERNION":
            if self.pose_source == "local_position":
                self._pose_dirty = True
        elif name == "ODOMETRY":
            if self.pose_source == "odometry":
                p = odometry_to_position(msg)
                if p is not None and p.q_frd2ned is not None:
                    self.estimator.on_pose(p.t_us, p.pos_ned_m, p.q_frd2ned, p.vel_ned_m_s, p.rates_frd_rad_s)
        elif name == "HIGHRES_IMU" and self._wants_imu:
            self.estimator.on_imu(int(msg.time_usec), np.array((msg.xacc, msg.yacc, msg.zacc)),
                                  np.array((msg.xgyro, msg.ygyro, msg.zgyro)))

    def _flush_pose(self) -> None:
        if not self._pose_dirty:
            return
        self._pose_dirty = False
        c = self.vehicle.cache
        lp, aq = c.get("LOCAL_POSITION_NED"), c.get("ATTITUDE_QUATERNION")
        if lp is None or aq is None:
            return
        m, a = lp.msg, aq.msg
        if type(m) is LazyMessage and type(a) is LazyMessage:  # the lockstep path: the unpacked values
            lv = _lp_values(m._values)  # time_boot_ms, pos (3), vel (3)
            av = _aq_values(a._values)  # q (4), rates (3)
            if self._on_pose_values is not None:
                self._on_pose_values(int(lv[0]) * 1000, lv[1:] + av)
            else:
                self.estimator.on_pose(int(lv[0]) * 1000, np.array(lv[1:4]), np.array(av[0:4]), np.array(lv[4:7]),
                                       np.array(av[4:7]))
            return
        self.estimator.on_pose(int(m.time_boot_ms) * 1000, np.array((m.x, m.y, m.z)),
                               np.array((a.q1, a.q2, a.q3, a.q4)), np.array((m.vx, m.vy, m.vz)),
                               np.array((a.rollspeed, a.pitchspeed, a.yawspeed)))

    def state(self, t_us: int) -> VehicleState | None:
        self._flush_pose()
        s = self.estimator.estimate(t_us)
        if s is not None:
            return s
        p = self.vehicle.position()
        if p is None or p.q_frd2ned is None:
            return None
        return VehicleState(p.t_us, p.pos_ned_m, p.vel_ned_m_s, p.q_frd2ned,
                            p.rates_frd_rad_s if p.rates_frd_rad_s is not None else np.zeros(3))

    # -- one step ----------------------------------------------------------------------------------
    def step(self, t_us: int, state: VehicleState, ref: Reference,
             t_s: float | None = None) -> tuple[Command, bool, float]:
        """controller.step timed (the call alone: the validity check and the logging are outside the
        timer, in the tick time); returns (command, fallback, step_us).  A controller that declares a
        ``preview`` gets the trajectory over that horizon from trajectory time ``t_s``."""
        clock = time.perf_counter_ns
        try:
            if self._preview is not None:
                preview = sample_preview(self.trajectory, 0.0 if t_s is None else t_s, self._preview)
                t0 = clock()
                cmd = self.controller.step(state, ref, self.dt_s, preview=preview)
            else:
                t0 = clock()
                cmd = self.controller.step(state, ref, self.dt_s)
            t1 = clock()
            ok = isinstance(cmd, Command) and _command_finite(cmd)
            err = "" if ok else f"non-finite or invalid command {cmd!r}"
        except Exception as e:  # a controller bug must not crash the flight: hold instead
            t1 = clock()
            ok, err, cmd = False, f"{type(e).__name__}: {e}", None
        step_us = (t1 - t0) / 1000.0
        self.step_us.append(step_us)
        if not ok:
            self.fallbacks += 1
            if self.log is not None:
                self.log.event(t_us, "fallback", f"controller {self.controller.name}: {err}; holding position")
            return self.hold_command(state.pos_ned_m, yaw_from_quat(state.q_frd2ned)), True, step_us
        if self.log is not None:
            self._ctrl_log = (t_us, step_us)  # written after the setpoint is out (log_tick)
        return cmd, False, step_us  # type: ignore[return-value]

    @staticmethod
    def hold_command(pos_ned_m: np.ndarray, yaw_rad: float) -> PositionTarget:
        return PositionTarget(np.asarray(pos_ned_m, float).copy(), None, None, float(yaw_rad), None)

    def send(self, t_us: int, cmd: Command) -> None:
        """Turn a command into its MAVLink setpoint stamped ``t_us``, send and log it (the log record is
        built after the setpoint is out: in lockstep it is the grant)."""
        v = self.vehicle
        ts, tc = v.target_system or 1, v.target_component or 1
        u: list[float] = []
        thr = 0.0
        if isinstance(cmd, ThrustTorques):  # tested first: the direct motor path is the lockstep hot path
            u, controls = self.mapping.motors_controls(cmd.thrust_n, cmd.torque_frd_nm)
            v.send_args(mavlink.MAVLink_set_actuator_control_target_message, t_us, 0, ts, tc, controls)
        elif isinstance(cmd, PositionTarget):
            mask = 0
            pos, vel, acc = cmd.pos_ned_m, cmd.vel_ned_m_s, cmd.acc_ned_m_s2
            if pos is None:
                mask |= _POS_IGNORE
            if vel is None:
                mask |= _VEL_IGNORE
            if acc is None:
                mask |= _ACC_IGNORE
            if cmd.yaw_rad is None:
                mask |= _YAW_IGNORE
            if cmd.yaw_rate_rad_s is None:
                mask |= _YAW_RATE_IGNORE
            p = pos if pos is not None else (0.0, 0.0, 0.0)
            vv = vel if vel is not None else (0.0, 0.0, 0.0)
            aa = acc if acc is not None else (0.0, 0.0, 0.0)
            v.send_args(mavlink.MAVLink_set_position_target_local_ned_message,
                        t_us // 1000, ts, tc, mavlink.MAV_FRAME_LOCAL_NED, mask,
                        float(p[0]), float(p[1]), float(p[2]), float(vv[0]), float(vv[1]), float(vv[2]),
                        float(aa[0]), float(aa[1]), float(aa[2]),
                        float(cmd.yaw_rad) if cmd.yaw_rad is not None else 0.0,
                        float(cmd.yaw_rate_rad_s) if cmd.yaw_rate_rad_s is not None else 0.0)
        elif isinstance(cmd, AttitudeThrust):
            thr = self.mapping.thrust_normalized(cmd.thrust_n)
            v.send_args(mavlink.MAVLink_set_attitude_target_message, t_us // 1000, ts, tc, _ATT_WITH_RATES_FF,
                        _vec(cmd.q_frd2ned), 0.0, 0.0, float(cmd.yaw_rate_ff_rad_s), thr)
        elif isinstance(cmd, RatesThrust):
            thr = self.mapping.thrust_normalized(cmd.thrust_n)
            r = cmd.rates_frd_rad_s
            v.send_args(mavlink.MAVLink_set_attitude_target_message, t_us // 1000, ts, tc, _ATT_IGNORE,
                        [1.0, 0.0, 0.0, 0.0], float(r[0]), float(r[1]), float(r[2]), thr)
        else:  # pragma: no cover - the Command kinds are closed
            raise TypeError(f"unknown command type {type(cmd).__name__}")
        v.granted_setpoint(t_us)
        self.setpoints += 1
        self.last_setpoint_t_us = t_us
        if self.log is not None:
            rec: dict[str, Any]
            if isinstance(cmd, ThrustTorques):
                rec = {"t_us": t_us, "kind": "actuators", "thrust_n": float(cmd.thrust_n),
                       "torque_frd_nm": _vec(cmd.torque_frd_nm), "u_norm": u}
            elif isinstance(cmd, PositionTarget):
                rec = {"t_us": t_us, "kind": "position"}
                if cmd.pos_ned_m is not None:
                    rec["pos_ned_m"] = _vec(cmd.pos_ned_m)
                if cmd.vel_ned_m_s is not None:
                    rec["vel_ned_m_s"] = _vec(cmd.vel_ned_m_s)
                if cmd.acc_ned_m_s2 is not None:
                    rec["acc_ned_m_s2"] = _vec(cmd.acc_ned_m_s2)
                rec["yaw_rad"] = cmd.yaw_rad
            elif isinstance(cmd, AttitudeThrust):
                rec = {"t_us": t_us, "kind": "attitude", "q_frd2ned": _vec(cmd.q_frd2ned),
                       "thrust_n": float(cmd.thrust_n), "thrust_norm": thr}
            else:
                assert isinstance(cmd, RatesThrust)
                rec = {"t_us": t_us, "kind": "rates", "rates_frd_rad_s": _vec(cmd.rates_frd_rad_s),
                       "thrust_n": float(cmd.thrust_n), "thrust_norm": thr}
            self._records.append(("/setpoint", t_us, rec))
        if self._wants_command:
            self._feed_command(t_us, cmd)

    def _feed_command(self, t_us: int, cmd: Command) -> None:
        """Tell the estimator the control input as accelerations (the ESO's u_v / u_omega)."""
        acc = ang = None
        if isinstance(cmd, ThrustTorques | AttitudeThrust):
            s = self.estimator.estimate(t_us)
            q = cmd.q_frd2ned if isinstance(cmd, AttitudeThrust) else (s.q_frd2ned if s is not None else None)
            if q is not None:
                acc = rotate_frd2ned(np.asarray(q, float), np.array((0.0, 0.0, -float(cmd.thrust_n) / self.mass_kg)))
                acc[2] += GRAVITY_M_S2
            if isinstance(cmd, ThrustTorques):
                ang = np.linalg.solve(self.profile.vehicle.inertia, np.asarray(cmd.torque_frd_nm, float))
        if acc is not None or ang is not None:
            self.estimator.on_command(t_us, acc, ang)

    def log_tick(self, t_us: int, state: VehicleState, ref: Reference | None, period_us: float,
                 jitter_us: float, step_us: float, fallback: bool) -> None:
        log = self.log
        if log is None:
            return
        recs = self._records
        if self._ctrl_log is not None:
            ct_us, step_us_ = self._ctrl_log
            self._ctrl_log = None
            try:
                internals = dict(self.controller.internals())
            except Exception:
                internals = {}
            internals["t_us"] = ct_us
            internals["step_us"] = step_us_
            recs.append(("/controller", ct_us, internals))
            pred = internals.get("predicted_pos_ned_m")
            if pred:  # any controller that reports its predicted path: Foxglove-viewable on /prediction
                recs.append(prediction_record(ct_us, pred))
        if ref is not None:
            recs.append(("/reference", t_us, {"t_us": t_us, "pos_ned_m": _vec(ref.pos_ned_m),
                                              "vel_ned_m_s": _vec(ref.vel_ned_m_s),
                                              "acc_ned_m_s2": _vec(ref.acc_ned_m_s2),
                                              "yaw_rad": float(ref.yaw_rad)}))
        est: dict[str, Any] = {"t_us": t_us, "state_t_us": int(state.t_us), "pos_ned_m": _vec(state.pos_ned_m),
                               "vel_ned_m_s": _vec(state.vel_ned_m_s), "q_frd2ned": _vec(state.q_frd2ned),
                               "rates_frd_rad_s": _vec(state.rates_frd_rad_s)}
        if state.disturbance_acc_ned_m_s2 is not None:
            est["disturbance_acc_ned_m_s2"] = _vec(state.disturbance_acc_ned_m_s2)
        if state.disturbance_ang_acc_frd_rad_s2 is not None:
            est["disturbance_ang_acc_frd_rad_s2"] = _vec(state.disturbance_ang_acc_frd_rad_s2)
        if self._wants_imu:  # a real estimator (not the pass-through): its health flag beside the estimate
            h = self.estimator.health()
            est["healthy"] = bool(h.ok)
            est["pose_age_us"] = int(h.pose_age_us)
        recs.append(("/estimate", t_us, est))
        recs.append(("/loop", t_us, {"t_us": t_us, "period_us": period_us, "jitter_us": jitter_us,
                                     "step_us": step_us, "fallback": fallback}))
        recs.extend(log.pose_records(t_us, state.pos_ned_m, state.q_frd2ned))

    def flush_log(self) -> None:
        """Write the tick's records (setpoint, controller, reference, estimate, loop, pose) in one call;
        the drivers call it after the tick, when the setpoint (the lockstep grant) is already out."""
        if self._records:
            recs, self._records = self._records, []
            if self.log is not None:
                self.log.write_many(recs)
