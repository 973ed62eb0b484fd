"""The shape both compiled thrust + torque laws share: a packed vector stepped by one entry kernel."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .._util import call_thrust_torque_entry
from ..base import Reference, ThrustTorques, VehicleState


class PackedThrustTorqueLaw:
    """Owns ``_mem`` (the kernel's packed vector), ``_memory`` (the view of it that ``reset`` clears: the
    integrators) and the entry kernel that steps it; subclasses lay out the vector and read its outputs."""

    _mem: np.ndarray
    _memory: np.ndarray
    _entry: Callable[..., float]
    _stepped: bool = False

    def reset(self) -> None:
        self._memory[:] = 0.0
        self._stepped = False

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> ThrustTorques:
        torque = np.empty(3)
        thrust = call_thrust_torque_entry(self._entry, state, reference, dt_s, self._mem, torque)
        self._stepped = True
        return ThrustTorques(thrust, torque)
