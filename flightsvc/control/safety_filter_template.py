"""Safety filter template: copy this file to add a safety filter (then add its test).

A safety filter has the :class:`flightsvc.control.safety.SafetyFilter` shape: it declares the command kinds
it understands and returns the command to send.  Modules of ``flightsvc/control`` with a ``PLUGINS`` tuple
are registered; a package of your own uses the ``flightsvc.safety_filters`` entry-point group.
``--safety safety_filter_template:max_thrust_fraction=0.5`` then wraps the controller.

This one clips the collective thrust to a fraction of the vehicle's maximum.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from firmware_profiles.specs import Param, PluginInfo

from .base import AttitudeThrust, Command, RatesThrust, Reference, ThrustTorques, VehicleState
from .model import nominal_vehicle


class ThrustCap:
    """Caps the collective thrust at max_thrust_fraction of the vehicle's maximum (the safety filter template)."""

    name = "safety_filter_template"
    command_kinds = frozenset({ThrustTorques.kind, AttitudeThrust.kind, RatesThrust.kind})
    PARAMS = (Param("max_thrust_fraction", float, 0.8, "", "cap as a fraction of max_total_thrust_n", low=0.0),)

    def __init__(self, profile: Any = None, *, max_thrust_fraction: float = 0.8) -> None:
        self.max_thrust_n = float(max_thrust_fraction) * nominal_vehicle(profile).max_total_thrust_n
        self.max_thrust_fraction = float(max_thrust_fraction)
        self._acted = False

    def reset(self, state: VehicleState, reference: Reference) -> None:
        self._acted = False

    def filter(self, state: VehicleState, reference: Reference, command: Command, dt_s: float) -> Command:
        assert isinstance(command, ThrustTorques | AttitudeThrust | RatesThrust)
        self._acted = bool(command.thrust_n > self.max_thrust_n)
        return dataclasses.replace(command, thrust_n=self.max_thrust_n) if self._acted else command

    def internals(self) -> Mapping[str, Any]:
        return {"acted": self._acted}

    def config(self) -> Mapping[str, Any]:
        return {"safety_filter": self.name, "max_thrust_fraction": self.max_thrust_fraction,
                "max_thrust_n": self.max_thrust_n}


PLUGINS = (PluginInfo("safety filter", ThrustCap.name, ThrustCap, ThrustCap.PARAMS,
                      "thrust cap (the safety filter template)", hidden=True),)
