"""Disturbance template: copy this file to add a disturbance (register it at the end of
``disturbances.py``, or from a package of your own through the ``flightsvc.disturbances`` entry-point
group naming the class; then add its test).

A disturbance has the :class:`simplant.physics.disturbances.Disturbance` shape: ``sample(t0_us, dt_us, k,
state)`` returns ``(force_ned_n, torque_frd_nm, wind_ned_m_s)``, each ``(k, 3)``, row ``i`` at
``t0_us + i * dt_us`` (integer microseconds, so the result does not depend on how a run is split into
batches).  Its keyword constructor parameters are its spec keys (``disturbance_template:peak_n=0.3``); a
parameter named ``mass_kg`` / ``inertia_kg_m2`` receives the true plant's instead.

This one is a half-sine gust: ``F = peak_n sin(pi (t - start_s) / width_s)`` along north for
``start_s <= t < start_s + width_s``.
"""

from __future__ import annotations

import numpy as np


class HalfSineGust:
    """Half-sine force pulse along north (the disturbance template)."""

    name = "disturbance_template"

    def __init__(self, *, peak_n: float = 0.2, start_s: float = 1.0, width_s: float = 0.5) -> None:
        if not (np.isfinite(peak_n) and width_s > 0.0):
            raise ValueError(f"disturbance_template: need a finite peak_n and width_s > 0, got {peak_n}, {width_s}")
        self.peak_n, self.start_s, self.width_s = float(peak_n), float(start_s), float(width_s)

    def sample(self, t0_us: int, dt_us: int, k: int, state: np.ndarray):
        t = (int(t0_us) + int(dt_us) * np.arange(k, dtype=np.int64)) * 1e-6 - self.start_s
        on = (t >= 0.0) & (t < self.width_s)
        force = np.zeros((k, 3))
        force[:, 0] = np.where(on, self.peak_n * np.sin(np.pi * t / self.width_s), 0.0)
        return force, np.zeros((k, 3)), np.zeros((k, 3))
