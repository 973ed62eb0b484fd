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
``vehicle`` (this class: set-up, scenario, commander, ``advance``) and the parts of the class by concern:
``setpoint_input`` (the offboard setpoints; their checks are :mod:`simplant.autopilot.setpoints`),
``readouts`` (telemetry estimate, IMU, truth, tracked setpoints) and ``arm_io`` (the Delta arm).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from firmware_profiles.allocation import effectiveness_matrix
from simplant.autopilot import crazyflie_pid as cf
from simplant.autopilot import px4_control as px4
from simplant.autopilot.commander import AUTO_LOITER, Commander, Directive, OffboardSetpoint
from simplant.autopilot.params import ParamStore
from simplant.autopilot.setpoints import SetpointError
from simplant.physics import arm as arm_mod
from simplant.physics import rigid_body as rb
from simplant.physics.disturbances import Disturbance, Uncertainty, make_disturbance
from simplant.physics.plant import arm_variant

from .arena import ARENA_SLOTS, pack_arena
from .arm_io import ArmIO
from .kernels import control_period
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
    OB_ALPHA_VELD,
    OB_N,
    OB_PC_FAIL,
    OB_POS,
    OB_POS_DT,
    OB_Q,
    OB_RATES,
    OB_THRUST,
    OB_VEL,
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
    SP_YAW_RATE_FF,
    ST_LANDED,
    ST_N,
    TEL_N,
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
from .readouts import Readouts
from .setpoint_input import SetpointInput

if TYPE_CHECKING:
    from firmware_profiles.scenario import InitialState
    from firmware_profiles.schema import Profile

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


class VehicleCore(SetpointInput, ArmIO, Readouts):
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

    # ----------------------------------------------------------------------------------------- the arm
