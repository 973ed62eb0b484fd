"""OffboardSession + ControlRunner: fly a trajectory in PX4's OFFBOARD mode (I/O glue around pure parts).

``ControlRunner.tick(t_us)`` is one control step: the estimator's state at ``t_us`` and the trajectory's
reference -> ``controller.step`` -> the command's MAVLink setpoint (position/velocity/acceleration target,
attitude + thrust, body rates + thrust, or -- simplant's extension -- per-motor commands from thrust +
torques), stamped ``t_us``.  It measures the step's compute time and the loop period; a step that raises or
returns non-finite numbers is replaced by a position-hold setpoint at the current position (event
``fallback``), and the runner keeps holding (``controller.reset`` before any resume).

``OffboardSession.follow()`` applies PX4's offboard rules around it:

1. stream hold setpoints for ``prestream_s`` (> 1 s) of vehicle time, then ask for OFFBOARD;
2. once the commander's verdict (PX4's second COMMAND_ACK, or the heartbeat) says OFFBOARD, run the
   controller on the trajectory for its duration, at a fixed rate on absolute deadlines;
3. notice being thrown out (a heartbeat showing another mode: failsafe or a user's mode change, loss of
   heartbeat, disarm) and stop streaming at once;
4. at the end hold the last reference point, switch to AUTO_LOITER and stop streaming;

and returns a :class:`FollowResult` saying why it ended.

Clocks: in ``lockstep`` every tick runs synchronously in the link's receive callback on the vehicle's
end-of-frame marker ``t_k`` and the setpoint stamped ``t_k`` is the grant of the next frame (without a
setpoint -- stream cut -- the runner grants with SYSTEM_TIME), so a run is deterministic.  In ``realtime``
a task follows ``time.monotonic()``: it sleeps to just before each absolute deadline and spins the rest.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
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
from flightsvc.vehicle import (
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_RTL,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    VehicleSession,
    odometry_to_position,
    px4_mode_name,
)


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


GC_GEN0_THRESHOLD = 50_000
"""Allocations between two young-generation collections while a trajectory is flown (CPython's default is
700: at about a thousand short-lived objects per control tick that is a collection or two per tick, a
noticeable share of the service's time in lockstep; docs/architecture.md).  The objects made per tick are acyclic and freed by reference counting;
the collector still runs, just less often."""


@contextlib.contextmanager
def _gc_relaxed() -> Any:
    """Raise the gen-0 threshold to :data:`GC_GEN0_THRESHOLD` for the flight, restore it after."""
    before = gc.get_threshold()
    if before[0] and before[0] < GC_GEN0_THRESHOLD:
        gc.set_threshold(GC_GEN0_THRESHOLD, *before[1:])
    try:
        yield
    finally:
        if gc.get_threshold()[0] == GC_GEN0_THRESHOLD:  # nobody changed it meanwhile
            gc.set_threshold(*before)


@dataclass(frozen=True)
class RunnerConfig:
    rate_hz: float = 100.0
    prestream_s: float = 1.2
    """Setpoints streamed (vehicle time) before asking for OFFBOARD (PX4 wants > 1 s... of a >= 2 Hz stream)."""
    duration_s: float | None = None
    """Trajectory time to fly; None: the trajectory's own duration."""
    mode_timeout_s: float = 3.0
    """Wall time to wait for a mode verdict before giving up."""
    spin_s: float = 0.002
    """Realtime: the last part of each period is busy-waited (asyncio's sleep resolution is ~1 ms)."""
    resume_after_s: float | None = None
    """After a fallback, resume the controller (reset first) after this many seconds of holding; None:
    hold for the rest of the trajectory."""
    stream_cutoff_s: float | None = None
    """Fault injection (tests): stop sending setpoints this many trajectory seconds in, keep granting."""
    set_stream_rates: bool = True
    """Ask the vehicle for the pose messages at the control rate (PX4's defaults are 30-50 Hz)."""
    pose_source: str = "local_position"
    """``local_position`` (LOCAL_POSITION_NED + ATTITUDE_QUATERNION) or ``odometry`` (ODOMETRY)."""


@dataclass(frozen=True)
class FollowResult:
    """How a follow() ended."""

    reason: str
    """``completed``, ``failsafe``, ``mode_change``, ``offboard_refused``, ``heartbeat_lost``, ``disarmed``,
    ``error``."""
    text: str
    mode: str
    """The vehicle's mode at the end."""
    t_start_us: int | None
    t_end_us: int | None
    steps: int
    fallbacks: int
    step_p50_us: float
    step_p99_us: float
    jitter_p99_us: float
    setpoints: int
    wall_s: float = float("nan")
    """Wall (monotonic) seconds from the trajectory start to the end."""
    tick_p50_us: float = float("nan")
    tick_p99_us: float = float("nan")
    """Whole control tick of the active phase (state, reference, step, setpoint, logging): the loop's own
    overhead is ``tick - step``."""
    missed_deadlines: int = 0
    """Realtime loop, active phase: deadlines of the fixed grid that passed without a step (the process or
    its event loop was paused, or a tick overran a whole period); ``steps + missed_deadlines`` deadlines were
    due.  0 in lockstep (every frame is stepped)."""
    longest_gap_us: float = float("nan")
    """Realtime loop, active phase: the longest interval between two consecutive steps (monotonic us)."""

    @property
    def completed(self) -> bool:
        return self.reason == "completed"

    def as_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        d = asdict(self)
        d["completed"] = self.completed
        return d


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    return float(np.percentile(np.asarray(values, float), q))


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


class OffboardSession:
    """Fly one trajectory in OFFBOARD by PX4's rules (see the module doc)."""

    def __init__(self, vehicle: VehicleSession, runner: ControlRunner, trajectory: Any,
                 config: RunnerConfig | None = None, log: Any = None) -> None:
        self.vehicle = vehicle
        self.runner = runner
        self.trajectory = trajectory
        runner.trajectory = trajectory
        self.config = config or RunnerConfig(rate_hz=1.0 / runner.dt_s)
        self.log = log
        self.duration_s = float(self.config.duration_s if self.config.duration_s is not None
                                else trajectory.duration_s)
        self.period_us = round(1e6 / self.config.rate_hz)
        self.phase = "idle"
        self._done: asyncio.Future[FollowResult] | None = None
        self._mode_fut: asyncio.Future[Any] | None = None
        self._mode_deadline = 0.0
        self._hold_pos: np.ndarray | None = None
        self._hold_yaw = 0.0
        self._t_pre_us = 0
        self._t0_us: int | None = None
        self._t_entry_s = 0.0
        self._hb_at_entry = 0
        self._last_t_us: int | None = None
        self._next_tick_us = 0
        self._fallback_since_us: int | None = None
        self._ref_next: tuple[int, Reference] | None = None  # lockstep: the next tick's reference, prefetched
        self._first_frame_us: int | None = None  # lockstep: the first frame seen (for the frame gap check)
        self._frame_gap_ok = False
        self._ending_since_s = 0.0
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ public
    async def follow(self) -> FollowResult:
        with _gc_relaxed():
            return await self._follow()

    async def _follow(self) -> FollowResult:
        v = self.vehicle
        loop = asyncio.get_running_loop()
        self._done = loop.create_future()
        if self.config.set_stream_rates:
            ids = ((mavlink.MAVLINK_MSG_ID_ODOMETRY,) if self.runner.pose_source == "odometry" else
                   (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION))
            for msg_id in ids:
                with contextlib.suppress(Exception):
                    await v.set_message_interval(msg_id, self.period_us)
        v.add_tap(self.runner.on_message, names=self.runner.needed_msg_names)
        state = self.runner.state(v.vehicle_t_us)
        if state is None:
            with contextlib.suppress(Exception):
                await v.wait_for(lambda m: self.runner.state(v.vehicle_t_us) is not None, 5.0,
                                 what="a position estimate")
            state = self.runner.state(v.vehicle_t_us)
        if state is None:
            v.remove_tap(self.runner.on_message)
            return self._result("error", "no position estimate from the vehicle")
        self._hold_pos = None  # captured at the first tick (deterministic in lockstep)
        self.phase = "prestream"
        self._t_pre_us = v.vehicle_now_us() if v.clock != "lockstep" else (
            v.pending_marker if v.pending_marker is not None else v.vehicle_now_us() + self.period_us)
        task: asyncio.Task[None] | None = None
        try:
            if v.clock == "lockstep":
                v.set_priority(self.runner.needed_msg_ids)  # the step's inputs decoded first
                v.set_drain(True)  # the next frames handled in the same callback
                v.frame_handler = self._on_frame
                pending = v.pending_marker
                if pending is not None:  # the frame we stand on (else the marker still to come) is tick 0
                    self._on_frame(pending)
            else:
                task = asyncio.create_task(self._realtime_loop(), name="control-loop")
            while not self._done.done():
                await asyncio.wait({self._done}, timeout=0.25)
                if not self._done.done() and v.heartbeat_lost:  # no frames come any more (lockstep)
                    self._finish("heartbeat_lost", self._out_text("heartbeat_lost"))
            return self._done.result()
        finally:
            v.set_priority(None)
            v.set_drain(False)
            if v.frame_handler == self._on_frame:  # bound methods: equal, never the same object
                v.frame_handler = None
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            v.remove_tap(self.runner.on_message)
            if self._mode_fut is not None and not self._mode_fut.done():
                self._mode_fut.cancel()

    # ------------------------------------------------------------------ drivers
    def _on_frame(self, t_k_us: int) -> None:
        if not self._frame_gap_ok and not self._check_frame_gap(t_k_us):
            return
        if self._next_tick_us and t_k_us < self._next_tick_us:
            self.vehicle.grant(t_k_us)  # a frame between control ticks (rate below the frame rate)
            return
        self._next_tick_us = t_k_us + self.period_us
        period = float(t_k_us - self._last_t_us) if self._last_t_us is not None else float(self.period_us)
        self._last_t_us = t_k_us
        r = self.runner
        n = len(r.step_us)
        t0 = time.perf_counter_ns()
        try:
            sent = self._tick(t_k_us, period, 0.0)
            if len(r.step_us) != n:
                r.tick_us.append((time.perf_counter_ns() - t0) / 1000.0)
        except Exception as e:  # never leave the vehicle waiting on a grant or the caller on a future
            self.error = e
            self._finish("error", f"{type(e).__name__}: {e}")
            sent = False
        if not sent:
            self.vehicle.grant(t_k_us)
        r.flush_log()
        if self.phase == "active" and self._t0_us is not None:
            # the vehicle computes the next frame now: sample the next tick's reference (a pure function of
            # time, so the same value the tick would compute) off the critical path
            t_next = t_k_us + self.period_us
            t_s = (t_next - self._t0_us) / 1e6
            self._ref_next = None
            if t_s < self.duration_s - 1e-9:
                with contextlib.suppress(Exception):  # a failing trajectory fails in the tick, as before
                    self._ref_next = (t_next, self.trajectory.sample(t_s))

    def _check_frame_gap(self, t_k_us: int) -> bool:
        """At the second lockstep frame: frames further apart than the control period cannot carry the
        controller's rate (each tick is one frame) -- end with an error instead of stepping with the wrong
        dt.  False when the flight was ended."""
        prev = self._first_frame_us
        if prev is None:
            self._first_frame_us = t_k_us
            return True
        self._frame_gap_ok = True
        gap = t_k_us - prev
        if gap > self.period_us:
            self.vehicle.grant(t_k_us)
            self._finish("error", f"control rate {self.config.rate_hz:g} Hz is faster than the vehicle's lockstep "
                         f"frames (every {gap} us); run the vehicle with a shorter lockstep period")
            return False
        return True

    async def _realtime_loop(self) -> None:
        period_s = 1.0 / self.config.rate_hz
        spin = self.config.spin_s
        mono = time.monotonic
        deadline = mono() + period_s
        prev = None
        while self._done is not None and not self._done.done():
            now = mono()
            if deadline - now > spin:
                await asyncio.sleep(deadline - now - spin)
            while mono() < deadline:
                pass
            t = mono()
            jitter_us = (t - deadline) * 1e6
            period_us = (t - prev) * 1e6 if prev is not None else period_s * 1e6
            prev = t
            try:
                r = self.runner
                n = len(r.step_us)
                t0 = time.perf_counter_ns()
                self._tick(self.vehicle.vehicle_now_us(), period_us, jitter_us)
                if len(r.step_us) != n:
                    r.tick_us.append((time.perf_counter_ns() - t0) / 1000.0)
                r.flush_log()
                if self.phase == "active":
                    r.jitter_us.append(jitter_us)
                    # (the first active step's period started before the phase did)
                    if len(r.jitter_us) > 1 and (math.isnan(r.longest_gap_us) or period_us > r.longest_gap_us):
                        r.longest_gap_us = period_us
            except Exception as e:
                self.error = e
                self._finish("error", f"{type(e).__name__}: {e}")
                return
            deadline += period_s
            if deadline < mono():  # overran a whole period (or was paused): skip, keep the grid
                missed = math.ceil((mono() - deadline) / period_s)
                deadline += missed * period_s
                if self.phase == "active":
                    self.runner.missed_deadlines += missed
            await asyncio.sleep(0)

    # ------------------------------------------------------------------ the phase machine
    def _hold(self, t_us: int, state: VehicleState | None = None, period_us: float = 0.0,
              jitter_us: float = 0.0) -> bool:
        assert self._hold_pos is not None
        cmd = ControlRunner.hold_command(self._hold_pos, self._hold_yaw)
        self.runner.send(t_us, cmd)
        if state is not None:
            self.runner.log_tick(t_us, state, None, period_us, jitter_us, 0.0, False)
        return True

    def _thrown_out(self) -> str | None:
        v = self.vehicle
        if v.heartbeat_lost:
            return "heartbeat_lost"
        if v.heartbeats <= self._hb_at_entry + (1 if v.clock == "realtime" else 0):
            return None  # no heartbeat since the switch yet (one sent just before it may still arrive)
        if v.custom_mode is not None and not v.in_mode(PX4_MAIN_OFFBOARD):
            if v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_RTL) or v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND) or \
                    any("failsafe" in t[2].lower() for t in list(v.statustext)[-5:]):
                return "failsafe"
            if v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER) and self._stream_stale():
                return "failsafe"
            return "mode_change"
        if not v.armed:
            return "disarmed"
        return None

    def _stream_stale(self) -> bool:
        """Our last setpoint is older than PX4's default COM_OF_LOSS_T: a hold now is the failsafe."""
        last = self.runner.last_setpoint_t_us
        return last is None or self.vehicle.vehicle_t_us - last > 500_000

    def _tick(self, t_us: int, period_us: float, jitter_us: float) -> bool:
        """One control period; returns True if a setpoint (a lockstep grant) was sent."""
        v = self.vehicle
        r = self.runner
        state = r.state(t_us)
        if self.phase == "prestream":
            if state is None:
                return False
            if self._hold_pos is None:
                self._hold_pos = np.asarray(state.pos_ned_m, float).copy()
                self._hold_yaw = float(yaw_from_quat(state.q_frd2ned))
            self._hold(t_us, state, period_us, jitter_us)
            if t_us - self._t_pre_us >= self.config.prestream_s * 1e6:
                self.phase = "entering"
                self._mode_fut = v.start_set_mode(PX4_MAIN_OFFBOARD)
                self._mode_deadline = time.monotonic() + self.config.mode_timeout_s
            return True
        if self.phase == "entering":
            f = self._mode_fut
            assert f is not None
            if f.done() and not f.cancelled() and f.result().result != mavlink.MAV_RESULT_ACCEPTED:
                from flightsvc.errors import mav_result_name

                self._finish("offboard_refused", f"OFFBOARD refused by the vehicle: "
                             f"{mav_result_name(f.result().result)}")
                return False
            if (f.done() and not f.cancelled()) or v.in_mode(PX4_MAIN_OFFBOARD):
                self.phase = "active"
                self._t0_us = t_us
                self._t_entry_s = time.monotonic()
                self._hb_at_entry = v.heartbeats
                if state is None:
                    self._finish("error", "lost the position estimate")
                    return False
                ref0 = self.trajectory.sample(0.0)
                r.controller.reset(state, ref0)
                if self.log is not None:
                    self.log.event(t_us, "mode_change", "OFFBOARD")
                    self.log.event(t_us, "trajectory_start", f"{getattr(self.trajectory, 'name', '')} "
                                   f"{self.duration_s:.3f} s")
            else:
                if time.monotonic() > self._mode_deadline:
                    self._finish("offboard_refused", "no OFFBOARD verdict from the vehicle in "
                                 f"{self.config.mode_timeout_s:.1f} s")
                    return False
                return self._hold(t_us, state, period_us, jitter_us) if state is not None else False
        if self.phase == "active":
            out = self._thrown_out()
            if out is not None:
                self._finish(out, self._out_text(out))
                return False
            assert self._t0_us is not None
            t_s = (t_us - self._t0_us) / 1e6
            if state is None:
                self._finish("error", "lost the position estimate")
                return False
            if t_s >= self.duration_s - 1e-9:
                ref_end = self.trajectory.sample(self.duration_s)
                self._hold_pos = np.asarray(ref_end.pos_ned_m, float).copy()
                self._hold_yaw = float(ref_end.yaw_rad)
                if self.log is not None:
                    self.log.event(t_us, "trajectory_end", f"{t_s:.3f} s")
                self.phase = "ending"
                self._mode_fut = v.start_set_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
                self._mode_deadline = time.monotonic() + self.config.mode_timeout_s
                return self._hold(t_us, state, period_us, jitter_us)
            pre = self._ref_next
            ref = pre[1] if pre is not None and pre[0] == t_us else self.trajectory.sample(t_s)
            cut = self.config.stream_cutoff_s
            if cut is not None and t_s >= cut:
                r.log_tick(t_us, state, ref, period_us, jitter_us, 0.0, False)
                return False  # fault injection: the stream stops, time still runs
            if self._fallback_since_us is not None:
                resume = self.config.resume_after_s
                if resume is not None and t_us - self._fallback_since_us >= resume * 1e6:
                    r.controller.reset(state, ref)
                    self._fallback_since_us = None
                else:
                    cmd = ControlRunner.hold_command(self._hold_pos, self._hold_yaw)  # type: ignore[arg-type]
                    r.send(t_us, cmd)
                    r.log_tick(t_us, state, ref, period_us, jitter_us, 0.0, True)
                    return True
            if r.arm is not None:  # the arm link (flightsvc.arm): q_d out; in E-P mode the planned base in
                ref = r.arm.on_tick(t_us, t_s, state, ref)
            cmd, fallback, step_us = r.step(t_us, state, ref, t_s)
            if fallback:
                self._fallback_since_us = t_us
                self._hold_pos = np.asarray(state.pos_ned_m, float).copy()
                self._hold_yaw = float(yaw_from_quat(state.q_frd2ned))
                cmd = ControlRunner.hold_command(self._hold_pos, self._hold_yaw)
            r.send(t_us, cmd)
            r.log_tick(t_us, state, ref, period_us, jitter_us, step_us, fallback)
            return True
        if self.phase == "ending":
            f = self._mode_fut
            assert f is not None
            if v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER) or (f.done() and not f.cancelled()):
                ok = v.in_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER) or f.result().result == mavlink.MAV_RESULT_ACCEPTED
                if self.log is not None:
                    self.log.event(t_us, "mode_change", "AUTO_LOITER" if ok else "hold refused")
                    self.log.event(t_us, "completed", "trajectory flown, holding")
                self._finish("completed", "trajectory flown; vehicle holding (AUTO_LOITER)" if ok else
                             "trajectory flown; hold (AUTO_LOITER) refused, vehicle left in OFFBOARD")
                return False
            if time.monotonic() > self._mode_deadline:
                self._finish("completed", "trajectory flown; no verdict on AUTO_LOITER")
                return False
            return self._hold(t_us, state, period_us, jitter_us) if state is not None else False
        return False

    def _out_text(self, reason: str) -> str:
        v = self.vehicle
        if reason == "heartbeat_lost":
            return "vehicle heartbeat lost during the trajectory"
        if reason == "disarmed":
            return "vehicle disarmed during the trajectory"
        last = f" ({v.statustext[-1][2]})" if v.statustext else ""
        return f"thrown out of OFFBOARD: vehicle now in {px4_mode_name(v.custom_mode)}{last}"

    def _finish(self, reason: str, text: str) -> None:
        if self._done is None or self._done.done():
            return
        self.phase = "done"
        v = self.vehicle
        if self._mode_fut is not None and not self._mode_fut.done():
            self._mode_fut.cancel()  # now, not when the coroutine resumes: a pending wait lets time run
        if v.frame_handler == self._on_frame:  # bound methods: equal, never the same object
            v.frame_handler = None  # stop streaming at once
        v.set_drain(False)  # back to the event loop: the follow coroutine resumes now
        t_us = self._last_t_us if self._last_t_us is not None else v.vehicle_t_us
        if self.log is not None and reason != "completed":
            kind = {"failsafe": "failsafe", "mode_change": "mode_change"}.get(reason, "error")
            self.log.event(t_us, kind, text)
        self._done.set_result(self._result(reason, text, t_us))

    def _result(self, reason: str, text: str, t_end_us: int | None = None) -> FollowResult:
        r = self.runner
        mode = "AUTO_LOITER" if reason == "completed" and "holding" in text else px4_mode_name(
            self.vehicle.custom_mode)
        return FollowResult(reason, text, mode, self._t0_us, t_end_us,
                            len(r.step_us), r.fallbacks, _pct(r.step_us, 50), _pct(r.step_us, 99),
                            _pct(r.jitter_us, 99), r.setpoints,
                            time.monotonic() - self._t_entry_s if self._t0_us is not None else float("nan"),
                            _pct(r.tick_us, 50), _pct(r.tick_us, 99), r.missed_deadlines, r.longest_gap_us)
