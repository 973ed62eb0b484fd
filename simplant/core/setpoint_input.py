"""The offboard setpoint inputs of :class:`~simplant.core.vehicle.VehicleCore` (a part of the class): position /
velocity / acceleration, attitude + thrust, rates + thrust and direct motor commands, each checked
(:mod:`simplant.autopilot.setpoints`) and handed to the commander as an ``OffboardSetpoint`` stamped ``t_us``;
a refused one is counted (``rejected_setpoints``, the reason in ``last_setpoint_error``).
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING

import numpy as np

from firmware_profiles.frames import euler_to_quat, rotate_frd2ned, yaw_from_quat
from simplant.autopilot import setpoints as spv
from simplant.autopilot.commander import OffboardSetpoint
from simplant.autopilot.setpoints import SetpointError

if TYPE_CHECKING:
    from simplant.autopilot.commander import Commander

_NAN3L = [math.nan, math.nan, math.nan]
_POS_SP_KEY = struct.Struct("<11d")
"""Exact identity of a LOCAL_NED position setpoint (pos, vel, acc, yaw, yaw rate; NaN = not given)."""


class SetpointInput:
    """The setpoint part of VehicleCore (which provides the state below)."""

    # provided by VehicleCore
    t_us: int
    n_rotors: int
    commander: Commander
    rejected_setpoints: int
    last_setpoint_error: str
    _pos_sp_key: bytes | None
    _pos_sp: OffboardSetpoint | None
    _est_pos: np.ndarray
    _est_q: np.ndarray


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
