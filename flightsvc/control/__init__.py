"""Pure controllers (no I/O, no clock) and their registry.

``make_controller("lqi:weights=paper", profile, **params)`` builds one from a spec string;
``CONTROLLER_REGISTRY`` holds the declarations (built-ins and ``flightsvc.controllers`` entry points),
``CONTROLLERS`` maps names to classes.  Every
controller implements :class:`flightsvc.control.base.Controller`.
"""

from __future__ import annotations

from .base import (
    AttitudeThrust,
    Command,
    Controller,
    PositionTarget,
    RatesThrust,
    Reference,
    ThrustTorques,
    VehicleState,
)
from .lqr import Lqi, Lqr
from .model import PAPER_VEHICLE, NominalVehicle
from .pid import CascadedPid
from .px4 import Px4Baseline
from .registry import (
    CONTROLLER_REGISTRY,
    CONTROLLERS,
    SAFETY_FILTER_REGISTRY,
    UnknownControllerError,
    make_controller,
    make_safety_filter,
)

__all__ = [
    "CONTROLLERS",
    "CONTROLLER_REGISTRY",
    "PAPER_VEHICLE",
    "SAFETY_FILTER_REGISTRY",
    "AttitudeThrust",
    "CascadedPid",
    "Command",
    "Controller",
    "Lqi",
    "Lqr",
    "NominalVehicle",
    "PositionTarget",
    "Px4Baseline",
    "RatesThrust",
    "Reference",
    "ThrustTorques",
    "UnknownControllerError",
    "VehicleState",
    "make_controller",
    "make_safety_filter",
]
