"""Telemetry streams of simplant: PX4's onboard-link set and rates, scheduled on simulation time.

Default rates are PX4's ``MAVLINK_MODE_ONBOARD`` ones (``mavlink_main.cpp``): ATTITUDE 100 Hz,
ATTITUDE_QUATERNION 50, HIGHRES_IMU 50, LOCAL_POSITION_NED 30, ODOMETRY 30, ATTITUDE_TARGET 10,
POSITION_TARGET_LOCAL_NED 10, SERVO_OUTPUT_RAW 10, SYS_STATUS 5, EXTENDED_SYS_STATE 5, SYSTEM_TIME 1,
BATTERY_STATUS 0.5, HOME_POSITION 0.5, plus HEARTBEAT 1 Hz.  GLOBAL_POSITION_INT (PX4: 50 Hz) is
available (SET_MESSAGE_INTERVAL / REQUEST_MESSAGE) but off by default: this vehicle has a local frame
only, the global position is the local one around a fixed home (PX4 SITL's default home).

Every message is produced from the core at the frame time ``t_us``; a stream with interval ``T`` is
sent at the first frame at or after each ``k*T`` (average rate exact, jitter < one frame).
``SET_MESSAGE_INTERVAL`` semantics (MAVLink): interval ``-1`` disables, ``0`` restores the default,
``> 0`` is the interval in microseconds (sent at most once per frame).

Optional debug streams (not sent by PX4, so off unless the server is started with them):

* ``--truth``: the TRUE state (no sensor noise) at 50 Hz, as a pair of messages PX4 never sends, both
  stamped ``time_usec`` = the exact simulation time ``t_us`` of the frame and sent together in it:

  - ``LOCAL_POSITION_NED_COV``: ``x, y, z`` = true ``pos_ned_m``, ``vx, vy, vz`` = true ``vel_ned_m_s``
    (float32: sub-millimetre within km, unlike HIL_STATE_QUATERNION's degE7 / mm / cm/s fields), ``ax..az``
    NaN (not provided), ``covariance[0]`` NaN (unknown), ``estimator_type = MAV_ESTIMATOR_TYPE_NAIVE``;
  - ``ATTITUDE_QUATERNION_COV``: ``q`` = true ``q_frd2ned`` [w, x, y, z], ``rollspeed..yawspeed`` = true
    ``rates_frd_rad_s``, ``covariance[0]`` NaN.

  Each is its own stream: SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL / REQUEST_MESSAGE work on either.
  With obstacles (``--world`` / ``--obstacle``) the truth channel also carries ``DEBUG_FLOAT_ARRAY`` (common
  dialect, id 350) name ``CLEARANCE``, ``array_id`` = the number of obstacles, ``data[i]`` = the true signed
  distance from the vehicle to obstacle ``i``'s surface (m, negative inside; NaN past the last obstacle, at
  most 58), ``time_usec`` = sim time, 50 Hz with the other truth messages.
* a vehicle with a Delta arm (profile ``[arm]``) streams ``DEBUG_FLOAT_ARRAY`` name ``ARM`` (100 Hz) and, with
  ``--truth``, ``ARM_TRUTH`` (100 Hz); fields in docs/architecture.md "Delta arm".  Streams of one message id
  are keyed ``"DEBUG_FLOAT_ARRAY:ARM"``; SET_MESSAGE_INTERVAL / REQUEST_MESSAGE of id 350 act on the first
  one registered (ARM on an arm vehicle, CLEARANCE otherwise).
* ``--thrust-stand``: ``NAMED_VALUE_FLOAT`` name ``STAND_N``, the load cell's measured total thrust in
  newtons (``simplant.server.stand``), 50 Hz, ``time_boot_ms`` = simulation time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from math import isfinite
from typing import Any

import numpy as np
from numba import njit

from firmware_profiles.frames import ned_to_geodetic, quat_to_euler, rotate_ned2frd
from simplant.core import layouts as _L

from .codec import Encoder, MessageSpec, mavlink2, spec

# positions in the core's telemetry list (simplant.core.TELEMETRY), named once here
_POS, _VEL, _Q, _RATES = _L.TEL_POS, _L.TEL_VEL, _L.TEL_Q, _L.TEL_RATES
_RPY, _VEL_FRD, _ACC, _GYRO = _L.TEL_RPY, _L.TEL_VEL_FRD, _L.TEL_ACC, _L.TEL_GYRO
_PX, _PY, _PZ = _POS, _POS + 1, _POS + 2
_VX, _VY, _VZ = _VEL, _VEL + 1, _VEL + 2
_QW, _QX, _QY, _QZ = _Q, _Q + 1, _Q + 2, _Q + 3
_WX, _WY, _WZ = _RATES, _RATES + 1, _RATES + 2
_ROLL, _PITCH, _YAW = _RPY, _RPY + 1, _RPY + 2
_MAG = _L.TEL_MAG
_UX, _UY, _UZ = _VEL_FRD, _VEL_FRD + 1, _VEL_FRD + 2
_AX, _AY, _AZ = _ACC, _ACC + 1, _ACC + 2
_GX, _GY, _GZ = _GYRO, _GYRO + 1, _GYRO + 2

M = mavlink2

HOME_LAT_DEG = 47.397742
"""PX4 SITL's default home (Zurich), used for HOME_POSITION / GLOBAL_POSITION_INT."""
HOME_LON_DEG = 8.545594
HOME_ALT_AMSL_M = 488.0
_MAG_NED_GAUSS = np.array([0.21, 0.015, 0.43])
"""Nominal Earth field near the home point (north, east, down), gauss."""

NAN = float("nan")

SENSORS_PRESENT = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
    | M.MAV_SYS_STATUS_PREARM_CHECK
)

SENSORS_HEALTH = SENSORS_PRESENT | M.MAV_SYS_STATUS_GEOFENCE
"""SYS_STATUS health.  The geofence: PX4 v1.17 (``SYS_STATUS.hpp``) has no health component for it, so its
bit is clear in all three masks (so in the PX4 SITL captures); a health bit means "no error" in PX4's own
rule for every other component, and ground stations read a clear geofence health bit as a breach (MAVProxy
1.8.75 starts with the fence healthy and says "fence breach" at the first SYS_STATUS, against PX4 too).
simplant has no fence and no breach: geofence not present, not enabled, healthy."""

DEFAULT_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "HIGHRES_IMU": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0,
    "ATTITUDE_TARGET": 10.0,
    "POSITION_TARGET_LOCAL_NED": 10.0,
    "SERVO_OUTPUT_RAW": 10.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "SYSTEM_TIME": 1.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.5,
    "GLOBAL_POSITION_INT": 5.0,
}
"""Stream name -> default rate (0 = available, off by default).  Order = send order within a frame."""

TRUTH_RATES_HZ: dict[str, float] = {"LOCAL_POSITION_NED_COV": 50.0, "ATTITUDE_QUATERNION_COV": 50.0}
"""The truth debug channel (``--truth``)."""
CLEARANCE_RATES_HZ: dict[str, float] = {"DEBUG_FLOAT_ARRAY": 50.0}
"""The obstacle clearances on the truth channel (``--truth`` with obstacles)."""
MAX_OBSTACLES_ON_WIRE = 58
"""DEBUG_FLOAT_ARRAY.data holds 58 floats."""
ARM_RATES_HZ: dict[str, float] = {"DEBUG_FLOAT_ARRAY:ARM": 100.0}
"""The Delta arm's telemetry (vehicles with an arm)."""
ARM_TRUTH_RATES_HZ: dict[str, float] = {"DEBUG_FLOAT_ARRAY:ARM_TRUTH": 100.0}
"""The arm's true coupling terms on the truth channel (``--truth``, vehicles with an arm)."""
STAND_RATES_HZ: dict[str, float] = {"NAMED_VALUE_FLOAT": 50.0}
"""The load cell of the thrust stand (``--thrust-stand``)."""


ARM_ARRAY_VERSION = 1
"""DEBUG_FLOAT_ARRAY.array_id of the ARM / ARM_TRUTH layouts (bumped when their fields change)."""


def _f(x: Any) -> float:
    return float(x) if x is not None else NAN


_POSE_STREAMS = frozenset(("LOCAL_POSITION_NED", "ODOMETRY"))


class Streams:
    """Produces encoded telemetry frames from a VehicleCore; owns the stream schedule.

    Each message has a *values* function (its flat wire-order value tuple at the frame time, see
    :meth:`MessageSpec.flat`) and a spec; :meth:`due` encodes the values of every stream due, :meth:`produce`
    one message on request."""

    def __init__(self, core: Any, profile: Any, encoder: Encoder, *, counters: Callable[[], int] | None = None,
                 lockstep: bool = False, truth: bool = False, load_cell: Any = None, pose_loss: float = 0.0,
                 seed: int = 0, world: Any = None) -> None:
        self.core = core
        self.world = world if world else None
        # fault injection (--pose-loss): each frame's position messages (LOCAL_POSITION_NED and ODOMETRY,
        # together) are dropped with this probability, from their own seeded generator
        self.pose_loss = float(pose_loss)
        self._loss_rng = np.random.default_rng([int(seed), 0x9057])
        self.poses_dropped = 0
        self.profile = profile
        self.enc = encoder
        self._errors_comm = counters or (lambda: 0)
        values: dict[str, Callable[[int], tuple]] = {
            "HEARTBEAT": self._v_heartbeat,
            "ATTITUDE": self._v_attitude,
            "ATTITUDE_QUATERNION": self._v_attitude_quaternion,
            "HIGHRES_IMU": self._v_highres_imu,
            "LOCAL_POSITION_NED": self._v_local_position_ned,
            "ODOMETRY": self._v_odometry,
            "ATTITUDE_TARGET": self._v_attitude_target,
            "POSITION_TARGET_LOCAL_NED": self._v_position_target_local_ned,
            "SERVO_OUTPUT_RAW": self._v_servo_output_raw,
            "SYS_STATUS": self._v_sys_status,
            "EXTENDED_SYS_STATE": self._v_extended_sys_state,
            "SYSTEM_TIME": self._v_system_time,
            "BATTERY_STATUS": self._v_battery_status,
            "HOME_POSITION": self._v_home_position,
            "GLOBAL_POSITION_INT": self._v_global_position_int,
            "AUTOPILOT_VERSION": self._v_autopilot_version,
        }
        rates = dict(DEFAULT_RATES_HZ)
        arm = bool(getattr(core, "has_arm", False))
        if arm:
            values["DEBUG_FLOAT_ARRAY:ARM"] = self._v_arm
            rates.update(ARM_RATES_HZ)
        if truth:
            values["LOCAL_POSITION_NED_COV"] = self._v_truth_position
            values["ATTITUDE_QUATERNION_COV"] = self._v_truth_attitude
            rates.update(TRUTH_RATES_HZ)
            if self.world is not None:
                values["DEBUG_FLOAT_ARRAY"] = self._v_truth_clearance
                rates.update(CLEARANCE_RATES_HZ)
            if arm:
                values["DEBUG_FLOAT_ARRAY:ARM_TRUTH"] = self._v_arm_truth
                rates.update(ARM_TRUTH_RATES_HZ)
        self.load_cell = load_cell
        if load_cell is not None:
            values["NAMED_VALUE_FLOAT"] = self._v_stand_thrust
            rates.update(STAND_RATES_HZ)
        # name -> (spec, values function); name -> a function returning the encoded frame
        # a key "MSG:NAME" is a second stream of one message (the arm's DEBUG_FLOAT_ARRAYs)
        self._values: dict[str, tuple[MessageSpec, Callable[[int], tuple]]] = {
            n: (spec(n.partition(":")[0]), f) for n, f in values.items()}
        self._producers: dict[str, Callable[[int], bytes]] = {n: self._producer(n) for n in values}
        self._msgid_to_name: dict[int, str] = {}
        for n in self._producers:
            self._msgid_to_name.setdefault(self._values[n][0].msgid, n)
        self._default_us: dict[str, int] = {
            n: (round(1e6 / r) if r > 0 else -1) for n, r in rates.items()
        }
        if lockstep:
            # the end-of-frame marker is a SYSTEM_TIME every frame: no separate 1 Hz stream
            self._default_us["SYSTEM_TIME"] = -1
        self.interval_us: dict[str, int] = dict(self._default_us)
        # next due time of each stream, one mutable cell per stream (shared with the active list)
        self._next_due: dict[str, list[int]] = {n: [0] for n in self.interval_us}
        self._order = list(rates)
        self._active: list[str] = []
        self._frame_t_us = -1
        self._est: tuple | None = None
        self._tel: list | None = None
        self._telemetry_flat = getattr(core, "telemetry_flat", None)
        self._truth_flat = getattr(core, "truth_flat", None)
        self._att_target_flat = getattr(core, "attitude_target_flat", None)
        self._pos_target_flat = getattr(core, "position_target_flat", None)
        cmd = profile.plant.command
        self._raw_unit = cmd.raw_unit
        self._cmd = cmd
        self._n_motors = profile.geometry.n_rotors
        if cmd.raw_unit == "normalized":
            self._raw_lo, self._raw_span = 1000.0, 1000.0
        else:
            self._raw_lo, self._raw_span = float(cmd.raw_min), float(cmd.raw_max) - float(cmd.raw_min)
        cells = int(getattr(profile.plant, "battery_cells", 0) or 1)
        self._cells = cells
        self._sp_hb = spec("HEARTBEAT")
        self._sp_ver = spec("AUTOPILOT_VERSION")
        self.custom_version = b"simplant"
        """AUTOPILOT_VERSION.flight_custom_version (8 bytes; PX4 puts its git hash there; ``--as-px4`` does)."""
        self._nan21 = (NAN,) + (0.0,) * 20  # covariance unknown (first element NaN, MAVLink convention)
        self._nan45 = (NAN,) + (0.0,) * 44
        self._nan9 = (NAN,) + (0.0,) * 8
        self._stand_name = b"STAND_N"
        # constant messages (values fixed for the run)
        mv = int(4200 * self._cells)
        self._sys_head = (SENSORS_PRESENT, SENSORS_PRESENT, SENSORS_HEALTH, 100, mv, -1, 0)
        batt = [4200] * min(self._cells, 10)
        batt += [65535] * (10 - len(batt))
        self._battery = spec("BATTERY_STATUS").flat(
            current_consumed=-1, energy_consumed=-1, temperature=32767, voltages=batt, current_battery=-1,
            id=0, battery_function=M.MAV_BATTERY_FUNCTION_ALL, type=M.MAV_BATTERY_TYPE_LIPO,
            battery_remaining=100, time_remaining=0, charge_state=M.MAV_BATTERY_CHARGE_STATE_OK,
        )
        self._home_head = (round(HOME_LAT_DEG * 1e7), round(HOME_LON_DEG * 1e7), round(HOME_ALT_AMSL_M * 1000),
                           0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._refresh_active()

    def _producer(self, name: str) -> Callable[[int], bytes]:
        sp, values = self._values[name]
        encode = self.enc.encode

        def produce(t_us: int) -> bytes:
            return encode(sp, values(t_us))

        return produce

    # ---------------------------------------------------------------- schedule
    def _refresh_active(self) -> None:
        self._active = [n for n in self._order if self.interval_us.get(n, -1) > 0]
        # (next-due cell, interval, spec, values function, is a pose stream) of each active stream, in
        # send order (for due())
        self._active_p = [
            (self._next_due[n], self.interval_us[n], *self._values[n], n in _POSE_STREAMS) for n in self._active
        ]

    def can_send(self, msgid: int) -> bool:
        return msgid in self._msgid_to_name

    def streamable(self, msgid: int) -> bool:
        return self._msgid_to_name.get(msgid) in self.interval_us

    def set_interval(self, msgid: int, interval_us: int, t_us: int) -> bool:
        """SET_MESSAGE_INTERVAL; False if the message cannot be streamed."""
        name = self._msgid_to_name.get(msgid)
        if name is None or name not in self.interval_us:
            return False
        if interval_us == 0:
            interval_us = self._default_us[name]
        elif interval_us < 0:
            interval_us = -1
        self.interval_us[name] = interval_us
        self._next_due[name][0] = t_us
        self._refresh_active()
        return True

    def get_interval(self, msgid: int) -> int | None:
        """Current interval (us, -1 disabled), or None if not a stream."""
        name = self._msgid_to_name.get(msgid)
        if name is None or name not in self.interval_us:
            return None
        return self.interval_us[name]

    def due(self, t_us: int) -> list[bytes]:
        """Encoded frames of every stream due at ``t_us`` (call once per frame, in time order)."""
        specs: list[MessageSpec] = []
        values: list[Any] = []
        self.due_into(t_us, specs, values)
        out = []
        i = 0
        encode = self.enc.encode
        for sp in specs:
            k = _n_values(sp)
            out.append(encode(sp, tuple(values[i : i + k])))
            i += k
        return out

    def due_into(self, t_us: int, specs: list[MessageSpec], values: list[Any]) -> None:
        """Append the spec of every stream due at ``t_us`` to ``specs`` and its flat wire-order values to
        ``values``, in send order, for :class:`FrameBatch` (the schedule moves on: call once per frame, in
        time order, and send them all)."""
        if t_us != self._frame_t_us:
            self._new_frame(t_us)
        lossy = self.pose_loss > 0.0
        drop_pose: bool | None = None
        for cell, iv, sp, vfun, pose in self._active_p:
            due = cell[0]
            if due <= t_us:
                due += iv
                cell[0] = due if due > t_us else t_us + iv
                if lossy and pose:
                    if drop_pose is None:
                        drop_pose = bool(self._loss_rng.random() < self.pose_loss)
                        self.poses_dropped += drop_pose
                    if drop_pose:
                        continue
                specs.append(sp)
                values += vfun(t_us)

    def produce(self, msgid: int, t_us: int) -> bytes | None:
        """One message now (REQUEST_MESSAGE), or None if this vehicle cannot send it."""
        name = self._msgid_to_name.get(msgid)
        if name is None:
            return None
        self._new_frame(t_us)
        return self._producers[name](t_us)

    # ---------------------------------------------------------------- cached state per frame
    def _new_frame(self, t_us: int) -> None:
        if t_us != self._frame_t_us:
            self._frame_t_us = t_us
            self._est = None
            self._tel = None

    def _estimate(self) -> tuple:
        """(pos, vel, q, rates) of the core's estimate as Python lists (fast element access)."""
        if self._est is None:
            e = self._flat()
            self._est = (e[_POS:_POS + 3], e[_VEL:_VEL + 3], e[_Q:_Q + 4], e[_RATES:_RATES + 3])
        return self._est

    def _flat(self) -> list:
        """The frame's telemetry values as one flat list (``simplant.core.TELEMETRY``), cached per frame."""
        e = self._tel
        if e is None:
            fast = self._telemetry_flat
            e = fast() if fast is not None else self._generic_flat()
            self._tel = e
        return e

    def _generic_flat(self) -> list:
        """The same list from any core with ``estimate()`` and ``imu()``."""
        p, v, q, w = self.core.estimate()
        q = np.ascontiguousarray(q, dtype=np.float64)
        acc, gyro = self.core.imu()
        d = np.zeros(9)
        _derive(np.concatenate((np.asarray(v, dtype=np.float64), q)), _MAG_NED_GAUSS, d)
        return p.tolist() + v.tolist() + q.tolist() + w.tolist() + d.tolist() + acc.tolist() + gyro.tolist()

    def _rpy(self) -> list:
        return self._flat()[_RPY:_RPY + 3]

    def _truth(self) -> list:
        """The exact [pos_ned_m (3), vel_ned_m_s (3), q_frd2ned (4), rates_frd_rad_s (3)] now."""
        fast = self._truth_flat
        if fast is not None:
            return fast()
        tr = self.core.truth()
        return (tr["pos_ned_m"].tolist() + tr["vel_ned_m_s"].tolist() + tr["q_frd2ned"].tolist()
                + tr["rates_frd_rad_s"].tolist())

    # ---------------------------------------------------------------- producers (encoded frames)
    def heartbeat(self, t_us: int) -> bytes:
        return self.enc.encode(self._sp_hb, self._v_heartbeat(t_us))

    def autopilot_version(self, t_us: int) -> bytes:
        return self.enc.encode(self._sp_ver, self._v_autopilot_version(t_us))

    # ---------------------------------------------------------------- values of each message
    def _v_heartbeat(self, t_us: int) -> tuple:
        c = self.core
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if c.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return (int(c.custom_mode), M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, int(c.system_status), 3)

    def _v_attitude(self, t_us: int) -> tuple:
        e = self._tel
        if e is None:
            e = self._flat()
        return (t_us // 1000, e[_ROLL], e[_PITCH], e[_YAW], e[_WX], e[_WY], e[_WZ])

    def _v_attitude_quaternion(self, t_us: int) -> tuple:
        e = self._tel
        if e is None:
            e = self._flat()
        return (t_us // 1000, e[_QW], e[_QX], e[_QY], e[_QZ], e[_WX], e[_WY], e[_WZ], 0.0, 0.0, 0.0, 0.0)

    def _v_highres_imu(self, t_us: int) -> tuple:
        e = self._tel
        if e is None:
            e = self._flat()
        alt = HOME_ALT_AMSL_M - e[_PZ]
        p_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return (t_us, e[_AX], e[_AY], e[_AZ], e[_GX], e[_GY], e[_GZ], e[_MAG], e[_MAG + 1], e[_MAG + 2], p_hpa, 0.0,
                alt, 25.0, 0x1BFF, 0)

    def _v_local_position_ned(self, t_us: int) -> tuple:
        e = self._tel
        if e is None:
            e = self._flat()
        return (t_us // 1000, e[_PX], e[_PY], e[_PZ], e[_VX], e[_VY], e[_VZ])

    def _v_odometry(self, t_us: int) -> tuple:
        e = self._tel
        if e is None:
            e = self._flat()
        return (t_us, e[_PX], e[_PY], e[_PZ], e[_QW], e[_QX], e[_QY], e[_QZ], e[_UX], e[_UY], e[_UZ], e[_WX], e[_WY],
                e[_WZ],
                *self._nan21, *self._nan21, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, 0,
                M.MAV_ESTIMATOR_TYPE_VIO, 100)

    def _v_attitude_target(self, t_us: int) -> tuple:
        fast = self._att_target_flat
        if fast is not None:  # [q (4), thrust, rates (3)]
            v = fast()
            q = v[0:4]
            rates = v[5:8]
            thrust = v[4]
            if not (isfinite(q[0]) and isfinite(q[1]) and isfinite(q[2]) and isfinite(q[3])):
                q = None
            if not (isfinite(rates[0]) and isfinite(rates[1]) and isfinite(rates[2])):
                rates = None
        else:
            q, thrust, rates = _attitude_target(self.core)
            q = None if q is None else _finite_list(q)
            rates = None if rates is None else _finite_list(rates)
        mask = 0
        if rates is None:
            rates = (0.0, 0.0, 0.0)
            mask |= 0x07  # body rates ignored
        if q is None:
            q = (1.0, 0.0, 0.0, 0.0)
            mask |= 0x80  # attitude ignored
        return (t_us // 1000, q[0], q[1], q[2], q[3], rates[0], rates[1], rates[2], _f(thrust), mask)

    def _v_position_target_local_ned(self, t_us: int) -> tuple:
        fast = self._pos_target_flat
        if fast is not None:  # [pos (3), vel (3), acc (3), yaw] (NaN where not set); no yaw rate
            v = fast()
            pos: Any = v[0:3]
            vel: Any = v[3:6]
            acc: Any = v[6:9]
            yaw: Any = v[9]
            yaw_rate = None
            if not (isfinite(pos[0]) and isfinite(pos[1]) and isfinite(pos[2])):
                pos = None
            if not (isfinite(vel[0]) and isfinite(vel[1]) and isfinite(vel[2])):
                vel = None
            if not (isfinite(acc[0]) and isfinite(acc[1]) and isfinite(acc[2])):
                acc = None
            if not isfinite(yaw):
                yaw = None
        else:
            pos, vel, acc, yaw, yaw_rate = _position_target(self.core)
        mask = 0
        if pos is None:
            pos = (NAN, NAN, NAN)
            mask |= 0x007
        if vel is None:
            vel = (NAN, NAN, NAN)
            mask |= 0x038
        if acc is None:
            acc = (NAN, NAN, NAN)
            mask |= 0x1C0
        if yaw is None:
            mask |= 0x400
        if yaw_rate is None:
            mask |= 0x800
        return (t_us // 1000, pos[0], pos[1], pos[2], vel[0], vel[1], vel[2], acc[0], acc[1], acc[2],
                _f(yaw), _f(yaw_rate), mask, M.MAV_FRAME_LOCAL_NED)

    def raw_outputs(self) -> list[int]:
        """Motor outputs in the profile's raw command unit as uint16 (``normalized`` profiles: a
        PWM-like 1000 + 1000 u)."""
        lo, span = self._raw_lo, self._raw_span
        out = []
        for u in self.core.motor_outputs_norm().tolist():
            u = 0.0 if not u > 0.0 else (1.0 if u > 1.0 else u)  # NaN -> 0
            r = round(lo + u * span)
            out.append(0 if r < 0 else (65535 if r > 65535 else r))
        return out

    def _v_servo_output_raw(self, t_us: int) -> tuple:
        raw = self.raw_outputs()[:16]
        raw += [0] * (16 - len(raw))
        return ((t_us & 0xFFFFFFFF), *raw[:8], 0, *raw[8:])

    def _v_sys_status(self, t_us: int) -> tuple:
        errors = min(65535, int(self._errors_comm()))
        return (*self._sys_head, errors, 0, 0, 0, 0, 100, 0, 0, 0)

    def _v_extended_sys_state(self, t_us: int) -> tuple:
        return (M.MAV_VTOL_STATE_UNDEFINED, landed_state(self.core))

    def _v_system_time(self, t_us: int) -> tuple:
        return (0, t_us // 1000)

    def _v_battery_status(self, t_us: int) -> tuple:
        return self._battery

    def _v_home_position(self, t_us: int) -> tuple:
        return (*self._home_head, t_us)

    def _v_global_position_int(self, t_us: int) -> tuple:
        p, v, _, _ = self._estimate()
        lat, lon, _ = ned_to_geodetic(float(p[0]), float(p[1]), float(p[2]), HOME_LAT_DEG, HOME_LON_DEG,
                                      HOME_ALT_AMSL_M)
        yaw = float(self._rpy()[2])
        hdg = round(math.degrees(yaw) % 360.0 * 100) % 36000
        return (t_us // 1000, round(lat * 1e7), round(lon * 1e7), round((HOME_ALT_AMSL_M - float(p[2])) * 1000),
                round(-float(p[2]) * 1000), _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), hdg)

    # ---------------------------------------------------------------- debug: truth, thrust stand
    def _v_truth_position(self, t_us: int) -> tuple:
        """LOCAL_POSITION_NED_COV with the true position and velocity (see the module docstring)."""
        x = self._truth()
        return (t_us, x[0], x[1], x[2], x[3], x[4], x[5], NAN, NAN, NAN, *self._nan45, M.MAV_ESTIMATOR_TYPE_NAIVE)

    def _v_truth_attitude(self, t_us: int) -> tuple:
        """ATTITUDE_QUATERNION_COV with the true attitude and body rates (see the module docstring)."""
        x = self._truth()
        return (t_us, x[6], x[7], x[8], x[9], x[10], x[11], x[12], *self._nan9)

    def _v_truth_clearance(self, t_us: int) -> tuple:
        """DEBUG_FLOAT_ARRAY CLEARANCE: the true clearance to every obstacle (see the module docstring)."""
        c = self.world.clearances_m(self._truth()[0:3]).tolist()[:MAX_OBSTACLES_ON_WIRE]
        data = c + [NAN] * (MAX_OBSTACLES_ON_WIRE - len(c))
        return (t_us, len(self.world.obstacles), b"CLEARANCE", *data)

    def _v_arm(self, t_us: int) -> tuple:
        """DEBUG_FLOAT_ARRAY ARM: the arm's joint state, end-effector and mass model (docs/architecture.md)."""
        d = self.core.arm_flat()
        return (t_us, ARM_ARRAY_VERSION, b"ARM", *d, *(NAN,) * (58 - len(d)))

    def _v_arm_truth(self, t_us: int) -> tuple:
        """DEBUG_FLOAT_ARRAY ARM_TRUTH: the arm's true coupling terms (docs/architecture.md "Delta arm")."""
        d = self.core.arm_truth_flat()
        return (t_us, ARM_ARRAY_VERSION, b"ARM_TRUTH", *d, *(NAN,) * (58 - len(d)))

    def _v_stand_thrust(self, t_us: int) -> tuple:
        """NAMED_VALUE_FLOAT STAND_N: the load cell's measured total thrust (N)."""
        return (t_us // 1000, float(self.load_cell.read_n()), self._stand_name)

    def _v_autopilot_version(self, t_us: int) -> tuple:
        caps = (
            M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | M.MAV_PROTOCOL_CAPABILITY_FTP
            | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        # flight_sw_version: major.minor.patch.type (0xFF = release), as PX4 v1.17.0
        sw = (1 << 24) | (17 << 16) | (0 << 8) | 0xFF
        return self._sp_ver.flat(
            capabilities=caps, uid=0x53494D504C414E54, flight_sw_version=sw, middleware_sw_version=sw,
            os_sw_version=0, board_version=0, vendor_id=0, product_id=0,
            flight_custom_version=self.custom_version,
        )


@njit(cache=True)
def _derive(vq: np.ndarray, mag_ned: np.ndarray, out: np.ndarray) -> None:
    """From ``vq`` = [vel_ned (3), q_frd2ned (4)]: out = [roll, pitch, yaw, mag_frd (3), vel_frd (3)]."""
    q = vq[3:7]
    rpy = quat_to_euler(q)
    mag = rotate_ned2frd(q, mag_ned)
    vb = rotate_ned2frd(q, vq[0:3])
    for j in range(3):
        out[j] = rpy[j]
        out[3 + j] = mag[j]
        out[6 + j] = vb[j]


_N_VALUES: dict[str, int] = {}


def _n_values(sp: MessageSpec) -> int:
    """Length of the flat wire-order value tuple of ``sp``."""
    n = _N_VALUES.get(sp.name)
    if n is None:
        n = _N_VALUES[sp.name] = len(sp.st.unpack(bytes(sp.size)))
    return n


def _i16(x: float) -> int:
    return max(-32768, min(32767, round(float(x))))


def _attitude_target(core: Any) -> tuple:
    """(q_frd2ned | None, thrust_norm | None, rates_frd_rad_s | None) from the core."""
    t = core.attitude_target()
    if t is None:
        return None, None, None
    if isinstance(t, dict):
        return t.get("q_frd2ned"), t.get("thrust_norm"), t.get("rates_frd_rad_s")
    t = tuple(t)
    return ((*t, None, None, None))[:3]


def _finite_list(x: Any) -> list | None:
    """A vector as a list of floats, or None if any element is not finite."""
    v = x.tolist() if hasattr(x, "tolist") else [float(e) for e in x]
    return v if all(math.isfinite(e) for e in v) else None


def _position_target(core: Any) -> tuple:
    """(pos, vel, acc, yaw, yaw_rate), each None when unset / NaN."""
    t = core.position_target()
    if t is None:
        return None, None, None, None, None
    if isinstance(t, dict):
        t = (t.get("pos_ned_m"), t.get("vel_ned_m_s"), t.get("acc_ned_m_s2"), t.get("yaw_rad"), t.get("yaw_rate_rad_s"))
    t = (*t, None, None, None, None, None)[:5]
    out: list[Any] = [None if x is None else _finite_list(x) for x in t[:3]]
    for x in t[3:]:
        out.append(float(x) if x is not None and math.isfinite(float(x)) else None)
    return tuple(out)


def landed_state(core: Any) -> int:
    """MAV_LANDED_STATE from the core (its own ``landed_state`` if it has one)."""
    ls = getattr(core, "landed_state", None)
    if ls is not None:
        return int(ls)
    if core.landed:
        return M.MAV_LANDED_STATE_ON_GROUND
    if core.main_mode == 4 and core.sub_mode == 2:
        return M.MAV_LANDED_STATE_TAKEOFF
    if core.main_mode == 4 and core.sub_mode == 6:
        return M.MAV_LANDED_STATE_LANDING
    return M.MAV_LANDED_STATE_IN_AIR


__all__ = ["DEFAULT_RATES_HZ", "HOME_ALT_AMSL_M", "HOME_LAT_DEG", "HOME_LON_DEG", "STAND_RATES_HZ", "TRUTH_RATES_HZ", "MessageSpec", "Streams", "landed_state"]
