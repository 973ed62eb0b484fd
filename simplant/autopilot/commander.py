"""PX4-like commander: arming, modes, offboard rules, failsafes, auto takeoff / hold / land / RTL, land
detector.  Pure state machine on simulation time ``t_us`` (no I/O, no clock, no threads).

What it emulates (PX4 v1.17, as measured on SITL where noted in issue 3):

* custom modes ``main << 16 | sub << 24`` (MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4 with sub TAKEOFF 2,
  LOITER 3, MISSION 4, RTL 5, LAND 6, ACRO 5, OFFBOARD 6, STABILIZED 7); the vehicle boots in AUTO_LOITER
  (Hold): it has a position estimate and no RC.
* while disarmed any valid mode switch is accepted; while armed a switch to OFFBOARD needs a valid
  offboard setpoint fresher than ``COM_OF_LOSS_T`` (else TEMPORARILY_REJECTED); the manual modes (MANUAL,
  ALTCTL, POSCTL, ACRO, STABILIZED) need manual control input, which simplant never has: arming in them and
  switching to them while armed are TEMPORARILY_REJECTED (PX4: "no manual control input").
* arming: refused (TEMPORARILY_REJECTED, as PX4's commander answers a failed arming) during a 2 s
  preflight-check delay after boot (sim time; real PX4 SITL refuses arming for about 2 s after boot
  while its checks settle; param free here), in OFFBOARD without a fresh setpoint, in a manual mode, in
  AUTO_LAND / AUTO_RTL (PX4 prevents arming in those).  ``force`` (21196) bypasses every check.
  Disarming in flight without force is refused too (TEMPORARILY_REJECTED, "Disarming denied: not
  landed", as PX4's commander answers every denied arm/disarm transition).
* DO_SET_MODE: an unsupported AUTO sub mode is TEMPORARILY_REJECTED (PX4: "Unsupported auto mode"); AUTO
  without a sub mode means Mission; an unknown main mode is DENIED (PX4 acks it ACCEPTED and ignores it).
* offboard loss: armed in OFFBOARD and no valid setpoint for more than ``COM_OF_LOSS_T`` -> failsafe
  action ``COM_OBL_RC_ACT`` (0 Position, 1 Altitude, 2 Manual -> with no RC, PX4 falls back to Return;
  3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm).  The user's mode stays OFFBOARD (heartbeat reports the
  failsafe mode while it is active); when the stream resumes the vehicle goes back to OFFBOARD by itself.
  After landing and auto-disarm the failsafe is cleared and the heartbeat shows the user's mode again.
* auto modes: takeoff to ``MIS_TAKEOFF_ALT`` (or the command's altitude) at ``MPC_TKO_SPEED``, then Hold
  (AUTO_LOITER) at the takeoff point; land at ``MPC_LAND_SPEED``; RTL climbs to
  ``min(RTL_RETURN_ALT, max(current, horizontal distance x tan(RTL_CONE_ANG)))`` (a simplified cone), flies
  home at ``min(MPC_XY_CRUISE, MPC_XY_VEL_MAX)`` and lands.  Auto-disarm ``COM_DISARM_LAND`` s after
  landing, ``COM_DISARM_PRFLT`` s after arming if it never took off.
* takeoff state (PX4's ``TakeoffHandling``): after arming the motors spool up for ``MPC_SPOOLUP_TIME``;
  on the ground the position setpoint only takes off once it asks for a climb (> 0.2 m above or an upward
  velocity), the upward speed then ramps up over ``MPC_TKO_RAMP_T``.
* land detector: PX4's multicopter conditions (low thrust below ``MPC_THR_MIN + (MPC_THR_HOVER -
  MPC_THR_MIN) * LNDMC_LOW_T_THR`` or, while descending at the land speed, no vertical movement any more
  (PX4's hit_ground), no vertical / horizontal movement, no rotation) held for 0.9 s (PX4's
  ground contact 0.35 s + maybe landed 0.25 s + landed 0.3 s); leaving the ground clears it at once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from firmware_profiles.mavlink_wire import dialect as mavcommon
from firmware_profiles.mavlink_wire.px4_modes import (
    MAIN_ACRO,
    MAIN_ALTCTL,
    MAIN_AUTO,
    MAIN_MANUAL,
    MAIN_OFFBOARD,
    MAIN_POSCTL,
    MAIN_STABILIZED,
    SUB_AUTO_LAND,
    SUB_AUTO_LOITER,
    SUB_AUTO_MISSION,
    SUB_AUTO_READY,
    SUB_AUTO_RTL,
    SUB_AUTO_TAKEOFF,
    px4_custom_mode,
    px4_mode_label,
)

from .mission import MissionExecutor, NavSetpoint
from .orbit import RADIUS_MAX_M, RADIUS_MIN_M, Orbit
from .params import ParamStore

__all__ = [
    "AUTO_LAND",
    "AUTO_LOITER",
    "AUTO_MISSION",
    "AUTO_RTL",
    "AUTO_TAKEOFF",
    "MAIN_ACRO",
    "MAIN_ALTCTL",
    "MAIN_AUTO",
    "MAIN_MANUAL",
    "MAIN_OFFBOARD",
    "MAIN_POSCTL",
    "MAIN_STABILIZED",
    "ORBIT",
    "PREFLIGHT_DELAY_US",
    "Commander",
    "Directive",
    "LandDetector",
    "OffboardSetpoint",
    "custom_mode",
    "mean_as_numpy",
    "mode_name",
]

MAV_RESULT_ACCEPTED = mavcommon.MAV_RESULT_ACCEPTED
MAV_RESULT_TEMPORARILY_REJECTED = mavcommon.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_DENIED = mavcommon.MAV_RESULT_DENIED
MAV_STATE_STANDBY = mavcommon.MAV_STATE_STANDBY
MAV_STATE_ACTIVE = mavcommon.MAV_STATE_ACTIVE
MAV_STATE_CRITICAL = mavcommon.MAV_STATE_CRITICAL

AUTO_TAKEOFF = (MAIN_AUTO, SUB_AUTO_TAKEOFF)
AUTO_LOITER = (MAIN_AUTO, SUB_AUTO_LOITER)
AUTO_MISSION = (MAIN_AUTO, SUB_AUTO_MISSION)
AUTO_RTL = (MAIN_AUTO, SUB_AUTO_RTL)
AUTO_LAND = (MAIN_AUTO, SUB_AUTO_LAND)
OFFBOARD = (MAIN_OFFBOARD, 0)
ORBIT = (MAIN_POSCTL, 1)
"""PX4's Orbit (POSCTL main mode, sub mode ORBIT): entered only by MAV_CMD_DO_ORBIT."""

_MANUAL_MAINS = {MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_STABILIZED}
_VALID_AUTO_SUBS = {SUB_AUTO_READY, SUB_AUTO_TAKEOFF, SUB_AUTO_LOITER, SUB_AUTO_MISSION, SUB_AUTO_RTL, SUB_AUTO_LAND}

PREFLIGHT_DELAY_US = 2_000_000
"""Arming is refused for this long after boot (sim time), as real PX4 SITL does while its checks settle."""

custom_mode = px4_custom_mode
"""PX4's custom_mode encoding (main << 16 | sub << 24), from the wire module."""

mode_name = px4_mode_label
"""PX4's name of a main / sub mode (``AUTO_LOITER``), from the wire module."""


def mean_as_numpy(u: np.ndarray) -> float:
    """``float(np.mean(u))`` of a 1-D float64 array, bit for bit: numpy sums fewer than 8 elements left
    to right from 0.0 (pairwise blocks only from 8 on), so small vectors skip numpy's per-call overhead."""
    n = u.shape[0]
    if n == 0 or n >= 8:
        return float(np.mean(u)) if n else 0.0
    s = 0.0
    for x in u.tolist():
        s += x
    return s / n


@dataclass(slots=True)
class OffboardSetpoint:
    """The last valid offboard setpoint (one kind at a time, as PX4's offboard control mode)."""

    kind: str
    """``position`` (pos/vel/acc with NaN per unused component), ``attitude``, ``rates`` or ``actuator``."""
    t_us: int
    pos_ned_m: np.ndarray | None = None
    """None (or NaN components) where not given."""
    vel_ned_m_s: np.ndarray | None = None
    acc_ned_m_s2: np.ndarray | None = None
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan
    q_frd2ned: np.ndarray | None = None
    thrust_norm: float = 0.0
    rates_frd_rad_s: np.ndarray | None = None
    u_norm: np.ndarray | None = None


@dataclass(slots=True)
class Directive:
    """What the controllers should do during the next control period (produced by Commander.update)."""

    kind: str
    """``off`` (motors stopped: disarmed or ground idle), ``position``, ``attitude``, ``rates``, ``actuator``."""
    pos_ned_m: np.ndarray | None = None
    """Position-controller setpoints, None (or NaN components) where not given."""
    vel_ned_m_s: np.ndarray | None = None
    acc_ned_m_s2: np.ndarray | None = None
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan
    vel_max_up_m_s: float = math.nan
    """Overrides of the velocity limits (NaN: the MPC_* parameter)."""
    vel_max_dn_m_s: float = math.nan
    vel_max_xy_m_s: float = math.nan
    q_frd2ned: np.ndarray | None = None
    thrust_norm: float = 0.0
    rates_frd_rad_s: np.ndarray | None = None
    u_norm: np.ndarray | None = None
    reset_integrators: bool = False


class LandDetector:
    """PX4 multicopter land detector, simplified to one hysteresis (see the module docstring)."""

    TRIGGER_US = 900_000
    ROT_MAX_RAD_S = math.radians(20.0)

    def __init__(self) -> None:
        self.landed = True
        self._since_us: int | None = None

    def update(
        self,
        t_us: int,
        armed: bool,
        vel_ned_m_s: Sequence[float],
        rates_frd_rad_s: Sequence[float],
        thrust_norm: float,
        params: ParamStore,
        in_descend: bool = False,
    ) -> bool:
        """``in_descend``: the controller is commanding a descent at about MPC_LAND_SPEED (PX4's
        ``_in_descend``): then hitting the ground (no vertical movement) counts as ground contact even
        before the thrust has dropped."""
        pv = params.values
        vz_max = pv["LNDMC_Z_VEL_MAX"]
        vxy_max = pv["LNDMC_XY_VEL_MAX"]
        if not armed:
            # disarmed: on the ground unless clearly falling
            self.landed = abs(float(vel_ned_m_s[2])) < 2.0 * vz_max
            self._since_us = t_us if self.landed else None
            return self.landed
        thr_min = pv["MPC_THR_MIN"]
        hover = pv["MPC_THR_HOVER"]
        low = thrust_norm <= thr_min + (hover - thr_min) * pv["LNDMC_LOW_T_THR"]
        vz = abs(float(vel_ned_m_s[2]))
        if in_descend and vz < min(0.45 * pv["MPC_LAND_SPEED"], vz_max):
            low = True  # PX4: hit_ground = in_descend && !vertical_movement
        still = (
            vz < vz_max
            and math.hypot(float(vel_ned_m_s[0]), float(vel_ned_m_s[1])) < vxy_max
            and math.sqrt(float(rates_frd_rad_s[0]) ** 2 + float(rates_frd_rad_s[1]) ** 2 + float(rates_frd_rad_s[2]) ** 2)
            < self.ROT_MAX_RAD_S
        )
        if low and still:
            if self._since_us is None:
                self._since_us = t_us
            if t_us - self._since_us >= self.TRIGGER_US:
                self.landed = True
        else:
            self._since_us = None
            self.landed = False
        return self.landed


class Commander:
    """Modes, arming and failsafes; ``update`` once per control period returns a :class:`Directive`."""

    def __init__(self, params: ParamStore) -> None:
        self.params = params
        self.armed = False
        self.user_mode: tuple[int, int] = AUTO_LOITER
        self.failsafe_mode: tuple[int, int] | None = None
        self.failsafe_reason = ""
        self.events: list[tuple[int, str]] = []
        self.land_detector = LandDetector()
        self.offboard: OffboardSetpoint | None = None
        self.rejected_setpoints = 0
        self.t_us = 0
        self.home_ned_m = np.zeros(3)
        self.terminated = False
        # estimate at the last update
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._yaw = 0.0
        # arming / takeoff state
        self._arm_t_us = 0
        self._taken_off = False
        self._landed_since_us: int | None = None
        self._flying = False  # PX4 takeoff state "flight"
        self._ramp_start_us: int | None = None
        # mode-entry state
        self._mode_entry: tuple[int, int] | None = None
        self._hold_ned_m = np.zeros(3)
        self._hold_yaw = 0.0
        self._takeoff_alt_m: float | None = None
        self._takeoff_target_ned_m = np.zeros(3)
        self._rtl_phase = 0
        self._rtl_alt_m = 0.0
        self._last_thrust = 0.0
        self._in_descend = False
        # steady offboard: the directive made from the current setpoint object, reused while it and the
        # takeoff state are unchanged (the controllers then skip reloading it)
        self._ob_src: OffboardSetpoint | None = None
        self._ob_directive: Directive | None = None
        self._thrust_src: Directive | None = None
        self._thrust_mean = 0.0
        # mission, reposition and orbit (the navigator's part of PX4)
        self.mission: MissionExecutor | None = None
        """The mission flown in AUTO_MISSION (None: no mission: hold)."""
        self._reposition = False
        self._loiter_vel_xy = math.nan
        self._loiter_yaw = math.nan
        self.orbit: Orbit | None = None

    # ------------------------------------------------------------------------------------------- state

    @property
    def nav_mode(self) -> tuple[int, int]:
        """The mode actually flown (the failsafe action while one is active)."""
        return self.failsafe_mode if self.failsafe_mode is not None else self.user_mode

    @property
    def main_mode(self) -> int:
        return self.nav_mode[0]

    @property
    def sub_mode(self) -> int:
        return self.nav_mode[1]

    @property
    def custom_mode(self) -> int:
        return custom_mode(*self.nav_mode)

    @property
    def landed(self) -> bool:
        return self.land_detector.landed

    @property
    def system_status(self) -> int:
        if self.failsafe_mode is not None:
            return MAV_STATE_CRITICAL
        return MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY

    def _event(self, text: str) -> None:
        self.events.append((self.t_us, text))

    def offboard_fresh(self, t_us: int) -> bool:
        """A valid offboard setpoint arrived within the last COM_OF_LOSS_T (sim time)."""
        sp = self.offboard
        if sp is None:
            return False
        return (t_us - sp.t_us) <= self.params.values["COM_OF_LOSS_T"] * 1e6

    # ---------------------------------------------------------------------------------------- commands

    def set_offboard_setpoint(self, sp: OffboardSetpoint) -> None:
        self.offboard = sp

    def restamp_offboard_setpoint(self, t_us: int) -> None:
        """The current offboard setpoint was received again unchanged: only its time moves on (the same
        as ``set_offboard_setpoint`` with an equal setpoint stamped ``t_us``)."""
        sp = self.offboard
        if sp is not None:
            sp.t_us = t_us

    def arm(self, t_us: int, force: bool = False) -> int:
        self.t_us = t_us
        if self.armed:
            return MAV_RESULT_ACCEPTED
        if not force:
            reason = self._arming_check(t_us)
            if reason:
                self._event(f"Arming denied: {reason}")
                return MAV_RESULT_TEMPORARILY_REJECTED
        self.armed = True
        self.terminated = False
        self._arm_t_us = t_us
        self._taken_off = False
        self._flying = not self.land_detector.landed
        self._ramp_start_us = None
        self._landed_since_us = None
        if self.land_detector.landed:
            self.home_ned_m = np.array(self._pos, dtype=float)
        self._mode_entry = None
        self._event("Armed by external command" if not force else "Armed by external command (forced)")
        return MAV_RESULT_ACCEPTED

    def start_airborne(self, t_us: int) -> None:
        """A scenario that starts in flight (``VehicleCore(initial_state=...)``): armed, taken off and flying
        in HOLD, as if it had flown there (no preflight auto-disarm, no takeoff ramp)."""
        self.t_us = t_us
        self.armed = True
        self._arm_t_us = t_us
        self._taken_off = True
        self._flying = True
        self._landed_since_us = None
        self.land_detector.landed = False
        self.user_mode = AUTO_LOITER
        self._mode_entry = None
        self._event("Armed in flight at the scenario's initial state (held until it leaves Hold)")

    def _arming_check(self, t_us: int) -> str:
        if t_us < PREFLIGHT_DELAY_US:
            return "system not ready (preflight checks)"
        mode = self.user_mode
        if mode[0] in _MANUAL_MAINS:
            return "no manual control input"
        if mode == OFFBOARD and not self.offboard_fresh(t_us):
            return "offboard signal lost"
        if mode in (AUTO_LAND, AUTO_RTL):
            return f"mode {mode_name(*mode)} not suitable for arming"
        return ""

    def disarm(self, t_us: int, force: bool = False, reason: str = "external command") -> int:
        self.t_us = t_us
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if not force and not self.land_detector.landed:
            self._event("Disarming denied: not landed")
            return MAV_RESULT_TEMPORARILY_REJECTED  # PX4 answers every denied (dis)arming so
        self._do_disarm(f"Disarmed by {reason}")
        return MAV_RESULT_ACCEPTED

    def _do_disarm(self, text: str) -> None:
        self.armed = False
        self._flying = False
        if self.failsafe_mode is not None:
            self.failsafe_mode = None
            self.failsafe_reason = ""
        self._mode_entry = None
        self._event(text)

    def set_mode(self, t_us: int, main_mode: int, sub_mode: int = 0) -> int:
        self.t_us = t_us
        main_mode = int(main_mode)
        sub_mode = int(sub_mode)
        if main_mode == MAIN_AUTO:
            if sub_mode == 0:
                sub_mode = SUB_AUTO_MISSION  # PX4: AUTO without a sub mode is Mission
            if sub_mode not in _VALID_AUTO_SUBS or sub_mode == SUB_AUTO_READY:
                self._event("Unsupported auto mode")
                return MAV_RESULT_TEMPORARILY_REJECTED  # PX4: TRANSITION_DENIED
        elif main_mode in _MANUAL_MAINS or main_mode == MAIN_OFFBOARD:
            if main_mode != MAIN_POSCTL or sub_mode not in (0, 1):
                sub_mode = 0
        else:
            # PX4 acks an unknown main mode ACCEPTED and changes nothing; we refuse it explicitly
            return MAV_RESULT_DENIED
        mode = (main_mode, sub_mode)
        if self.armed:
            if mode[0] in _MANUAL_MAINS:
                self._event(f"Switching to {mode_name(*mode)} is currently not possible: no manual control input")
                return MAV_RESULT_TEMPORARILY_REJECTED
            if mode == OFFBOARD and not self.offboard_fresh(t_us):
                self._event("Switching to Offboard is currently not possible: no offboard signal")
                return MAV_RESULT_TEMPORARILY_REJECTED
        if mode == AUTO_TAKEOFF and self._takeoff_alt_m is None:
            self._takeoff_alt_m = self.params.value("MIS_TAKEOFF_ALT")
        if self.failsafe_mode is not None:
            self._event(f"Failsafe cleared by user mode switch to {mode_name(*mode)}")
            self.failsafe_mode = None
            self.failsafe_reason = ""
        if mode != self.user_mode:
            self.user_mode = mode
            self._mode_entry = None
        return MAV_RESULT_ACCEPTED

    def takeoff(self, t_us: int, alt_m: float | None = None) -> int:
        """NAV_TAKEOFF: switch to AUTO_TAKEOFF with ``alt_m`` above home (None/NaN: MIS_TAKEOFF_ALT)."""
        if alt_m is None or not math.isfinite(alt_m):
            alt = self.params.value("MIS_TAKEOFF_ALT")
        else:
            alt = float(alt_m)
            if alt <= 0.0:
                return MAV_RESULT_DENIED
        self._takeoff_alt_m = alt
        res = self.set_mode(t_us, *AUTO_TAKEOFF)
        self._mode_entry = None
        return res

    def land(self, t_us: int) -> int:
        return self.set_mode(t_us, *AUTO_LAND)

    # ------------------------------------------------------------------------------------------ update

    def update(
        self,
        t_us: int,
        pos_ned_m: Sequence[float],
        vel_ned_m_s: Sequence[float],
        yaw_rad: float,
        rates_frd_rad_s: Sequence[float],
    ) -> Directive:
        """One control period: land detector, timers, failsafes, then the setpoint for the controllers
        (the estimate as plain sequences: lists are cheapest)."""
        self.t_us = t_us
        self._pos = pos_ned_m
        self._vel = vel_ned_m_s
        self._yaw = yaw_rad
        p = self.params
        landed = self.land_detector.update(
            t_us, self.armed, vel_ned_m_s, rates_frd_rad_s, self._last_thrust, p, self._in_descend
        )

        if self.armed:
            if not landed:
                self._taken_off = True
                self._landed_since_us = None
            elif self._landed_since_us is None:
                self._landed_since_us = t_us
            if landed and self._flying and self._taken_off:
                self._flying = False
                self._event("Landing detected")
            # auto disarm
            if landed and self._landed_since_us is not None:
                if self._taken_off:
                    t_dis = p.value("COM_DISARM_LAND")
                    if t_dis > 0 and t_us - self._landed_since_us >= t_dis * 1e6:
                        self._do_disarm("Disarmed by auto disarm on land")
                else:
                    t_dis = p.value("COM_DISARM_PRFLT")
                    if t_dis > 0 and t_us - self._arm_t_us >= t_dis * 1e6:
                        self._do_disarm("Disarmed by auto preflight disarming")

        # offboard loss failsafe and recovery
        if self.armed and self.user_mode == OFFBOARD:
            fresh = self.offboard_fresh(t_us)
            if not fresh and self.failsafe_mode is None:
                self._offboard_lost()
            elif fresh and self.failsafe_reason == "offboard":
                self.failsafe_mode = None
                self.failsafe_reason = ""
                self._mode_entry = None
                self._event("Failsafe: offboard regained, back to Offboard")

        d = self._directive(t_us)
        kind = d.kind
        self._in_descend = bool(
            kind == "position" and d.vel_ned_m_s is not None and d.vel_ned_m_s[2] >= 0.9 * p.values["MPC_LAND_SPEED"]
        )
        if kind == "position":
            pass
        elif kind == "attitude" or kind == "rates":
            self._last_thrust = d.thrust_norm
        elif kind == "actuator" and d.u_norm is not None:
            if d is not self._thrust_src:  # once per actuator directive
                self._thrust_src = d
                self._thrust_mean = mean_as_numpy(d.u_norm)
            self._last_thrust = self._thrust_mean
        else:
            self._last_thrust = 0.0
        return d

    def report_thrust(self, thrust_norm: float) -> None:
        """The collective thrust the position controller produced (for the land detector)."""
        self._last_thrust = float(thrust_norm)

    def _offboard_lost(self) -> None:
        act = int(self.params.value("COM_OBL_RC_ACT"))
        if act in (0, 1, 2, 3):
            mode, name = AUTO_RTL, "RTL"  # Position / Altitude / Manual need RC: PX4 falls back to Return
        elif act == 4:
            mode, name = AUTO_LAND, "Land"
        elif act == 5:
            mode, name = AUTO_LOITER, "Hold"
        elif act == 6:
            self._event("Failsafe: offboard lost, Terminate")
            self.terminated = True
            self._do_disarm("Disarmed by flight termination")
            return
        elif act == 7:
            self._event("Failsafe: offboard lost, Disarm")
            self._do_disarm("Disarmed by failsafe")
            return
        else:
            mode, name = AUTO_RTL, "RTL"
        self.failsafe_mode = mode
        self.failsafe_reason = "offboard"
        self._mode_entry = None
        self._event(f"Failsafe: offboard lost, {name}")

    # ------------------------------------------------------------------------------------- flight tasks

    def _enter(self, mode: tuple[int, int]) -> None:
        self._mode_entry = mode
        self._hold_ned_m = np.array(self._pos, dtype=float)
        self._hold_yaw = self._yaw
        self._reposition = False
        self._loiter_vel_xy = math.nan
        if mode == AUTO_MISSION and self.mission is not None:
            self.mission.restart_if_finished()
        if mode == AUTO_TAKEOFF:
            alt = self._takeoff_alt_m if self._takeoff_alt_m is not None else self.params.value("MIS_TAKEOFF_ALT")
            self._takeoff_target_ned_m = np.array([self._pos[0], self._pos[1], self.home_ned_m[2] - alt])
        if mode == AUTO_RTL:
            self._rtl_phase = 0
            dist = math.hypot(self._pos[0] - self.home_ned_m[0], self._pos[1] - self.home_ned_m[1])
            cur_alt = self.home_ned_m[2] - self._pos[2]
            cone = dist * math.tan(math.radians(self.params.value("RTL_CONE_ANG")))
            self._rtl_alt_m = max(cur_alt, min(self.params.value("RTL_RETURN_ALT"), cone))

    def _ground_idle_or_takeoff(self, t_us: int, d: Directive, wants_climb: bool) -> Directive:
        """PX4's takeoff handling for position-controlled setpoints."""
        p = self.params
        if not self._flying:
            spooled = t_us - self._arm_t_us >= p.value("MPC_SPOOLUP_TIME") * 1e6
            if not (spooled and wants_climb):
                return Directive(kind="off", reset_integrators=True)
            self._flying = True
            self._ramp_start_us = t_us
            self._event("Takeoff detected")
        if self._ramp_start_us is not None:
            ramp_t = p.value("MPC_TKO_RAMP_T")
            frac = 1.0 if ramp_t <= 0 else (t_us - self._ramp_start_us) / (ramp_t * 1e6)
            if frac >= 1.0:
                self._ramp_start_us = None
            else:
                lim = max(frac, 0.05) * p.value("MPC_TKO_SPEED")
                if not math.isfinite(d.vel_max_up_m_s) or d.vel_max_up_m_s > lim:
                    d.vel_max_up_m_s = lim
        return d

    def _wants_climb(self, d: Directive) -> bool:
        if d.pos_ned_m is not None and d.pos_ned_m[2] < self._pos[2] - 0.2:
            return True
        if d.vel_ned_m_s is not None and d.vel_ned_m_s[2] < -0.1 * self.params.value("MPC_TKO_SPEED"):
            return True
        return bool(d.acc_ned_m_s2 is not None and d.acc_ned_m_s2[2] < -0.5)

    def _directive(self, t_us: int) -> Directive:
        if not self.armed:
            return Directive(kind="off", reset_integrators=True)
        mode = self.nav_mode
        if self._mode_entry != mode:
            self._enter(mode)
        p = self.params

        if mode == OFFBOARD and self.offboard is not None:
            return self._offboard_directive(t_us, self.offboard)

        if mode == AUTO_TAKEOFF:
            tgt = self._takeoff_target_ned_m
            d = Directive(kind="position", pos_ned_m=tgt.copy(), yaw_rad=self._hold_yaw, vel_max_up_m_s=p.value("MPC_TKO_SPEED"))
            d = self._ground_idle_or_takeoff(t_us, d, True)
            if d.kind == "position" and abs(self._pos[2] - tgt[2]) < max(0.05, 0.1 * abs(tgt[2] - self.home_ned_m[2])):
                self._event("Takeoff complete, holding")
                self.user_mode = AUTO_LOITER
                self._takeoff_alt_m = None
                self._mode_entry = AUTO_LOITER
                self._hold_ned_m = tgt.copy()
            return d

        if mode == AUTO_LAND:
            return self._land_directive(t_us, self._hold_ned_m)

        if mode == AUTO_RTL:
            return self._rtl_directive(t_us)

        if mode == AUTO_MISSION and self.mission is not None and self.mission.items:
            return self._mission_directive(t_us, self.mission)

        if mode == ORBIT and self.orbit is not None and self._flying:
            return self._orbit_directive(self.orbit)

        # AUTO_LOITER (a reposition target or the entry point), AUTO_MISSION without a mission: hold;
        # manual modes when force-armed (no sticks: hold)
        d = Directive(kind="position", pos_ned_m=self._hold_ned_m.copy(), yaw_rad=self._hold_yaw,
                      vel_max_xy_m_s=self._loiter_vel_xy)
        if not self._flying:
            if self._reposition:  # PX4: a reposition target above the vehicle takes it off
                return self._ground_idle_or_takeoff(t_us, d, self._wants_climb(d))
            if self.land_detector.landed:
                return Directive(kind="off", reset_integrators=True)
        return d

    # ------------------------------------------------------------------ mission, reposition, orbit

    def set_mission(self, mission: MissionExecutor | None) -> None:
        """A new mission (uploaded or cleared).  Flown from its current item when in AUTO_MISSION."""
        self.mission = mission

    def reposition(self, t_us: int, pos_ned_m: Sequence[float], speed_m_s: float = math.nan,
                   yaw_rad: float = math.nan, change_mode: bool = True) -> int:
        """MAV_CMD_DO_REPOSITION as PX4: go to ``pos_ned_m`` (NaN components: keep the current one) and hold
        there in AUTO_LOITER, at ``speed_m_s`` (NaN or <= 0: MPC_XY_CRUISE), yaw ``yaw_rad`` (NaN: keep).
        Without ``change_mode`` it only applies when already in Hold (PX4: bit 0 of param2)."""
        self.t_us = t_us
        if not self.armed:
            self._event("Reposition denied: not armed")
            return MAV_RESULT_TEMPORARILY_REJECTED
        if self.failsafe_mode is not None:
            self._event("Reposition denied: failsafe active")
            return MAV_RESULT_TEMPORARILY_REJECTED
        if not change_mode and self.nav_mode != AUTO_LOITER:
            return MAV_RESULT_ACCEPTED  # PX4: the target is taken only in Hold
        base = self._hold_ned_m if (self.nav_mode == AUTO_LOITER and self._reposition) else np.array(self._pos)
        tgt = np.array([float(v) if math.isfinite(v) else float(base[i]) for i, v in enumerate(pos_ned_m)])
        self.user_mode = AUTO_LOITER
        self._mode_entry = AUTO_LOITER
        self._hold_ned_m = tgt
        self._hold_yaw = float(yaw_rad) if math.isfinite(yaw_rad) else self._yaw
        self._reposition = True
        self._loiter_vel_xy = speed_m_s if math.isfinite(speed_m_s) and speed_m_s > 0 else min(
            self.params.value("MPC_XY_CRUISE"), self.params.value("MPC_XY_VEL_MAX"))
        self.orbit = None
        return MAV_RESULT_ACCEPTED

    def start_orbit(self, t_us: int, center_ne_m: Sequence[float], down_m: float, radius_m: float,
                    speed_m_s: float, yaw_behaviour: int) -> int:
        """MAV_CMD_DO_ORBIT as PX4: switch to Orbit about ``center_ne_m`` (NaN: the current position, or the
        current centre when already orbiting) at ``down_m`` (NaN: the current altitude)."""
        self.t_us = t_us
        if not self.armed or not self._flying:
            self._event("Orbit denied: not flying")
            return MAV_RESULT_TEMPORARILY_REJECTED
        if self.failsafe_mode is not None:
            return MAV_RESULT_TEMPORARILY_REJECTED
        cur = self.orbit if self.nav_mode == ORBIT else None
        cn, ce = float(center_ne_m[0]), float(center_ne_m[1])
        if not (math.isfinite(cn) and math.isfinite(ce)):
            cn, ce = (cur.center_n_m, cur.center_e_m) if cur else (float(self._pos[0]), float(self._pos[1]))
        dn = float(down_m) if math.isfinite(down_m) else (cur.down_m if cur else float(self._pos[2]))
        if not math.isfinite(radius_m):
            radius_m = cur.radius_m if cur else RADIUS_MIN_M
        r = math.copysign(min(max(abs(radius_m), RADIUS_MIN_M), RADIUS_MAX_M), radius_m)
        if not math.isfinite(speed_m_s):
            speed_m_s = cur.speed_m_s if cur else 1.0  # PX4's default orbit speed, 1 m/s
        yb = int(yaw_behaviour) if math.isfinite(yaw_behaviour) and 0 <= yaw_behaviour <= 4 else 0
        self.orbit = Orbit(cn, ce, dn, r, float(speed_m_s), yb, self._yaw)
        self.user_mode = ORBIT
        self._mode_entry = ORBIT
        self._reposition = False
        return MAV_RESULT_ACCEPTED

    def _orbit_directive(self, orbit: Orbit) -> Directive:
        p = self.params
        acc = p.values.get("MPC_ACC_HOR", 3.0)
        sp = orbit.step(self._pos, self._yaw, acc, p.value("MPC_XY_VEL_MAX"),
                        min(p.value("MPC_XY_CRUISE"), p.value("MPC_XY_VEL_MAX")))
        return Directive(
            kind="position",
            pos_ned_m=np.array(sp.pos_ned_m),
            vel_ned_m_s=None if sp.vel_ned_m_s is None else np.array(sp.vel_ned_m_s),
            acc_ned_m_s2=None if sp.acc_ned_m_s2 is None else np.array(sp.acc_ned_m_s2),
            yaw_rad=sp.yaw_rad,
            vel_max_xy_m_s=sp.vel_max_xy_m_s,
        )

    def _mission_directive(self, t_us: int, mission: MissionExecutor) -> Directive:
        p = self.params
        mission.cruise_m_s = min(p.value("MPC_XY_CRUISE"), p.value("MPC_XY_VEL_MAX"))
        mission.takeoff_alt_m = p.value("MIS_TAKEOFF_ALT")
        if "NAV_ACC_RAD" in p:
            mission.acc_rad_m = p.value("NAV_ACC_RAD")
        if "NAV_MC_ALT_RAD" in p:
            mission.alt_rad_m = p.value("NAV_MC_ALT_RAD")
        sp: NavSetpoint = mission.step(t_us, self._pos, self._flying, self.land_detector.landed,
                                       float(self.home_ned_m[2]), self._yaw)
        if sp.kind == "rtl":
            self._event("Mission: return to launch")
            self.user_mode = AUTO_RTL
            return self._directive(t_us)
        if sp.kind == "land":
            xy = np.array([sp.pos_ned_m[0], sp.pos_ned_m[1], math.nan])
            if math.isfinite(sp.yaw_rad):
                self._hold_yaw = sp.yaw_rad
            return self._land_directive(t_us, xy)
        if sp.kind == "hold" and not self._flying:
            return Directive(kind="off", reset_integrators=True)
        if math.isfinite(sp.yaw_rad):
            self._hold_yaw = sp.yaw_rad
        d = Directive(kind="position", pos_ned_m=np.array(sp.pos_ned_m), yaw_rad=self._hold_yaw,
                      vel_max_xy_m_s=sp.vel_max_xy_m_s)
        if sp.climb:
            d.vel_max_up_m_s = p.value("MPC_TKO_SPEED")
        if not self._flying:
            return self._ground_idle_or_takeoff(t_us, d, self._wants_climb(d))
        return d

    def _offboard_directive(self, t_us: int, sp: OffboardSetpoint) -> Directive:
        """The directive of an offboard setpoint.  Made once per setpoint object: while the same setpoint
        stays current (restamped) and the vehicle flies with its takeoff ramp done, the same Directive is
        returned again (nothing in it could differ)."""
        cached = self._ob_directive
        if sp.kind == "position":
            if cached is not None and sp is self._ob_src and self._flying and self._ramp_start_us is None:
                return cached
            d = Directive(
                kind="position",
                pos_ned_m=sp.pos_ned_m,
                vel_ned_m_s=sp.vel_ned_m_s,
                acc_ned_m_s2=sp.acc_ned_m_s2,
                yaw_rad=sp.yaw_rad,
                yaw_rate_rad_s=sp.yaw_rate_rad_s,
            )
            d = self._ground_idle_or_takeoff(t_us, d, self._flying or self._wants_climb(d))
            if d.kind == "position" and self._flying and self._ramp_start_us is None:
                self._ob_src, self._ob_directive = sp, d  # not modified by the (finished) ramp
            else:
                self._ob_src = self._ob_directive = None
            return d
        self._flying = True
        self._ramp_start_us = None
        if cached is not None and sp is self._ob_src:
            return cached
        if sp.kind == "attitude":
            d = Directive(kind="attitude", q_frd2ned=sp.q_frd2ned, thrust_norm=sp.thrust_norm, yaw_rate_rad_s=sp.yaw_rate_rad_s)
        elif sp.kind == "rates":
            d = Directive(kind="rates", rates_frd_rad_s=sp.rates_frd_rad_s, thrust_norm=sp.thrust_norm)
        else:
            d = Directive(kind="actuator", u_norm=sp.u_norm)
        self._ob_src, self._ob_directive = sp, d
        return d

    def _land_directive(self, t_us: int, xy_ned_m: np.ndarray) -> Directive:
        if self.land_detector.landed or not self._flying:
            self._flying = False
            return Directive(kind="off", reset_integrators=True)
        v = self.params.value("MPC_LAND_SPEED")
        return Directive(
            kind="position",
            pos_ned_m=np.array([xy_ned_m[0], xy_ned_m[1], np.nan]),
            vel_ned_m_s=np.array([np.nan, np.nan, v]),
            yaw_rad=self._hold_yaw,
            vel_max_dn_m_s=v,
        )

    def _rtl_directive(self, t_us: int) -> Directive:
        p = self.params
        home = self.home_ned_m
        z_ret = home[2] - self._rtl_alt_m
        if self._rtl_phase == 0:  # climb
            if not self._flying:
                self._rtl_phase = 2
            elif self._pos[2] <= z_ret + 0.1:
                self._rtl_phase = 1
            else:
                return Directive(kind="position", pos_ned_m=np.array([self._hold_ned_m[0], self._hold_ned_m[1], z_ret]), yaw_rad=self._hold_yaw)
        if self._rtl_phase == 1:  # return
            if math.hypot(self._pos[0] - home[0], self._pos[1] - home[1]) < 0.2:
                self._rtl_phase = 2
                self._event("RTL: land at home")
            else:
                return Directive(
                    kind="position",
                    pos_ned_m=np.array([home[0], home[1], z_ret]),
                    yaw_rad=self._hold_yaw,
                    vel_max_xy_m_s=min(p.value("MPC_XY_CRUISE"), p.value("MPC_XY_VEL_MAX")),
                )
        return self._land_directive(t_us, home)
