"""The HIL bridge: simplant's plant as the simulator of PX4's simulator MAVLink API (pure: no I/O, no clock).

What PX4 v1.17 expects (src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp, read for this):

* **HIL_SENSOR** (107) once per IMU step, ``id = 0``: PX4 sets its lockstep clock to ``time_usec`` (so the
  stamps are simulation time, strictly increasing, never 0: a zero clock means "unset" to PX4) and publishes
  only the groups whose ``fields_updated`` bits are *all* set: accel ``0x7`` (m/s^2, FRD specific force),
  gyro ``0x38`` (rad/s, FRD), mag ``0x1C0`` (gauss, FRD), baro ``0x1A00`` = abs_pressure | pressure_alt |
  temperature (``abs_pressure`` in hPa, PX4 multiplies by 100; temperature in deg C).  Mag and baro go out
  at their own rates (every k-th IMU step); between their samples their fields repeat the last values with
  the bits clear.
* **HIL_GPS** (113) at the GPS rate: lat/lon degE7, alt mm (MSL), eph/epv cm, vel/vn/ve/vd cm/s, cog cdeg
  (65535 = unknown), satellites_visible, ``time_usec`` (PX4 copies it to time_utc_usec; simulation time here).
* **HIL_STATE_QUATERNION** (115): ground truth, at the interval PX4 asks for with COMMAND_LONG
  SET_MESSAGE_INTERVAL (it asks for 5000 us at start); 50 Hz until asked.  ``attitude_quaternion`` is
  q_frd2ned [w, x, y, z] (PX4's vehicle_attitude convention), body rates FRD, lat/lon/alt as HIL_GPS,
  vx/vy/vz NED cm/s, airspeeds cm/s, acceleration = the body (FRD) specific force in mG.
* **HIL_ACTUATOR_CONTROLS** (93) from PX4: ``controls[i]`` is actuator output i (``PWM_MAIN_FUNC(i+1)``;
  Motor n = 100 + n), motors scaled to [0, 1] by pwm_out_sim, all zero while disarmed; ``mode`` has
  MAV_MODE_FLAG_SAFETY_ARMED (128) when armed, ``flags`` bit 0 (HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP) in a
  lockstep build; ``time_usec`` is PX4's clock, i.e. the last HIL_SENSOR's stamp.

Lockstep (PX4's sequence, docs sim_gazebo_classic "Lockstep Sequence"): send the sensors of step k, wait
for HIL_ACTUATOR_CONTROLS, apply it, simulate one IMU period, repeat.  Here the grant for step k is an
actuator message whose ``time_usec`` is at least step k's sensor stamp, so a stale message cannot advance
time; every actuator message's values are applied (the last one before the step wins).  Until PX4's first
actuator message there is the "freewheeling" period in which the simulation runs without waiting (PX4
boots on these sensors); after it :meth:`HilBridge.advance` refuses to step without the grant.  A realtime
bridge (``lockstep=False``, serial HITL) steps on its caller's clock and holds the last actuator values.

Motor order: the profile's ``[px4_hil] motor_outputs[i]`` is the PX4 output (1-based) that drives the
profile's rotor ``i``; the value goes through the profile's command curve (:class:`PlantSim`: normalized
``u`` -> raw command -> thrust).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_profiles import load_profile
from firmware_profiles.frames import ned_to_geodetic, rotate_ned2frd
from firmware_profiles.mavlink_wire import dialect as mavlink
from firmware_profiles.schema import GRAVITY_M_S2, Profile, Px4Hil

from ..physics import rigid_body as rb
from ..physics.disturbances import Uncertainty
from ..physics.plant import PlantSim
from ..server.codec import Encoder, spec
from ._kernels import (
    _A_GPS,
    _A_HOME,
    _A_MAG,
    _A_WIND,
    AUX_LAYOUT,
    FRAMES_MAX,
    actuator_kernel,
    sensor_frame_kernel,
)
from .sensors import GpsSample, HilSensors, Home
from .wire import FramePacker, StreamDecoder

__all__ = [
    "FIELDS_ACCEL",
    "FIELDS_BARO",
    "FIELDS_GYRO",
    "FIELDS_MAG",
    "HilBridge",
    "HilConfig",
    "HilError",
    "LockstepError",
    "default_px4_hil",
]

M = mavlink
FIELDS_ACCEL = M.HIL_SENSOR_UPDATED_XACC | M.HIL_SENSOR_UPDATED_YACC | M.HIL_SENSOR_UPDATED_ZACC
FIELDS_GYRO = M.HIL_SENSOR_UPDATED_XGYRO | M.HIL_SENSOR_UPDATED_YGYRO | M.HIL_SENSOR_UPDATED_ZGYRO
FIELDS_MAG = M.HIL_SENSOR_UPDATED_XMAG | M.HIL_SENSOR_UPDATED_YMAG | M.HIL_SENSOR_UPDATED_ZMAG
FIELDS_BARO = M.HIL_SENSOR_UPDATED_ABS_PRESSURE | M.HIL_SENSOR_UPDATED_PRESSURE_ALT | M.HIL_SENSOR_UPDATED_TEMPERATURE
"""PX4's ``SensorSource::BARO`` (0b1101000000000): all three bits, or PX4 ignores the baro fields."""
_FIELDS_IMU = FIELDS_ACCEL | FIELDS_GYRO
_MG_PER_M_S2 = 1000.0 / GRAVITY_M_S2

_SP_SENSOR = spec("HIL_SENSOR")
_SP_GPS = spec("HIL_GPS")
_SP_STATE = spec("HIL_STATE_QUATERNION")
_ID_ACT = M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_ID_CMD = M.MAVLINK_MSG_ID_COMMAND_LONG
_ID_HB = M.MAVLINK_MSG_ID_HEARTBEAT
_ID_STATE = M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
DEFAULT_STATE_INTERVAL_US = 20_000


class HilError(ValueError):
    """Bad HIL configuration (one line)."""


class LockstepError(RuntimeError):
    """Asked to advance a lockstep bridge without PX4's actuator message for the last sensor step."""


def default_px4_hil(profile: Profile) -> Px4Hil:
    """The HIL settings of a profile without a ``[px4_hil]`` section: PX4's generic external-simulator quad
    (10016 none_iris) with the profile's rotors in output order 1..n."""
    return Px4Hil(sim_model="none_iris", sys_autostart=10016, motor_outputs=tuple(range(1, profile.geometry.n_rotors + 1)))


@dataclass(frozen=True)
class HilConfig:
    profile: str | Profile = "crazyflie21"
    seed: int = 0
    disturbance: str | None = None
    uncertainty: str | None = None
    sensors: bool = True
    """False: exact sensor values (no noise or bias)."""
    lockstep: bool = True
    sysid: int = 1
    compid: int = 51
    home: Home = field(default_factory=Home)


@dataclass
class HilCounters:
    sensor_msgs: int = 0
    gps_msgs: int = 0
    state_msgs: int = 0
    actuator_msgs: int = 0
    stale_actuator_msgs: int = 0
    bad_actuator_msgs: int = 0
    other_msgs: int = 0


def _i16(v: float) -> int:
    return max(-32768, min(32767, round(v)))


def _u16(v: float) -> int:
    return max(0, min(65535, round(v)))


class HilBridge:
    """One simulated vehicle speaking PX4's simulator MAVLink API.  Drive it as::

        frame = bridge.sensor_frame()        # bytes for PX4: the sensors of the current step
        ... send, read PX4's answer ...
        bridge.receive(data)                 # HIL_ACTUATOR_CONTROLS, SET_MESSAGE_INTERVAL, HEARTBEAT
        if bridge.granted: bridge.advance()  # one IMU period of physics
    """

    def __init__(self, config: HilConfig) -> None:
        try:
            profile = load_profile(config.profile)
            unc = Uncertainty.parse(config.uncertainty) if config.uncertainty else None
            self.plant = PlantSim(profile, disturbance=config.disturbance, uncertainty=unc, seed=config.seed)
        except ValueError as e:
            raise HilError(str(e).splitlines()[0]) from None
        self.config = config
        self.profile = profile
        self.hil = profile.px4_hil or default_px4_hil(profile)
        self.lockstep = bool(config.lockstep)
        self.home = config.home
        rate = profile.sim.physics_rate_hz
        self.physics_steps = round(rate / self.hil.imu_rate_hz)
        self.imu_dt_us = self.physics_steps * self.plant.dt_us
        every = {k: round(self.hil.imu_rate_hz / hz) for k, hz in
                 (("gps", self.hil.gps_rate_hz), ("mag", self.hil.mag_rate_hz), ("baro", self.hil.baro_rate_hz))}
        self.gps_every, self.mag_every, self.baro_every = every["gps"], every["mag"], every["baro"]
        self.sensors = HilSensors(profile.sensors, self.home, seed=config.seed, enabled=config.sensors)
        self.n_rotors = profile.geometry.n_rotors
        self.output_of_rotor = np.array([o - 1 for o in self.hil.motor_outputs], dtype=np.int64)
        """PX4 output index (0-based, ``controls[]``) driving each profile rotor."""
        self.u = np.zeros(self.n_rotors)
        """Normalized motor commands applied to the plant, profile rotor order."""
        self._outputs = tuple(int(o) for o in self.output_of_rotor)
        self.enc = Encoder(config.sysid, config.compid)
        self._pack_sensor = FramePacker(_SP_SENSOR, self.enc).pack
        self._pack_gps = FramePacker(_SP_GPS, self.enc).pack
        self._pack_state = FramePacker(_SP_STATE, self.enc).pack
        self._calm = self.plant.disturbance is None
        """No disturbance: no wind, ever (the bridge's plant has no other source of it)."""
        self._aux = np.zeros(len(AUX_LAYOUT))
        """Held mag and baro samples, the last GPS sample, home, wind: :data:`._kernels.AUX_LAYOUT`."""
        self._held = self._aux[_A_MAG:_A_GPS]
        self._gps = self._aux[_A_GPS:_A_HOME]
        self._aux[_A_HOME:_A_WIND] = (self.home.lat_deg, self.home.lon_deg, self.home.alt_amsl_m)
        self._wind = self._aux[_A_WIND:]
        self._dst = np.zeros(FRAMES_MAX, dtype=np.uint8)
        self.decoder = StreamDecoder()
        self.counters = HilCounters()
        self.step_index = 0
        self.sensor_t_us = -1
        """Stamp of the last sensor frame sent (-1: none yet)."""
        self.granted = False
        self.peer_answered = False
        """PX4 has sent its first HIL_ACTUATOR_CONTROLS (the freewheeling period is over)."""
        self.peer_armed = False
        self.peer_lockstep_flag = False
        self.last_actuator_t_us = -1
        self._controls = np.zeros(16)
        self._outputs_arr = np.array(self._outputs, dtype=np.int64)
        self.state_interval_us = DEFAULT_STATE_INTERVAL_US
        self._next_state_us = 0
        self.last_gps: GpsSample | None = None
        self._zero_inputs = np.zeros((self.physics_steps, 3))
        self._no_hook = True
        """No external wrench set on the plant (the bridge sets none; its disturbance comes by spec)."""
        # the first sensors are those of t = one IMU period (motors off, at rest): PX4 reads a zero clock as unset
        self.plant.step(self.physics_steps)
        self._warm_up()

    def _warm_up(self) -> None:
        """Load (or compile) the compiled functions of the step now, not in the first lockstep step (where
        it would count as simulation time not advancing): called on scratch data, no state changes."""
        x = self.plant.state
        sf = self.plant.specific_force_frd_m_s2
        rotate_ned2frd(np.ascontiguousarray(x[rb.IX_Q:rb.IX_Q + 4]), np.zeros(3))
        sensor_frame_kernel(x, sf, np.zeros((1, 6)), 0, self._aux.copy(), 0, 1, True, True, 0, 0, 0, 0,
                            np.zeros_like(self._dst))
        actuator_kernel(b"", self._outputs_arr, self.u.copy(), self._controls.copy())

    # ------------------------------------------------------------------------------------------ time
    @property
    def t_us(self) -> int:
        """Simulation time (the plant's), exact integer microseconds."""
        return self.plant.t_us


    # ------------------------------------------------------------------------------------------ output
    def sensor_frame(self) -> bytes:
        """The messages of the current step, encoded: HIL_SENSOR always, HIL_GPS and HIL_STATE_QUATERNION
        when due.  Marks the step as waiting for PX4's answer.  Encoded by one compiled call
        (:func:`._kernels.sensor_frame_kernel`); :meth:`sensor_frame_reference` is the same in Python."""
        return self._sensor_frame(True)

    def sensor_frame_reference(self) -> bytes:
        """:meth:`sensor_frame` in plain Python (:class:`.wire.FramePacker`): the readable version, the same
        bytes (tested)."""
        return self._sensor_frame(False)

    def _sensor_frame(self, compiled: bool) -> bytes:
        plant = self.plant
        x = plant.state
        k = self.step_index
        t = plant.t_us
        sf = plant.specific_force_frd_m_s2
        sensors = self.sensors
        held = self._held  # mag (gauss, FRD) and baro (hPa, m, degC): sent again, bits clear, between samples
        fields = _FIELDS_IMU
        if k % self.mag_every == 0:
            held[0:3] = sensors.mag(x)
            fields |= FIELDS_MAG
        if k % self.baro_every == 0:
            b = sensors.baro(x)
            held[3:6] = (b.abs_pressure_hpa, b.pressure_alt_m, b.temperature_degc)
            fields |= FIELDS_BARO
        gps_due = k % self.gps_every == 0
        if gps_due:
            g = sensors.gps(x)
            self.last_gps = g
            v = g.vel_ned_m_s
            self._gps[:] = (g.lat_deg, g.lon_deg, g.alt_amsl_m, v[0], v[1], v[2], g.eph_m, g.epv_m, g.fix_type,
                            g.satellites)
        state_due = self.state_interval_us > 0 and t >= self._next_state_us
        if not self._calm:
            self._wind[:] = plant.last_wind_ned_m_s
        if compiled:
            enc = self.enc
            ni = sensors.imu_noise_index()  # first: it may draw a new block
            n = sensor_frame_kernel(x, sf, sensors.imu_noise_block, ni, self._aux, fields, t, gps_due, state_due,
                                    enc.seq, enc.sysid, enc.compid, enc.iflags, self._dst)
            enc.seq = (enc.seq + 1 + gps_due + state_due) & 0xFF
            out = self._dst[:n].tobytes()
        else:
            a0, a1, a2, g0, g1, g2 = sensors.imu_list(x, sf)
            m0, m1, m2, p_hpa, p_alt, temp = held.tolist()
            out = self._pack_sensor(t, a0, a1, a2, g0, g1, g2, m0, m1, m2, p_hpa, 0.0, p_alt, temp, fields, 0)
            if gps_due:
                out += self._gps_msg(t)
            if state_due:
                out += self._state_msg(t, x, sf, self._wind)
        self.counters.sensor_msgs += 1
        self.counters.gps_msgs += gps_due
        if state_due:
            self.counters.state_msgs += 1
            self._next_state_us = max(self._next_state_us + self.state_interval_us, t - self.imu_dt_us + 1)
        self.sensor_t_us = t
        self.granted = False
        return out

    def _gps_msg(self, t: int) -> bytes:
        lat, lon, alt, vn, ve, vd, eph, epv, fix_type, sats = self._gps.tolist()
        gs = math.hypot(vn, ve)
        cog = _u16(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0) % 36000 if gs > 0.05 else 65535
        return self._pack_gps(
            t, round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), _u16(eph * 100.0), _u16(epv * 100.0),
            _u16(gs * 100.0), _i16(vn * 100.0), _i16(ve * 100.0), _i16(vd * 100.0), cog, int(fix_type), int(sats), 0, 0)

    def _state_msg(self, t: int, x: np.ndarray, sf_frd_m_s2: np.ndarray, wind_ned_m_s: np.ndarray) -> bytes:
        pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, wx, wy, wz = x[:13].tolist()
        home = self.home
        lat, lon, alt = ned_to_geodetic(pn, pe, pd, home.lat_deg, home.lon_deg, home.alt_amsl_m)
        wn, we, wd = wind_ned_m_s.tolist()
        air = math.sqrt((vn - wn) ** 2 + (ve - we) ** 2 + (vd - wd) ** 2)
        s0, s1, s2 = sf_frd_m_s2.tolist()
        return self._pack_state(
            t, qw, qx, qy, qz, wx, wy, wz, round(lat * 1e7), round(lon * 1e7), round(alt * 1000.0), _i16(vn * 100.0),
            _i16(ve * 100.0), _i16(vd * 100.0), _u16(air * 100.0), _u16(air * 100.0), _i16(s0 * _MG_PER_M_S2),
            _i16(s1 * _MG_PER_M_S2), _i16(s2 * _MG_PER_M_S2))

    # ------------------------------------------------------------------------------------------ input
    def receive(self, data: bytes) -> None:
        """Bytes from PX4 (any split): every message is handled in order."""
        if not data:
            return
        if not self.decoder.pending:  # the common read: exactly PX4's answer for the last step, one compiled call
            status, time_usec, flags, mode = actuator_kernel(data, self._outputs_arr, self.u, self._controls)
            if status >= 0:
                self.decoder.stats.frames_ok += 1
                if status == 0:
                    self.counters.bad_actuator_msgs += 1
                else:
                    self._granted_by(time_usec, flags, mode)
                return
        for rx in self.decoder.feed(data):
            mid = rx.msgid
            if mid == _ID_ACT:
                f = rx.f
                self._on_actuators(f.time_usec, f.flags, f.controls, f.mode)
            elif mid == _ID_CMD:
                self._on_command(rx.f)
            elif mid == _ID_HB:
                self.peer_armed = bool(rx.f.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                self.counters.other_msgs += 1
            else:
                self.counters.other_msgs += 1

    @property
    def last_controls(self) -> tuple[float, ...]:
        """PX4's 16 actuator outputs of the last applied HIL_ACTUATOR_CONTROLS."""
        return tuple(self._controls.tolist())

    def _on_actuators(self, time_usec: int, flags: int, controls: tuple[float, ...], mode: int) -> None:
        """A decoded HIL_ACTUATOR_CONTROLS (the readable version of :func:`._kernels.actuator_kernel`)."""
        vals = [controls[o] for o in self._outputs]
        for v in vals:
            if not math.isfinite(v):
                self.counters.bad_actuator_msgs += 1
                return
        self._controls[:] = controls
        # PX4's motor range is [0, 1]; clipped like PlantSim.set_motor_commands
        self.u[:] = [0.0 if v < 0.0 else (1.0 if v > 1.0 else v) for v in vals]
        self._granted_by(time_usec, flags, mode)

    def _granted_by(self, time_usec: int, flags: int, mode: int) -> None:
        self.counters.actuator_msgs += 1
        self.peer_armed = bool(mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        self.peer_lockstep_flag = bool(flags & M.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP)
        self.last_actuator_t_us = int(time_usec)
        self.peer_answered = True
        if self.sensor_t_us >= 0 and time_usec >= self.sensor_t_us:
            self.granted = True
        else:
            self.counters.stale_actuator_msgs += 1

    def _on_command(self, f: Any) -> None:
        self.counters.other_msgs += 1
        if f.command == M.MAV_CMD_SET_MESSAGE_INTERVAL and int(f.param1) == _ID_STATE:
            iv = f.param2
            self.state_interval_us = 0 if iv < 0 else (DEFAULT_STATE_INTERVAL_US if iv == 0 else int(iv))
            self._next_state_us = 0

    # ------------------------------------------------------------------------------------------ step
    def advance(self) -> None:
        """One IMU period of physics with the current motor commands.  In lockstep, once PX4 has answered
        (the freewheeling period is over), only with the grant for the last sensor step."""
        if self.lockstep and self.peer_answered and not self.granted:
            raise LockstepError(
                f"lockstep: no HIL_ACTUATOR_CONTROLS for the sensors stamped {self.sensor_t_us} us yet; "
                f"simulation time stays at {self.t_us} us")
        plant, k = self.plant, self.physics_steps
        if plant.disturbance is None and self._no_hook:  # nothing external: the same zero inputs every step
            z = self._zero_inputs
            landed = rb.advance(plant.state_buffer, self.u, plant.params, z, z, z, plant.dt_s, k)
            plant.commit_external_steps(k, bool(landed))
        else:  # the documented path of a loop that steps the plant itself
            inputs = plant.inputs(k)
            landed = rb.advance(plant.state_buffer, self.u, plant.params, inputs[0], inputs[1], inputs[2],
                                plant.dt_s, k)
            plant.commit_external_steps(k, bool(landed), inputs)
        self.step_index += 1
        self.granted = False

    def truth_bytes(self) -> bytes:
        """The exact state vector (float64 bytes), for determinism checks."""
        return self.plant.state.tobytes()
