"""Thrust stand: the vehicle clamped to a load cell, motors commanded, total thrust measured with noise.

Pure (no I/O).  The clamp is an external downward force far above the vehicle's maximum thrust, so the
ground contact holds the airframe still while the real motor model (lag, curve, saturation) runs; the
"load cell" reads the sum of the rotor thrusts plus Gaussian noise from a seeded generator.  This is the
identification rig of the Crazyflie MPC paper (commands swept, thrust measured, a fit of the two).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_profiles.schema import Profile

from .physics.plant import PlantSim


@dataclass(frozen=True)
class StandSample:
    u_norm: float
    raw: float
    thrust_n: float
    """Measured total thrust (load cell, with noise)."""
    true_thrust_n: float


class ThrustStand:
    def __init__(self, profile: Profile, seed: int = 0, load_cell_noise_n: float | None = None,
                 settle_s: float = 0.6, average_s: float = 0.2) -> None:
        self.profile = profile
        self.sim = PlantSim(profile, seed=seed)
        self.rng = np.random.default_rng(seed)
        max_total = float(profile.vehicle.max_total_thrust_n)
        # default: 0.2 % of full scale, a typical strain-gauge load cell
        self.noise_n = 0.002 * max_total if load_cell_noise_n is None else float(load_cell_noise_n)
        if not self.noise_n >= 0.0:
            raise ValueError("load_cell_noise_n must be >= 0")
        self.settle_steps = max(1, round(settle_s * profile.sim.physics_rate_hz))
        self.avg_steps = max(1, round(average_s * profile.sim.physics_rate_hz))
        self.sim.set_external_wrench(force_ned_n=(0.0, 0.0, 10.0 * max_total + 10.0))

    @property
    def n_motors(self) -> int:
        return self.sim.n_rotors

    def measure(self, u_norm: float) -> StandSample:
        """Command every motor to ``u_norm``, wait for the motors to settle, average the load cell."""
        if not np.isfinite(u_norm) or not 0.0 <= u_norm <= 1.0:
            raise ValueError(f"thrust stand: command must be in [0, 1], got {u_norm!r}")
        self.sim.set_motor_commands(np.full(self.n_motors, float(u_norm)))
        self.sim.step(self.settle_steps)
        readings = []
        true = 0.0
        chunk = max(1, self.avg_steps // 20)
        for _ in range(20):
            self.sim.step(chunk)
            true = float(np.sum(self.sim.rotor_thrust_n))
            readings.append(true + self.rng.normal(0.0, self.noise_n) if self.noise_n > 0 else true)
        raw = float(self.profile.plant.command.normalized_to_raw(u_norm))
        return StandSample(float(u_norm), raw, float(np.mean(readings)), true)
