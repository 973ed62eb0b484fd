"""Estimator template: copy this file to add an estimator (register it in ``estimation/__init__.py``, or
from a package of your own through the ``flightsvc.estimators`` entry-point group; then add its test).

An estimator has the :class:`flightsvc.estimation.base.Estimator` shape and is built by a factory
``(profile, **params)``; ``PARAMS`` declares the spec keys (``estimator_template:alpha=0.5``).

This one is an alpha-beta filter on the mocap position (constant-velocity model), per pose:

    x_pred = x + v dt,   r = z - x_pred,   x = x_pred + alpha r,   v = v + (beta / dt) r

and ``estimate(t_us)`` predicts the position to ``t_us`` (x + v (t - t_pose)); attitude and rates are the
pose's own.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware_profiles.specs import Param

from .base import EstimatorHealth, VehicleState, finite


class AlphaBeta:
    """Alpha-beta position filter (the estimator template)."""

    name = "estimator_template"
    PARAMS = (
        Param("alpha", float, 0.6, "", "position correction gain (0, 1]", low=0.0),
        Param("beta", float, 0.2, "", "velocity correction gain (0, 2)", low=0.0),
        Param("stale_after_us", int, 200_000, "us", "pose age counted stale", low=0),
    )

    def __init__(self, profile: Any = None, *, alpha: float = 0.6, beta: float = 0.2,
                 stale_after_us: int = 200_000) -> None:
        if not (0.0 < alpha <= 1.0 and 0.0 < beta < 2.0):
            raise ValueError(f"estimator_template: need 0 < alpha <= 1 and 0 < beta < 2, got {alpha}, {beta}")
        self.alpha, self.beta, self.stale_after_us = float(alpha), float(beta), int(stale_after_us)
        self.reset()

    def reset(self) -> None:
        self._t_us = -1  # time of the last fused pose
        self._x = np.zeros(3)
        self._v = np.zeros(3)
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._w = np.zeros(3)
        self._n_pose = self._n_imu = self._n_rej = self._n_late = 0
        self._now_us = 0

    def on_pose(self, t_us: int, pos_ned_m: np.ndarray, q_frd2ned: np.ndarray,
                vel_ned_m_s: np.ndarray | None = None, rates_frd_rad_s: np.ndarray | None = None) -> None:
        if not finite(pos_ned_m, q_frd2ned, vel_ned_m_s, rates_frd_rad_s):
            self._n_rej += 1
            return
        t_us = int(t_us)
        self._now_us = max(self._now_us, t_us)
        z = np.asarray(pos_ned_m, float)
        if self._t_us < 0:  # first pose: take it as it is
            self._x = z.copy()
        elif t_us <= self._t_us:
            self._n_late += 1  # this simple filter drops late poses
            return
        else:
            dt = (t_us - self._t_us) * 1e-6
            x_pred = self._x + self._v * dt
            r = z - x_pred
            self._x = x_pred + self.alpha * r
            self._v = self._v + (self.beta / dt) * r
        self._q = np.asarray(q_frd2ned, float).copy()
        self._w = np.zeros(3) if rates_frd_rad_s is None else np.asarray(rates_frd_rad_s, float).copy()
        self._t_us = t_us
        self._n_pose += 1

    def on_imu(self, t_us: int, accel_frd_m_s2: np.ndarray, gyro_frd_rad_s: np.ndarray) -> None:
        self._now_us = max(self._now_us, int(t_us))
        self._n_imu += 1  # unused by this filter

    def on_command(self, t_us: int, acc_cmd_ned_m_s2: np.ndarray | None,
                   ang_acc_cmd_frd_rad_s2: np.ndarray | None) -> None:
        return None

    def estimate(self, t_us: int) -> VehicleState | None:
        if self._t_us < 0:
            return None
        t_us = int(t_us)
        self._now_us = max(self._now_us, t_us)
        dt = max(0, t_us - self._t_us) * 1e-6
        return VehicleState(t_us, self._x + self._v * dt, self._v.copy(), self._q.copy(), self._w.copy())

    def health(self) -> EstimatorHealth:
        age = self._now_us - self._t_us if self._t_us >= 0 else 0
        ok = self._t_us >= 0 and age <= self.stale_after_us
        return EstimatorHealth(ok, age, self._n_pose, self._n_imu, self._n_late, self._n_rej)

    def internals(self) -> Mapping[str, Any]:
        return {"vel_ned_m_s": self._v.tolist()}

    def config(self) -> Mapping[str, Any]:
        return {"name": self.name, "alpha": self.alpha, "beta": self.beta, "stale_after_us": self.stale_after_us}
