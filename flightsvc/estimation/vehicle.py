"""``vehicle``: use the vehicle's own estimate from telemetry as it is (the behaviour before issue 5)."""

from __future__ import annotations

from collections.abc import Mapping
from math import isfinite as _isfinite
from typing import Any

import numpy as np

from flightsvc.control.base import VehicleState

from .base import EstimatorHealth, finite, make_state

_ZERO3 = (0.0, 0.0, 0.0)


class VehicleEstimator:
    """Pass-through of the newest pose (older arrivals are ignored, as they carry no new information)."""

    name = "vehicle"

    def __init__(self, stale_after_us: int = 200_000) -> None:
        self.stale_after_us = int(stale_after_us)
        self.reset()

    def reset(self) -> None:
        self._state: VehicleState | None = None
        self._n_pose = 0
        self._n_imu = 0
        self._n_late = 0
        self._n_rej = 0
        self._last_t_us = -1
        self._now_us = 0

    def on_pose(self, t_us: int, pos_ned_m: np.ndarray, q_frd2ned: np.ndarray,
                vel_ned_m_s: np.ndarray | None = None, rates_frd_rad_s: np.ndarray | None = None) -> None:
        t_us = self._accept(t_us, finite(pos_ned_m, q_frd2ned, vel_ned_m_s, rates_frd_rad_s))
        if t_us < 0:
            return
        prev = self._state
        vel = np.array(vel_ned_m_s, float) if vel_ned_m_s is not None else (
            prev.vel_ned_m_s if prev is not None else np.zeros(3))
        rates = np.array(rates_frd_rad_s, float) if rates_frd_rad_s is not None else (
            prev.rates_frd_rad_s if prev is not None else np.zeros(3))
        # the state is built once per pose (estimate returns it as it is): the arrays are the estimator's
        # own copies, never changed afterwards
        self._state = make_state(t_us, np.array(pos_ned_m, float), vel, np.array(q_frd2ned, float), rates,
                                 np.zeros(3))
        self._last_t_us = t_us
        self._n_pose += 1

    def _accept(self, t_us: int, finite_values: bool) -> int:
        """The pose's time if it is used, else -1 (non-finite: rejected; older than the last: late)."""
        if not finite_values:
            self._n_rej += 1
            return -1
        t_us = int(t_us)
        if t_us > self._now_us:
            self._now_us = t_us
        if t_us < self._last_t_us:
            self._n_late += 1
            return -1
        return t_us

    def on_pose_values(self, t_us: int, values: tuple[float, ...]) -> None:
        """:meth:`on_pose` for plain floats (the runner's lockstep hot path: the values as unpacked from
        LOCAL_POSITION_NED / ATTITUDE_QUATERNION): ``values`` = pos_ned_m (3), vel_ned_m_s (3), q_frd2ned (4),
        rates_frd_rad_s (3).  The same state; its arrays are views of one new array (never changed after)."""
        # NaN or inf somewhere makes the sum non-finite (a sum of float32-range values cannot overflow)
        t_us = self._accept(t_us, _isfinite(sum(values)))
        if t_us < 0:
            return
        a = np.array(values + _ZERO3)
        self._state = make_state(t_us, a[0:3], a[3:6], a[6:10], a[10:13], a[13:16])
        self._last_t_us = t_us
        self._n_pose += 1

    def on_imu(self, t_us: int, accel_frd_m_s2: np.ndarray, gyro_frd_rad_s: np.ndarray) -> None:
        t_us = int(t_us)
        if t_us > self._now_us:
            self._now_us = t_us
        self._n_imu += 1

    def on_command(self, t_us: int, acc_cmd_ned_m_s2: np.ndarray | None,
                   ang_acc_cmd_frd_rad_s2: np.ndarray | None) -> None:
        return None

    def estimate(self, t_us: int) -> VehicleState | None:
        t_us = int(t_us)
        if t_us > self._now_us:
            self._now_us = t_us
        return self._state

    def health(self) -> EstimatorHealth:
        if self._state is None:
            return EstimatorHealth(False, 0, 0, self._n_imu, self._n_late, self._n_rej, "no pose yet")
        age = max(0, self._now_us - self._state.t_us)
        return EstimatorHealth(age <= self.stale_after_us, age, self._n_pose, self._n_imu, self._n_late,
                               self._n_rej)

    def internals(self) -> Mapping[str, Any]:
        return {}

    def config(self) -> Mapping[str, Any]:
        return {"name": self.name, "stale_after_us": self.stale_after_us}
