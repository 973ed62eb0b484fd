"""VehicleCore: the simulated PX4-like vehicle's brain and body, advanced in fixed steps (pure: no I/O,
no sockets, no wall clock; time is the simulation's ``t_us``).

One ``advance(dt_us)`` runs, for each position-control period (``profile.autopilot.position_rate_hz``):

1. in Python: the sensor estimate (truth + the profile's noise, seeded), the commander (modes, failsafes,
   land detector, auto flight tasks) and PX4's PositionControl + thrust-to-attitude;
2. one compiled loop (:func:`simplant.core.kernels.control_period`) over the physics steps of that period, interleaving the
   inner loops at their own rates: PX4 attitude control (``attitude_rate_hz``) and rate control
   (``rate_rate_hz``) with PX4's normalized allocation and desaturation, or, for ``autopilot.kind ==
   "crazyflie"``, the Crazyflie firmware's attitude + rate PID and legacy power distribution; the motor
   commands are held between controller updates (zero-order hold) and fed to the RK4 physics.

Determinism: every noise stream comes from ``numpy.random.SeedSequence(seed)``; the same seed and the same
sequence of calls give bit-identical states and estimates.  ``speed`` is only stored for the server's
pacing: every timeout here (COM_OF_LOSS_T, auto-disarm, ...) is in simulation time.

Sensors and estimation.  The telemetry estimate (:meth:`VehicleCore.estimate`) is the truth plus the
profile's white noise, one sample per ``advance``.  The onboard loops use: for the position controller a
fresh noisy sample each period (PX4's EKF output stand-in), for the rate loops the noisy gyro low-passed
like PX4 (``IMU_GYRO_CUTOFF``, D term on ``IMU_DGYRO_CUTOFF``; the Crazyflie's 80 Hz gyro LPF), and for the
attitude loops a complementary filter on the gyro and the noisy attitude (:data:`ATT_ESTIMATOR_GAIN_1_S`).
The commander sees the previous period's estimate (it runs beside the controllers, as in PX4).

Thrust units.  PX4 profiles: the cascade's collective thrust and the offboard attitude/rates thrust are
PX4's normalized thrust, allocated per rotor and turned into motor commands through ``THR_MDL_FAC``.
Crazyflie: the internal position loop's (force-linear, ``MPC_THR_HOVER``) thrust goes through
``THR_MDL_FAC`` to the 16-bit thrust command; an offboard SET_ATTITUDE_TARGET thrust is the 16-bit thrust
command / 65535 directly (issue 3), fed to the Crazyflie PID and power distribution.

Modules: ``layouts`` (every packed vector, declared once), ``arena`` (the period's fixed arrays in one
buffer), ``kernels`` (the compiled period, estimator, telemetry), ``px4_params`` (PX4 parameters -> gains),
``vehicle`` (this class); the setpoint checks are :mod:`simplant.autopilot.setpoints`.
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING

import numpy as np

from firmware_profiles import delta_arm
from firmware_profiles.allocation import effectiveness_matrix
from firmware_profiles.frames import euler_to_quat, rotate_frd2ned, rotate_ned2frd, yaw_from_quat
from simplant.autopilot import crazyflie_pid as cf
from simplant.autopilot import px4_control as px4
from simplant.autopilot import setpoints as spv
from simplant.autopilot.commander import AUTO_LOITER, Commander, Directive, OffboardSetpoint
from simplant.autopilot.params import ParamStore
from simplant.autopilot.setpoints import SetpointError
from simplant.physics import arm as arm_mod
from simplant.physics import rigid_body as rb
from simplant.physics.disturbances import Disturbance, Uncertainty, make_disturbance
from simplant.physics.plant import arm_variant

from .arena import ARENA_SLOTS, pack_arena
from .kernels import control_period, tel_all
from .layouts import (
    DV_ACC,
    DV_KIND,
    DV_KINDS,
    DV_N,
    DV_POS,
    DV_Q,
    DV_RATES,
    DV_RESET,
    DV_THRUST,
    DV_VEL,
    DV_VMAX_DN,
    DV_VMAX_UP,
    DV_VMAX_XY,
    DV_YAW,
    DV_YAW_RATE,
    IZ_ATT,
    IZ_GYRO,
    IZ_N,
    KIND_CRAZYFLIE,
    KIND_PX4,
    OB_ACC_SP,
    OB_ALPHA_VELD,
    OB_N,
    OB_PC_FAIL,
    OB_POS,
    OB_POS_DT,
    OB_Q,
    OB_RATES,
    OB_THRUST,
    OB_VEL,
    OB_VEL_SP,
    OB_YAW_SP,
    OZ_N,
    SC_ATT_GAIN,
    SC_DT,
    SC_K_ATT,
    SC_K_RATE,
    SC_KIND,
    SC_N,
    SC_RAW_MAX,
    SC_RAW_MIN,
    SG_ATT,
    SG_GYRO,
    SG_N,
    SG_POS,
    SG_VEL,
    SP_N,
    SP_Q,
    SP_THRUST,
    SP_YAW_RATE_FF,
    ST_LANDED,
    ST_N,
    ST_RATES_SP,
    TEL_ACC,
    TEL_GYRO,
    TEL_N,
    TEL_POS,
    TEL_Q,
    TEL_RATES,
    TEL_VEL,
    TP_ACC_BIAS,
    TP_GYRO_BIAS,
    TP_MAG,
    TP_N,
    TP_SIG_ACC,
    TP_SIG_ATT,
    TP_SIG_GYRO,
    TP_SIG_POS,
    TP_SIG_VEL,
    TZ_N,
)
from .px4_params import load_gains

if TYPE_CHECKING:
    from firmware_profiles.scenario import InitialState
    from firmware_profiles.schema import ParamValue, Profile

__all__ = ["ATT_ESTIMATOR_GAIN_1_S", "MAG_NED_GAUSS", "SetpointError", "VehicleCore"]

ATT_ESTIMATOR_GAIN_1_S = 2.0
"""Correction gain of the onboard attitude estimator the inner loops use (a complementary filter on the
gyro and the noisy attitude measurement, standing in for PX4's EKF2 / the Crazyflie's estimator: white
attitude noise of 1 deg fed straight into a 500 Hz D term would shake the vehicle, which no real autopilot
does).  The attitude noise reaching the inner loops is reduced by about sqrt(gain * dt / 2)."""
MAG_NED_GAUSS = (0.21, 0.015, 0.43)
"""Nominal Earth field near PX4 SITL's default home (north, east, down), gauss."""

_NAN3 = np.full(3, np.nan)
_NAN3.setflags(write=False)
_NAN3L = [math.nan, math.nan, math.nan]
_POS_SP_KEY = struct.Struct("<11d")
"""Exact identity of a LOCAL_NED position setpoint (pos, vel, acc, yaw, yaw rate; NaN = not given)."""


class VehicleCore:
    """Physics + PX4-like autopilot + sensors of one vehicle (see the module docstring and
    docs/architecture.md "simplant autopilot + VehicleCore")."""

    def __init__(
        self,
        profile: Profile,
        seed: int = 0,
        disturbance: Disturbance | str | None = None,
        uncertainty: Uncertainty | None = None,
        sensors: bool = True,
        speed: float = 1.0,
        initial_state: InitialState | None = None,
        arm_payload_kg: float | None = None,
    ) -> None:
        profile = arm_variant(profile, True, arm_payload_kg)
        self.profile = profile
        self.has_arm = profile.arm is not None
        """A Delta arm under the base (profile ``[arm]``): joint/end-effector targets and its telemetry."""
        self.seed = int(seed)
        self.speed = float(speed)
        self.n_rotors = profile.geometry.n_rotors
        rate = float(profile.sim.physics_rate_hz)
        self.dt_us = round(1e6 / rate)
        if self.dt_us < 1 or abs(self.dt_us - 1e6 / rate) > 1e-9:
            raise ValueError(f"{profile.name}: sim.physics_rate_hz={rate} must divide 1 s into whole microseconds")
        self.dt_s = self.dt_us * 1e-6
        ap = profile.autopilot
        self._kind = KIND_CRAZYFLIE if ap.kind == "crazyflie" else KIND_PX4

        def ratio(hz: float, what: str) -> int:
            k = round(rate / float(hz))
            if k < 1:
                raise ValueError(f"{profile.name}: autopilot.{what}={hz} Hz is faster than the physics ({rate} Hz)")
            return k

        self.k_pos = ratio(ap.position_rate_hz, "position_rate_hz")
        if self._kind == KIND_CRAZYFLIE and ap.crazyflie is not None:
            self.k_att = self.k_rate = ratio(ap.crazyflie.rate_hz, "crazyflie.rate_hz")
        else:
            self.k_att = ratio(ap.attitude_rate_hz, "attitude_rate_hz")
            self.k_rate = ratio(ap.rate_rate_hz, "rate_rate_hz")
        self.pos_dt_s = self.k_pos * self.dt_s

        self._pp = rb.pack_params(profile, uncertainty)
        self._x = rb.initial_state(self.n_rotors, self._pp)
        self._rotors = slice(rb.IX_ROTOR, rb.IX_ROTOR + self.n_rotors)
        self._arm_out = np.zeros(arm_mod.TRUTH_N) if self.has_arm else None
        self._arm_t_us = -1
        self._last_torque = np.zeros(3)
        if isinstance(disturbance, str):
            disturbance = make_disturbance(
                disturbance,
                mass_kg=float(self._pp[rb.P_MASS]),
                inertia_kg_m2=self._pp[rb.P_J : rb.P_J + 9].reshape(3, 3).copy(),
                default_seed=seed,
            )
        self.disturbance = disturbance
        self.sensors_enabled = bool(sensors)
        ss = np.random.SeedSequence(self.seed)
        s_in, s_out, s_tel = ss.spawn(3)
        self._rng_inner = np.random.default_rng(s_in)
        self._rng_outer = np.random.default_rng(s_out)
        self._rng_tel = np.random.default_rng(s_tel)
        sn = profile.sensors
        on = 1.0 if self.sensors_enabled else 0.0
        self._sig_pos = on * sn.pos_noise_m
        self._sig_vel = on * sn.vel_noise_m_s
        self._sig_att = on * sn.att_noise_rad
        self._sig_gyro = on * sn.gyro_noise_rad_s
        self._sig_acc = on * sn.accel_noise_m_s2
        self._gyro_bias = on * np.asarray(sn.gyro_bias_rad_s, dtype=float)
        self._acc_bias = on * np.asarray(sn.accel_bias_m_s2, dtype=float)

        # allocation (PX4 normalized mixer) and Crazyflie mixer signs
        B = np.asarray(effectiveness_matrix(profile.geometry), dtype=float)
        t_max = float(profile.plant.command.max_thrust_n)
        self._mix, self._alloc_scale = px4.allocation_mix(B * t_max)
        self._bn = np.ascontiguousarray(np.linalg.pinv(self._mix).astype(float))  # rows roll, pitch, yaw, thrust
        self._cf_signs = cf.cf_mixer_signs(B)
        self._cf_gains = (
            cf.cf_gain_table(ap.crazyflie) if ap.crazyflie is not None else np.zeros((6, 5))
        )

        self.params = ParamStore(ap.params)
        self.params.add_listener(self._on_param)
        self.commander = Commander(self.params)

        # kernel arrays
        self._sc = np.zeros(SC_N)
        self._sc[SC_DT] = self.dt_s
        self._sc[SC_K_ATT] = self.k_att
        self._sc[SC_K_RATE] = self.k_rate
        self._sc[SC_KIND] = self._kind
        self._sc[SC_ATT_GAIN] = ATT_ESTIMATOR_GAIN_1_S
        cmd = profile.plant.command
        self._sc[SC_RAW_MIN] = 0.0 if self._kind == KIND_CRAZYFLIE and cmd.raw_min > 0 else cmd.raw_min
        self._sc[SC_RAW_MAX] = cmd.raw_max
        if self._kind == KIND_CRAZYFLIE:
            self._sc[SC_RAW_MIN] = cmd.raw_min
        self._st = np.zeros(ST_N)
        self._st[ST_LANDED] = 1.0
        self._sp = np.zeros(SP_N)
        self._sp[SP_Q] = 1.0
        self._sp[SP_YAW_RATE_FF] = np.nan
        self._u_direct = np.zeros(self.n_rotors)
        self._u_out = np.zeros(self.n_rotors)
        self._cf_s = np.zeros((6, 2))
        self._work = np.zeros(rb.work_size(self._x.shape[0]))
        self._pc = np.zeros(px4.PC_N)
        self._pc_base = np.zeros(px4.PC_N)
        self._ac = np.zeros(px4.AC_N)
        self._rc = np.zeros((3, px4.RC_N))
        self._reload_gains()

        # outer-loop state
        self._steps = 0
        self.t_us = 0
        self._advances = 0
        self._ob = np.zeros(OB_N)
        self._ob[OB_ALPHA_VELD] = self._alpha_veld
        self._ob[OB_POS_DT] = self.pos_dt_s
        self._ob[OB_Q] = 1.0
        self._dv = np.zeros(DV_N)
        self._dv[DV_Q] = 1.0
        self._sig = np.zeros(SG_N)
        self._sig[SG_POS], self._sig[SG_VEL], self._sig[SG_ATT], self._sig[SG_GYRO] = (
            self._sig_pos, self._sig_vel, self._sig_att, self._sig_gyro)
        self._directive = Directive(kind="off")
        self._last_force = np.zeros(3)
        self._last_wind = np.zeros(3)
        self._phys_landed = True
        self.rejected_setpoints = 0
        self.last_setpoint_error = ""
        self._pos_sp_key = b""
        self._pos_sp: OffboardSetpoint | None = None
        self._zero3 = np.zeros((0, 3))
        # noise blocks (consumed row by row: the streams do not depend on how time is split into calls)
        self._blk = 4096
        self._nz_in = np.empty((0, IZ_N))
        self._nz_in_i = 0
        self._nz_out = np.empty((0, OZ_N))
        self._nz_dummy = np.zeros((1, OZ_N))
        self._nz_out_i = 0
        self._nz_tel = np.empty((0, TZ_N))
        self._nz_tel_i = 0
        self._tel_row: np.ndarray | None = None
        self._tel_cache: list[float] | None = None
        self._tel_fresh = False
        self._tel_buf = np.zeros(TEL_N)
        tp = self._tel_par = np.zeros(TP_N)
        tp[TP_SIG_POS], tp[TP_SIG_VEL], tp[TP_SIG_ATT] = self._sig_pos, self._sig_vel, self._sig_att
        tp[TP_SIG_GYRO], tp[TP_SIG_ACC] = self._sig_gyro, self._sig_acc
        tp[TP_ACC_BIAS : TP_ACC_BIAS + 3] = self._acc_bias
        tp[TP_GYRO_BIAS : TP_GYRO_BIAS + 3] = self._gyro_bias
        tp[TP_MAG : TP_MAG + 3] = MAG_NED_GAUSS
        self.initial_state = initial_state
        self.held = False
        """True while a scenario's initial state holds the vehicle (see :meth:`_hold_at`)."""
        if initial_state is not None:
            self._hold_at(initial_state)
        self._ob_estimate_from_truth()
        self._next_tel_row()
        # the kernel's fixed arrays become views of one buffer (in place updates keep working)
        self._arena, self._arena_lay, views = pack_arena([getattr(self, "_" + n) for n in ARENA_SLOTS])
        for name, v in zip(ARENA_SLOTS, views, strict=True):
            setattr(self, "_" + name, v)

    # ----------------------------------------------------------------------------------------- scenario

    def _hold_at(self, init: InitialState) -> None:
        """Boot armed and airborne at exactly ``init`` (rotors at the true hover speed, commander flying in
        HOLD) and hold there: :meth:`advance` moves time and runs the commander but not the physics until
        the vehicle leaves HOLD (OFFBOARD, or any other mode, or a disarm); then it is released and the
        physics runs from that state (firmware_profiles.scenario)."""
        x = self._x
        x[rb.STATE["pos_ned_m"]] = init.pos_ned_m
        x[rb.STATE["vel_ned_m_s"]] = init.vel_ned_m_s
        x[rb.STATE["q_frd2ned"]] = init.q_frd2ned()
        x[rb.STATE["rates_frd_rad_s"]] = init.rates_frd_rad_s
        pp = self._pp
        u_hover = float(rb.command_for_thrust(float(pp[rb.P_MASS]) * float(pp[rb.P_G]) / self.n_rotors, pp))
        x[self._rotors] = rb.rotor_speed_for_command(u_hover, pp)
        self._u_out[:] = u_hover
        self._st[ST_LANDED] = 0.0
        self._phys_landed = False
        self.commander.start_airborne(self.t_us)
        self.held = True

    def _release_if_leaving_hold(self) -> None:
        com = self.commander
        if com.armed and com.nav_mode == AUTO_LOITER:
            return
        self.held = False
        com.events.append((self.t_us, "Scenario released: the vehicle flies from its initial state"))

    # ------------------------------------------------------------------------------------------ params

    def _on_param(self, name: str) -> None:
        self._reload_gains()

    def _reload_gains(self) -> None:
        self._alpha_veld = load_gains(self.params.value, self._kind, self.dt_s, self.k_rate, self.k_pos,
                                      self._pc, self._ac, self._rc, self._sc)
        self._pc_base[:] = self._pc
        if hasattr(self, "_ob"):
            self._ob[OB_ALPHA_VELD] = self._alpha_veld

    # --------------------------------------------------------------------------------------- commander

    @property
    def armed(self) -> bool:
        return self.commander.armed

    @property
    def main_mode(self) -> int:
        return self.commander.main_mode

    @property
    def sub_mode(self) -> int:
        return self.commander.sub_mode

    @property
    def custom_mode(self) -> int:
        return self.commander.custom_mode

    @property
    def system_status(self) -> int:
        return self.commander.system_status

    @property
    def landed(self) -> bool:
        return self.commander.landed

    @property
    def events(self) -> list[tuple[int, str]]:
        return self.commander.events

    @property
    def home_ned_m(self) -> np.ndarray:
        return self.commander.home_ned_m.copy()

    def arm(self, force: bool = False) -> int:
        return self.commander.arm(self.t_us, force)

    def disarm(self, force: bool = False) -> int:
        return self.commander.disarm(self.t_us, force)

    def set_mode(self, main_mode: int, sub_mode: int = 0) -> int:
        return self.commander.set_mode(self.t_us, main_mode, sub_mode)

    def takeoff(self, alt_m: float | None = None) -> int:
        return self.commander.takeoff(self.t_us, alt_m)

    def land(self) -> int:
        return self.commander.land(self.t_us)

    # ---------------------------------------------------------------------------------------- setpoints

    def _reject(self, e: SetpointError) -> bool:
        self.rejected_setpoints += 1
        self.last_setpoint_error = str(e)
        return False

    def set_position_target(
        self,
        pos_ned_m: object = None,
        vel_ned_m_s: object = None,
        acc_ned_m_s2: object = None,
        yaw_rad: float | None = None,
        yaw_rate_rad_s: float | None = None,
        frame: str = "local_ned",
    ) -> bool:
        """Offboard position / velocity / acceleration setpoint (each None = not given, the others are
        feed-forward as PX4).  ``frame="body_ned"``: vectors rotated by the current yaw and the position
        taken relative to the current position.  Returns False (and counts) for NaN/Inf/out-of-range input
        (:mod:`simplant.autopilot.setpoints`; the reason in ``last_setpoint_error``)."""
        try:
            pos, vel, acc, yaw, yr = spv.check_position(pos_ned_m, vel_ned_m_s, acc_ned_m_s2, yaw_rad, yaw_rate_rad_s)
            if frame not in ("local_ned", "body_ned"):
                raise SetpointError(f"frame {frame!r}: expected 'local_ned' or 'body_ned'")
        except SetpointError as e:
            return self._reject(e)
        if frame == "body_ned":
            # MAV_FRAME_BODY_NED: the heading-aligned frame (yaw only) -> NED
            psi = yaw_from_quat(self._est_q)
            q_yaw = euler_to_quat(0.0, 0.0, psi)
            if pos is not None:
                pos = self._est_pos + rotate_frd2ned(q_yaw, pos)
            if vel is not None:
                vel = rotate_frd2ned(q_yaw, vel)
            if acc is not None:
                acc = rotate_frd2ned(q_yaw, acc)
            if math.isfinite(yaw):
                yaw = psi + yaw
        self.commander.set_offboard_setpoint(
            OffboardSetpoint(
                kind="position", t_us=self.t_us, pos_ned_m=pos, vel_ned_m_s=vel, acc_ned_m_s2=acc, yaw_rad=yaw, yaw_rate_rad_s=yr
            )
        )
        return True

    def set_position_target_local(
        self,
        pos_ned_m: tuple[float, float, float] | None,
        vel_ned_m_s: tuple[float, float, float] | None,
        acc_ned_m_s2: tuple[float, float, float] | None,
        yaw_rad: float | None,
        yaw_rate_rad_s: float | None,
    ) -> bool:
        """:meth:`set_position_target` with ``frame="local_ned"`` for 3-tuples of Python floats (or None)
        and float (or None) yaw / yaw rate, as the MAVLink server passes them: the same checks and the
        same resulting setpoint, without the generic conversions."""
        try:
            yaw, yr = spv.check_position_local(pos_ned_m, vel_ned_m_s, acc_ned_m_s2, yaw_rad, yaw_rate_rad_s)
        except SetpointError as e:
            return self._reject(e)
        # the same setpoint again (bit for bit, so -0.0 differs from 0.0): only its stamp moves on
        key = _POS_SP_KEY.pack(
            *(_NAN3L if pos_ned_m is None else pos_ned_m), *(_NAN3L if vel_ned_m_s is None else vel_ned_m_s),
            *(_NAN3L if acc_ned_m_s2 is None else acc_ned_m_s2), yaw, yr,
        )
        com = self.commander
        if key == self._pos_sp_key and com.offboard is self._pos_sp and self._pos_sp is not None:
            com.restamp_offboard_setpoint(self.t_us)
            return True
        sp = OffboardSetpoint(
            kind="position", t_us=self.t_us,
            pos_ned_m=None if pos_ned_m is None else np.array(pos_ned_m),
            vel_ned_m_s=None if vel_ned_m_s is None else np.array(vel_ned_m_s),
            acc_ned_m_s2=None if acc_ned_m_s2 is None else np.array(acc_ned_m_s2),
            yaw_rad=yaw, yaw_rate_rad_s=yr,
        )
        self._pos_sp_key, self._pos_sp = key, sp
        com.set_offboard_setpoint(sp)
        return True

    def restamp_position_target(self) -> bool:
        """A repeat of the last LOCAL_NED position target accepted by :meth:`set_position_target_local`:
        if it is still the commander's offboard setpoint, stamp it now (what that call would do for the same
        values) and return True; otherwise False (the caller then passes the values)."""
        com = self.commander
        if self._pos_sp is not None and com.offboard is self._pos_sp:
            com.restamp_offboard_setpoint(self.t_us)
            return True
        return False

    def set_attitude_target(self, q_frd2ned: object, thrust_norm: float, body_rates: object = None) -> bool:
        """Attitude quaternion + collective thrust in [0, 1] (PX4: thrust_body z = -thrust; Crazyflie:
        16-bit thrust = thrust x 65535).  ``body_rates[2]``, if given, is fed forward as the yaw rate."""
        try:
            q, t, yr = spv.check_attitude(q_frd2ned, thrust_norm, body_rates)
        except SetpointError as e:
            return self._reject(e)
        self.commander.set_offboard_setpoint(
            OffboardSetpoint(kind="attitude", t_us=self.t_us, q_frd2ned=q, thrust_norm=t, yaw_rate_rad_s=yr)
        )
        return True

    def set_rates_target(self, rates_frd_rad_s: object, thrust_norm: float) -> bool:
        try:
            r, t = spv.check_rates(rates_frd_rad_s, thrust_norm)
        except SetpointError as e:
            return self._reject(e)
        self.commander.set_offboard_setpoint(OffboardSetpoint(kind="rates", t_us=self.t_us, rates_frd_rad_s=r, thrust_norm=t))
        return True

    def set_actuator_target(self, u_norm: object) -> bool:
        """simplant extension: direct normalized motor commands (n,), each in [0, 1], bypassing the cascade."""
        try:
            u = spv.check_actuator(u_norm, self.n_rotors)
        except SetpointError as e:
            return self._reject(e)
        self.commander.set_offboard_setpoint(OffboardSetpoint(kind="actuator", t_us=self.t_us, u_norm=u))
        return True

    # ------------------------------------------------------------------------------------------- advance

    def _ob_estimate_from_truth(self) -> None:
        x = self._x
        self._ob[OB_POS : OB_POS + 3] = x[rb.STATE["pos_ned_m"]]
        self._ob[OB_VEL : OB_VEL + 3] = x[rb.STATE["vel_ned_m_s"]]
        self._ob[OB_Q : OB_Q + 4] = x[rb.STATE["q_frd2ned"]]
        self._ob[OB_RATES : OB_RATES + 3] = x[rb.STATE["rates_frd_rad_s"]]

    def advance(self, dt_us: int) -> None:
        """Advance simulation time by ``dt_us`` (int >= 0) in fixed physics steps."""
        dt_us = int(dt_us)
        if dt_us < 0:
            raise ValueError(f"dt_us must be >= 0, got {dt_us}")
        target_t = self.t_us + dt_us
        target_steps = target_t // self.dt_us
        k_pos = self.k_pos
        while self._steps < target_steps:
            phase = self._steps % k_pos
            do_outer = phase == 0
            if do_outer:
                self._commander_tick()
            n = min(target_steps - self._steps, k_pos - phase)
            if self.held:
                self._release_if_leaving_hold()
                if self.held:  # held on the rig: time passes, the state does not change
                    self._steps += n
                    continue
            tel = self._steps + n == target_steps  # the last period: its call also computes the telemetry
            if tel:
                self._next_tel_row()
            self._run_period(n, do_outer, tel)
            self._steps += n
            if tel:
                self._tel_fresh = True
                break
        else:
            self._next_tel_row()
        self.t_us = target_t

    def _commander_tick(self) -> None:
        """Commander on the last estimate (PX4's commander runs beside the controllers, a period behind)."""
        o = self._ob[: OB_RATES + 3].tolist()
        t_us = self._steps * self.dt_us
        w, qx, qy, qz = o[OB_Q], o[OB_Q + 1], o[OB_Q + 2], o[OB_Q + 3]
        yaw = math.atan2(2.0 * (w * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        com = self.commander
        d = com.update(t_us, o[OB_POS : OB_POS + 3], o[OB_VEL : OB_VEL + 3], yaw, o[OB_RATES : OB_RATES + 3])
        if d is not self._directive:
            self._directive = d
            k = d.kind
            if k == "position":
                # slice copies from the arrays and scalar stores: no list -> array conversion
                dv = self._dv
                dv[DV_KIND] = 1.0
                dv[DV_POS : DV_POS + 3] = _NAN3 if d.pos_ned_m is None else d.pos_ned_m
                dv[DV_VEL : DV_VEL + 3] = _NAN3 if d.vel_ned_m_s is None else d.vel_ned_m_s
                dv[DV_ACC : DV_ACC + 3] = _NAN3 if d.acc_ned_m_s2 is None else d.acc_ned_m_s2
                dv[DV_YAW] = d.yaw_rad
                dv[DV_YAW_RATE] = d.yaw_rate_rad_s
                dv[DV_VMAX_UP] = d.vel_max_up_m_s
                dv[DV_VMAX_DN] = d.vel_max_dn_m_s
                dv[DV_VMAX_XY] = d.vel_max_xy_m_s
                dv[DV_RESET] = 1.0 if d.reset_integrators else 0.0
            else:
                dv = self._dv
                dv[DV_KIND] = DV_KINDS[k]
                dv[DV_RESET] = 1.0 if d.reset_integrators else 0.0
                if k == "attitude":
                    dv[DV_Q : DV_Q + 4] = d.q_frd2ned
                    dv[DV_THRUST] = d.thrust_norm
                    dv[DV_YAW_RATE] = d.yaw_rate_rad_s
                elif k == "rates":
                    dv[DV_RATES : DV_RATES + 3] = d.rates_frd_rad_s
                    dv[DV_THRUST] = d.thrust_norm
                elif k == "actuator":
                    self._u_direct[:] = d.u_norm
        # PX4 rate controller: no integration while landed
        self._st[ST_LANDED] = 1.0 if com.landed else 0.0

    def _run_period(self, n: int, do_outer: bool, tel: bool = False) -> None:
        """``n`` physics steps (the outer update first if ``do_outer``); ``tel``: also the telemetry of the
        state after them (noise row: the one :meth:`_next_tel_row` just drew), as :meth:`telemetry_flat`
        would compute it."""
        x = self._x
        steps = self._steps
        if self.disturbance is not None:
            F, T, W = self.disturbance.sample(steps * self.dt_us, self.dt_us, n, x)
            F = np.ascontiguousarray(F, dtype=float)
            T = np.ascontiguousarray(T, dtype=float)
            W = np.ascontiguousarray(W, dtype=float)
            self._last_force = F[-1]
            self._last_wind = W[-1]
            self._last_torque = T[-1]
        else:
            F = self._zero3
            if F.shape[0] != n:
                F = self._zero3 = np.zeros((n, 3))
            T = W = F
        i_in = self._nz_in_i
        if i_in + n > self._nz_in.shape[0]:
            blk = self._rng_inner.standard_normal((max(self._blk, n), IZ_N))
            blk[:, IZ_GYRO : IZ_GYRO + 3] *= self._sig_gyro
            blk[:, IZ_GYRO : IZ_GYRO + 3] += self._gyro_bias
            blk[:, IZ_ATT : IZ_ATT + 3] *= self._sig_att
            self._nz_in = blk
            i_in = 0
        self._nz_in_i = i_in + n
        i_out = self._nz_out_i
        nz_out = self._nz_out
        if do_outer:
            if i_out >= nz_out.shape[0]:
                nz_out = self._nz_out = self._rng_outer.standard_normal((self._blk, OZ_N))
                i_out = 0
            self._nz_out_i = i_out + 1
        elif nz_out.shape[0] == 0:
            nz_out = self._nz_dummy
            i_out = 0
        else:
            i_out = 0
        self._phys_landed = control_period(
            x, self._pp, n, steps, do_outer, F, T, W, self._nz_in, i_in, nz_out, i_out, self._arena, self._arena_lay,
            self._nz_tel, self._nz_tel_i - 1 if tel else -1,
        )
        if do_outer and self._directive.kind == "position":
            self.commander.report_thrust(self._ob[OB_THRUST])

    @property
    def position_control_failures(self) -> int:
        return int(self._ob[OB_PC_FAIL])

    @property
    def _est_pos(self) -> np.ndarray:
        return self._ob[OB_POS : OB_POS + 3].copy()

    @property
    def _est_q(self) -> np.ndarray:
        return self._ob[OB_Q : OB_Q + 4].copy()

    # ----------------------------------------------------------------------------------------- telemetry

    def _next_tel_row(self) -> None:
        """One telemetry noise row per advance (always consumed, so the streams are independent of how
        often estimate()/imu() are called); the samples themselves are computed lazily."""
        if self._nz_tel_i >= self._nz_tel.shape[0]:
            self._nz_tel = self._rng_tel.standard_normal((self._blk, TZ_N))
            self._nz_tel_i = 0
        self._tel_row = self._nz_tel[self._nz_tel_i]
        self._nz_tel_i += 1
        self._tel_cache = None
        self._tel_fresh = False

    def estimate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(pos_ned_m, vel_ned_m_s, q_frd2ned, rates_frd_rad_s) at ``t_us``: truth + the profile's white
        noise (one seeded sample per advance, deterministic)."""
        if self._tel_cache is None:
            self.telemetry_flat()
        b = self._tel_buf
        return (b[TEL_POS : TEL_POS + 3].copy(), b[TEL_VEL : TEL_VEL + 3].copy(), b[TEL_Q : TEL_Q + 4].copy(),
                b[TEL_RATES : TEL_RATES + 3].copy())

    def imu(self) -> tuple[np.ndarray, np.ndarray]:
        """Raw IMU at ``t_us``: (accel_frd_m_s2 specific force, gyro_frd_rad_s) with noise and biases."""
        if self._tel_cache is None:
            self.telemetry_flat()
        b = self._tel_buf
        return b[TEL_ACC : TEL_ACC + 3].copy(), b[TEL_GYRO : TEL_GYRO + 3].copy()

    def telemetry_flat(self) -> list[float]:
        """The frame's estimate, its derived values and the raw IMU as one list of :data:`TEL_N` Python
        floats (one compiled call per advance, cached; the caller must not modify it): the telemetry's fast
        path.  The same values as :meth:`estimate` and :meth:`imu`."""
        c = self._tel_cache
        if c is None:
            if not self._tel_fresh:  # computed by the advance's last compiled call unless no step ran
                tel_all(self._x, self._tel_row, self._tel_par, self._pp, self._last_force, self._last_wind,
                         self._phys_landed, self._tel_buf)
            c = self._tel_cache = self._tel_buf.tolist()
        return c

    def truth(self) -> dict[str, object]:
        x = self._x
        return {
            "t_us": self.t_us,
            "pos_ned_m": x[rb.STATE["pos_ned_m"]].copy(),
            "vel_ned_m_s": x[rb.STATE["vel_ned_m_s"]].copy(),
            "q_frd2ned": x[rb.STATE["q_frd2ned"]].copy(),
            "rates_frd_rad_s": x[rb.STATE["rates_frd_rad_s"]].copy(),
            "rotor_speed_rad_s": x[self._rotors].copy(),
            "on_ground": bool(self._phys_landed),
        }

    def truth_flat(self) -> list[float]:
        """The exact pos_ned_m (3), vel_ned_m_s (3), q_frd2ned (4), rates_frd_rad_s (3) as one list (the
        values of :meth:`truth`, for the server's truth channel)."""
        return self._x[0 : rb.N_BASE].tolist()

    def attitude_target_flat(self) -> list[float]:
        """:meth:`attitude_target` as one list: q_sp (4), thrust_norm, body rates sp (3)."""
        sp = self._sp
        return [*sp[SP_Q : SP_Q + 4].tolist(), float(sp[SP_THRUST]), *self._st[ST_RATES_SP : ST_RATES_SP + 3].tolist()]

    def position_target_flat(self) -> list[float]:
        """:meth:`position_target` as one list: pos (3), vel (3), acc (3), yaw (NaN where not set)."""
        if self._directive.kind != "position":
            return [math.nan] * 10
        ob = self._ob
        return [*self._dv[DV_POS : DV_POS + 3].tolist(), *ob[OB_VEL_SP : OB_VEL_SP + 3].tolist(),
                *ob[OB_ACC_SP : OB_ACC_SP + 3].tolist(), float(ob[OB_YAW_SP])]

    def attitude_target(self) -> tuple[np.ndarray, float, np.ndarray]:
        """(q_sp_frd2ned, thrust_norm, body_rates_sp_frd_rad_s) the inner loops are tracking."""
        return (
            self._sp[SP_Q : SP_Q + 4].copy(),
            float(self._sp[SP_THRUST]),
            self._st[ST_RATES_SP : ST_RATES_SP + 3].copy(),
        )

    def position_target(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(pos_sp_ned_m, vel_sp_ned_m_s, acc_sp_ned_m_s2, yaw_sp_rad) of the position controller (NaN
        where not position controlled)."""
        if self._directive.kind != "position":
            nan3 = np.full(3, np.nan)
            return nan3, nan3.copy(), nan3.copy(), math.nan
        ob = self._ob
        return (
            self._dv[DV_POS : DV_POS + 3].copy(),
            ob[OB_VEL_SP : OB_VEL_SP + 3].copy(),
            ob[OB_ACC_SP : OB_ACC_SP + 3].copy(),
            float(ob[OB_YAW_SP]),
        )

    # ----------------------------------------------------------------------------------------- the arm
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

    def motor_outputs_norm(self) -> np.ndarray:
        return self._u_out.copy()

    def param_value(self, name: str) -> ParamValue:
        return self.params.get(name)

    def body_velocity_frd_m_s(self) -> np.ndarray:
        return rotate_ned2frd(self._x[rb.STATE["q_frd2ned"]].copy(), self._x[rb.STATE["vel_ned_m_s"]].copy())
