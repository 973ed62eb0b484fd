"""``px4``: the PX4 baseline.  Streams the reference (position, velocity, acceleration feed-forward, yaw)
as SET_POSITION_TARGET_LOCAL_NED; the vehicle's onboard PX4 cascade does the control."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from firmware_profiles.specs import Param, PluginInfo

from ._util import jsonable
from .base import PositionTarget, Reference, VehicleState


class Px4Baseline:
    name = "px4"
    command_kind = PositionTarget.kind

    def __init__(self, profile: Any = None, *, velocity_ff: bool = True, acceleration_ff: bool = True,
                 yaw_rate_ff: bool = True, **vehicle: Any) -> None:
        bad = set(vehicle) - {"mass_kg", "inertia_diag_kg_m2", "max_total_thrust_n", "max_torque_nm"}
        if bad:
            raise ValueError(f"px4: unknown parameter(s) {sorted(bad)}")
        del profile  # the onboard cascade knows the vehicle
        self.velocity_ff = bool(velocity_ff)
        self.acceleration_ff = bool(acceleration_ff)
        self.yaw_rate_ff = bool(yaw_rate_ff)
        self._last: dict[str, Any] = {}

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self._last = {}

    def step(self, state: VehicleState, reference: Reference, dt_s: float) -> PositionTarget:
        pos = np.array(reference.pos_ned_m, dtype=float)
        err = pos - np.asarray(state.pos_ned_m, dtype=float)
        self._last = {"pos_err_ned_m": [float(e) for e in err]}
        return PositionTarget(
            pos_ned_m=pos,
            vel_ned_m_s=np.array(reference.vel_ned_m_s, dtype=float) if self.velocity_ff else None,
            acc_ned_m_s2=np.array(reference.acc_ned_m_s2, dtype=float) if self.acceleration_ff else None,
            yaw_rad=float(reference.yaw_rad),
            yaw_rate_rad_s=float(reference.yaw_rate_rad_s) if self.yaw_rate_ff else None,
        )

    def internals(self) -> Mapping[str, Any]:
        return jsonable(self._last)

    def config(self) -> Mapping[str, Any]:
        return {"controller": self.name, "velocity_ff": self.velocity_ff,
                "acceleration_ff": self.acceleration_ff, "yaw_rate_ff": self.yaw_rate_ff}


PLUGINS = (
    PluginInfo("controller", "px4", Px4Baseline, (
        Param("velocity_ff", bool, True, "", "send the reference velocity"),
        Param("acceleration_ff", bool, True, "", "send the reference acceleration"),
        Param("yaw_rate_ff", bool, True, "", "send the reference yaw rate"),
    ), "PX4 baseline: streams the reference as a position target (onboard cascade)"),
)
