"""Thrust-stand mode of ``simplant serve --thrust-stand``: the vehicle clamped on a load cell.

The same clamp trick as :class:`simplant.stand.ThrustStand`, inside the server's :class:`VehicleCore`: an
external downward force far above the vehicle's maximum thrust (``10 x max total thrust + 10 N``, world
NED) so that the ground contact holds the airframe at ``z = 0`` while the real motor model (lag, true
thrust curve, saturation) runs with whatever the autopilot commands.  The "load cell" reads the sum of the
rotor thrusts (``k_f w_i^2`` from the true rotor speeds) plus white Gaussian noise of 0.2 % of the
vehicle's full-scale total thrust (a typical strain-gauge cell, the same default as ``ThrustStand``) from
its own seeded generator (``--seed``), one draw per reading.

The clamp holds the vertical axis; the stand is meant for equal commands on every motor (the
identification sweep), which put no roll/pitch torque on a symmetric airframe.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

LOAD_CELL_NOISE_FRAC = 0.002
"""Load-cell noise (1 sigma) as a fraction of the vehicle's maximum total thrust."""
STAND_VALUE_NAME = "STAND_N"
"""NAMED_VALUE_FLOAT name of the load-cell reading (newtons)."""


class StandClamp:
    """Disturbance holding the vehicle down: a constant force along +z (NED, down), no torque, no wind."""

    name = "thrust_stand_clamp"

    def __init__(self, max_total_thrust_n: float) -> None:
        if not (math.isfinite(max_total_thrust_n) and max_total_thrust_n > 0.0):
            raise ValueError(f"thrust stand: max total thrust must be finite and > 0, got {max_total_thrust_n!r}")
        self.force_down_n = 10.0 * float(max_total_thrust_n) + 10.0
        self._k = -1
        self._f = np.zeros((0, 3))
        self._z = np.zeros((0, 3))

    def sample(self, t0_us: Any, dt_us: Any, k: int, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if k != self._k:
            self._k = k
            self._f = np.zeros((k, 3))
            self._f[:, 2] = self.force_down_n
            self._z = np.zeros((k, 3))
        return self._f, self._z, self._z


class LoadCell:
    """Measured total rotor thrust (N) of a core on the stand, with seeded noise."""

    def __init__(self, core: Any, profile: Any, seed: int = 0, noise_n: float | None = None) -> None:
        self.core = core
        self.kf = float(profile.plant.motor.thrust_coefficient_n_s2)
        max_total = float(profile.vehicle.max_total_thrust_n)
        self.noise_n = LOAD_CELL_NOISE_FRAC * max_total if noise_n is None else float(noise_n)
        if not (math.isfinite(self.noise_n) and self.noise_n >= 0.0):
            raise ValueError(f"load cell noise must be finite and >= 0, got {self.noise_n!r}")
        # own stream, independent of the core's sensor noise (which is spawned from the same seed)
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5354414E44]))
        self.readings = 0

    def true_thrust_n(self) -> float:
        w = np.asarray(self.core.truth()["rotor_speed_rad_s"], dtype=float)
        return float(self.kf * np.dot(w, w))

    def read_n(self) -> float:
        self.readings += 1
        return self.true_thrust_n() + (float(self.rng.normal(0.0, self.noise_n)) if self.noise_n > 0.0 else 0.0)


__all__ = ["LOAD_CELL_NOISE_FRAC", "STAND_VALUE_NAME", "LoadCell", "StandClamp"]
