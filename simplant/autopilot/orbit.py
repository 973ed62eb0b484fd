"""PX4's multicopter Orbit flight task (``FlightTaskOrbit``, entered by MAV_CMD_DO_ORBIT), pure.

PX4 v1.17 (``src/modules/flight_mode_manager/tasks/Orbit``): a circle of ``radius_m`` about a centre at a
fixed altitude, flown at a tangential speed ``speed_m_s`` (positive radius or speed: clockwise seen from
above, negative: counter-clockwise), the speed limited so the centripetal acceleration stays within
``MPC_ACC_HOR`` (``v <= sqrt(a r)``) and to ``MPC_XY_VEL_MAX``; radius within [1, ``MC_ORBIT_RAD_MAX``
(1000 m)].  Far from the circle (more than 3 m off the radius, PX4's approach check) it first flies
straight to the nearest point of the circle at the cruise speed (``_in_circle_approach``), then circles:
position setpoint on the circle, tangential velocity and centripetal acceleration as feed-forward.
Yaw behaviours (ORBIT_YAW_BEHAVIOUR): 0 front to the centre, 1 hold the initial heading, 2 uncontrolled
(kept), 3 front tangent to the circle, 4 RC-controlled (no RC here: as 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

RADIUS_MIN_M = 1.0
RADIUS_MAX_M = 1000.0
APPROACH_M = 3.0
"""Farther than this from the circle: fly to it first."""


@dataclass(slots=True)
class OrbitSetpoint:
    pos_ned_m: tuple[float, float, float]
    vel_ned_m_s: tuple[float, float, float] | None
    acc_ned_m_s2: tuple[float, float, float] | None
    yaw_rad: float
    vel_max_xy_m_s: float
    approaching: bool


@dataclass
class Orbit:
    """One orbit: centre (NED, m), signed radius and speed (sign: direction), altitude (NED down)."""

    center_n_m: float
    center_e_m: float
    down_m: float
    radius_m: float
    speed_m_s: float
    yaw_behaviour: int = 0
    initial_yaw_rad: float = 0.0

    @property
    def clockwise(self) -> bool:
        return (self.radius_m >= 0.0) == (self.speed_m_s >= 0.0)

    @property
    def r_m(self) -> float:
        return abs(self.radius_m)

    def limited_speed(self, acc_hor_m_s2: float, vel_max_m_s: float) -> float:
        """|speed| after PX4's limits (centripetal acceleration and the horizontal speed limit)."""
        return min(abs(self.speed_m_s), math.sqrt(max(acc_hor_m_s2, 0.0) * self.r_m), vel_max_m_s)

    def step(self, pos_ned_m, yaw_rad: float, acc_hor_m_s2: float, vel_max_m_s: float,
             cruise_m_s: float) -> OrbitSetpoint:
        px, py = float(pos_ned_m[0]), float(pos_ned_m[1])
        dx, dy = px - self.center_n_m, py - self.center_e_m
        dist = math.hypot(dx, dy)
        r = self.r_m
        if dist < 1e-6:
            ux, uy = 1.0, 0.0
        else:
            ux, uy = dx / dist, dy / dist
        on = (self.center_n_m + r * ux, self.center_e_m + r * uy, self.down_m)
        # tangent: clockwise seen from above in NED (north x, east y) turns north -> east
        s = 1.0 if self.clockwise else -1.0
        tx, ty = -uy * s, ux * s
        b = self.yaw_behaviour
        if b == 0:
            yaw = math.atan2(-uy, -ux)
        elif b == 3:
            yaw = math.atan2(ty, tx)
        elif b == 2:
            yaw = yaw_rad
        else:
            yaw = self.initial_yaw_rad
        if abs(dist - r) > APPROACH_M:
            return OrbitSetpoint(on, None, None, yaw, cruise_m_s, True)
        v = self.limited_speed(acc_hor_m_s2, vel_max_m_s)
        a = v * v / r
        return OrbitSetpoint(on, (v * tx, v * ty, 0.0), (-a * ux, -a * uy, 0.0), yaw, math.nan, False)


__all__ = ["APPROACH_M", "RADIUS_MAX_M", "RADIUS_MIN_M", "Orbit", "OrbitSetpoint"]
